//! Vectors, rotations and frames. Everything inside fieldpilot is SI in one world frame: **NED**
//! (x north, y east, z down), origin at the mocap origin. Yaw is the NED heading: 0 along +x,
//! positive clockwise seen from above.
//!
//! The paper's rotation matrices have errata (DESIGN.md): the yaw matrix entry (2,2) is cos ψ, not
//! sin ψ; the pitch matrix misses a 0; the printed full rotation is Z-Y-X. [`Quat::from_euler`]
//! builds the correct Z-Y-X rotation body → world, and [`world_to_body_xy`] is its transpose
//! restricted to yaw: `v_b = [cψ vx + sψ vy, −sψ vx + cψ vy]`.

use serde::{Deserialize, Serialize};
use std::ops::{Add, AddAssign, Div, Index, Mul, Neg, Sub, SubAssign};

/// A 3-vector of `f64`. Which frame it lives in is carried by the name of the variable
/// (`pos_ned`, `vel_body`, …); inside `control/` and `sim/` everything is NED unless stated.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(from = "[f64; 3]", into = "[f64; 3]")]
pub struct Vec3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl From<[f64; 3]> for Vec3 {
    fn from(a: [f64; 3]) -> Self {
        Vec3::new(a[0], a[1], a[2])
    }
}

impl From<Vec3> for [f64; 3] {
    fn from(v: Vec3) -> Self {
        [v.x, v.y, v.z]
    }
}

impl Vec3 {
    pub const ZERO: Vec3 = Vec3 {
        x: 0.0,
        y: 0.0,
        z: 0.0,
    };
    pub const X: Vec3 = Vec3 {
        x: 1.0,
        y: 0.0,
        z: 0.0,
    };
    pub const Y: Vec3 = Vec3 {
        x: 0.0,
        y: 1.0,
        z: 0.0,
    };
    pub const Z: Vec3 = Vec3 {
        x: 0.0,
        y: 0.0,
        z: 1.0,
    };

    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Vec3 { x, y, z }
    }

    pub fn dot(self, o: Vec3) -> f64 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }

    pub fn cross(self, o: Vec3) -> Vec3 {
        Vec3::new(
            self.y * o.z - self.z * o.y,
            self.z * o.x - self.x * o.z,
            self.x * o.y - self.y * o.x,
        )
    }

    pub fn norm_sq(self) -> f64 {
        self.dot(self)
    }

    pub fn norm(self) -> f64 {
        self.norm_sq().sqrt()
    }

    /// Horizontal (north-east) length.
    pub fn norm_xy(self) -> f64 {
        self.x.hypot(self.y)
    }

    /// The unit vector along `self`, or `None` when its length is below `eps` (direction undefined).
    pub fn try_unit(self, eps: f64) -> Option<Vec3> {
        let n = self.norm();
        if n > eps && n.is_finite() {
            Some(self / n)
        } else {
            None
        }
    }

    pub fn is_finite(self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }

    /// Scales the vector down so its length is at most `max` (a vector of length ≤ `max` is
    /// returned unchanged). `max` must be ≥ 0.
    pub fn clamp_norm(self, max: f64) -> Vec3 {
        let n = self.norm();
        if n > max && n > 0.0 {
            self * (max / n)
        } else {
            self
        }
    }

    pub fn map(self, f: impl Fn(f64) -> f64) -> Vec3 {
        Vec3::new(f(self.x), f(self.y), f(self.z))
    }

    pub fn zip(self, o: Vec3, f: impl Fn(f64, f64) -> f64) -> Vec3 {
        Vec3::new(f(self.x, o.x), f(self.y, o.y), f(self.z, o.z))
    }

    pub fn to_array(self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }

    pub fn with_z(self, z: f64) -> Vec3 {
        Vec3::new(self.x, self.y, z)
    }
}

impl Index<usize> for Vec3 {
    type Output = f64;
    fn index(&self, i: usize) -> &f64 {
        match i {
            0 => &self.x,
            1 => &self.y,
            _ => &self.z,
        }
    }
}

impl Add for Vec3 {
    type Output = Vec3;
    fn add(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}
impl AddAssign for Vec3 {
    fn add_assign(&mut self, o: Vec3) {
        *self = *self + o;
    }
}
impl Sub for Vec3 {
    type Output = Vec3;
    fn sub(self, o: Vec3) -> Vec3 {
        Vec3::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}
impl SubAssign for Vec3 {
    fn sub_assign(&mut self, o: Vec3) {
        *self = *self - o;
    }
}
impl Mul<f64> for Vec3 {
    type Output = Vec3;
    fn mul(self, s: f64) -> Vec3 {
        Vec3::new(self.x * s, self.y * s, self.z * s)
    }
}
impl Mul<Vec3> for f64 {
    type Output = Vec3;
    fn mul(self, v: Vec3) -> Vec3 {
        v * self
    }
}
impl Div<f64> for Vec3 {
    type Output = Vec3;
    fn div(self, s: f64) -> Vec3 {
        Vec3::new(self.x / s, self.y / s, self.z / s)
    }
}
impl Neg for Vec3 {
    type Output = Vec3;
    fn neg(self) -> Vec3 {
        Vec3::new(-self.x, -self.y, -self.z)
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

/// A unit quaternion `w + xi + yj + zk` rotating body vectors into the world (NED) frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quat {
    pub w: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Default for Quat {
    fn default() -> Self {
        Quat::IDENTITY
    }
}

impl Quat {
    pub const IDENTITY: Quat = Quat {
        w: 1.0,
        x: 0.0,
        y: 0.0,
        z: 0.0,
    };

    pub const fn new(w: f64, x: f64, y: f64, z: f64) -> Self {
        Quat { w, x, y, z }
    }

    /// Rotation by `angle` (rad) about the unit vector `axis`.
    pub fn from_axis_angle(axis: Vec3, angle: f64) -> Quat {
        let (s, c) = (angle * 0.5).sin_cos();
        Quat::new(c, axis.x * s, axis.y * s, axis.z * s)
    }

    /// Z-Y-X (yaw, then pitch, then roll) Euler angles, the aerospace convention the paper intends:
    /// R = R_z(ψ) R_y(θ) R_x(φ).
    pub fn from_euler(roll: f64, pitch: f64, yaw: f64) -> Quat {
        let (sr, cr) = (roll * 0.5).sin_cos();
        let (sp, cp) = (pitch * 0.5).sin_cos();
        let (sy, cy) = (yaw * 0.5).sin_cos();
        Quat::new(
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        )
    }

    /// (roll, pitch, yaw) of the Z-Y-X convention.
    pub fn to_euler(self) -> (f64, f64, f64) {
        let Quat { w, x, y, z } = self;
        let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
        let sp = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0);
        let pitch = sp.asin();
        let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
        (roll, pitch, yaw)
    }

    pub fn yaw(self) -> f64 {
        self.to_euler().2
    }

    pub fn conj(self) -> Quat {
        Quat::new(self.w, -self.x, -self.y, -self.z)
    }

    pub fn norm(self) -> f64 {
        (self.w * self.w + self.x * self.x + self.y * self.y + self.z * self.z).sqrt()
    }

    /// The same rotation with unit length; identity for a degenerate (zero or non-finite) input.
    pub fn normalized(self) -> Quat {
        let n = self.norm();
        if n > 1e-12 && n.is_finite() {
            Quat::new(self.w / n, self.x / n, self.y / n, self.z / n)
        } else {
            Quat::IDENTITY
        }
    }

    /// Hamilton product `self ⊗ o` (apply `o` first, then `self`).
    pub fn compose(self, o: Quat) -> Quat {
        Quat::new(
            self.w * o.w - self.x * o.x - self.y * o.y - self.z * o.z,
            self.w * o.x + self.x * o.w + self.y * o.z - self.z * o.y,
            self.w * o.y - self.x * o.z + self.y * o.w + self.z * o.x,
            self.w * o.z + self.x * o.y - self.y * o.x + self.z * o.w,
        )
    }

    /// Rotates a body-frame vector into the world frame.
    pub fn rotate(self, v: Vec3) -> Vec3 {
        let u = Vec3::new(self.x, self.y, self.z);
        let t = 2.0 * u.cross(v);
        v + self.w * t + u.cross(t)
    }

    /// Rotates a world-frame vector into the body frame (Rᵀ).
    pub fn inverse_rotate(self, v: Vec3) -> Vec3 {
        self.conj().rotate(v)
    }

    /// Integrates body rates `omega` (rad/s, body frame) over `dt` seconds.
    pub fn integrate(self, omega: Vec3, dt: f64) -> Quat {
        let angle = omega.norm() * dt;
        if angle < 1e-12 {
            return self;
        }
        self.compose(Quat::from_axis_angle(omega / omega.norm(), angle))
            .normalized()
    }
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
        Quat::from_axis_angle(Vec3::Z, self.yaw_offset)
    }

    /// A mocap position (m) in NED.
    pub fn position(&self, p: Vec3) -> Vec3 {
        let v = self.permute(p);
        if self.yaw_offset == 0.0 {
            v
        } else {
            self.offset().rotate(v)
        }
    }

    /// A mocap orientation (body → mocap, quaternion x, y, z, w as NatNet sends it) in NED.
    pub fn orientation(&self, q_xyzw: [f64; 4]) -> Quat {
        let [x, y, z, w] = q_xyzw;
        let v = self.permute(Vec3::new(x, y, z));
        let q = Quat::new(w, v.x, v.y, v.z).normalized();
        if self.yaw_offset == 0.0 {
            q
        } else {
            self.offset().compose(q).normalized()
        }
    }

    /// The inverse of [`AxisMap::position`] (what the mock rig sends for a NED position).
    pub fn position_to_mocap(&self, p: Vec3) -> Vec3 {
        let v = if self.yaw_offset == 0.0 {
            p
        } else {
            self.offset().inverse_rotate(p)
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
            self.offset().conj().compose(q)
        };
        let v = self.position_to_mocap_unrotated(Vec3::new(q.x, q.y, q.z));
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
        let q = Quat::from_euler(0.0, 0.0, FRAC_PI_2);
        assert!(close(q.rotate(Vec3::X), Vec3::Y));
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
        let q = Quat::from_euler(r, p, y);
        let (r2, p2, y2) = q.to_euler();
        assert!((r - r2).abs() < 1e-12 && (p - p2).abs() < 1e-12 && (y - y2).abs() < 1e-12);
        // Z-Y-X: composing single-axis rotations in that order gives the same quaternion.
        let qz = Quat::from_axis_angle(Vec3::Z, y);
        let qy = Quat::from_axis_angle(Vec3::Y, p);
        let qx = Quat::from_axis_angle(Vec3::X, r);
        let q2 = qz.compose(qy).compose(qx);
        let v = Vec3::new(0.3, -1.0, 2.0);
        assert!(close(q.rotate(v), q2.rotate(v)));
        assert!(close(q.inverse_rotate(q.rotate(v)), v));
    }

    #[test]
    fn wrap_and_heading() {
        assert!((wrap_pi(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(-0.5) + 0.5).abs() < 1e-12);
        assert_eq!(wrap_pi(f64::NAN), 0.0);
        assert!((heading_to(Vec3::ZERO, Vec3::new(0.0, 2.0, 0.0)) - FRAC_PI_2).abs() < 1e-12);
    }

    #[test]
    fn integrate_body_rates() {
        let q = Quat::IDENTITY.integrate(Vec3::new(0.0, 0.0, 1.0), FRAC_PI_2);
        assert!((q.yaw() - FRAC_PI_2).abs() < 1e-9);
    }

    #[test]
    fn mocap_axes_map_to_ned() {
        let y = AxisMap {
            up: UpAxis::Y,
            yaw_offset: 0.0,
        };
        // Moving along mocap +x, +y (up), +z.
        assert_eq!(y.position(Vec3::X), Vec3::X);
        assert_eq!(y.position(Vec3::Y), -Vec3::Z);
        assert_eq!(y.position(Vec3::Z), Vec3::Y);
        assert_eq!(
            y.position(Vec3::new(1.0, 2.0, 3.0)),
            Vec3::new(1.0, 3.0, -2.0)
        );
        let z = AxisMap {
            up: UpAxis::Z,
            yaw_offset: 0.0,
        };
        assert_eq!(z.position(Vec3::Z), -Vec3::Z);
        assert_eq!(z.position(Vec3::Y), -Vec3::Y);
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
        let nose = q.rotate(Vec3::X);
        assert!((nose - (-Vec3::Y)).norm() < 1e-9, "{nose:?}");
        // Yaw offset: +90° turns mocap +x into east.
        let off = AxisMap {
            up: UpAxis::Y,
            yaw_offset: std::f64::consts::FRAC_PI_2,
        };
        assert!((off.position(Vec3::X) - Vec3::Y).norm() < 1e-12);
        assert!(
            (off.orientation([0.0, 0.0, 0.0, 1.0]).yaw() - std::f64::consts::FRAC_PI_2).abs()
                < 1e-12
        );
        // Round trips.
        for m in [y, z, off] {
            let p = Vec3::new(0.3, -1.2, 2.5);
            assert!((m.position(m.position_to_mocap(p)) - p).norm() < 1e-12);
            let q = Quat::from_euler(0.1, -0.2, 2.0);
            let back = m.orientation(m.orientation_to_mocap(q));
            assert!((back.compose(q.conj()).w.abs() - 1.0).abs() < 1e-12);
        }
    }
}
