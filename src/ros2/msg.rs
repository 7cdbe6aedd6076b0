//! The ROS 2 messages the node publishes and takes, as their IDL lays them out (fields in order:
//! serde's order is the CDR order), and the NED/FRD → ENU/FLU conversion of REP 103.
//!
//! Layouts from the message definitions of `common_interfaces` (Jazzy): `std_msgs/Header`,
//! `geometry_msgs/{Point,Quaternion,Pose,PoseStamped,Vector3,Transform,TransformStamped,Twist,
//! TwistStamped,PoseWithCovariance,TwistWithCovariance}`, `nav_msgs/Odometry`,
//! `tf2_msgs/TFMessage`, `diagnostic_msgs/{DiagnosticArray,DiagnosticStatus,KeyValue}`,
//! `std_srvs/Trigger`. An empty IDL structure gets one `uint8` member in ROS 2's generated
//! types (`structure_needs_at_least_one_member`), so `Trigger`'s request is one byte.

use crate::geometry::{Quat, Vec3};
use nalgebra::{Matrix3, Rotation3};
use serde::{Deserialize, Serialize};

/// `builtin_interfaces/Time`: seconds and nanoseconds since the Unix epoch (ROS time).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    /// From seconds since the Unix epoch (clamped to what `i32` seconds hold).
    pub fn from_unix_s(t: f64) -> Time {
        let t = if t.is_finite() { t.max(0.0) } else { 0.0 };
        let mut sec = t.floor();
        let mut nanosec = ((t - sec) * 1e9).round();
        if nanosec >= 1e9 {
            sec += 1.0;
            nanosec = 0.0;
        }
        Time {
            sec: sec.min(i32::MAX as f64) as i32,
            nanosec: nanosec as u32,
        }
    }

    pub fn as_unix_s(&self) -> f64 {
        self.sec as f64 + self.nanosec as f64 * 1e-9
    }
}

/// `std_msgs/Header`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `geometry_msgs/Point` and `geometry_msgs/Vector3` (the same layout).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Xyz {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl Xyz {
    fn of(v: Vec3) -> Xyz {
        Xyz {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

/// `geometry_msgs/Quaternion` (x, y, z, w, in that order).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/Pose`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub position: Xyz,
    pub orientation: Quaternion,
}

/// `geometry_msgs/PoseStamped`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}

/// `geometry_msgs/Transform`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    pub translation: Xyz,
    pub rotation: Quaternion,
}

/// `geometry_msgs/TransformStamped`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub transform: Transform,
}

/// `tf2_msgs/TFMessage`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TfMessage {
    pub transforms: Vec<TransformStamped>,
}

/// `geometry_msgs/Twist`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Xyz,
    pub angular: Xyz,
}

/// `geometry_msgs/TwistStamped`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistStamped {
    pub header: Header,
    pub twist: Twist,
}

/// A row-major 6 × 6 covariance (`float64[36]`: a fixed array, no length on the wire).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Covariance(pub [f64; 36]);

impl Default for Covariance {
    fn default() -> Self {
        Covariance([0.0; 36])
    }
}

impl Serialize for Covariance {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeTuple;
        let mut t = s.serialize_tuple(36)?;
        for v in &self.0 {
            t.serialize_element(v)?;
        }
        t.end()
    }
}

impl<'de> Deserialize<'de> for Covariance {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Covariance;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("36 float64")
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(
                self,
                mut a: A,
            ) -> Result<Covariance, A::Error> {
                let mut c = [0.0; 36];
                for (i, slot) in c.iter_mut().enumerate() {
                    *slot = a
                        .next_element()?
                        .ok_or_else(|| serde::de::Error::invalid_length(i, &self))?;
                }
                Ok(Covariance(c))
            }
        }
        d.deserialize_tuple(36, V)
    }
}

/// `geometry_msgs/PoseWithCovariance`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance,
}

/// `geometry_msgs/TwistWithCovariance`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance,
}

/// `nav_msgs/Odometry`: the pose in `header.frame_id` (the world), the twist in
/// `child_frame_id` (the body).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    pub header: Header,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

/// `diagnostic_msgs/KeyValue`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct KeyValue {
    pub key: String,
    pub value: String,
}

/// `diagnostic_msgs/DiagnosticStatus` (`level`: OK 0, WARN 1, ERROR 2, STALE 3).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    pub level: u8,
    pub name: String,
    pub message: String,
    pub hardware_id: String,
    pub values: Vec<KeyValue>,
}

pub const DIAG_OK: u8 = 0;
pub const DIAG_WARN: u8 = 1;
pub const DIAG_ERROR: u8 = 2;
pub const DIAG_STALE: u8 = 3;

/// `diagnostic_msgs/DiagnosticArray`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct DiagnosticArray {
    pub header: Header,
    pub status: Vec<DiagnosticStatus>,
}

/// `std_srvs/Trigger` request: no fields, hence ROS 2's one placeholder byte.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TriggerRequest {
    pub structure_needs_at_least_one_member: u8,
}

/// `std_srvs/Trigger` response.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TriggerResponse {
    pub success: bool,
    pub message: String,
}

macro_rules! messages {
    ($($t:ty),*) => { $(impl ros2_client::Message for $t {})* };
}
messages!(
    PoseStamped,
    TfMessage,
    TwistStamped,
    Odometry,
    DiagnosticArray,
    TriggerRequest,
    TriggerResponse
);

/// NED → ENU, for a vector (REP 103's world frame: x east, y north, z up).
pub fn enu(v: Vec3) -> Xyz {
    Xyz::of(Vec3::new(v.y, v.x, -v.z))
}

/// ENU → NED, for a vector (a goal from ROS 2).
pub fn ned(p: &Xyz) -> Vec3 {
    Vec3::new(p.y, p.x, -p.z)
}

/// A body's attitude (body FRD in world NED) as REP 103's (body FLU in world ENU):
/// `R_enu_flu = P · R_ned_frd · F`, `P` swapping x/y and negating z, `F` = diag(1, −1, −1).
pub fn enu_flu(q: &Quat) -> Quaternion {
    let p = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);
    let f = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
    let r = p * q.to_rotation_matrix().into_inner() * f;
    let u = Quat::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Quaternion {
        x: u.i,
        y: u.j,
        z: u.k,
        w: u.w,
    }
}

/// A world NED velocity in the body's FLU axes (`nav_msgs/Odometry`'s twist frame).
pub fn flu_of(q: &Quat, v_ned: Vec3) -> Xyz {
    let frd = q.inverse_transform_vector(&v_ned);
    Xyz::of(Vec3::new(frd.x, -frd.y, -frd.z))
}

/// The pose message of a body.
pub fn pose(pos_ned: Vec3, att: &Quat) -> Pose {
    Pose {
        position: enu(pos_ned),
        orientation: enu_flu(att),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_heading_east_in_ned_is_yaw_zero_in_enu() {
        // NED yaw ψ is clockwise from north; ENU yaw is counter-clockwise from east: π/2 − ψ.
        for psi in [0.0f64, 0.3, std::f64::consts::FRAC_PI_2, -2.0, 3.0] {
            let q = Quat::from_euler_angles(0.0, 0.0, psi);
            let e = enu_flu(&q);
            let u = Quat::from_quaternion(nalgebra::Quaternion::new(e.w, e.x, e.y, e.z));
            let (roll, pitch, yaw) = u.euler_angles();
            let want = std::f64::consts::FRAC_PI_2 - psi;
            let d = (yaw - want + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            assert!(d.abs() < 1e-9, "psi {psi}: yaw {yaw}, want {want}");
            assert!(roll.abs() < 1e-9 && pitch.abs() < 1e-9, "{roll} {pitch}");
        }
    }

    #[test]
    fn nose_up_in_frd_is_nose_up_in_flu() {
        // Pitch up (FRD: positive pitch raises the nose) stays pitch up in FLU, where the
        // nose-up rotation about +y (left) is negative... the nose's direction is what counts.
        let q = Quat::from_euler_angles(0.0, 0.4, 0.0);
        let e = enu_flu(&q);
        let u = Quat::from_quaternion(nalgebra::Quaternion::new(e.w, e.x, e.y, e.z));
        let nose = u.transform_vector(&Vec3::new(1.0, 0.0, 0.0));
        // Facing north (ENU +y) and climbing: the nose points up (+z).
        assert!(nose.z > 0.38 && nose.y > 0.9, "{nose:?}");
    }

    #[test]
    fn points_map_north_east_down_to_east_north_up() {
        let e = enu(Vec3::new(1.0, 2.0, -3.0));
        assert_eq!((e.x, e.y, e.z), (2.0, 1.0, 3.0));
        assert_eq!(ned(&e), Vec3::new(1.0, 2.0, -3.0));
    }

    #[test]
    fn forward_flight_is_forward_in_the_body() {
        let q = Quat::from_euler_angles(0.0, 0.0, 0.7);
        let v = q.transform_vector(&Vec3::new(2.0, 0.0, 0.0));
        let b = flu_of(&q, v);
        assert!((b.x - 2.0).abs() < 1e-12 && b.y.abs() < 1e-12 && b.z.abs() < 1e-12);
        let up = flu_of(&q, Vec3::new(0.0, 0.0, -1.0));
        assert!((up.z - 1.0).abs() < 1e-12);
    }

    #[test]
    fn stamps_round_to_the_nanosecond() {
        let t = Time::from_unix_s(1_766_000_000.25);
        assert_eq!(t.sec, 1_766_000_000);
        assert!((t.nanosec as i64 - 250_000_000).abs() < 300);
        assert_eq!(Time::from_unix_s(f64::NAN), Time::default());
    }
}
