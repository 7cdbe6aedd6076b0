//! The mock vehicle: a MAVLink endpoint (through the `mavlink` crate, like the link) flying the
//! `quadrotor` plant (or any of the simulator's: `VehicleConfig::plant`, `mock --plant`) and
//! behaving, as far as a ground station can see, like the autopilot of its
//! flavour:
//!
//! - HEARTBEAT at 1 Hz with `base_mode` (custom mode enabled, armed) and the flavour's
//!   `custom_mode` for the mode it is really in; LOCAL_POSITION_NED 30 Hz, ATTITUDE 50 Hz,
//!   EXTENDED_SYS_STATE 2 Hz, SYS_STATUS 1 Hz.
//! - COMMAND_ACK for every COMMAND_LONG addressed to it: arm (DENIED with a STATUSTEXT without a
//!   position estimate — with `external` position source, a pose forwarded in the last 0.5 s),
//!   disarm, NAV_TAKEOFF, NAV_LAND, DO_SET_MODE; UNSUPPORTED for anything else.
//! - PX4: OFFBOARD only while setpoints stream (the newest < 0.5 s old), and back to AUTO.LOITER when
//!   they stop for `COM_OF_LOSS_T` (1 s). ArduCopter: GUIDED velocity targets time out after 3 s
//!   (the vehicle stops); NAV_TAKEOFF needs GUIDED, armed and landed.
//! - Takeoff, hold and land; on touchdown it disarms itself.
//!
//! - The requests standard ground stations send on connect: REQUEST_MESSAGE for
//!   AUTOPILOT_VERSION and HOME_POSITION, SET_MESSAGE_INTERVAL (LOCAL_POSITION_NED, ATTITUDE),
//!   PING, MISSION_REQUEST_LIST (an empty mission); the parameter protocol (PARAM_REQUEST_LIST /
//!   READ / SET → PARAM_VALUE) with the parameters of [`default_params`].
//!
//! - MAVLink 2 signing with a configured key; injected link faults (loss, latency, duplication,
//!   outages) and reboots.
//!
//! Flown by MAVSDK and MAVProxy in `tests/gcs.rs`.

use crate::control::Command as Setpoint;
use crate::geometry::{quat, wrap_pi, Quat, QuatExt, Vec3, Vec3Ext};
use crate::link::flavour::{self, Flavour, FlightMode};
use crate::sim::plant::{Plant, PlantKind, PlantParams};
// PING and REQUEST_AUTOPILOT_CAPABILITIES are deprecated in the definitions, but ground stations
// still send them, so the mock answers them.
#[allow(deprecated)]
use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavLandedState, MavMessage, MavModeFlag, MavParamType,
    MavProtocolCapability, MavResult, MavSeverity, MavState, MavSysStatusSensor,
    MavSysStatusSensorExtended, MavType, MavVtolState, ATTITUDE_DATA, AUTOPILOT_VERSION_DATA,
    COMMAND_ACK_DATA, COMMAND_LONG_DATA, EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA,
    HOME_POSITION_DATA, LOCAL_POSITION_NED_DATA, MISSION_COUNT_DATA, PARAM_VALUE_DATA, PING_DATA,
    STATUSTEXT_DATA, SYS_STATUS_DATA,
};
use mavlink::{AsyncMavConnection, MavHeader};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// Where the vehicle's position estimate comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionSource {
    /// Mocap poses forwarded to it (VISION_POSITION_ESTIMATE / ODOMETRY); without them it has no
    /// position, refuses to arm and, in flight, falls back to holding then landing.
    External,
    /// Its own (perfect) position, so a ground station alone can fly it.
    Simulated,
}

#[derive(Clone, Debug)]
pub struct VehicleConfig {
    pub flavour: Flavour,
    pub system_id: u8,
    pub component_id: u8,
    pub position_source: PositionSource,
    /// Where it starts, on the ground, NED.
    pub start: Vec3,
    pub plant: PlantParams,
    /// PX4 COM_OF_LOSS_T, s.
    pub offboard_loss_s: f64,
    /// ArduPilot GUID_TIMEOUT, s.
    pub guided_timeout_s: f64,
    /// PX4 MIS_TAKEOFF_ALT, m (used when NAV_TAKEOFF gives no altitude).
    pub takeoff_alt_m: f64,
    /// The altitude of its EKF origin / home, m AMSL (a lab's, e.g. 488 m): what PX4 subtracts
    /// from a finite NAV_TAKEOFF altitude.
    pub home_amsl_m: f64,
    /// MAVLink 2 signing key: sign what it sends, reject unsigned or wrongly signed messages.
    pub signing_key: Option<[u8; 32]>,
    /// Its clock: the time since it booted, s, when the mock starts (a vehicle's clock is never
    /// the ground station's) …
    pub clock_offset_s: f64,
    /// … running this many parts per million fast (crystal drift).
    pub clock_drift_ppm: f64,
}

impl VehicleConfig {
    pub fn new(flavour: Flavour) -> VehicleConfig {
        VehicleConfig {
            flavour,
            system_id: 1,
            component_id: 1,
            position_source: PositionSource::Simulated,
            start: Vec3::zeros(),
            // The quadrotor by default: a vehicle with its own attitude and rate loops.
            plant: PlantParams {
                kind: PlantKind::Quadrotor,
                ..PlantParams::default()
            },
            offboard_loss_s: 1.0,
            guided_timeout_s: 3.0,
            takeoff_alt_m: 2.5,
            home_amsl_m: 488.0,
            signing_key: None,
            clock_offset_s: 1234.5,
            clock_drift_ppm: 80.0,
        }
    }
}

/// One autopilot parameter, under its real name.
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    pub name: &'static str,
    pub value: f32,
    pub kind: MavParamType,
}

/// The parameters that matter here, with the autopilot's names, types and defaults. Setting one
/// changes the mock's behaviour as it would the real autopilot's.
pub fn default_params(cfg: &VehicleConfig) -> Vec<Param> {
    let p = |name, value, kind| Param { name, value, kind };
    use MavParamType::{
        MAV_PARAM_TYPE_INT32 as I32, MAV_PARAM_TYPE_INT8 as I8, MAV_PARAM_TYPE_REAL32 as F32,
    };
    match cfg.flavour {
        Flavour::Px4 => vec![
            // Take-off altitude of AUTO.TAKEOFF (and NAV_TAKEOFF without p7), m.
            p("MIS_TAKEOFF_ALT", cfg.takeoff_alt_m as f32, F32),
            // Offboard loss time-out, s.
            p("COM_OF_LOSS_T", cfg.offboard_loss_s as f32, F32),
            // Landing descent speed, m/s.
            p("MPC_LAND_SPEED", 0.7, F32),
            // Auto-disarm after landing, s.
            p("COM_DISARM_LAND", 2.0, F32),
            p("MAV_SYS_ID", f32::from(cfg.system_id), I32),
        ],
        Flavour::Ardupilot => vec![
            // GUIDED position/velocity target time-out, s.
            p("GUID_TIMEOUT", cfg.guided_timeout_s as f32, F32),
            // LAND descent speed, cm/s.
            p("LAND_SPEED", 50.0, I32),
            // The GCS whose heartbeats reset the GCS failsafe.
            p("SYSID_MYGCS", 255.0, I32),
            p("SYSID_THISMAV", f32::from(cfg.system_id), I32),
            // GCS failsafe: 0 off, 1 land when SYSID_MYGCS's heartbeats stop for FS_GCS_TIMEOUT.
            p("FS_GCS_ENABLE", 0.0, I8),
            p("FS_GCS_TIMEOUT", 5.0, F32),
        ],
    }
}

/// What the vehicle is doing, for tests and the mock lab.
#[derive(Clone, Debug, PartialEq)]
pub struct VehicleState {
    pub armed: bool,
    pub mode: FlightMode,
    pub custom_mode: u32,
    pub pos: Vec3,
    pub vel: Vec3,
    pub att: Quat,
    pub in_air: bool,
    pub setpoints_received: u64,
    /// The last external (mocap) pose the autopilot accepted: position and velocity as its EKF
    /// reads them, NED.
    pub external_pos: Option<Vec3>,
    pub external_vel_ned: Option<Vec3>,
    /// External poses dropped as the firmware drops them (wrong ODOMETRY frames).
    pub external_rejected: u64,
    /// Its TIMESYNC with the ground station converged (PX4: the stamps are converted from then).
    pub timesync_converged: bool,
    /// The last external pose's age when it arrived, on its own clock: now − the pose's stamp
    /// converted with TIMESYNC (PX4's `sync_stamp`). `None` before convergence.
    pub vision_stamp_age_s: Option<f64>,
    /// External poses whose stamp was converted.
    pub vision_stamps: u64,
    /// Its clock − the ground station's, s, as its TIMESYNC learnt it.
    pub timesync_offset_s: f64,
    /// LOCAL_POSITION_NED's and ATTITUDE's intervals, s (the defaults or what
    /// SET_MESSAGE_INTERVAL set).
    pub position_interval_s: f64,
    pub attitude_interval_s: f64,
}

/// The autopilot's behaviour, pure apart from the plant it flies. Time is an argument.
pub struct Autopilot {
    cfg: VehicleConfig,
    plant: Plant,
    armed: bool,
    custom_mode: u32,
    in_air: bool,
    hold_point: Vec3,
    takeoff_alt: f64,
    setpoint: Option<(f64, Setpoint)>,
    setpoints_received: u64,
    external_pose_s: Option<f64>,
    external_pos: Option<Vec3>,
    external_vel_ned: Option<Vec3>,
    external_rejected: u64,
    /// Injected: deny take-offs.
    pub refuse_takeoff: bool,
    touchdown_s: Option<f64>,
    params: Vec<Param>,
    origin_set: bool,
    /// The EKF origin it was given: latitude, longitude (degE7), altitude (mm).
    origin: (i32, i32, i32),
    /// Last heartbeat from SYSID_MYGCS, s.
    gcs_heartbeat_s: Option<f64>,
    /// Message intervals set with SET_MESSAGE_INTERVAL, by message id, s.
    pub intervals: std::collections::HashMap<u32, f64>,
    /// STATUSTEXTs to send.
    pub outbox: Vec<(MavSeverity, String)>,
    /// TIMESYNC, as PX4's `Timesync` does it: its clock − the ground station's, ns, smoothed,
    /// and the answers taken.
    ts_offset_ns: f64,
    ts_samples: u32,
    vision_stamp_age_s: Option<f64>,
    vision_stamps: u64,
}

/// Answers a TIMESYNC needs before the stamps are converted (PX4's CONVERGENCE_WINDOW is 500
/// at 10 Hz; the mock converges sooner so tests need not wait 50 s).
pub const TIMESYNC_CONVERGED: u32 = 10;

impl Autopilot {
    pub fn new(cfg: VehicleConfig) -> Autopilot {
        let plant = Plant::new(&cfg.plant, cfg.start, 0.0);
        let idle = flavour::custom_mode(cfg.flavour, FlightMode::Other);
        Autopilot {
            hold_point: cfg.start,
            takeoff_alt: cfg.takeoff_alt_m,
            plant,
            armed: false,
            custom_mode: idle,
            in_air: false,
            setpoint: None,
            setpoints_received: 0,
            external_pose_s: None,
            external_pos: None,
            external_vel_ned: None,
            external_rejected: 0,
            refuse_takeoff: false,
            touchdown_s: None,
            params: default_params(&cfg),
            origin_set: false,
            origin: (0, 0, 0),
            gcs_heartbeat_s: None,
            intervals: Default::default(),
            outbox: Vec::new(),
            ts_offset_ns: 0.0,
            ts_samples: 0,
            vision_stamp_age_s: None,
            vision_stamps: 0,
            cfg,
        }
    }

    /// A parameter's value (0 for a name this flavour does not have).
    pub fn param(&self, name: &str) -> f64 {
        self.params
            .iter()
            .find(|p| p.name == name)
            .map_or(0.0, |p| f64::from(p.value))
    }

    pub fn params(&self) -> &[Param] {
        &self.params
    }

    /// PARAM_SET: returns the index of the parameter set, or `None` (unknown name or a
    /// non-finite value: refused, as the autopilots do).
    pub fn set_param(&mut self, name: &str, value: f32) -> Option<usize> {
        if !value.is_finite() {
            return None;
        }
        let i = self.params.iter().position(|p| p.name == name)?;
        let p = &mut self.params[i];
        p.value = match p.kind {
            MavParamType::MAV_PARAM_TYPE_REAL32 => value,
            _ => value.round(),
        };
        Some(i)
    }

    pub fn mode(&self) -> FlightMode {
        flavour::decode_mode(self.cfg.flavour, self.custom_mode)
    }

    /// Message `id`'s interval: as the ground station set it, else `default`, s.
    fn interval(&self, id: u32, default: f64) -> f64 {
        self.intervals.get(&id).copied().unwrap_or(default)
    }

    pub fn state(&self) -> VehicleState {
        let s = self.plant.state();
        VehicleState {
            armed: self.armed,
            mode: self.mode(),
            custom_mode: self.custom_mode,
            pos: s.pos,
            vel: s.vel,
            att: s.att,
            in_air: self.in_air,
            setpoints_received: self.setpoints_received,
            external_pos: self.external_pos,
            external_vel_ned: self.external_vel_ned,
            external_rejected: self.external_rejected,
            timesync_converged: self.ts_samples >= TIMESYNC_CONVERGED,
            vision_stamp_age_s: self.vision_stamp_age_s,
            vision_stamps: self.vision_stamps,
            timesync_offset_s: self.ts_offset_ns * 1e-9,
            position_interval_s: self.interval(32, POSITION_INTERVAL_S),
            attitude_interval_s: self.interval(30, ATTITUDE_INTERVAL_S),
        }
    }

    /// Its own clock at `now_s` (mock time), ns.
    pub fn clock_ns(&self, now_s: f64) -> i64 {
        ((self.cfg.clock_offset_s + now_s * (1.0 + self.cfg.clock_drift_ppm * 1e-6)) * 1e9) as i64
    }

    /// Its own TIMESYNC request (both autopilots ask the ground station for its clock).
    pub fn timesync_request(&self, now_s: f64) -> MavMessage {
        MavMessage::TIMESYNC(mavlink::dialects::common::TIMESYNC_DATA {
            tc1: 0,
            ts1: self.clock_ns(now_s),
            target_system: 0,
            target_component: 0,
        })
    }

    /// A TIMESYNC arrived from `asker` (system, component): a request is answered with its
    /// clock; an answer to its own request (its `ts1` echoed, a round trip under 10 ms) updates
    /// the offset, as PX4's does. PX4 addresses the answer to the asker
    /// (`MavlinkTimesync::handle_message`: `target_component = msg->compid`, sent to
    /// `msg->sysid`), so behind a router every other ground station sees it is not theirs;
    /// ArduPilot's `GCS_MAVLINK::handle_timesync` sends it to everyone (no target).
    pub fn on_timesync(
        &mut self,
        tc1: i64,
        ts1: i64,
        now_s: f64,
        asker: (u8, u8),
    ) -> Option<MavMessage> {
        let now = self.clock_ns(now_s);
        if tc1 == 0 {
            let (target_system, target_component) = match self.cfg.flavour {
                Flavour::Px4 => asker,
                Flavour::Ardupilot => (0, 0),
            };
            return Some(MavMessage::TIMESYNC(
                mavlink::dialects::common::TIMESYNC_DATA {
                    tc1: now,
                    ts1,
                    target_system,
                    target_component,
                },
            ));
        }
        let rtt = now - ts1;
        if !(0..=10_000_000).contains(&rtt) {
            return None;
        }
        // Local − remote, the remote clock read halfway through the round trip.
        let sample = (ts1 + rtt / 2 - tc1) as f64;
        self.ts_offset_ns = if self.ts_samples == 0 {
            sample
        } else {
            self.ts_offset_ns + 0.2 * (sample - self.ts_offset_ns)
        };
        self.ts_samples = self.ts_samples.saturating_add(1);
        None
    }

    /// The age of a pose stamped `usec` on the ground station's clock, on its own clock once
    /// TIMESYNC converged (PX4: `sync_stamp(usec) = usec + offset`).
    fn take_stamp(&mut self, usec: u64, now_s: f64) {
        if self.ts_samples < TIMESYNC_CONVERGED {
            return;
        }
        let local = usec as f64 * 1e3 + self.ts_offset_ns;
        self.vision_stamp_age_s = Some((self.clock_ns(now_s) as f64 - local) * 1e-9);
        self.vision_stamps += 1;
    }

    fn has_position(&self, now_s: f64) -> bool {
        match self.cfg.position_source {
            PositionSource::Simulated => true,
            // ArduPilot's EKF also needs an origin (SET_GPS_GLOBAL_ORIGIN) without GPS.
            PositionSource::External => {
                self.external_pose_s.is_some_and(|t| now_s - t <= 0.5)
                    && (self.cfg.flavour == Flavour::Px4 || self.origin_set)
            }
        }
    }

    /// SET_GPS_GLOBAL_ORIGIN arrived: accepted once, as ArduPilot does
    /// (`GCS_MAVLINK::set_ekf_origin` returns without a word when an origin is already set, and
    /// answers a new one with GPS_GLOBAL_ORIGIN). Returns the answer, if any.
    #[allow(deprecated)] // SET_GPS_GLOBAL_ORIGIN: what ArduPilot takes (PROTOCOLS.md D7)
    pub fn on_origin(
        &mut self,
        o: &mavlink::dialects::common::SET_GPS_GLOBAL_ORIGIN_DATA,
    ) -> Option<MavMessage> {
        if self.origin_set {
            return None;
        }
        self.origin_set = true;
        self.origin = (o.latitude, o.longitude, o.altitude);
        self.outbox
            .push((MavSeverity::MAV_SEVERITY_INFO, "EKF origin set".into()));
        self.gps_global_origin()
    }

    /// GPS_GLOBAL_ORIGIN, once the origin is set (`send_ekf_origin` sends nothing before).
    pub fn gps_global_origin(&self) -> Option<MavMessage> {
        self.origin_set.then_some(MavMessage::GPS_GLOBAL_ORIGIN(
            mavlink::dialects::common::GPS_GLOBAL_ORIGIN_DATA {
                latitude: self.origin.0,
                longitude: self.origin.1,
                altitude: self.origin.2,
                time_usec: 0,
            },
        ))
    }

    /// The pilot's RC mode switch: the mode changes without a ground station's word (a hold
    /// stops where the vehicle is).
    pub fn rc_mode_switch(&mut self, mode: FlightMode) {
        self.outbox.push((
            MavSeverity::MAV_SEVERITY_INFO,
            format!("RC: mode changed to {mode:?}"),
        ));
        self.set_mode(mode);
        self.setpoint = None;
    }

    fn set_mode(&mut self, mode: FlightMode) {
        if mode == FlightMode::Hold {
            self.hold_point = self.plant.state().pos;
        }
        self.custom_mode = flavour::custom_mode(self.cfg.flavour, mode);
    }

    fn deny(&mut self, why: &str) -> MavResult {
        self.outbox
            .push((MavSeverity::MAV_SEVERITY_CRITICAL, why.to_string()));
        MavResult::MAV_RESULT_DENIED
    }

    /// PX4's offboard availability: real PX4 (commander's `OffboardChecks`) accepts OFFBOARD while
    /// the newest setpoint is younger than `COM_OF_LOSS_T`; it does not count a rate. The mock
    /// asks a little more — a setpoint in the last 0.5 s, the "> 2 Hz" stream the PX4 docs ask
    /// for — but, like PX4, not several of them: MAVSDK's `offboard.start()` switches right after
    /// its first setpoint and must be accepted.
    fn setpoint_rate_ok(&self, now_s: f64) -> bool {
        let window = 0.5_f64.min(self.param("COM_OF_LOSS_T").max(0.0));
        self.setpoint
            .as_ref()
            .is_some_and(|(t, _)| now_s - *t <= window)
    }

    /// A forwarded external pose arrived.
    pub fn on_external_pose(&mut self, now_s: f64) {
        self.external_pose_s = Some(now_s);
    }

    /// An external pose message, read as the firmware reads it.
    ///
    /// - ArduPilot, ODOMETRY: `GCS_MAVLINK::handle_odometry` returns without a word unless
    ///   `frame_id` is MAV_FRAME_LOCAL_FRD and `child_frame_id` MAV_FRAME_BODY_FRD; the position
    ///   is fused as NED, the velocity is body-frame and rotated by `q` (PROTOCOLS.md D4).
    /// - PX4, ODOMETRY: `frame_id` LOCAL_NED/FRD (ENU/FLU are converted by PX4, not simulated
    ///   here) with child BODY_FRD, and an estimator type other than MOCAP, which EKF2 does not
    ///   fuse (PROTOCOLS.md D4). VISION_POSITION_ESTIMATE: position NED, fused by both.
    pub fn on_external_message(&mut self, msg: &MavMessage, now_s: f64) {
        use mavlink::dialects::common::{MavEstimatorType, MavFrame};
        match msg {
            MavMessage::VISION_POSITION_ESTIMATE(v) => {
                self.take_stamp(v.usec, now_s);
                self.external_pos = Some(Vec3::new(v.x.into(), v.y.into(), v.z.into()));
                self.external_vel_ned = None;
                self.on_external_pose(now_s);
            }
            MavMessage::ODOMETRY(o) => {
                let frames_ok = match self.cfg.flavour {
                    Flavour::Ardupilot => {
                        o.frame_id == MavFrame::MAV_FRAME_LOCAL_FRD
                            && o.child_frame_id == MavFrame::MAV_FRAME_BODY_FRD
                    }
                    Flavour::Px4 => {
                        matches!(
                            o.frame_id,
                            MavFrame::MAV_FRAME_LOCAL_NED | MavFrame::MAV_FRAME_LOCAL_FRD
                        ) && o.child_frame_id == MavFrame::MAV_FRAME_BODY_FRD
                            && o.estimator_type != MavEstimatorType::MAV_ESTIMATOR_TYPE_MOCAP
                    }
                };
                let q = quat(o.q[0].into(), o.q[1].into(), o.q[2].into(), o.q[3].into());
                let finite = [o.x, o.y, o.z, o.q[0], o.q[1], o.q[2], o.q[3]]
                    .iter()
                    .all(|c| c.is_finite());
                if !frames_ok || !finite {
                    self.external_rejected += 1;
                    return;
                }
                self.take_stamp(o.time_usec, now_s);
                self.external_pos = Some(Vec3::new(o.x.into(), o.y.into(), o.z.into()));
                let v = Vec3::new(o.vx.into(), o.vy.into(), o.vz.into());
                // The velocity is in the child frame (BODY_FRD): rotate it by the attitude.
                self.external_vel_ned = v.is_finite().then(|| q.transform_vector(&v));
                self.on_external_pose(now_s);
            }
            _ => {}
        }
    }

    /// A velocity setpoint arrived.
    pub fn on_setpoint(&mut self, now_s: f64, vel: Vec3, yaw_rate: f64) {
        if !vel.is_finite() || !yaw_rate.is_finite() {
            return;
        }
        self.setpoints_received += 1;
        self.setpoint = Some((
            now_s,
            Setpoint {
                vel_ned: vel,
                yaw_rate,
                sanitized: false,
            },
        ));
    }

    /// A COMMAND_LONG; returns the ACK result.
    pub fn on_command(&mut self, cmd: MavCmd, p: [f32; 7], now_s: f64) -> MavResult {
        match cmd {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => self.on_arm_disarm(p, now_s),
            MavCmd::MAV_CMD_NAV_TAKEOFF if self.refuse_takeoff => {
                self.deny("Takeoff denied: pre-flight check failed (injected)")
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => self.on_takeoff(p, now_s),
            MavCmd::MAV_CMD_NAV_LAND => {
                if !self.armed {
                    return self.deny("Land denied: not armed");
                }
                self.set_mode(FlightMode::Land);
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_DO_SET_MODE => self.on_set_mode(p, now_s),
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        }
    }

    /// MAV_CMD_COMPONENT_ARM_DISARM: arming needs a position estimate; disarming in the air
    /// needs the force magic number 21196.
    fn on_arm_disarm(&mut self, p: [f32; 7], now_s: f64) -> MavResult {
        if p[0] >= 0.5 {
            if self.armed {
                return MavResult::MAV_RESULT_ACCEPTED;
            }
            if !self.has_position(now_s) {
                return self.deny("Arming denied: no position estimate");
            }
            self.armed = true;
            self.touchdown_s = None;
            return MavResult::MAV_RESULT_ACCEPTED;
        }
        let forced = (p[1] - 21196.0).abs() < 0.5;
        if self.in_air && !forced {
            return self.deny("Disarming denied: not landed");
        }
        self.armed = false;
        self.in_air = false;
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// MAV_CMD_NAV_TAKEOFF as each autopilot reads it.
    fn on_takeoff(&mut self, p: [f32; 7], now_s: f64) -> MavResult {
        let f = self.cfg.flavour;
        let alt = match f {
            // ArduCopter: p7 is the height above home.
            Flavour::Ardupilot if p[6].is_finite() && p[6] > 0.0 => f64::from(p[6]),
            // PX4's Navigator reads a finite p7 as an AMSL altitude: above home only what
            // exceeds the origin's altitude; one not above the vehicle falls back to
            // MIS_TAKEOFF_ALT (PROTOCOLS.md D5). NaN = MIS_TAKEOFF_ALT.
            Flavour::Px4 if p[6].is_finite() && f64::from(p[6]) - self.cfg.home_amsl_m > 0.5 => {
                f64::from(p[6]) - self.cfg.home_amsl_m
            }
            _ => self.param("MIS_TAKEOFF_ALT").max(0.5),
        };
        match f {
            Flavour::Ardupilot => {
                if self.mode() != FlightMode::Offboard {
                    return self.deny("Takeoff denied: not in GUIDED");
                }
                if !self.armed {
                    return self.deny("Takeoff denied: not armed");
                }
                if self.in_air {
                    return self.deny("Takeoff denied: already flying");
                }
                self.takeoff_alt = alt;
                self.in_air = true;
                // GUIDED takeoff: climbs while staying in GUIDED.
                self.hold_point = self.plant.state().pos.with_z(self.cfg.start.z - alt);
                self.setpoint = None;
                MavResult::MAV_RESULT_ACCEPTED
            }
            Flavour::Px4 => {
                if !self.has_position(now_s) {
                    return self.deny("Takeoff denied: no position estimate");
                }
                if !self.armed {
                    return self.deny("Takeoff denied: not armed");
                }
                self.takeoff_alt = alt;
                self.in_air = true;
                self.set_mode(FlightMode::Takeoff);
                MavResult::MAV_RESULT_ACCEPTED
            }
        }
    }

    /// MAV_CMD_DO_SET_MODE: p2/p3 as the flavour reads them; PX4's Offboard needs a setpoint
    /// stream first.
    fn on_set_mode(&mut self, p: [f32; 7], now_s: f64) -> MavResult {
        let f = self.cfg.flavour;
        let Some(custom) = flavour::mode_from_set_mode(f, p[1], p[2]) else {
            return MavResult::MAV_RESULT_DENIED;
        };
        let mode = flavour::decode_mode(f, custom);
        if mode == FlightMode::Other && custom != flavour::custom_mode(f, FlightMode::Other) {
            // An unknown or truncated mode: PX4 silently does nothing.
            return MavResult::MAV_RESULT_ACCEPTED;
        }
        if f == Flavour::Px4 && mode == FlightMode::Offboard && !self.setpoint_rate_ok(now_s) {
            return self.deny("Switching to Offboard rejected: no setpoints");
        }
        if f == Flavour::Px4 && mode == FlightMode::Takeoff {
            if !self.armed {
                return self.deny("Takeoff denied: not armed");
            }
            self.in_air = true;
        }
        self.set_mode(mode);
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// The velocity the autopilot commands its own loops this instant.
    fn guidance(&mut self, now_s: f64) -> Setpoint {
        let s = self.plant.state();
        let hold = |target: Vec3| Setpoint {
            vel_ned: (1.0 * (target - s.pos)).clamp_norm(2.0),
            yaw_rate: 0.0,
            sanitized: false,
        };
        let f = self.cfg.flavour;
        match self.mode() {
            FlightMode::Takeoff => {
                let target = s.pos.with_z(self.cfg.start.z - self.takeoff_alt);
                if (s.pos.z - target.z).abs() < 0.1 {
                    // PX4: AUTO.TAKEOFF ends in AUTO.LOITER.
                    self.set_mode(FlightMode::Hold);
                    self.hold_point = target;
                }
                hold(target)
            }
            FlightMode::Hold => hold(self.hold_point),
            FlightMode::Land => Setpoint {
                vel_ned: Vec3::new(0.0, 0.0, self.land_speed()),
                yaw_rate: 0.0,
                sanitized: false,
            },
            FlightMode::Offboard => {
                let timeout = match f {
                    Flavour::Px4 => self.param("COM_OF_LOSS_T"),
                    Flavour::Ardupilot => self.param("GUID_TIMEOUT"),
                };
                match self.setpoint {
                    Some((t, sp)) if now_s - t <= timeout => sp,
                    Some(_) => {
                        // Setpoints lost.
                        match f {
                            Flavour::Px4 => {
                                self.outbox.push((
                                    MavSeverity::MAV_SEVERITY_WARNING,
                                    "Offboard signal lost: holding".into(),
                                ));
                                self.set_mode(FlightMode::Hold);
                            }
                            Flavour::Ardupilot => {
                                self.setpoint = None;
                                self.hold_point = s.pos;
                            }
                        }
                        hold(s.pos)
                    }
                    // GUIDED without a target (or after takeoff): hold the last point.
                    None => hold(self.hold_point),
                }
            }
            FlightMode::Other => hold(self.hold_point),
        }
    }

    fn land_speed(&self) -> f64 {
        match self.cfg.flavour {
            Flavour::Px4 => self.param("MPC_LAND_SPEED").clamp(0.1, 3.0),
            Flavour::Ardupilot => (self.param("LAND_SPEED") / 100.0).clamp(0.1, 3.0),
        }
    }

    /// A HEARTBEAT from system `sys` (ArduPilot's GCS failsafe listens to SYSID_MYGCS only).
    pub fn on_gcs_heartbeat(&mut self, sys: u32, now_s: f64) {
        if f64::from(sys) == self.param("SYSID_MYGCS") || self.cfg.flavour == Flavour::Px4 {
            self.gcs_heartbeat_s = Some(now_s);
        }
    }

    /// Advances the vehicle by `h` seconds.
    pub fn step(&mut self, now_s: f64, h: f64) {
        if self.cfg.flavour == Flavour::Ardupilot
            && self.param("FS_GCS_ENABLE") >= 1.0
            && self.in_air
            && self.mode() != FlightMode::Land
            // As ArduPilot: only once SYSID_MYGCS has been heard from at all.
            && self.gcs_heartbeat_s.is_some_and(|t| now_s - t > self.param("FS_GCS_TIMEOUT"))
        {
            self.outbox.push((
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "GCS Failsafe: landing".into(),
            ));
            self.set_mode(FlightMode::Land);
        }
        // In flight without a position estimate: a real EKF would fail; hold, then land.
        if self.in_air && !self.has_position(now_s) && self.mode() != FlightMode::Land {
            self.outbox.push((
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "Position estimate lost: landing".into(),
            ));
            self.set_mode(FlightMode::Land);
        }
        if !self.armed || !self.in_air {
            return;
        }
        let sp = self.guidance(now_s);
        self.plant.step(&sp, Vec3::zeros(), h);
        let mut s = self.plant.state();
        // The ground: nothing flies through it (while the autopilot waits to disarm, its
        // landing speed would carry the plant on below the floor).
        if s.pos.z > self.cfg.start.z {
            self.plant = Plant::new(&self.cfg.plant, s.pos.with_z(self.cfg.start.z), s.att.yaw());
            s = self.plant.state();
        }
        if s.pos.z >= self.cfg.start.z && self.mode() == FlightMode::Land {
            let t0 = *self.touchdown_s.get_or_insert(now_s);
            let delay = match self.cfg.flavour {
                Flavour::Px4 => self.param("COM_DISARM_LAND").max(0.0),
                Flavour::Ardupilot => 0.5,
            };
            if now_s - t0 >= delay {
                self.in_air = false;
                self.armed = false;
                self.touchdown_s = None;
                self.plant =
                    Plant::new(&self.cfg.plant, s.pos.with_z(self.cfg.start.z), s.att.yaw());
                // The mode stays what it was (LAND): both autopilots report it until the
                // operator picks another.
                self.outbox.push((
                    MavSeverity::MAV_SEVERITY_INFO,
                    "Landing detected: disarmed".into(),
                ));
            }
        }
    }

    pub fn param_value(&self, i: usize) -> MavMessage {
        let p = &self.params[i.min(self.params.len().saturating_sub(1))];
        MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: p.value,
            param_count: self.params.len() as u16,
            param_index: i as u16,
            param_id: p.name.into(),
            param_type: p.kind,
        })
    }

    pub fn autopilot_version(&self) -> MavMessage {
        MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
            capabilities: MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
                | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2,
            uid: 0xF1E1_D000_0000_0000 | u64::from(self.cfg.system_id),
            flight_sw_version: match self.cfg.flavour {
                Flavour::Px4 => 0x010F_0000,       // 1.15.0
                Flavour::Ardupilot => 0x0405_0000, // 4.5.0
            },
            middleware_sw_version: 0,
            os_sw_version: 0,
            board_version: 0,
            vendor_id: 0,
            product_id: 0,
            flight_custom_version: *b"mocksim\0",
            middleware_custom_version: [0; 8],
            os_custom_version: [0; 8],
            uid2: [0; 18],
        })
    }

    pub fn home_position(&self) -> MavMessage {
        let h = self.cfg.start;
        MavMessage::HOME_POSITION(HOME_POSITION_DATA {
            latitude: 0,
            longitude: 0,
            altitude: 0,
            x: h.x as f32,
            y: h.y as f32,
            z: h.z as f32,
            q: [1.0, 0.0, 0.0, 0.0],
            approach_x: 0.0,
            approach_y: 0.0,
            approach_z: 0.0,
            time_usec: 0,
        })
    }

    pub fn heartbeat(&self) -> MavMessage {
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: match self.cfg.flavour {
                Flavour::Px4 => MavAutopilot::MAV_AUTOPILOT_PX4,
                Flavour::Ardupilot => MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            },
            base_mode: base,
            system_status: if self.armed {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            },
            mavlink_version: 3,
        })
    }

    pub fn local_position(&self, time_boot_ms: u32) -> MavMessage {
        let s = self.plant.state();
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms,
            x: s.pos.x as f32,
            y: s.pos.y as f32,
            z: s.pos.z as f32,
            vx: s.vel.x as f32,
            vy: s.vel.y as f32,
            vz: s.vel.z as f32,
        })
    }

    pub fn attitude(&self, time_boot_ms: u32) -> MavMessage {
        let (roll, pitch, yaw) = self.plant.state().att.to_euler();
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms,
            roll: roll as f32,
            pitch: pitch as f32,
            yaw: wrap_pi(yaw) as f32,
            rollspeed: 0.0,
            pitchspeed: 0.0,
            yawspeed: 0.0,
        })
    }

    pub fn extended_sys_state(&self) -> MavMessage {
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_MC,
            landed_state: match (self.in_air, self.mode()) {
                (false, _) => MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                (true, FlightMode::Takeoff) => MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                (true, FlightMode::Land) => MavLandedState::MAV_LANDED_STATE_LANDING,
                (true, _) => MavLandedState::MAV_LANDED_STATE_IN_AIR,
            },
        })
    }

    /// SYS_STATUS with the sensor bits ground stations read for "ready to fly" (MAVSDK's
    /// `health()`, QGC's status): IMU, magnetometer and barometer present, enabled and healthy;
    /// the vision position sensor with an `external` source, healthy while poses arrive; the
    /// pre-arm check bit healthy when arming would be accepted.
    pub fn sys_status(&self, now_s: f64) -> MavMessage {
        use MavSysStatusSensor as S;
        let mut present = S::MAV_SYS_STATUS_SENSOR_3D_GYRO
            | S::MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | S::MAV_SYS_STATUS_SENSOR_3D_MAG
            | S::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | S::MAV_SYS_STATUS_AHRS
            | S::MAV_SYS_STATUS_PREARM_CHECK;
        if self.cfg.position_source == PositionSource::External {
            present |= S::MAV_SYS_STATUS_SENSOR_VISION_POSITION;
        }
        let mut health = present;
        if !self.has_position(now_s) {
            health
                .remove(S::MAV_SYS_STATUS_SENSOR_VISION_POSITION | S::MAV_SYS_STATUS_PREARM_CHECK);
        }
        MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            onboard_control_sensors_present: present,
            onboard_control_sensors_enabled: present,
            onboard_control_sensors_health: health,
            load: 200,
            voltage_battery: 16_200,
            current_battery: 1_000,
            battery_remaining: 87,
            drop_rate_comm: 0,
            errors_comm: 0,
            errors_count1: 0,
            errors_count2: 0,
            errors_count3: 0,
            errors_count4: 0,
            onboard_control_sensors_present_extended: MavSysStatusSensorExtended::empty(),
            onboard_control_sensors_enabled_extended: MavSysStatusSensorExtended::empty(),
            onboard_control_sensors_health_extended: MavSysStatusSensorExtended::empty(),
        })
    }
}

/// Link faults the mock vehicle injects, in both directions.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Faults {
    /// Probability that a message (either way) is lost.
    pub loss: f64,
    /// Delay added to every message the vehicle sends, s.
    pub latency_s: f64,
    /// Probability that a message the vehicle sends is sent twice.
    pub duplicate: f64,
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Control {
    faults: Faults,
    /// Silent (nothing in or out) for this long from the next tick, s.
    outage_s: f64,
    outages: u64,
    reboots: u64,
    /// Deny every take-off (a pre-flight check failing).
    refuse_takeoff: bool,
    /// Mode switches from the pilot's RC (counted; the latest mode applies once).
    rc_switches: u64,
    rc_mode: Option<FlightMode>,
}

/// A running mock vehicle.
pub struct MockVehicle {
    pub state: watch::Receiver<VehicleState>,
    control: FaultHandle,
    cancel: CancellationToken,
    /// Reads and answers the ground station's messages.
    task: tokio::task::JoinHandle<()>,
    /// The physics clock it flies on (it runs while a vehicle or its creator holds it).
    _clock: Fleet,
}

/// One physics clock (250 Hz) for many mock vehicles: a single timer task steps every member's
/// physics and sends its due telemetry, instead of a timer and a task per vehicle (at 250
/// vehicles those per-vehicle wake-ups were most of a swarm mock's CPU beside the sockets).
/// `fieldpilot mock --vehicles N` flies all N in one; [`MockVehicle::spawn`] gives a vehicle its
/// own. The clock ends when every clone of the `Fleet` (each vehicle holds one) is dropped; a
/// vehicle leaves it when it stops.
#[derive(Clone)]
pub struct Fleet {
    members: Arc<std::sync::Mutex<Vec<std::sync::Weak<Member>>>>,
}

impl Default for Fleet {
    fn default() -> Fleet {
        Fleet::new()
    }
}

impl Fleet {
    /// Starts the clock (on the current tokio runtime).
    pub fn new() -> Fleet {
        let members = Arc::new(std::sync::Mutex::new(Vec::new()));
        tokio::spawn(fleet_clock(Arc::downgrade(&members)));
        Fleet { members }
    }

    fn join(&self, m: &Arc<Member>) {
        if let Ok(mut list) = self.members.lock() {
            list.push(Arc::downgrade(m));
        }
    }
}

/// A vehicle's simulation, shared by its message reader and the fleet's physics clock.
struct Member {
    /// Held while a message is handled or a physics tick runs, and while what it queued is sent,
    /// so the vehicle's frames leave in the order of their sequence numbers.
    core: tokio::sync::Mutex<Core>,
    conn: Arc<mavlink::AsyncConnection<MavMessage>>,
    /// The vehicle's own clock: it boots when it starts.
    start: Instant,
}

struct Core {
    ap: Autopilot,
    out: Outbound,
    seen: Seen,
    due: Due,
    last_physics: f64,
    tx: watch::Sender<VehicleState>,
    control: watch::Receiver<Control>,
}

impl Core {
    /// One message from the ground station (unless the link lost it): the vehicle's answers are
    /// queued, and those due now taken into `send`.
    fn on_message(
        &mut self,
        hdr: &MavHeader,
        msg: MavMessage,
        now: f64,
        send: &mut Vec<mavlink::MAVLinkV2MessageRaw>,
    ) {
        let faults = self.control.borrow().faults;
        if now < self.seen.silent_until || self.out.rng.uniform() < faults.loss {
            return;
        }
        let replies = answer(&mut self.ap, hdr, msg, now, &self.control);
        for r in replies {
            self.out.push(now, r, &faults, self.seen.silent_until);
        }
        self.out.take_due(now, send);
    }

    /// A physics tick: faults acted on, the plant integrated up to `now` in 1 ms steps, the due
    /// telemetry queued and taken into `send`, the state published.
    fn on_physics(&mut self, now: f64, send: &mut Vec<mavlink::MAVLinkV2MessageRaw>) {
        let ctl = *self.control.borrow();
        self.seen
            .apply(&ctl, &mut self.ap, &mut self.due, &mut self.out, now);
        let mut h = now - self.last_physics;
        self.last_physics = now;
        while h > 1e-9 {
            let dt = h.min(0.001);
            self.ap.step(now, dt);
            h -= dt;
        }
        let mut msgs = Vec::new();
        take_text(&mut self.ap, &mut msgs);
        self.due.messages(&self.ap, now, &mut msgs);
        for m in msgs {
            self.out.push(now, m, &ctl.faults, self.seen.silent_until);
        }
        self.out.take_due(now, send);
        self.tx.send_replace(self.ap.state());
    }
}

impl Member {
    fn now(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    /// Runs `f` on the vehicle's state, then sends what it queued.
    async fn act(
        &self,
        send: &mut Vec<mavlink::MAVLinkV2MessageRaw>,
        f: impl FnOnce(&mut Core, f64, &mut Vec<mavlink::MAVLinkV2MessageRaw>),
    ) {
        let mut core = self.core.lock().await;
        f(&mut core, self.now(), send);
        for raw in send.drain(..) {
            let _ = self
                .conn
                .send_raw(&mavlink::MAVLinkMessageRaw::V2(raw))
                .await;
        }
    }
}

/// The fleet's physics clock: every 4 ms, each member that still runs steps once.
async fn fleet_clock(members: std::sync::Weak<std::sync::Mutex<Vec<std::sync::Weak<Member>>>>) {
    let mut physics = tokio::time::interval(Duration::from_millis(4));
    physics.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let (mut live, mut send) = (Vec::new(), Vec::new());
    loop {
        physics.tick().await;
        let Some(list) = members.upgrade() else {
            return;
        };
        if let Ok(mut list) = list.lock() {
            list.retain(|m| match m.upgrade() {
                Some(m) => {
                    live.push(m);
                    true
                }
                None => false,
            });
        }
        drop(list);
        for m in live.drain(..) {
            m.act(&mut send, |c, now, send| c.on_physics(now, send))
                .await;
        }
    }
}

/// Injects faults into a running mock vehicle from elsewhere (the daemon's mock-lab API).
#[derive(Clone)]
pub struct FaultHandle(Arc<watch::Sender<Control>>);

impl FaultHandle {
    /// Sets the injected link faults.
    pub fn set_faults(&self, faults: Faults) {
        self.0.send_modify(|c| c.faults = faults);
    }

    /// Goes silent (a Wi-Fi drop-out) for `d`.
    pub fn outage(&self, d: Duration) {
        self.0.send_modify(|c| {
            c.outage_s = d.as_secs_f64();
            c.outages += 1;
        });
    }

    /// Reboots the autopilot: 1.5 s of silence, then it comes back disarmed, on the ground at its
    /// start position, in its default mode, with default parameters.
    pub fn reboot(&self) {
        self.0.send_modify(|c| c.reboots += 1);
    }

    /// Denies take-offs from now on (`false` allows them again), as a failing pre-flight check.
    pub fn refuse_takeoff(&self, refuse: bool) {
        self.0.send_modify(|c| c.refuse_takeoff = refuse);
    }

    /// The pilot flips the switch to hold (what the API's `rc_mode_switch` fault does).
    pub fn rc_switch_to_hold(&self) {
        self.rc_mode_switch(FlightMode::Hold);
    }

    /// The pilot flips the RC mode switch: the autopilot changes to `mode` by itself (PX4 and
    /// ArduCopter both leave OFFBOARD/GUIDED on an RC mode change), whatever the ground station
    /// last asked for.
    pub fn rc_mode_switch(&self, mode: FlightMode) {
        self.0.send_modify(|c| {
            c.rc_switches += 1;
            c.rc_mode = Some(mode);
        });
    }
}

impl MockVehicle {
    /// Serves `cfg` on a MAVLink address (`udpin:…` to wait for a ground station, or
    /// `udpout:…` to send to one), or on an already bound std socket (`udpin`, so a test can
    /// bind port 0 and learn it).
    pub async fn spawn(
        cfg: VehicleConfig,
        socket: std::net::UdpSocket,
    ) -> std::io::Result<MockVehicle> {
        MockVehicle::spawn_in(None, cfg, socket).await
    }

    /// [`MockVehicle::spawn`] on `fleet`'s physics clock (its own without one).
    pub async fn spawn_in(
        fleet: Option<&Fleet>,
        cfg: VehicleConfig,
        socket: std::net::UdpSocket,
    ) -> std::io::Result<MockVehicle> {
        socket.set_nonblocking(true)?;
        let udp = mavlink::UdpConfig::from_socket(socket, mavlink::UdpMode::Udpin)?;
        let conn = mavlink::AsyncConnectable::connect_async::<MavMessage>(&udp).await?;
        Ok(MockVehicle::start(cfg, conn, fleet))
    }

    /// Runs the vehicle on an open connection (signing set up from `cfg`), on `fleet`'s physics
    /// clock or, without one, on its own.
    fn start(
        cfg: VehicleConfig,
        mut conn: mavlink::AsyncConnection<MavMessage>,
        fleet: Option<&Fleet>,
    ) -> MockVehicle {
        if let Some(key) = cfg.signing_key {
            conn.setup_signing(Some(mavlink::SigningConfig::new(key, 1, true, false)));
        }
        let ap = Autopilot::new(cfg);
        let (tx, rx) = watch::channel(ap.state());
        let (ctl_tx, ctl_rx) = watch::channel(Control::default());
        let cancel = CancellationToken::new();
        let header = MavHeader {
            system_id: u32::from(ap.cfg.system_id),
            component_id: ap.cfg.component_id,
            sequence: 0,
        };
        let out = Outbound::new(ap.cfg.system_id.into(), header, ap.cfg.signing_key);
        let member = Arc::new(Member {
            core: tokio::sync::Mutex::new(Core {
                ap,
                out,
                seen: Seen::default(),
                due: Due::default(),
                last_physics: 0.0,
                tx,
                control: ctl_rx,
            }),
            conn: Arc::new(conn),
            start: Instant::now(),
        });
        let clock = fleet.cloned().unwrap_or_else(Fleet::new);
        clock.join(&member);
        let task = tokio::spawn(read_and_answer(member, cancel.clone()));
        MockVehicle {
            state: rx,
            control: FaultHandle(Arc::new(ctl_tx)),
            cancel,
            task,
            _clock: clock,
        }
    }

    /// Serves `cfg` on a `mavlink` crate address. For `udpin:HOST:PORT` the socket is bound here
    /// (port 0 picks a free one) and its address is returned; `udpout:`/`tcpout:` connect out.
    pub async fn spawn_address(
        cfg: VehicleConfig,
        address: &str,
    ) -> std::io::Result<(MockVehicle, Option<std::net::SocketAddr>)> {
        MockVehicle::spawn_address_in(None, cfg, address).await
    }

    /// [`MockVehicle::spawn_address`] on `fleet`'s physics clock (its own without one).
    pub async fn spawn_address_in(
        fleet: Option<&Fleet>,
        cfg: VehicleConfig,
        address: &str,
    ) -> std::io::Result<(MockVehicle, Option<std::net::SocketAddr>)> {
        if let Some(bind) = address.strip_prefix("udpin:") {
            let sock = std::net::UdpSocket::bind(bind)?;
            let local = sock.local_addr()?;
            return Ok((MockVehicle::spawn_in(fleet, cfg, sock).await?, Some(local)));
        }
        let conn = mavlink::connect_async::<MavMessage>(address).await?;
        Ok((MockVehicle::start(cfg, conn, fleet), None))
    }

    /// Sets the injected link faults.
    pub fn set_faults(&self, faults: Faults) {
        self.control.set_faults(faults);
    }

    /// Goes silent (a Wi-Fi drop-out) for `d`.
    pub fn outage(&self, d: Duration) {
        self.control.outage(d);
    }

    /// Reboots the autopilot (see [`FaultHandle::reboot`]).
    pub fn reboot(&self) {
        self.control.reboot();
    }

    /// A handle that injects faults while someone else owns the vehicle.
    pub fn faults(&self) -> FaultHandle {
        self.control.clone()
    }

    /// Stops the vehicle (a link outage, or the end of a test).
    pub async fn stop(self) {
        self.cancel.cancel();
        let _ = self.task.await;
    }
}

/// The vehicle's task: reads the ground station's messages off the connection and answers each
/// at once (the physics runs on the fleet's clock).
async fn read_and_answer(member: Arc<Member>, cancel: CancellationToken) {
    let mut send = Vec::new();
    loop {
        tokio::select! {
            _ = cancel.cancelled() => return,
            r = member.conn.recv() => match r {
                Ok((hdr, msg)) => {
                    member
                        .act(&mut send, |c, now, send| c.on_message(&hdr, msg, now, send))
                        .await
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(1)).await,
            },
        }
    }
}

/// LOCAL_POSITION_NED and ATTITUDE until the ground station sets their intervals: 30 and 50 Hz.
const POSITION_INTERVAL_S: f64 = 1.0 / 30.0;
const ATTITUDE_INTERVAL_S: f64 = 1.0 / 50.0;

/// When each stream of telemetry is next due (s since start).
#[derive(Default)]
struct Due {
    heartbeat: f64,
    position: f64,
    attitude: f64,
    extended: f64,
    sys_status: f64,
    timesync: f64,
}

impl Due {
    /// The telemetry due at `now`, at the rates the ground station asked for (or the
    /// autopilot's defaults).
    fn messages(&mut self, ap: &Autopilot, now: f64, msgs: &mut Vec<MavMessage>) {
        let ms = (now * 1000.0) as u32;
        let interval = |id: u32, default: f64| ap.interval(id, default);
        if now >= self.heartbeat {
            self.heartbeat = now + 1.0;
            msgs.push(ap.heartbeat());
        }
        if now >= self.position {
            self.position = now + interval(32, POSITION_INTERVAL_S);
            msgs.push(ap.local_position(ms));
        }
        if now >= self.attitude {
            self.attitude = now + interval(30, ATTITUDE_INTERVAL_S);
            msgs.push(ap.attitude(ms));
        }
        if now >= self.extended {
            self.extended = now + 0.5;
            msgs.push(ap.extended_sys_state());
        }
        if now >= self.sys_status {
            self.sys_status = now + 1.0;
            msgs.push(ap.sys_status(now));
        }
        // PX4 asks at 10 Hz.
        if now >= self.timesync {
            self.timesync = now + 0.1;
            msgs.push(ap.timesync_request(now));
        }
    }
}

/// The faults the test asked for, as far as the vehicle has acted on them.
#[derive(Default)]
struct Seen {
    outages: u64,
    reboots: u64,
    rc_switches: u64,
    /// Deaf and mute until (an outage, a reboot).
    silent_until: f64,
}

impl Seen {
    /// Acts on new faults: an outage silences the vehicle, an RC switch changes its mode, a
    /// reboot starts it again (its telemetry schedule and queue too).
    fn apply(
        &mut self,
        ctl: &Control,
        ap: &mut Autopilot,
        due: &mut Due,
        out: &mut Outbound,
        now: f64,
    ) {
        if ctl.outages > self.outages {
            self.outages = ctl.outages;
            self.silent_until = now + ctl.outage_s;
        }
        ap.refuse_takeoff = ctl.refuse_takeoff;
        if ctl.rc_switches > self.rc_switches {
            self.rc_switches = ctl.rc_switches;
            if let Some(m) = ctl.rc_mode {
                ap.rc_mode_switch(m);
            }
        }
        if ctl.reboots > self.reboots {
            self.reboots = ctl.reboots;
            let mut cfg = ap.cfg.clone();
            // Its clock is time since boot (PX4's hrt_absolute_time, ArduPilot's micros64):
            // it starts again from 0.
            cfg.clock_offset_s = -now * (1.0 + cfg.clock_drift_ppm * 1e-6);
            *ap = Autopilot::new(cfg);
            self.silent_until = now + 1.5;
            out.clear();
            *due = Due {
                timesync: due.timesync,
                ..Due::default()
            };
        }
    }
}

/// Whether the autopilot executes a COMMAND_LONG. PX4 (`MavlinkReceiver::evaluate_target_ok`)
/// wants its own system id exactly — 0 only for REQUEST_AUTOPILOT_CAPABILITIES and
/// REQUEST_PROTOCOL_VERSION, whatever the component — and its component or 0; ArduPilot
/// routes commands like any addressed message (its system or 0, its component or 0).
#[allow(deprecated)] // PX4's two exceptions are deprecated in the dialect
fn command_for_me(flavour: Flavour, c: &COMMAND_LONG_DATA, sysid: u8, compid: u8) -> bool {
    let component = c.target_component == compid || c.target_component == 0;
    match flavour {
        Flavour::Px4 => match c.command {
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
            | MavCmd::MAV_CMD_REQUEST_PROTOCOL_VERSION => {
                c.target_system == sysid || c.target_system == 0
            }
            _ => c.target_system == sysid && component,
        },
        Flavour::Ardupilot => (c.target_system == sysid || c.target_system == 0) && component,
    }
}

/// What the vehicle does with one message from the ground station: its state changes, and the
/// replies it sends (acks, parameters, TIMESYNC answers, STATUSTEXTs).
#[allow(deprecated)]
fn answer(
    ap: &mut Autopilot,
    hdr: &MavHeader,
    msg: MavMessage,
    now: f64,
    control: &watch::Receiver<Control>,
) -> Vec<MavMessage> {
    let (sysid, compid) = (ap.cfg.system_id, ap.cfg.component_id);
    // Both firmwares take a message addressed to their system and component, or to everyone
    // (ArduPilot's MAVLink_routing::check_and_forward: `process_locally`; PX4's handlers of
    // SET_POSITION_TARGET_LOCAL_NED and the like). Other components' messages are theirs.
    let for_me = |t: u8, c: u8| (t == sysid || t == 0) && (c == compid || c == 0);
    let mut replies: Vec<MavMessage> = Vec::new();
    match msg {
        MavMessage::HEARTBEAT(_) => ap.on_gcs_heartbeat(hdr.system_id, now),
        MavMessage::TIMESYNC(ts) => replies.extend(ap.on_timesync(
            ts.tc1,
            ts.ts1,
            now,
            (hdr.system_id as u8, hdr.component_id),
        )),
        MavMessage::COMMAND_LONG(c) if command_for_me(ap.cfg.flavour, &c, sysid, compid) => {
            // An injected refusal applies from the moment it was set.
            ap.refuse_takeoff = control.borrow().refuse_takeoff;
            answer_command(ap, hdr, &c, now, &mut replies);
        }
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(s)
            if for_me(s.target_system, s.target_component) =>
        {
            ap.on_setpoint(
                now,
                Vec3::new(s.vx.into(), s.vy.into(), s.vz.into()),
                s.yaw_rate.into(),
            );
        }
        m @ (MavMessage::VISION_POSITION_ESTIMATE(_) | MavMessage::ODOMETRY(_)) => {
            ap.on_external_message(&m, now)
        }
        MavMessage::SET_GPS_GLOBAL_ORIGIN(o) if for_me(o.target_system, 0) => {
            replies.extend(ap.on_origin(&o));
        }
        MavMessage::PARAM_REQUEST_LIST(r) if for_me(r.target_system, r.target_component) => {
            for i in 0..ap.params().len() {
                replies.push(ap.param_value(i));
            }
        }
        MavMessage::PARAM_REQUEST_READ(r) if for_me(r.target_system, r.target_component) => {
            let name = param_name(&r.param_id);
            let i = if r.param_index >= 0 {
                Some(r.param_index as usize).filter(|i| *i < ap.params().len())
            } else {
                ap.params().iter().position(|p| p.name == name)
            };
            if let Some(i) = i {
                replies.push(ap.param_value(i));
            }
        }
        MavMessage::PARAM_SET(ps) if for_me(ps.target_system, ps.target_component) => {
            if let Some(i) = ap.set_param(&param_name(&ps.param_id), ps.param_value) {
                replies.push(ap.param_value(i));
            }
        }
        MavMessage::PING(pg) if pg.target_system == 0 => {
            replies.push(MavMessage::PING(PING_DATA {
                time_usec: pg.time_usec,
                seq: pg.seq,
                target_system: hdr.system_id as u8,
                target_component: hdr.component_id,
            }));
        }
        MavMessage::MISSION_REQUEST_LIST(m) if for_me(m.target_system, m.target_component) => {
            replies.push(MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                count: 0,
                target_system: hdr.system_id as u8,
                target_component: hdr.component_id,
                mission_type: m.mission_type,
                opaque_id: 0,
            }));
        }
        _ => {}
    }
    replies
}

/// A parameter name as MAVLink carries it (16 bytes, NUL-padded).
fn param_name(id: &mavlink::types::CharArray<16>) -> String {
    id.to_str().unwrap_or("").trim_end_matches('\0').to_string()
}

/// A COMMAND_LONG for this vehicle: the message requests and intervals answered here, the rest
/// by the autopilot; its STATUSTEXTs, then the ACK.
fn answer_command(
    ap: &mut Autopilot,
    hdr: &MavHeader,
    c: &COMMAND_LONG_DATA,
    now: f64,
    replies: &mut Vec<MavMessage>,
) {
    let p = [
        c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
    ];
    let result = match c.command {
        MavCmd::MAV_CMD_REQUEST_MESSAGE => match p[0] as u32 {
            148 => {
                replies.push(ap.autopilot_version());
                MavResult::MAV_RESULT_ACCEPTED
            }
            242 => {
                replies.push(ap.home_position());
                MavResult::MAV_RESULT_ACCEPTED
            }
            // Answered only once the origin is set (ArduPilot's MSG_ORIGIN).
            49 => {
                replies.extend(ap.gps_global_origin());
                MavResult::MAV_RESULT_ACCEPTED
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        },
        #[allow(deprecated)]
        MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
            replies.push(ap.autopilot_version());
            MavResult::MAV_RESULT_ACCEPTED
        }
        MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
            let id = p[0] as u32;
            match message_interval(ap.cfg.flavour, id, p[1]) {
                Some(Some(s)) => {
                    ap.intervals.insert(id, s);
                    MavResult::MAV_RESULT_ACCEPTED
                }
                Some(None) => {
                    ap.intervals.remove(&id);
                    MavResult::MAV_RESULT_ACCEPTED
                }
                None => MavResult::MAV_RESULT_FAILED,
            }
        }
        cmd => ap.on_command(cmd, p, now),
    };
    take_text(ap, replies);
    replies.push(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command: c.command,
        result,
        progress: 0,
        result_param2: 0,
        target_system: hdr.system_id as u8,
        target_component: hdr.component_id,
    }));
}

/// What SET_MESSAGE_INTERVAL's `param2` (µs) sets a message's interval to, s (infinite: stopped;
/// `Some(None)`: back to its default), as each firmware reads it; `None` is refused (FAILED).
/// PX4 (`MavlinkReceiver::set_message_interval`): HEARTBEAT refused, any negative value stops
/// the stream, 0 its default. ArduPilot (`GCS_MAVLINK::set_message_interval`): −1 stops, 0 the
/// default, anything else under 1000 µs is 1 ms and over 60 s is 60 s, in whole ms. Both refuse
/// an id they have no stream for with FAILED (PX4's `handle_message_command_both`: an error of
/// `set_message_interval` is VEHICLE_RESULT_FAILED; the mock too for PX4's HEARTBEAT); the
/// mock, which streams only a few, takes every other id as the real ones would take theirs.
fn message_interval(flavour: Flavour, id: u32, us: f32) -> Option<Option<f64>> {
    match flavour {
        // Float comparisons: a NaN is neither, so the default.
        Flavour::Px4 if id == 0 => None,
        Flavour::Px4 if us < -0.00001 => Some(Some(f64::INFINITY)),
        Flavour::Px4 if us > 0.00001 => Some(Some(f64::from(us) / 1e6)),
        Flavour::Px4 => Some(None),
        // `(int32_t)packet.param2`: truncated (a NaN is 0, as on the flight controller's ARM).
        _ => match us as i32 {
            0 => Some(None),
            -1 => Some(Some(f64::INFINITY)),
            v if v < 1000 => Some(Some(0.001)),
            v if v > 60_000_000 => Some(Some(60.0)),
            v => Some(Some(f64::from(v / 1000) / 1e3)),
        },
    }
}

/// Moves the autopilot's pending STATUSTEXTs into `msgs`.
fn take_text(ap: &mut Autopilot, msgs: &mut Vec<MavMessage>) {
    for (severity, text) in ap.outbox.drain(..) {
        msgs.push(MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity,
            text: text.as_str().into(),
            id: 0,
            chunk_seq: 0,
        }));
    }
}

/// The vehicle's outgoing messages, through the injected faults.
/// What the vehicle sends, through the injected faults. Every message is numbered (and signed)
/// when it is produced, so a message the faults drop leaves a gap in the sequence numbers, as a
/// lost radio packet does, and a duplicate repeats its number.
struct Outbound {
    queue: std::collections::VecDeque<(f64, mavlink::MAVLinkV2MessageRaw)>,
    rng: crate::sim::rng::Rng,
    header: MavHeader,
    signing: Option<mavlink::SigningData>,
}

impl Outbound {
    fn new(seed: u64, header: MavHeader, key: Option<[u8; 32]>) -> Outbound {
        Outbound {
            queue: Default::default(),
            rng: crate::sim::rng::Rng::new(seed ^ 0x0FA0_17ED),
            header,
            signing: key.map(|k| {
                mavlink::SigningData::from_config(mavlink::SigningConfig::new(k, 1, true, false))
            }),
        }
    }

    fn clear(&mut self) {
        self.queue.clear();
    }

    fn push(&mut self, now: f64, m: MavMessage, f: &Faults, silent_until: f64) {
        let mut raw = mavlink::MAVLinkV2MessageRaw::new();
        match &self.signing {
            Some(sd) => {
                raw.serialize_message_for_signing(self.header, &m);
                sd.sign_message(&mut raw);
            }
            None => raw.serialize_message(self.header, &m),
        }
        self.header.sequence = self.header.sequence.wrapping_add(1);
        if now < silent_until || self.rng.uniform() < f.loss {
            return;
        }
        let due = now + f.latency_s.max(0.0);
        if self.rng.uniform() < f.duplicate {
            self.queue.push_back((due, raw));
        }
        self.queue.push_back((due, raw));
    }

    /// Moves the messages due by `now` into `send`.
    fn take_due(&mut self, now: f64, send: &mut Vec<mavlink::MAVLinkV2MessageRaw>) {
        while self.queue.front().is_some_and(|(due, _)| *due <= now) {
            if let Some((_, raw)) = self.queue.pop_front() {
                send.push(raw);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    /// SET_MESSAGE_INTERVAL's `param2` as PX4's and ArduPilot's sources read it.
    #[test]
    fn message_intervals_are_read_as_each_firmware_reads_them() {
        use super::{message_interval, Flavour};
        let (px4, ap) = (Flavour::Px4, Flavour::Ardupilot);
        assert_eq!(message_interval(px4, 32, 100_000.0), Some(Some(0.1)));
        assert_eq!(message_interval(px4, 32, 0.0), Some(None));
        assert_eq!(message_interval(px4, 32, -1.0), Some(Some(f64::INFINITY)));
        assert_eq!(message_interval(px4, 32, -5.0), Some(Some(f64::INFINITY)));
        assert_eq!(message_interval(px4, 0, 100_000.0), None, "HEARTBEAT");
        assert_eq!(message_interval(ap, 32, 100_000.0), Some(Some(0.1)));
        assert_eq!(message_interval(ap, 32, 0.0), Some(None));
        assert_eq!(message_interval(ap, 32, -1.0), Some(Some(f64::INFINITY)));
        assert_eq!(
            message_interval(ap, 32, -5.0),
            Some(Some(0.001)),
            "under 1000 µs: 1 ms"
        );
        assert_eq!(
            message_interval(ap, 32, 2_500.7),
            Some(Some(0.002)),
            "whole ms"
        );
        assert_eq!(message_interval(ap, 32, 9e7), Some(Some(60.0)));
        assert_eq!(message_interval(ap, 32, -0.5), Some(None), "truncated to 0");
        assert_eq!(message_interval(px4, 32, f32::NAN), Some(None));
    }

    use super::*;

    /// The commands each firmware executes, by their address (PX4's `evaluate_target_ok`,
    /// ArduPilot's routing); the rest are another system's or component's, and unanswered.
    #[test]
    #[allow(deprecated)]
    fn commands_are_taken_by_their_address_as_each_firmware_does() {
        let cmd = |command, target_system, target_component| COMMAND_LONG_DATA {
            param1: 0.0,
            param2: 0.0,
            param3: 0.0,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
            command,
            target_system,
            target_component,
            confirmation: 0,
        };
        let arm = MavCmd::MAV_CMD_COMPONENT_ARM_DISARM;
        let caps = MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES;
        for (flavour, c, taken) in [
            (Flavour::Px4, cmd(arm, 1, 1), true),
            (Flavour::Px4, cmd(arm, 1, 0), true),
            (Flavour::Px4, cmd(arm, 0, 0), false), // PX4 wants its own id
            (Flavour::Px4, cmd(arm, 1, 100), false), // the camera's
            (Flavour::Px4, cmd(arm, 2, 1), false),
            (Flavour::Px4, cmd(caps, 0, 0), true),
            (Flavour::Px4, cmd(caps, 1, 100), true),
            (Flavour::Ardupilot, cmd(arm, 1, 1), true),
            (Flavour::Ardupilot, cmd(arm, 0, 0), true), // broadcast is processed locally
            (Flavour::Ardupilot, cmd(arm, 1, 100), false),
            (Flavour::Ardupilot, cmd(arm, 2, 0), false),
        ] {
            assert_eq!(
                command_for_me(flavour, &c, 1, 1),
                taken,
                "{flavour:?} {c:?}"
            );
        }
    }

    fn fly(ap: &mut Autopilot, from: f64, to: f64) {
        let mut t = from;
        while t < to {
            ap.step(t, 0.001);
            t += 0.001;
        }
    }

    fn airborne(flavour: Flavour) -> Autopilot {
        let mut ap = Autopilot::new(VehicleConfig::new(flavour));
        if flavour == Flavour::Ardupilot {
            let [p1, p2, p3] = flavour::set_mode_params(flavour, FlightMode::Offboard);
            assert_eq!(
                ap.on_command(
                    MavCmd::MAV_CMD_DO_SET_MODE,
                    [p1, p2, p3, 0.0, 0.0, 0.0, 0.0],
                    0.0
                ),
                MavResult::MAV_RESULT_ACCEPTED
            );
        }
        assert_eq!(
            ap.on_command(
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                0.0
            ),
            MavResult::MAV_RESULT_ACCEPTED
        );
        ap
    }

    #[test]
    fn mis_takeoff_alt_sets_the_px4_takeoff_altitude() {
        let mut ap = airborne(Flavour::Px4);
        assert!(ap.set_param("MIS_TAKEOFF_ALT", 1.2).is_some());
        let nan = f32::NAN;
        assert_eq!(
            ap.on_command(
                MavCmd::MAV_CMD_NAV_TAKEOFF,
                [0.0, 0.0, 0.0, nan, nan, nan, nan],
                0.0
            ),
            MavResult::MAV_RESULT_ACCEPTED
        );
        fly(&mut ap, 0.0, 8.0);
        let s = ap.state();
        assert_eq!(s.mode, FlightMode::Hold, "AUTO.TAKEOFF ends in AUTO.LOITER");
        assert!((s.pos.z + 1.2).abs() < 0.15, "{:?}", s.pos);
    }

    #[test]
    fn com_of_loss_t_sets_the_offboard_loss_timeout() {
        let mut ap = airborne(Flavour::Px4);
        ap.set_param("COM_OF_LOSS_T", 3.0);
        ap.on_command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            0.0,
        );
        fly(&mut ap, 0.0, 5.0);
        for k in 0..20 {
            ap.on_setpoint(5.0 + 0.05 * k as f64, Vec3::new(0.5, 0.0, 0.0), 0.0);
        }
        let [p1, p2, p3] = flavour::set_mode_params(Flavour::Px4, FlightMode::Offboard);
        assert_eq!(
            ap.on_command(
                MavCmd::MAV_CMD_DO_SET_MODE,
                [p1, p2, p3, 0.0, 0.0, 0.0, 0.0],
                6.0
            ),
            MavResult::MAV_RESULT_ACCEPTED
        );
        // Last setpoint at 5.95 s: still offboard 2 s later, holding after 3 s.
        fly(&mut ap, 6.0, 7.9);
        assert_eq!(ap.mode(), FlightMode::Offboard);
        fly(&mut ap, 7.9, 9.1);
        assert_eq!(ap.mode(), FlightMode::Hold);
        // An unknown parameter and a NaN are refused.
        assert!(ap.set_param("NO_SUCH_PARAM", 1.0).is_none());
        assert!(ap.set_param("COM_OF_LOSS_T", f32::NAN).is_none());
    }

    #[test]
    fn ardupilot_gcs_failsafe_listens_to_sysid_mygcs() {
        let mut ap = airborne(Flavour::Ardupilot);
        ap.set_param("FS_GCS_ENABLE", 1.0);
        ap.set_param("SYSID_MYGCS", 200.0);
        ap.on_command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            0.0,
        );
        // Heard from 200 once, then only from 255 (not MYGCS): after FS_GCS_TIMEOUT it lands.
        ap.on_gcs_heartbeat(200, 0.0);
        let mut t = 0.0;
        while t < 6.0 {
            ap.on_gcs_heartbeat(255, t);
            fly(&mut ap, t, t + 0.5);
            t += 0.5;
        }
        assert_eq!(ap.mode(), FlightMode::Land);
        // With heartbeats from 200 it would have stayed.
        let mut ap = airborne(Flavour::Ardupilot);
        ap.set_param("FS_GCS_ENABLE", 1.0);
        ap.set_param("SYSID_MYGCS", 200.0);
        ap.on_command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            0.0,
        );
        let mut t = 0.0;
        while t < 6.0 {
            ap.on_gcs_heartbeat(200, t);
            fly(&mut ap, t, t + 0.5);
            t += 0.5;
        }
        assert_eq!(ap.mode(), FlightMode::Offboard);
    }

    #[test]
    fn ardupilot_external_position_needs_an_origin() {
        let mut ap = Autopilot::new(VehicleConfig {
            position_source: PositionSource::External,
            ..VehicleConfig::new(Flavour::Ardupilot)
        });
        let arm = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        ap.on_external_pose(0.0);
        assert_eq!(
            ap.on_command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm, 0.1),
            MavResult::MAV_RESULT_DENIED
        );
        #[allow(deprecated)]
        let origin = mavlink::dialects::common::SET_GPS_GLOBAL_ORIGIN_DATA {
            latitude: 473_977_420,
            longitude: 85_455_940,
            altitude: 488_000,
            target_system: 1,
            time_usec: 0,
        };
        // A new origin is answered with GPS_GLOBAL_ORIGIN, a second one with nothing.
        assert!(matches!(
            ap.on_origin(&origin),
            Some(MavMessage::GPS_GLOBAL_ORIGIN(g)) if g.latitude == 473_977_420 && g.altitude == 488_000
        ));
        assert!(ap.on_origin(&origin).is_none());
        assert!(ap.gps_global_origin().is_some());
        assert_eq!(
            ap.on_command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm, 0.1),
            MavResult::MAV_RESULT_ACCEPTED
        );
        // A stale pose (older than 0.5 s) is no position.
        let mut px4 = Autopilot::new(VehicleConfig {
            position_source: PositionSource::External,
            ..VehicleConfig::new(Flavour::Px4)
        });
        px4.on_external_pose(0.0);
        assert_eq!(
            px4.on_command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm, 0.6),
            MavResult::MAV_RESULT_DENIED
        );
        assert_eq!(
            px4.on_command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm, 0.4),
            MavResult::MAV_RESULT_ACCEPTED
        );
    }

    #[test]
    fn land_speed_and_guided_takeoff_rules() {
        let mut ap = Autopilot::new(VehicleConfig::new(Flavour::Ardupilot));
        // NAV_TAKEOFF needs GUIDED and armed.
        let r = ap.on_command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            0.0,
        );
        assert_eq!(r, MavResult::MAV_RESULT_DENIED);
        assert!(ap.outbox.iter().any(|(_, t)| t.contains("GUIDED")));
        let mut ap = airborne(Flavour::Ardupilot);
        ap.set_param("LAND_SPEED", 100.0); // cm/s
        ap.on_command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0],
            0.0,
        );
        fly(&mut ap, 0.0, 8.0);
        ap.on_command(MavCmd::MAV_CMD_NAV_LAND, [0.0; 7], 8.0);
        fly(&mut ap, 8.0, 10.0);
        assert!(
            ap.state().vel.z > 0.8,
            "descending at LAND_SPEED: {:?}",
            ap.state().vel
        );
        assert_eq!(
            ap.on_command(MavCmd::MAV_CMD_DO_REPOSITION, [0.0; 7], 10.0),
            MavResult::MAV_RESULT_UNSUPPORTED
        );
    }
}
