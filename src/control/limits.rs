//! Saturation and the geofence, applied to the raw potential-field velocity in this order:
//! geofence barrier → speed caps → acceleration (slew) limit. With the fence gain chosen so that
//! `fence.gain · max_speed_xy ≤ max_accel` the slew limit can always follow the fence's
//! braking profile, so every limit holds on every command.

use super::{check_nonneg, ParamError};
use crate::geometry::{Vec3, Vec3Ext};
use serde::{Deserialize, Serialize};

/// Output limits of the controller.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Horizontal speed cap, m/s (norm of the north-east components).
    pub max_speed_xy: f64,
    /// Vertical speed cap, m/s.
    pub max_speed_z: f64,
    /// Acceleration (slew) limit on the command, m/s², per tick: ‖v_k − v_{k−1}‖ ≤ a·dt.
    /// `None` disables it (the paper's controller has none).
    pub max_accel: Option<f64>,
    /// Yaw-rate cap, rad/s.
    pub max_yaw_rate: f64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_speed_xy: 3.5,
            max_speed_z: 3.5,
            max_accel: None,
            max_yaw_rate: 1.5,
        }
    }
}

impl Limits {
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        check_nonneg(&format!("{prefix}.max_speed_xy"), self.max_speed_xy, true)?;
        check_nonneg(&format!("{prefix}.max_speed_z"), self.max_speed_z, true)?;
        check_nonneg(&format!("{prefix}.max_yaw_rate"), self.max_yaw_rate, true)?;
        if let Some(a) = self.max_accel {
            check_nonneg(&format!("{prefix}.max_accel"), a, true)?;
        }
        Ok(())
    }

    /// Caps the horizontal norm and the vertical component.
    pub fn cap_speed(&self, v: Vec3) -> Vec3 {
        let h = v.norm_xy();
        let s = if h > self.max_speed_xy && h > 0.0 {
            self.max_speed_xy / h
        } else {
            1.0
        };
        Vec3::new(
            v.x * s,
            v.y * s,
            v.z.clamp(-self.max_speed_z, self.max_speed_z),
        )
    }

    /// Limits the change from `prev` to `v` to `max_accel · dt` (a no-op when disabled or when
    /// `dt` is not a positive finite number).
    pub fn slew(&self, prev: Vec3, v: Vec3, dt: f64) -> Vec3 {
        match self.max_accel {
            Some(a) if dt > 0.0 && dt.is_finite() => prev + (v - prev).clamp_norm(a * dt),
            _ => v,
        }
    }

    pub fn cap_yaw_rate(&self, r: f64) -> f64 {
        r.clamp(-self.max_yaw_rate, self.max_yaw_rate)
    }
}

/// A box geofence in NED (m). Inside, velocities towards a wall are limited to `gain ·
/// (distance to the wall)`, so the vehicle slows down linearly and stops at the wall; outside, the
/// same bound turns negative and drives it back in.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fence {
    /// Lowest corner (north, east, down), m.
    pub min: Vec3,
    /// Highest corner, m.
    pub max: Vec3,
    /// Braking gain, 1/s.
    #[serde(default = "Fence::default_gain")]
    pub gain: f64,
}

impl Fence {
    fn default_gain() -> f64 {
        1.0
    }

    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        for (name, v) in [("min", self.min), ("max", self.max)] {
            if !v.is_finite() {
                return Err(ParamError::new(
                    format!("{prefix}.{name}"),
                    "must be three finite numbers",
                ));
            }
        }
        if self.min.x >= self.max.x || self.min.y >= self.max.y || self.min.z >= self.max.z {
            return Err(ParamError::new(
                format!("{prefix}.max"),
                "every component must be greater than the one in min",
            ));
        }
        check_nonneg(&format!("{prefix}.gain"), self.gain, true)
    }

    pub fn contains(&self, p: Vec3) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] && p[i] <= self.max[i])
    }

    /// The point of the box nearest to `p` (the fence applied to a goal).
    pub fn clamp_point(&self, p: Vec3) -> Vec3 {
        Vec3::new(
            p.x.clamp(self.min.x, self.max.x),
            p.y.clamp(self.min.y, self.max.y),
            p.z.clamp(self.min.z, self.max.z),
        )
    }

    /// The velocity barrier: per axis `gain·(min − p) ≤ v ≤ gain·(max − p)`.
    pub fn limit_velocity(&self, p: Vec3, v: Vec3) -> Vec3 {
        let k = self.gain;
        let lim = |v: f64, p: f64, lo: f64, hi: f64| {
            let (a, b) = (k * (lo - p), k * (hi - p));
            v.min(b).max(a)
        };
        Vec3::new(
            lim(v.x, p.x, self.min.x, self.max.x),
            lim(v.y, p.y, self.min.y, self.max.y),
            lim(v.z, p.z, self.min.z, self.max.z),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn speed_cap_keeps_direction() {
        let l = Limits {
            max_speed_xy: 2.0,
            max_speed_z: 0.5,
            ..Limits::default()
        };
        let v = l.cap_speed(Vec3::new(3.0, 4.0, -2.0));
        assert!((v.x - 1.2).abs() < 1e-12 && (v.y - 1.6).abs() < 1e-12);
        assert_eq!(v.z, -0.5);
        assert_eq!(
            l.cap_speed(Vec3::new(0.1, 0.1, 0.1)),
            Vec3::new(0.1, 0.1, 0.1)
        );
    }

    #[test]
    fn slew_limits_change_per_tick() {
        let l = Limits {
            max_accel: Some(2.0),
            ..Limits::default()
        };
        let v = l.slew(Vec3::zeros(), Vec3::new(3.0, 0.0, 0.0), 0.1);
        assert!((v.x - 0.2).abs() < 1e-12);
        assert_eq!(
            Limits::default().slew(Vec3::zeros(), Vec3::x(), 0.1),
            Vec3::x()
        );
    }

    #[test]
    fn fence_brakes_linearly_and_pushes_back() {
        let f = Fence {
            min: Vec3::new(-2.0, -2.0, -3.0),
            max: Vec3::new(2.0, 2.0, 0.0),
            gain: 1.0,
        };
        // 0.5 m from the north wall: at most 0.5 m/s northwards, southwards unrestricted.
        let p = Vec3::new(1.5, 0.0, -1.0);
        assert_eq!(f.limit_velocity(p, Vec3::new(3.0, 0.0, 0.0)).x, 0.5);
        assert_eq!(f.limit_velocity(p, Vec3::new(-3.0, 0.0, 0.0)).x, -3.0);
        // 1 m outside: forced back at ≥ 1 m/s.
        let out = Vec3::new(3.0, 0.0, -1.0);
        assert_eq!(f.limit_velocity(out, Vec3::new(2.0, 0.0, 0.0)).x, -1.0);
        assert!(!f.contains(out) && f.contains(p));
        assert_eq!(f.clamp_point(out), Vec3::new(2.0, 0.0, -1.0));
    }

    #[test]
    fn invalid_fence_is_named() {
        let f = Fence {
            min: Vec3::new(0.0, 0.0, 0.0),
            max: Vec3::new(1.0, -1.0, 1.0),
            gain: 1.0,
        };
        assert_eq!(
            f.validate("controller.fence").unwrap_err().key,
            "controller.fence.max"
        );
    }
}
