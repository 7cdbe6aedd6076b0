//! Identification of a vehicle's velocity loop from its own flight: per axis group, a first-order
//! lag with dead time and gain (FOPDT), `τ ẏ(t) = K u(t − θ) − y(t)`, from the velocity
//! setpoints sent (`u`) and the velocity measured (`y`).
//!
//! The fit, on the data resampled to its median period `T`:
//! 1. for every whole dead time `d T` (0 to [`MAX_DEAD_TIME_S`]), the equation-error (ARX) least
//!    squares `y[k+1] = a y[k] + b u[k−d]` gives `τ = −T / ln a`, `K = b / (1 − a)`; the `d` whose
//!    model, simulated from the measured `u` alone, is closest to the measured `y` starts
//! 2. a Nelder–Mead search of (τ, K, θ), θ continuous (the input interpolated between samples),
//!    minimising that simulation error (output error: unbiased by the measurement noise that
//!    biases step 1).
//!
//! The fit's quality is the normalised one of system identification, `100 (1 − ‖y − ŷ‖ /
//! ‖y − ȳ‖)` %; the excitation is the setpoints' spread. Data that cannot identify the model
//! (too short, too little excitation, a fit below [`MIN_FIT_PCT`], or parameters outside a
//! physical range) is refused with the reason.

use serde::Serialize;

/// The longest dead time searched, s.
pub const MAX_DEAD_TIME_S: f64 = 0.5;
/// The least data, s, over all segments.
pub const MIN_DURATION_S: f64 = 3.0;
/// The least setpoint standard deviation, m/s (or rad/s).
pub const MIN_EXCITATION: f64 = 0.05;
/// The least fit accepted, %.
pub const MIN_FIT_PCT: f64 = 70.0;

/// One contiguous stretch of samples of one axis: (time s, setpoint, measured).
pub type Segment = Vec<(f64, f64, f64)>;

/// An identified first-order lag with dead time and gain.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Fopdt {
    pub tau_s: f64,
    pub dead_time_s: f64,
    pub gain: f64,
    /// Normalised fit of the simulated response to the measured one, % (100: exact).
    pub fit_pct: f64,
}

/// What the data offered.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Excitation {
    pub samples: usize,
    pub duration_s: f64,
    pub period_s: f64,
    /// The setpoints' standard deviation and range.
    pub setpoint_std: f64,
    pub setpoint_min: f64,
    pub setpoint_max: f64,
}

/// The outcome for one axis group.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Identified {
    pub excitation: Excitation,
    /// The model, when the data supports one.
    pub model: Option<Fopdt>,
    /// Why there is no model.
    pub refused: Option<String>,
}

/// A segment resampled on a uniform grid of period `t`: (setpoints, measurements).
struct Uniform {
    u: Vec<f64>,
    y: Vec<f64>,
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    v.retain(|x| x.is_finite());
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

/// Linear interpolation of `seg` at the grid `t0 + k T`.
fn resample(seg: &Segment, period: f64) -> Uniform {
    let (mut u, mut y) = (Vec::new(), Vec::new());
    let Some(&(t0, _, _)) = seg.first() else {
        return Uniform { u, y };
    };
    let t_end = seg.last().map_or(t0, |s| s.0);
    let mut j = 0;
    let mut k = 0usize;
    loop {
        let t = t0 + k as f64 * period;
        if t > t_end + 1e-9 {
            break;
        }
        while j + 1 < seg.len() && seg[j + 1].0 < t {
            j += 1;
        }
        let (a, b) = (seg[j], seg[(j + 1).min(seg.len() - 1)]);
        let f = if b.0 > a.0 {
            ((t - a.0) / (b.0 - a.0)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        u.push(a.1 + f * (b.1 - a.1));
        y.push(a.2 + f * (b.2 - a.2));
        k += 1;
    }
    Uniform { u, y }
}

/// The input `theta / T` samples back, interpolated (before the segment's start: its first).
fn delayed(u: &[f64], k: usize, shift: f64) -> f64 {
    let d = shift.floor();
    let f = shift - d;
    let at = |i: f64| -> f64 {
        let i = k as f64 - i;
        if i < 0.0 {
            u[0]
        } else {
            u[(i as usize).min(u.len() - 1)]
        }
    };
    (1.0 - f) * at(d) + f * at(d + 1.0)
}

/// The simulated response's squared error over every segment (each starts at its measured
/// first value).
fn output_error(segs: &[Uniform], period: f64, tau: f64, gain: f64, theta: f64) -> f64 {
    if !(tau > 0.0 && gain.is_finite() && theta >= 0.0) {
        return f64::INFINITY;
    }
    let a = (-period / tau).exp();
    let b = gain * (1.0 - a);
    let shift = theta / period;
    let mut sse = 0.0;
    for s in segs {
        let mut yh = s.y[0];
        for k in 0..s.y.len() - 1 {
            yh = a * yh + b * delayed(&s.u, k, shift);
            let e = s.y[k + 1] - yh;
            sse += e * e;
        }
    }
    sse
}

/// The ARX estimate for a whole dead time of `d` samples: (a, b).
fn arx(segs: &[Uniform], d: usize) -> Option<(f64, f64)> {
    let (mut syy, mut syu, mut suu, mut sy1y, mut sy1u) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for s in segs {
        for k in d..s.y.len() - 1 {
            let (y, u, y1) = (s.y[k], s.u[k - d], s.y[k + 1]);
            syy += y * y;
            syu += y * u;
            suu += u * u;
            sy1y += y1 * y;
            sy1u += y1 * u;
        }
    }
    let det = syy * suu - syu * syu;
    if det.abs() < 1e-12 {
        return None;
    }
    let a = (sy1y * suu - sy1u * syu) / det;
    let b = (syy * sy1u - syu * sy1y) / det;
    (a > 0.0 && a < 1.0 && b.is_finite()).then_some((a, b))
}

/// Nelder–Mead over (ln τ, K, θ) from `x0`.
fn refine(segs: &[Uniform], period: f64, x0: [f64; 3]) -> ([f64; 3], f64) {
    let f = |x: &[f64; 3]| {
        let theta = x[2];
        if !(0.0..=MAX_DEAD_TIME_S).contains(&theta) {
            return f64::INFINITY;
        }
        output_error(segs, period, x[0].exp(), x[1], theta)
    };
    let steps = [0.2, 0.1 * x0[1].abs().max(0.1), period.max(0.01)];
    let mut simplex: Vec<([f64; 3], f64)> = (0..4)
        .map(|i| {
            let mut x = x0;
            if i > 0 {
                x[i - 1] += steps[i - 1];
            }
            (x, f(&x))
        })
        .collect();
    for _ in 0..400 {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let (best, worst) = (simplex[0].1, simplex[3].1);
        if (worst - best).abs() <= 1e-12 * (1.0 + best.abs()) {
            break;
        }
        let mut c = [0.0; 3];
        for (x, _) in &simplex[..3] {
            for i in 0..3 {
                c[i] += x[i] / 3.0;
            }
        }
        let w = simplex[3].0;
        let at = |t: f64| -> [f64; 3] { [0, 1, 2].map(|i| c[i] + t * (w[i] - c[i])) };
        let r = at(-1.0);
        let fr = f(&r);
        if fr < simplex[0].1 {
            let e = at(-2.0);
            let fe = f(&e);
            simplex[3] = if fe < fr { (e, fe) } else { (r, fr) };
        } else if fr < simplex[2].1 {
            simplex[3] = (r, fr);
        } else {
            let k = at(if fr < simplex[3].1 { -0.5 } else { 0.5 });
            let fk = f(&k);
            if fk < simplex[3].1.min(fr) {
                simplex[3] = (k, fk);
            } else {
                let b = simplex[0].0;
                for s in simplex.iter_mut().skip(1) {
                    s.0 = [0, 1, 2].map(|i| b[i] + 0.5 * (s.0[i] - b[i]));
                    s.1 = f(&s.0);
                }
            }
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    simplex[0]
}

fn excitation(segs: &[Segment], period: f64) -> Excitation {
    let us: Vec<f64> = segs.iter().flatten().map(|s| s.1).collect();
    let n = us.len().max(1) as f64;
    let mean = us.iter().sum::<f64>() / n;
    let var = us.iter().map(|u| (u - mean).powi(2)).sum::<f64>() / n;
    Excitation {
        samples: us.len(),
        duration_s: segs
            .iter()
            .filter_map(|s| Some(s.last()?.0 - s.first()?.0))
            .sum(),
        period_s: period,
        setpoint_std: var.sqrt(),
        setpoint_min: us.iter().copied().fold(f64::INFINITY, f64::min),
        setpoint_max: us.iter().copied().fold(f64::NEG_INFINITY, f64::max),
    }
}

/// Identifies one axis group from its segments (each axis's stretches, pooled).
pub fn identify(segments: &[Segment]) -> Identified {
    let segs: Vec<&Segment> = segments.iter().filter(|s| s.len() >= 3).collect();
    let dts: Vec<f64> = segs
        .iter()
        .flat_map(|s| s.windows(2).map(|w| w[1].0 - w[0].0))
        .filter(|d| *d > 0.0)
        .collect();
    let period = median(dts).unwrap_or(0.0);
    let owned: Vec<Segment> = segs.iter().map(|s| (*s).clone()).collect();
    let ex = excitation(&owned, period);
    let refuse = |why: String| Identified {
        excitation: ex,
        model: None,
        refused: Some(why),
    };
    if period.is_nan() || period <= 0.0 || ex.duration_s < MIN_DURATION_S {
        return refuse(format!(
            "{:.1} s of data: at least {MIN_DURATION_S} s of setpoints and measured velocities are needed",
            ex.duration_s
        ));
    }
    if ex.setpoint_std.is_nan() || ex.setpoint_std < MIN_EXCITATION {
        return refuse(format!(
            "the setpoints barely change (standard deviation {:.3}, at least {MIN_EXCITATION} is needed): fly steps or a chirp on that axis",
            ex.setpoint_std
        ));
    }
    let uni: Vec<Uniform> = owned
        .iter()
        .map(|s| resample(s, period))
        .filter(|u| u.y.len() >= 3)
        .collect();
    let max_d = (MAX_DEAD_TIME_S / period).floor() as usize;
    let start = (0..=max_d)
        .filter_map(|d| {
            let (a, b) = arx(&uni, d)?;
            let (tau, gain, theta) = (-period / a.ln(), b / (1.0 - a), d as f64 * period);
            Some((
                [tau.ln(), gain, theta],
                output_error(&uni, period, tau, gain, theta),
            ))
        })
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let Some((x0, _)) = start else {
        return refuse(
            "no first-order response fits: the velocity does not follow the setpoints".into(),
        );
    };
    let (x, sse) = refine(&uni, period, x0);
    let (tau, gain, theta) = (x[0].exp(), x[1], x[2]);
    let ys: Vec<f64> = uni.iter().flat_map(|s| s.y[1..].iter().copied()).collect();
    let mean = ys.iter().sum::<f64>() / ys.len().max(1) as f64;
    let total: f64 = ys.iter().map(|y| (y - mean).powi(2)).sum();
    let fit = 100.0 * (1.0 - (sse / total).sqrt());
    let model = Fopdt {
        tau_s: tau,
        dead_time_s: theta,
        gain,
        fit_pct: fit,
    };
    if fit.is_nan() || fit < MIN_FIT_PCT {
        return Identified {
            refused: Some(format!(
                "the best first-order model fits {fit:.1} % (at least {MIN_FIT_PCT} % is needed): the response is not a lag with dead time, or the data is too noisy"
            )),
            ..refuse(String::new())
        };
    }
    if !(0.01..=5.0).contains(&tau) || !(0.2..=5.0).contains(&gain) {
        return refuse(format!(
            "τ {tau:.3} s, gain {gain:.2}: outside 0.01–5 s and 0.2–5, not a vehicle's velocity loop"
        ));
    }
    Identified {
        excitation: ex,
        model: Some(model),
        refused: None,
    }
}

/// The model's response to the segment's setpoints (from its first measured value), at the
/// segment's own times: for the plot of measured against modelled.
pub fn simulate(m: &Fopdt, seg: &Segment) -> Vec<(f64, f64)> {
    let mut out = Vec::with_capacity(seg.len());
    let Some(&(t0, _, y0)) = seg.first() else {
        return out;
    };
    let mut y = y0;
    let mut t = t0;
    out.push((t0, y0));
    // The input θ ago, from the samples (held between them).
    let u_at = |at: f64| -> f64 {
        let i = seg.partition_point(|s| s.0 <= at);
        seg[i.saturating_sub(1)].1
    };
    for s in &seg[1..] {
        let h = s.0 - t;
        if h > 0.0 {
            let a = (-h / m.tau_s).exp();
            y = a * y + m.gain * (1.0 - a) * u_at(t - m.dead_time_s);
        }
        t = s.0;
        out.push((t, y));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A lag plant with dead time and gain, driven by random steps every 0.6–1.5 s, sampled
    /// every `period` s, measured with a Gaussian noise of `noise` m/s.
    fn fly(tau: f64, theta: f64, gain: f64, period: f64, noise: f64, seed: u64) -> Segment {
        let mut rng = crate::sim::rng::Rng::new(seed);
        let h = 0.001;
        let mut v = 0.0;
        let mut u = 0.0;
        let mut next = 0.0;
        let mut hist: std::collections::VecDeque<(f64, f64)> = Default::default();
        let mut out = Vec::new();
        let mut t = 0.0;
        let mut sample = 0.0;
        while t < 20.0 {
            // The setpoint changes at a step, as the daemon's does, and holds until the next.
            if t >= next && t >= sample {
                u = rng.range(-1.0, 1.0);
                next = t + rng.range(0.6, 1.5);
            }
            hist.push_back((t, u));
            while hist.len() > 1 && hist[1].0 <= t - theta {
                hist.pop_front();
            }
            let applied = if t >= theta { hist[0].1 } else { 0.0 };
            v += h / tau * (gain * applied - v);
            if t >= sample {
                let n = noise * (rng.gaussian());
                out.push((t, u, v + n));
                sample += period;
            }
            t += h;
        }
        out
    }

    #[test]
    fn a_lag_with_dead_time_and_gain_is_found_within_10_percent() {
        for (i, &(tau, theta, gain)) in [
            (0.1, 0.0, 1.0),
            (0.3, 0.04, 0.8),
            (0.5, 0.08, 1.3),
            (0.8, 0.02, 0.7),
            (1.0, 0.26, 1.0),
        ]
        .iter()
        .enumerate()
        {
            for noise in [0.0, 0.01] {
                let seg = fly(tau, theta, gain, 0.01, noise, 7 + i as u64);
                let r = identify(&[seg]);
                let m = r.model.unwrap_or_else(|| panic!("{:?}", r.refused));
                let close = |a: f64, b: f64, tol: f64| (a - b).abs() <= tol;
                assert!(
                    close(m.tau_s, tau, 0.1 * tau),
                    "τ {m:?} for {tau} {theta} {gain}"
                );
                assert!(
                    close(m.gain, gain, 0.1 * gain),
                    "K {m:?} for {tau} {theta} {gain}"
                );
                assert!(
                    close(m.dead_time_s, theta, (0.1 * theta).max(0.005)),
                    "θ {m:?} for {tau} {theta} {gain}"
                );
                assert!(m.fit_pct > 90.0, "{m:?}");
            }
        }
    }

    #[test]
    fn data_that_cannot_identify_is_refused_with_the_reason() {
        let flat: Segment = (0..2000).map(|k| (k as f64 * 0.01, 0.2, 0.2)).collect();
        let r = identify(&[flat]);
        assert!(r.model.is_none());
        assert!(r.refused.unwrap().contains("barely change"));
        let short = fly(0.3, 0.02, 1.0, 0.01, 0.0, 1)[..150].to_vec();
        assert!(identify(&[short]).refused.unwrap().contains("at least 3 s"));
        // The velocity unrelated to the setpoints: no lag explains it.
        let mut rng = crate::sim::rng::Rng::new(3);
        let noise: Segment = fly(0.3, 0.02, 1.0, 0.01, 0.0, 2)
            .into_iter()
            .map(|(t, u, _)| (t, u, rng.range(-1.0, 1.0)))
            .collect();
        let r = identify(&[noise]);
        assert!(r.model.is_none(), "{r:?}");
    }

    #[test]
    fn the_modelled_response_follows_the_measured_one() {
        let seg = fly(0.4, 0.05, 0.9, 0.01, 0.0, 5);
        let m = identify(std::slice::from_ref(&seg)).model.unwrap();
        let sim = simulate(&m, &seg);
        let worst = seg
            .iter()
            .zip(&sim)
            .map(|(a, b)| (a.2 - b.1).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.05, "{worst}");
    }
}
