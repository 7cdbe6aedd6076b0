//! `epfc-safe` gains from an identified velocity loop ([`super::identify::Fopdt`]).
//!
//! Near its goal `epfc-safe` is `u = λ1 e − λ2 v` (plus the target's velocity as feed-forward)
//! on the vehicle's `τ v̇ = K u(t − θ) − v`. Without the dead time that is the second-order
//! `τ s² + (1 + Kλ2) s + Kλ1`, damped by ζ = (1 + Kλ2) / (2√(τKλ1)); `epfc-safe` computes λ2
//! from ζ, `lag_s` and `plant_gain` ([`crate::control::safe::SafeParams::lambda2`]). The design:
//!
//! - `lag_s` = τ + θ (the safety filter's lag, and the damping's: a dead time slows the
//!   response as a lag does), `plant_gain` = K, ζ = [`DAMPING`] (no overshoot);
//! - λ1 the largest of a grid up to [`MAX_LAMBDA1`] whose loop, with the dead time θ and half the
//!   controller period (the command is held for it), keeps a phase margin of at least
//!   [`MIN_PHASE_MARGIN_DEG`] and a gain margin of at least [`MIN_GAIN_MARGIN`] — the outer loop
//!   `L = λ1 P / (s (1 + λ2 P))` and the inner velocity damping `λ2 P` both;
//! - η3, the approach-rate repulsion, is velocity feedback too (`η3 f w ρ̇ n̂`: up to η3 along
//!   an obstacle's direction while the drone closes on it), on top of λ2: it gets what is left
//!   of the velocity damping's gain margin, `η3 = K_u / MIN_GAIN_MARGIN − λ2` with `K_u` the
//!   gain at which `K_u P` alone reaches −180°, at most [`MAX_ETA3`] (the paper's, for a plant
//!   without dead time). With the paper's η3 = 3, a vehicle with a 0.2 s dead time rings near
//!   obstacles until its legs time out.
//!
//! The margins are evaluated on the frequency response, numerically.

use super::identify::Fopdt;
use serde::Serialize;

/// The damping ratio designed for: critically damped (the control goal: no overshoot).
pub const DAMPING: f64 = 1.0;
/// The loop gain Kλ1 is never above this, 1/s (the paper's λ1 on its unit-gain plant, with
/// which the obstacle terms were designed).
pub const MAX_LAMBDA1: f64 = 5.0;
/// The least λ1 proposed, 1/s: a loop that needs less is refused.
pub const MIN_LAMBDA1: f64 = 0.3;
pub const MIN_PHASE_MARGIN_DEG: f64 = 60.0;
/// As a factor (6 dB).
pub const MIN_GAIN_MARGIN: f64 = 2.0;
/// The most approach-rate repulsion η3 proposed (the paper's).
pub const MAX_ETA3: f64 = 3.0;

/// The gains derived, with the margins they keep.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Tuned {
    pub lambda1: f64,
    pub damping_ratio: f64,
    pub lag_s: f64,
    pub plant_gain: f64,
    /// The approach-rate repulsion η3 the velocity damping's margin leaves room for.
    pub eta3: f64,
    /// The λ2 these give (`epfc-safe` computes it itself from the above).
    pub lambda2: f64,
    pub phase_margin_deg: f64,
    pub gain_margin: f64,
    /// The velocity damping loop's own gain margin.
    pub inner_gain_margin: f64,
    pub crossover_rad_s: f64,
}

/// λ2 for `lambda1` on the model (as `SafeParams::lambda2` computes it).
fn lambda2(m: &Fopdt, lambda1: f64, lag: f64) -> f64 {
    ((2.0 * DAMPING * (lag * m.gain * lambda1).sqrt() - 1.0) / m.gain).max(0.0)
}

/// A complex number as (re, im).
type C = (f64, f64);

fn mul(a: C, b: C) -> C {
    (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0)
}

fn div(a: C, b: C) -> C {
    let d = b.0 * b.0 + b.1 * b.1;
    ((a.0 * b.0 + a.1 * b.1) / d, (a.1 * b.0 - a.0 * b.1) / d)
}

/// The margins of a loop given by its response at ω, on a log grid: (phase margin °, gain
/// margin, crossover rad/s). The phase is unwrapped along the grid.
fn margins(l: impl Fn(f64) -> C) -> (f64, f64, f64) {
    let (mut pm, mut gm, mut wc) = (180.0, f64::INFINITY, 0.0);
    let mut prev: Option<(f64, f64, f64)> = None; // (ω, |L|, unwrapped phase °)
    let mut offset = 0.0;
    let mut last_raw = 0.0;
    for i in 0..=4000 {
        let w = 10f64.powf(-2.0 + 5.0 * i as f64 / 4000.0);
        let z = l(w);
        let mag = z.0.hypot(z.1);
        let raw = z.1.atan2(z.0).to_degrees();
        if prev.is_some() {
            let d = raw - last_raw;
            if d > 180.0 {
                offset -= 360.0;
            } else if d < -180.0 {
                offset += 360.0;
            }
        }
        last_raw = raw;
        let ph = raw + offset;
        if let Some((w0, m0, p0)) = prev {
            if m0 >= 1.0 && mag < 1.0 && wc == 0.0 {
                wc = w0;
                pm = 180.0 + p0;
            }
            if p0 > -180.0 && ph <= -180.0 && gm.is_infinite() {
                gm = 1.0 / m0.max(1e-12);
            }
            let _ = w0;
        }
        prev = Some((w, mag, ph));
    }
    (pm, gm, wc)
}

/// The gains for `m`, the controller stepping every `period_s`; `None` when no λ1 of at least
/// [`MIN_LAMBDA1`] keeps the margins.
pub fn derive(m: &Fopdt, period_s: f64) -> Option<Tuned> {
    let lag = m.tau_s + m.dead_time_s;
    let theta = m.dead_time_s + 0.5 * period_s.max(0.0);
    let plant = |w: f64| -> C {
        let lag_term = div((m.gain, 0.0), (1.0, w * m.tau_s));
        mul(lag_term, ((-w * theta).cos(), (-w * theta).sin()))
    };
    // The gain at which the plant alone reaches −180° (none without a dead time).
    let ultimate = {
        let (_, gm, _) = margins(plant);
        gm
    };
    let mut best = None;
    let mut l1 = MIN_LAMBDA1;
    while l1 * m.gain <= MAX_LAMBDA1 + 1e-9 {
        let l2 = lambda2(m, l1, lag);
        let outer = |w: f64| {
            let p = plant(w);
            let inner = (1.0 + l2 * p.0, l2 * p.1);
            div(mul((l1, 0.0), p), mul((0.0, w), inner))
        };
        let (pm, gm, wc) = margins(outer);
        let inner_gm = if l2 > 0.0 {
            margins(|w| {
                let p = plant(w);
                (l2 * p.0, l2 * p.1)
            })
            .1
        } else {
            f64::INFINITY
        };
        if pm >= MIN_PHASE_MARGIN_DEG && gm >= MIN_GAIN_MARGIN && inner_gm >= MIN_GAIN_MARGIN {
            best = Some(Tuned {
                lambda1: l1,
                damping_ratio: DAMPING,
                lag_s: lag,
                plant_gain: m.gain,
                eta3: (ultimate / MIN_GAIN_MARGIN - l2).clamp(0.0, MAX_ETA3),
                lambda2: l2,
                phase_margin_deg: pm,
                gain_margin: gm,
                inner_gain_margin: inner_gm,
                crossover_rad_s: wc,
            });
        }
        l1 = (l1 * 1.02 * 1000.0).round() / 1000.0;
    }
    best
}

/// A TOML value for a JSON scalar (`None`: a null, which TOML leaves out).
fn toml_value(v: &serde_json::Value) -> Option<String> {
    match v {
        serde_json::Value::Bool(b) => Some(b.to_string()),
        serde_json::Value::Number(n) => {
            let f = n.as_f64()?;
            // A float stays a float in TOML (`1.0`, not `1`).
            Some(if n.is_f64() && f.fract() == 0.0 && f.abs() < 1e15 {
                format!("{f:.1}")
            } else {
                n.to_string()
            })
        }
        serde_json::Value::String(s) => serde_json::to_string(s).ok(),
        _ => None,
    }
}

/// One table of the snippet: every key of `base` (the vehicle's flown configuration), the
/// tuned ones replaced, each marked.
fn table(out: &mut String, header: &str, base: &serde_json::Value, tuned: &[(&str, f64)]) {
    out.push_str(header);
    out.push('\n');
    let mut keys: Vec<(String, String, bool)> = base
        .as_object()
        .map(|o| {
            o.iter()
                .filter_map(|(k, v)| Some((k.clone(), toml_value(v)?, false)))
                .collect()
        })
        .unwrap_or_default();
    for (k, v) in tuned {
        let v = format!("{v:.4}");
        match keys.iter_mut().find(|x| x.0 == *k) {
            Some(x) => *x = (k.to_string(), v, true),
            None => keys.push((k.to_string(), v, true)),
        }
    }
    for (k, v, t) in keys {
        out.push_str(&format!("{k} = {v}{}\n", if t { "  # tuned" } else { "" }));
    }
}

/// The configuration snippet for a vehicle: its `[vehicles.gains]` and `[vehicles.safe]`
/// whole (to replace the vehicle's own), from `base_gains` and `base_safe` — the flown
/// configuration (`null`: the tuned keys alone) — with the tuned keys set.
pub fn snippet(
    vehicle: &str,
    m: &Fopdt,
    t: &Tuned,
    base_gains: &serde_json::Value,
    base_safe: &serde_json::Value,
) -> String {
    let mut out = format!(
        "# {vehicle}: identified τ {:.3} s, dead time {:.3} s, gain {:.3} (fit {:.1} %);\n\
         # phase margin {:.0}°, gain margin {:.1}, velocity damping's gain margin {:.1}.\n\
         # These tables replace the vehicle's own (after its [[vehicles]] line).\n",
        m.tau_s,
        m.dead_time_s,
        m.gain,
        m.fit_pct,
        t.phase_margin_deg,
        t.gain_margin,
        t.inner_gain_margin,
    );
    if base_gains.is_null() || base_safe.is_null() {
        out.push_str("# (the flight log has no configuration: the other keys are not shown)\n");
    }
    table(
        &mut out,
        "[vehicles.gains]",
        base_gains,
        &[("lambda1", t.lambda1), ("eta3", t.eta3)],
    );
    table(
        &mut out,
        "[vehicles.safe]",
        base_safe,
        &[
            ("damping_ratio", t.damping_ratio),
            ("lag_s", t.lag_s),
            ("plant_gain", t.plant_gain),
        ],
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(tau: f64, theta: f64, gain: f64) -> Fopdt {
        Fopdt {
            tau_s: tau,
            dead_time_s: theta,
            gain,
            fit_pct: 99.0,
        }
    }

    #[test]
    fn margins_of_a_known_loop() {
        // L = 1/s: crossover 1 rad/s, phase margin 90°, no phase crossover.
        let (pm, gm, wc) = margins(|w| div((1.0, 0.0), (0.0, w)));
        assert!((pm - 90.0).abs() < 0.5 && gm.is_infinite() && (wc - 1.0).abs() < 0.01);
        // L = e^{-s}/s: phase −90° − ω·57.3°: crossover 1, PM 90 − 57.3; −180° at ω = π/2, GM π/2.
        let (pm, gm, _) = margins(|w| div(((-w).cos(), (-w).sin()), (0.0, w)));
        assert!((pm - (90.0 - 57.3)).abs() < 0.6, "{pm}");
        assert!((gm - std::f64::consts::FRAC_PI_2).abs() < 0.01, "{gm}");
    }

    #[test]
    fn a_slower_or_later_vehicle_gets_gentler_gains_with_the_margins_kept() {
        let fast = derive(&model(0.1, 0.0, 1.0), 0.01).unwrap();
        let slow = derive(&model(1.0, 0.0, 1.0), 0.01).unwrap();
        let late = derive(&model(0.3, 0.3, 1.0), 0.01).unwrap();
        for t in [fast, slow, late] {
            assert!(t.phase_margin_deg >= MIN_PHASE_MARGIN_DEG, "{t:?}");
            assert!(t.gain_margin >= MIN_GAIN_MARGIN, "{t:?}");
        }
        assert!(late.lambda1 < fast.lambda1, "{late:?} {fast:?}");
        // A fast vehicle needs almost no velocity damping; a slow one much.
        assert!(
            fast.lambda2 < 0.5 && slow.lambda2 > 1.5,
            "{fast:?} {slow:?}"
        );
        // A dead time that no gain survives is refused.
        assert!(derive(&model(0.1, 2.0, 1.0), 0.01).is_none());
    }

    /// η3 takes what the velocity damping's gain margin leaves: the paper's 3 on a plant with
    /// no dead time worth the name, much less behind a 0.2 s one, and with it the damping loop
    /// `(λ2 + η3) P` still keeps its margin.
    #[test]
    fn the_approach_rate_repulsion_fits_in_the_velocity_dampings_margin() {
        let prompt = derive(&model(1.0, 0.0, 1.0), 0.004).unwrap();
        assert_eq!(prompt.eta3, MAX_ETA3, "{prompt:?}");
        let m = model(0.23, 0.2, 1.06);
        let late = derive(&m, 0.004).unwrap();
        assert!(late.eta3 < 0.5, "{late:?}");
        let theta = m.dead_time_s + 0.002;
        let k = late.lambda2 + late.eta3;
        let (_, gm, _) = margins(|w| {
            let p = mul(
                div((m.gain, 0.0), (1.0, w * m.tau_s)),
                ((-w * theta).cos(), (-w * theta).sin()),
            );
            (k * p.0, k * p.1)
        });
        assert!(gm >= MIN_GAIN_MARGIN - 1e-3, "{gm} for {late:?}");
    }
}
