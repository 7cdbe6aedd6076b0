//! Performance metrics, one definition everywhere (sim, tests, flight-log reports), exactly as
//! DESIGN.md defines them:
//!
//! - **Step k**: the reference jumps from r_{k−1} to r_k at t_k, Δ = r_k − r_{k−1}; its window lasts
//!   until the next switch. An axis is evaluated only when |Δ_a| ≥ 0.05 m; error e_a = p_a − r_{k,a}.
//! - **Overshoot %** = 100·max(0, max_window sgn(Δ_a)·e_a)/|Δ_a|.
//! - **Settling time (2 %)**: band 0.02·|Δ_a|; the time from t_k to the first sample after the last
//!   one outside the band; "not settled" (`None`) if the window ends outside the band.
//! - **Minimum clearance**: min over time and obstacles of (distance − obstacle radius − vehicle
//!   radius), on the segments between samples (relative motion linear between samples), so a fast
//!   pass between two samples is not missed.

use crate::geometry::Vec3;
use serde::Serialize;

/// Steps smaller than this on an axis are not evaluated on that axis, m.
pub const MIN_STEP_M: f64 = 0.05;
/// Settling band, as a fraction of the step.
pub const SETTLING_BAND: f64 = 0.02;

/// A reference switch: at `t_s` the reference jumps from `from` to `to`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Switch {
    pub t_s: f64,
    pub from: Vec3,
    pub to: Vec3,
}

/// Metrics of one axis of one step.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct AxisMetrics {
    pub overshoot_pct: f64,
    /// `None` when not settled by the end of the window.
    pub settling_s: Option<f64>,
}

/// Metrics of one step; `axes[a]` is `None` when axis a was not evaluated (|Δ_a| < 5 cm).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepMetrics {
    pub index: usize,
    pub t_start_s: f64,
    pub from: Vec3,
    pub to: Vec3,
    pub axes: [Option<AxisMetrics>; 3],
}

/// Computes every step's metrics from a position trace `(t, p)` sorted by time.
pub fn step_metrics(trace: &[(f64, Vec3)], switches: &[Switch]) -> Vec<StepMetrics> {
    let mut out = Vec::with_capacity(switches.len());
    for (k, sw) in switches.iter().enumerate() {
        let t_end = switches.get(k + 1).map_or(f64::INFINITY, |n| n.t_s);
        let lo = trace.partition_point(|(t, _)| *t < sw.t_s);
        let hi = trace.partition_point(|(t, _)| *t < t_end);
        let window = &trace[lo..hi];
        let delta = sw.to - sw.from;
        let mut axes = [None; 3];
        for (a, slot) in axes.iter_mut().enumerate() {
            let d = delta[a];
            if d.abs() < MIN_STEP_M || window.is_empty() {
                continue;
            }
            *slot = Some(axis_metrics(window, sw.t_s, sw.to[a], d, a));
        }
        out.push(StepMetrics {
            index: k,
            t_start_s: sw.t_s,
            from: sw.from,
            to: sw.to,
            axes,
        });
    }
    out
}

fn axis_metrics(window: &[(f64, Vec3)], t0: f64, r: f64, delta: f64, a: usize) -> AxisMetrics {
    let sign = delta.signum();
    let band = SETTLING_BAND * delta.abs();
    let mut worst = 0.0f64;
    let mut last_out: Option<usize> = None;
    for (i, (_, p)) in window.iter().enumerate() {
        let e = p[a] - r;
        worst = worst.max(sign * e);
        if e.abs() > band {
            last_out = Some(i);
        }
    }
    let settling_s = match last_out {
        None => Some(window[0].0 - t0),
        Some(i) => window.get(i + 1).map(|(t, _)| t - t0),
    };
    AxisMetrics {
        overshoot_pct: 100.0 * worst / delta.abs(),
        settling_s,
    }
}

/// Smallest distance between two points moving linearly over one sample interval: the vehicle
/// from `a0` to `a1`, the obstacle from `o0` to `o1`.
pub fn segment_distance(a0: Vec3, a1: Vec3, o0: Vec3, o1: Vec3) -> f64 {
    let d0 = a0 - o0;
    let dd = (a1 - o1) - d0;
    let len2 = dd.norm_squared();
    let s = if len2 > 0.0 {
        (-d0.dot(&dd) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (d0 + s * dd).norm()
}

/// Running minimum clearance over a trace, fed sample by sample.
#[derive(Clone, Debug)]
pub struct ClearanceMeter {
    vehicle_radius: f64,
    prev: Option<(Vec3, Vec<Vec3>)>,
    min: f64,
}

impl ClearanceMeter {
    pub fn new(vehicle_radius: f64) -> Self {
        ClearanceMeter {
            vehicle_radius,
            prev: None,
            min: f64::INFINITY,
        }
    }

    /// Feeds the vehicle position and every obstacle's (centre, radius) at one sample. The obstacle
    /// list must keep its order and length between calls.
    pub fn update(&mut self, p: Vec3, obstacles: impl Iterator<Item = (Vec3, f64)> + Clone) {
        let prev = self.prev.take();
        let mut centres = prev
            .as_ref()
            .map(|(_, c)| Vec::with_capacity(c.len()))
            .unwrap_or_default();
        for (i, (o, r)) in obstacles.enumerate() {
            let d = match &prev {
                Some((pp, po)) if i < po.len() => segment_distance(*pp, p, po[i], o),
                _ => (p - o).norm(),
            };
            self.min = self.min.min(d - r - self.vehicle_radius);
            centres.push(o);
        }
        self.prev = Some((p, centres));
    }

    /// The minimum so far, m (`None` before any obstacle was seen).
    pub fn min(&self) -> Option<f64> {
        self.min.is_finite().then_some(self.min)
    }
}

/// Root-mean-square and maximum of a series of errors.
pub fn rms_max(errors: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (mut n, mut sq, mut mx) = (0usize, 0.0, 0.0f64);
    for e in errors {
        n += 1;
        sq += e * e;
        mx = mx.max(e.abs());
    }
    (n > 0).then(|| ((sq / n as f64).sqrt(), mx))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trace(f: impl Fn(f64) -> f64, t_end: f64, dt: f64) -> Vec<(f64, Vec3)> {
        (0..=((t_end / dt) as usize))
            .map(|i| {
                let t = i as f64 * dt;
                (t, Vec3::new(f(t), 0.0, 0.0))
            })
            .collect()
    }

    #[test]
    fn overshoot_and_settling_of_a_known_response() {
        // Reference 0 → 5 m at t = 0; response rises to 6 m (20 % overshoot) at t = 1,
        // and is exactly on 5 m from t = 3 on.
        let tr = trace(
            |t| {
                if t < 1.0 {
                    6.0 * t
                } else if t < 3.0 {
                    6.0 - 0.5 * (t - 1.0)
                } else {
                    5.0
                }
            },
            10.0,
            0.01,
        );
        let sw = [Switch {
            t_s: 0.0,
            from: Vec3::zeros(),
            to: Vec3::new(5.0, 0.0, 0.0),
        }];
        let m = step_metrics(&tr, &sw);
        let x = m[0].axes[0].unwrap();
        assert!((x.overshoot_pct - 20.0).abs() < 1e-9);
        // Band 0.1 m: outside while 6 − 0.5(t − 1) > 5.1, i.e. t < 2.8; first sample after: 2.8 (+dt).
        let s = x.settling_s.unwrap();
        assert!((2.79..=2.82).contains(&s), "{s}");
        // y and z did not move: not evaluated.
        assert!(m[0].axes[1].is_none() && m[0].axes[2].is_none());
    }

    #[test]
    fn negative_steps_and_unsettled_windows() {
        // 2 → 0 with an undershoot to −0.2 (10 %), never settling inside the window.
        let tr = trace(|t| if t < 1.0 { 2.0 - 2.2 * t } else { -0.2 }, 5.0, 0.1);
        let sw = [
            Switch {
                t_s: 0.0,
                from: Vec3::new(2.0, 0.0, 0.0),
                to: Vec3::zeros(),
            },
            Switch {
                t_s: 4.0,
                from: Vec3::zeros(),
                to: Vec3::new(1.0, 0.0, 0.0),
            },
        ];
        let m = step_metrics(&tr, &sw);
        let x = m[0].axes[0].unwrap();
        assert!((x.overshoot_pct - 10.0).abs() < 1e-6);
        assert_eq!(x.settling_s, None);
        assert_eq!(m[1].index, 1);
    }

    #[test]
    fn clearance_catches_a_pass_between_samples() {
        // The vehicle jumps from (−1, 0.3) to (1, 0.3) in one sample past a point at the origin.
        let mut c = ClearanceMeter::new(0.1);
        let obst = [(Vec3::zeros(), 0.05)];
        c.update(Vec3::new(-1.0, 0.3, 0.0), obst.iter().copied());
        c.update(Vec3::new(1.0, 0.3, 0.0), obst.iter().copied());
        assert!((c.min().unwrap() - (0.3 - 0.05 - 0.1)).abs() < 1e-12);
        // Moving obstacle passing through the vehicle's path.
        let d = segment_distance(
            Vec3::zeros(),
            Vec3::zeros(),
            Vec3::new(-1.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
        );
        assert_eq!(d, 0.0);
        assert_eq!(ClearanceMeter::new(0.0).min(), None);
    }

    #[test]
    fn rms() {
        let (r, m) = rms_max([3.0, -4.0].into_iter()).unwrap();
        assert!((r - 12.5f64.sqrt()).abs() < 1e-12 && m == 4.0);
        assert!(rms_max(std::iter::empty()).is_none());
    }
}
