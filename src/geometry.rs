//! Vectors, rotations and frames. Everything inside fieldpilot is SI in one world frame: **NED**
//! (x north, y east, z down), origin at the mocap origin. Yaw is the NED heading: 0 along +x,
//! positive clockwise seen from above.
//!
//! The vector and the rotation are nalgebra's ([`Vec3`] = `Vector3<f64>`, [`Quat`] =
//! `UnitQuaternion<f64>`); this module adds what fieldpilot asks of them beyond nalgebra
//! ([`Vec3Ext`], [`QuatExt`]) and the mocap → NED axis maps.
//!
//! The paper's rotation matrices have errata (DESIGN.md): the yaw matrix entry (2,2) is cos ψ, not
//! sin ψ; the pitch matrix misses a 0; the printed full rotation is Z-Y-X.
//! `Quat::from_euler_angles(roll, pitch, yaw)` (nalgebra's) is the correct Z-Y-X rotation
//! body → world, R = R_z(ψ) R_y(θ) R_x(φ), and [`world_to_body_xy`] is its transpose restricted to
//! yaw: `v_b = [cψ vx + sψ vy, −sψ vx + cψ vy]`.

use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

/// A 3-vector of `f64`. Which frame it lives in is carried by the name of the variable
/// (`pos_ned`, `vel_body`, …); inside `control/` and `sim/` everything is NED unless stated.
/// Serialized as `[x, y, z]`.
pub type Vec3 = Vector3<f64>;

/// A unit quaternion rotating body vectors into the world (NED) frame.
pub type Quat = UnitQuaternion<f64>;

/// What fieldpilot asks of a vector beyond nalgebra's own methods.
pub trait Vec3Ext {
    /// Horizontal (north-east) length.
    fn norm_xy(&self) -> f64;
    /// The unit vector along `self`, or `None` when its length is below `eps` or not finite
    /// (direction undefined). nalgebra's `try_normalize` returns a NaN vector for a NaN input.
    fn try_unit(&self, eps: f64) -> Option<Vec3>;
    /// Every component finite.
    fn is_finite(&self) -> bool;
    /// Scaled down so its length is at most `max` (a vector of length ≤ `max` is returned
    /// unchanged). `max` must be ≥ 0.
    fn clamp_norm(&self, max: f64) -> Vec3;
    /// The same vector with another down component.
    fn with_z(&self, z: f64) -> Vec3;
    fn to_array(&self) -> [f64; 3];
}

impl Vec3Ext for Vec3 {
    fn norm_xy(&self) -> f64 {
        self.x.hypot(self.y)
    }

    fn try_unit(&self, eps: f64) -> Option<Vec3> {
        let n = self.norm();
        if n > eps && n.is_finite() {
            Some(self / n)
        } else {
            None
        }
    }

    fn is_finite(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }

    fn clamp_norm(&self, max: f64) -> Vec3 {
        let n = self.norm();
        if n > max && n > 0.0 {
            self * (max / n)
        } else {
            *self
        }
    }

    fn with_z(&self, z: f64) -> Vec3 {
        Vec3::new(self.x, self.y, z)
    }

    fn to_array(&self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }
}

/// A rotation from the four numbers `w + xi + yj + zk` as a wire or a file gives them: normalized,
/// and the identity for a degenerate (zero or non-finite) input.
pub fn quat(w: f64, x: f64, y: f64, z: f64) -> Quat {
    let q = Quaternion::new(w, x, y, z);
    let n = q.norm();
    if n > 1e-12 && n.is_finite() {
        Quat::new_unchecked(q / n)
    } else {
        Quat::identity()
    }
}

/// What fieldpilot asks of a rotation beyond nalgebra's own methods.
pub trait QuatExt {
    /// Rotation by `angle` (rad) about the unit vector `axis` (not checked: the caller's axis is
    /// a unit vector by construction).
    fn about(axis: Vec3, angle: f64) -> Quat;
    /// (roll, pitch, yaw) of the Z-Y-X convention, computed straight from the quaternion (the
    /// per-step `yaw` avoids nalgebra's trip through a rotation matrix).
    fn to_euler(&self) -> (f64, f64, f64);
    /// The NED heading ψ of the Z-Y-X convention.
    fn yaw(&self) -> f64;
    /// Integrates body rates `omega` (rad/s, body frame) over `dt` seconds.
    fn integrate(&self, omega: Vec3, dt: f64) -> Quat;
}

impl QuatExt for Quat {
    fn about(axis: Vec3, angle: f64) -> Quat {
        Quat::from_axis_angle(&Unit::new_unchecked(axis), angle)
    }

    fn to_euler(&self) -> (f64, f64, f64) {
        let (w, x, y, z) = (self.w, self.i, self.j, self.k);
        let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
        let sp = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0);
        let pitch = sp.asin();
        let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
        (roll, pitch, yaw)
    }

    fn yaw(&self) -> f64 {
        let (w, x, y, z) = (self.w, self.i, self.j, self.k);
        (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
    }

    fn integrate(&self, omega: Vec3, dt: f64) -> Quat {
        let n = omega.norm();
        let angle = n * dt;
        if angle < 1e-12 {
            return *self;
        }
        let q = self.into_inner() * Quat::about(omega / n, angle).into_inner();
        quat(q.w, q.i, q.j, q.k)
    }
}

/// Wraps an angle to (−π, π].
pub fn wrap_pi(a: f64) -> f64 {
    if !a.is_finite() {
        return 0.0;
    }
    let two_pi = std::f64::consts::TAU;
    let mut r = a.rem_euclid(two_pi);
    if r > std::f64::consts::PI {
        r -= two_pi;
    }
    r
}

/// NED heading from `from` to `to`: ψ = atan2(Δy, Δx) (0 = north, +π/2 = east).
pub fn heading_to(from: Vec3, to: Vec3) -> f64 {
    let d = to - from;
    d.y.atan2(d.x)
}

/// World (NED) horizontal velocity → body frame by yaw only, the corrected transpose of the paper's
/// yaw matrix: `v_b = [cψ vx + sψ vy, −sψ vx + cψ vy]`.
pub fn world_to_body_xy(yaw: f64, vx: f64, vy: f64) -> (f64, f64) {
    let (s, c) = yaw.sin_cos();
    (c * vx + s * vy, -s * vx + c * vy)
}

/// Body → world (NED) by yaw only; inverse of [`world_to_body_xy`].
pub fn body_to_world_xy(yaw: f64, u: f64, v: f64) -> (f64, f64) {
    let (s, c) = yaw.sin_cos();
    (c * u - s * v, s * u + c * v)
}

/// Which mocap axis points up. Both mocap conventions are right-handed; the map to NED is a
/// proper rotation, applied to positions and orientations alike:
///
/// | `up_axis` | mocap (x, y, z) → NED (north, east, down) | e.g. mocap (1, 2, 3) → |
/// |---|---|---|
/// | `y` (Motive default) | (x, z, −y) | (1, 3, −2) |
/// | `z` (Motive Z-up, Vicon, Qualisys) | (x, −y, −z) | (1, −2, −3) |
/// | `ned` (already NED) | (x, y, z) | (1, 2, 3) |
///
/// So mocap +x is north in both; "up" becomes −down. The body's own axes map the same way, so
/// a rigid body whose mocap x axis points along mocap +x has NED heading 0. A yaw offset then
/// rotates the result about the down axis (to align north with a different mocap axis).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum UpAxis {
    #[default]
    Y,
    Z,
    Ned,
}

/// The mapping from a mocap system's frame to NED.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AxisMap {
    pub up: UpAxis,
    /// Added to the NED heading, rad (positive clockwise seen from above).
    pub yaw_offset: f64,
}

impl AxisMap {
    fn permute(&self, v: Vec3) -> Vec3 {
        match self.up {
            UpAxis::Y => Vec3::new(v.x, v.z, -v.y),
            UpAxis::Z => Vec3::new(v.x, -v.y, -v.z),
            UpAxis::Ned => v,
        }
    }

    fn offset(&self) -> Quat {
        Quat::about(Vec3::z(), self.yaw_offset)
    }

    /// A mocap position (m) in NED.
    pub fn position(&self, p: Vec3) -> Vec3 {
        let v = self.permute(p);
        if self.yaw_offset == 0.0 {
            v
        } else {
            self.offset() * v
        }
    }

    /// A mocap orientation (body → mocap, quaternion x, y, z, w as NatNet sends it) in NED.
    pub fn orientation(&self, q_xyzw: [f64; 4]) -> Quat {
        let [x, y, z, w] = q_xyzw;
        let v = self.permute(Vec3::new(x, y, z));
        let q = quat(w, v.x, v.y, v.z);
        if self.yaw_offset == 0.0 {
            q
        } else {
            self.offset() * q
        }
    }

    /// The inverse of [`AxisMap::position`] (what the mock rig sends for a NED position).
    pub fn position_to_mocap(&self, p: Vec3) -> Vec3 {
        let v = if self.yaw_offset == 0.0 {
            p
        } else {
            self.offset().inverse_transform_vector(&p)
        };
        match self.up {
            UpAxis::Y => Vec3::new(v.x, -v.z, v.y),
            UpAxis::Z => Vec3::new(v.x, -v.y, -v.z),
            UpAxis::Ned => v,
        }
    }

    /// The inverse of [`AxisMap::orientation`], as x, y, z, w.
    pub fn orientation_to_mocap(&self, q: Quat) -> [f64; 4] {
        let q = if self.yaw_offset == 0.0 {
            q
        } else {
            self.offset().inverse() * q
        };
        let v = self.position_to_mocap_unrotated(Vec3::new(q.i, q.j, q.k));
        [v.x, v.y, v.z, q.w]
    }

    fn position_to_mocap_unrotated(&self, v: Vec3) -> Vec3 {
        match self.up {
            UpAxis::Y => Vec3::new(v.x, -v.z, v.y),
            UpAxis::Z => Vec3::new(v.x, -v.y, -v.z),
            UpAxis::Ned => v,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn close(a: Vec3, b: Vec3) -> bool {
        (a - b).norm() < 1e-9
    }

    #[test]
    fn yaw_rotation_matches_corrected_paper_matrix() {
        // Heading east (ψ = π/2): the body's forward axis points along +y (east).
        let q = Quat::from_euler_angles(0.0, 0.0, FRAC_PI_2);
        assert!(close(q.transform_vector(&Vec3::x()), Vec3::y()));
        // Corrected transpose: a world velocity east is "forward" in the body frame.
        let (u, v) = world_to_body_xy(FRAC_PI_2, 0.0, 1.0);
        assert!((u - 1.0).abs() < 1e-12 && v.abs() < 1e-12);
        let (vx, vy) = body_to_world_xy(0.3, u, v);
        let (u2, v2) = world_to_body_xy(0.3, vx, vy);
        assert!((u2 - u).abs() < 1e-12 && (v2 - v).abs() < 1e-12);
    }

    #[test]
    fn euler_round_trip_is_zyx() {
        let (r, p, y) = (0.1, -0.2, 2.5);
        let q = Quat::from_euler_angles(r, p, y);
        let (r2, p2, y2) = q.to_euler();
        assert!((r - r2).abs() < 1e-12 && (p - p2).abs() < 1e-12 && (y - y2).abs() < 1e-12);
        // Z-Y-X: composing single-axis rotations in that order gives the same quaternion.
        let qz = Quat::about(Vec3::z(), y);
        let qy = Quat::about(Vec3::y(), p);
        let qx = Quat::about(Vec3::x(), r);
        let q2 = qz * qy * qx;
        let v = Vec3::new(0.3, -1.0, 2.0);
        assert!(close(q.transform_vector(&v), q2.transform_vector(&v)));
        assert!(close(
            q.inverse_transform_vector(&q.transform_vector(&v)),
            v
        ));
    }

    #[test]
    fn wrap_and_heading() {
        assert!((wrap_pi(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(-0.5) + 0.5).abs() < 1e-12);
        assert_eq!(wrap_pi(f64::NAN), 0.0);
        assert!((heading_to(Vec3::zeros(), Vec3::new(0.0, 2.0, 0.0)) - FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn integrate_body_rates() {
        let q = Quat::identity().integrate(Vec3::new(0.0, 0.0, 1.0), FRAC_PI_2);
        assert!((q.yaw() - FRAC_PI_2).abs() < 1e-9);
    }

    #[test]
    fn mocap_axes_map_to_ned() {
        let y = AxisMap {
            up: UpAxis::Y,
            yaw_offset: 0.0,
        };
        // Moving along mocap +x, +y (up), +z.
        assert_eq!(y.position(Vec3::x()), Vec3::x());
        assert_eq!(y.position(Vec3::y()), -Vec3::z());
        assert_eq!(y.position(Vec3::z()), Vec3::y());
        assert_eq!(
            y.position(Vec3::new(1.0, 2.0, 3.0)),
            Vec3::new(1.0, 3.0, -2.0)
        );
        let z = AxisMap {
            up: UpAxis::Z,
            yaw_offset: 0.0,
        };
        assert_eq!(z.position(Vec3::z()), -Vec3::z());
        assert_eq!(z.position(Vec3::y()), -Vec3::y());
        assert_eq!(
            z.position(Vec3::new(1.0, 2.0, 3.0)),
            Vec3::new(1.0, -2.0, -3.0)
        );
        // Orientation: a body turned 90° about the mocap up axis, counter-clockwise seen from
        // above (right-handed about "up"), faces west in NED: heading −90°.
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let q = y.orientation([0.0, s, 0.0, s]);
        assert!(
            (q.yaw() + std::f64::consts::FRAC_PI_2).abs() < 1e-9,
            "{}",
            q.yaw()
        );
        let q = z.orientation([0.0, 0.0, s, s]);
        assert!(
            (q.yaw() + std::f64::consts::FRAC_PI_2).abs() < 1e-9,
            "{}",
            q.yaw()
        );
        // The body's nose (its x axis) points where the mapped position of mocap +x... west.
        let nose = q.transform_vector(&Vec3::x());
        assert!((nose - (-Vec3::y())).norm() < 1e-9, "{nose:?}");
        // Yaw offset: +90° turns mocap +x into east.
        let off = AxisMap {
            up: UpAxis::Y,
            yaw_offset: std::f64::consts::FRAC_PI_2,
        };
        assert!((off.position(Vec3::x()) - Vec3::y()).norm() < 1e-12);
        assert!(
            (off.orientation([0.0, 0.0, 0.0, 1.0]).yaw() - std::f64::consts::FRAC_PI_2).abs()
                < 1e-12
        );
        // Round trips.
        for m in [y, z, off] {
            let p = Vec3::new(0.3, -1.2, 2.5);
            assert!((m.position(m.position_to_mocap(p)) - p).norm() < 1e-12);
            let q = Quat::from_euler_angles(0.1, -0.2, 2.0);
            let back = m.orientation(m.orientation_to_mocap(q));
            assert!(((back * q.inverse()).w.abs() - 1.0).abs() < 1e-12);
        }
    }
}
