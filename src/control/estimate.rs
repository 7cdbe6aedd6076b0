//! Velocity from timestamped positions: an alpha–beta filter that takes each sample's own
//! timestamp, so irregular mocap rates, dropped frames and latency jitter are handled exactly.
//!
//! Predict `p̂ ← p̂ + v̂·dt`, residual `r = z − p̂`, correct `p̂ ← p̂ + α r`, `v̂ ← v̂ + (β/dt) r`.
//! The defaults (α = 0.5, β = 0.15) give about 40 ms of velocity lag at 120 Hz and attenuate
//! 2 mm position noise to a few cm/s.

use crate::geometry::{Vec3, Vec3Ext};

/// Outcome of feeding one sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Update {
    /// Accepted and filtered.
    Accepted,
    /// First sample (or first after a reset): position taken, velocity zero.
    Initialised,
    /// Rejected: timestamp not after the previous one (duplicate or out of order).
    NotNewer,
    /// Rejected: not finite.
    NotFinite,
}

#[derive(Clone, Debug)]
pub struct VelocityFilter {
    alpha: f64,
    beta: f64,
    /// A gap longer than this (s) restarts the filter instead of differentiating across it.
    max_gap_s: f64,
    state: Option<(f64, Vec3, Vec3)>,
}

impl Default for VelocityFilter {
    fn default() -> Self {
        VelocityFilter::new(0.5, 0.15, 0.5)
    }
}

impl VelocityFilter {
    pub fn new(alpha: f64, beta: f64, max_gap_s: f64) -> Self {
        VelocityFilter {
            alpha,
            beta,
            max_gap_s,
            state: None,
        }
    }

    pub fn reset(&mut self) {
        self.state = None;
    }

    /// Feeds the position `z` (m) measured at `t` (s).
    pub fn update(&mut self, t: f64, z: Vec3) -> Update {
        if !z.is_finite() || !t.is_finite() {
            return Update::NotFinite;
        }
        match self.state {
            Some((t0, p, v)) => {
                let dt = t - t0;
                if dt <= 0.0 {
                    return Update::NotNewer;
                }
                if dt > self.max_gap_s {
                    self.state = Some((t, z, Vec3::zeros()));
                    return Update::Initialised;
                }
                let pred = p + v * dt;
                let r = z - pred;
                self.state = Some((t, pred + self.alpha * r, v + (self.beta / dt) * r));
                Update::Accepted
            }
            None => {
                self.state = Some((t, z, Vec3::zeros()));
                Update::Initialised
            }
        }
    }

    /// Filtered position (m) and velocity (m/s), and the time of the last sample.
    pub fn estimate(&self) -> Option<(f64, Vec3, Vec3)> {
        self.state
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn converges_on_constant_velocity_with_irregular_steps() {
        let mut f = VelocityFilter::default();
        let v = Vec3::new(1.0, -0.5, 0.2);
        let mut t = 0.0;
        for k in 0..400 {
            t += if k % 3 == 0 { 0.012 } else { 0.007 };
            f.update(t, v * t);
        }
        let (_, p, ve) = f.estimate().unwrap();
        assert!((ve - v).norm() < 1e-6, "{ve:?}");
        assert!((p - v * t).norm() < 1e-6);
    }

    #[test]
    fn rejects_duplicates_non_finite_and_restarts_after_gap() {
        let mut f = VelocityFilter::default();
        assert_eq!(f.update(1.0, Vec3::zeros()), Update::Initialised);
        assert_eq!(f.update(1.0, Vec3::x()), Update::NotNewer);
        assert_eq!(f.update(0.9, Vec3::x()), Update::NotNewer);
        assert_eq!(
            f.update(1.1, Vec3::new(f64::NAN, 0.0, 0.0)),
            Update::NotFinite
        );
        assert_eq!(f.update(1.1, Vec3::x() * 0.1), Update::Accepted);
        assert_eq!(f.update(5.0, Vec3::x()), Update::Initialised);
        assert_eq!(f.estimate().unwrap().2, Vec3::zeros());
    }
}
