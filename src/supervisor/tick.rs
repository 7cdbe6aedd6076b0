//! The fixed-rate supervisor loop: every tick it reads the latest world (mocap) and each vehicle's
//! link state, runs each vehicle's [`Machine`], computes the setpoint with the controller
//! (`epfc-safe` by default) and hands it to the link. Operator requests arrive as typed
//! [`Operator`] messages with a `oneshot` reply; vehicle commands run in their own tasks so a slow
//! vehicle never stalls the loop.

use super::machine::{Action, Failsafe, Machine, Mode, Observation, Refusal, Request, Timeouts};
use crate::control::{
    Controller, ControllerKind, Gains, Goal, Limits, Obstacle, SafeParams, VehicleState, YawMode,
};
use crate::geometry::Vec3;
use crate::link::codec::{CommandOutcome, Landed, VehicleCommand};
use crate::link::flavour::{Flavour, FlightMode};
use crate::link::session::LinkHandle;
use crate::mocap::world::{BodyState, Role, WorldSnapshot};
use serde::{Deserialize, Serialize};
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// What a vehicle tracks. In JSON: `{"body": "wand"}`, `{"point": [x, y, z]}` or
/// `{"waypoints": [[x, y, z], …], "dwell_s": 2, "loop": true}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "RawTarget", into = "RawTarget")]
pub enum Target {
    /// A mocap body, by name.
    Body(String),
    /// A fixed point, NED.
    Point([f64; 3]),
    /// Waypoints (NED) visited in order; each reached after `dwell_s` within 0.1 m.
    Waypoints {
        points: Vec<[f64; 3]>,
        dwell_s: f64,
        looping: bool,
    },
}

crate::api_type! {
    /// A target as JSON: exactly one of `body`, `point` or `waypoints` (with `dwell_s`, `loop`).
    #[derive(Clone, Debug, Default, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct RawTarget {
        #[serde(default, skip_serializing_if = "Option::is_none")]
        body: Option<String>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        point: Option<[f64; 3]>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        waypoints: Option<Vec<[f64; 3]>>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        dwell_s: Option<f64>,
        #[serde(default, rename = "loop", skip_serializing_if = "Option::is_none")]
        looping: Option<bool>,
    }
}

/// Parsed through `RawTarget`, so that is its schema.
impl crate::openapi::Schema for Target {
    fn schema() -> serde_json::Value {
        <RawTarget as crate::openapi::Schema>::schema()
    }
}

/// The track target's schema: exactly one of the three forms, each with `RawTarget`'s own
/// property schemas (a point's coordinates within ±`point_limit_m`, as the handler checks;
/// waypoints 1 to 1000, `dwell_s` 0 to 600 s, as [`Target::try_from`] checks).
pub fn target_one_of(point_limit_m: f64) -> serde_json::Value {
    use serde_json::json;
    let raw = <RawTarget as crate::openapi::Schema>::schema();
    let prop = |name: &str| -> serde_json::Value {
        let p = &raw["properties"][name];
        // Each property is `anyOf [T, null]` (an Option); the form itself needs T.
        p["anyOf"][0].clone()
    };
    let mut point = prop("point");
    point["items"] = json!({"type": "number", "minimum": -point_limit_m, "maximum": point_limit_m});
    let mut waypoints = prop("waypoints");
    waypoints["minItems"] = json!(1);
    waypoints["maxItems"] = json!(1000);
    let mut dwell = prop("dwell_s");
    dwell["minimum"] = json!(0.0);
    dwell["maximum"] = json!(600.0);
    let form = |props: serde_json::Value, required: &str| json!({"type": "object", "properties": props, "required": [required], "additionalProperties": false});
    json!({"oneOf": [
        form(json!({"body": prop("body")}), "body"),
        form(json!({"point": point}), "point"),
        form(json!({"waypoints": waypoints, "dwell_s": dwell, "loop": prop("loop")}), "waypoints"),
    ]})
}

impl TryFrom<RawTarget> for Target {
    type Error = String;
    fn try_from(r: RawTarget) -> Result<Target, String> {
        match (r.body, r.point, r.waypoints) {
            (Some(b), None, None) if r.dwell_s.is_none() && r.looping.is_none() => Ok(Target::Body(b)),
            (None, Some(p), None) if r.dwell_s.is_none() && r.looping.is_none() => Ok(Target::Point(p)),
            (None, None, Some(points)) => {
                let dwell_s = r.dwell_s.unwrap_or(2.0);
                if points.is_empty() || points.len() > 1000 {
                    return Err("waypoints: 1 to 1000 points".into());
                }
                if !(dwell_s.is_finite() && (0.0..=600.0).contains(&dwell_s)) {
                    return Err("dwell_s must be 0 to 600 s".into());
                }
                Ok(Target::Waypoints {
                    points,
                    dwell_s,
                    looping: r.looping.unwrap_or(false),
                })
            }
            _ => Err("target: exactly one of body, point or waypoints (dwell_s and loop only with waypoints)".into()),
        }
    }
}

impl From<Target> for RawTarget {
    fn from(t: Target) -> RawTarget {
        match t {
            Target::Body(b) => RawTarget {
                body: Some(b),
                ..RawTarget::default()
            },
            Target::Point(p) => RawTarget {
                point: Some(p),
                ..RawTarget::default()
            },
            Target::Waypoints {
                points,
                dwell_s,
                looping,
            } => RawTarget {
                waypoints: Some(points),
                dwell_s: Some(dwell_s),
                looping: Some(looping),
                ..RawTarget::default()
            },
        }
    }
}

crate::api_type! {
    /// A track request's options.
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct TrackSpec {
        pub target: Target,
        #[serde(default)]
        pub standoff_m: f64,
        #[serde(default)]
        pub face_target: bool,
    }
}

crate::api_type! {
    /// `epfc-safe`'s model-based gains, as `fieldpilot tune` and the in-flight identification
    /// derive them: λ1 (1/s), the damping ratio λ2 is computed for, and the plant's lag (s) and
    /// gain (`τ v̇ = K u − v`); and the approach-rate repulsion η3 (absent: unchanged).
    #[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Tuning {
        pub lambda1: f64,
        pub damping_ratio: f64,
        pub lag_s: f64,
        pub plant_gain: f64,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        pub eta3: Option<f64>,
    }
}

impl Tuning {
    /// The range of each gain a vehicle takes (the API's spec states the same table).
    pub const RANGES: [(&'static str, f64, f64); 4] = [
        ("lambda1", 0.1, 20.0),
        ("damping_ratio", 0.5, 2.0),
        ("lag_s", 0.01, 3.0),
        ("plant_gain", 0.2, 5.0),
    ];

    /// η3's range.
    pub const ETA3_RANGE: (f64, f64) = (0.0, 10.0);

    /// Each gain finite and within [`Tuning::RANGES`] (η3 within [`Tuning::ETA3_RANGE`]).
    pub fn validate(&self) -> Result<(), String> {
        if let Some(e) = self.eta3 {
            let (lo, hi) = Self::ETA3_RANGE;
            if !(e.is_finite() && (lo..=hi).contains(&e)) {
                return Err(format!("eta3 must be {lo} to {hi}, not {e}"));
            }
        }
        let values = [
            self.lambda1,
            self.damping_ratio,
            self.lag_s,
            self.plant_gain,
        ];
        for ((what, lo, hi), v) in Self::RANGES.into_iter().zip(values) {
            if !(v.is_finite() && (lo..=hi).contains(&v)) {
                return Err(format!("{what} must be {lo} to {hi}, not {v}"));
            }
        }
        Ok(())
    }
}

/// One operator request for one vehicle.
pub enum Operator {
    Takeoff {
        altitude_m: f64,
    },
    Hover,
    Track(TrackSpec),
    Land,
    EmergencyStop,
    /// New `epfc-safe` gains, taken while landed or hovering (never in a manoeuvre).
    Tune(Tuning),
}

/// A vehicle's answer as a person reads it.
fn describe(o: &CommandOutcome) -> String {
    match o {
        CommandOutcome::Accepted => "the vehicle accepted".into(),
        CommandOutcome::Denied { code, reason } => match reason {
            Some(r) => format!("the vehicle refused ({code}: {r})"),
            None => format!("the vehicle refused ({code})"),
        },
        CommandOutcome::TimedOut { attempts } => {
            format!("the vehicle did not answer ({attempts} attempts)")
        }
        CommandOutcome::NoLink => "no link to the vehicle".into(),
        CommandOutcome::ParamNotSet { name, outcome } => describe_param(name, outcome),
    }
}

/// "the vehicle did not confirm the parameter MIS_TAKEOFF_ALT (4 attempts)".
fn describe_param(name: &str, o: &CommandOutcome) -> String {
    match o {
        CommandOutcome::Denied {
            reason: Some(r), ..
        } => {
            format!("the vehicle did not take the parameter {name}: {r}")
        }
        CommandOutcome::Denied { code, .. } => {
            format!("the vehicle did not take the parameter {name} ({code})")
        }
        CommandOutcome::TimedOut { attempts } => {
            format!("the vehicle did not confirm the parameter {name} ({attempts} attempts)")
        }
        other => format!("the parameter {name}: {}", describe(other)),
    }
}

/// "the vehicle refused arming (MAV_RESULT_DENIED: Arming denied: no position estimate)".
fn describe_command(command: &str, o: &CommandOutcome) -> String {
    match o {
        CommandOutcome::Denied { code, reason } => match reason {
            Some(r) => format!("the vehicle refused {command} ({code}: {r})"),
            None => format!("the vehicle refused {command} ({code})"),
        },
        CommandOutcome::TimedOut { attempts } => {
            format!("the vehicle did not answer {command} ({attempts} attempts)")
        }
        CommandOutcome::ParamNotSet { name, outcome } => format!(
            "{}, so {command} was not sent",
            describe_param(name, outcome)
        ),
        other => format!("{command}: {}", describe(other)),
    }
}

/// What a command is called in a message.
fn command_name(c: &VehicleCommand) -> &'static str {
    match c {
        VehicleCommand::Arm => "arming",
        VehicleCommand::Disarm { force: true } => "the emergency stop",
        VehicleCommand::Disarm { force: false } => "disarming",
        VehicleCommand::Takeoff { .. } => "the take-off",
        VehicleCommand::Land => "landing",
        VehicleCommand::SetMode { .. } => "the mode change",
    }
}

/// Why an operator request failed.
#[derive(Clone, Debug, PartialEq, Serialize, thiserror::Error)]
pub enum RequestError {
    #[error("unknown vehicle {0}")]
    UnknownVehicle(String),
    #[error(transparent)]
    Refused(#[from] Refusal),
    /// The vehicle refused or did not answer.
    #[error("{}", describe(.0))]
    Vehicle(CommandOutcome),
    /// A later request for the same vehicle took over before these commands were all sent.
    #[error("superseded by a later command")]
    Superseded,
    /// The vehicle refused or did not answer one of the commands of a request.
    #[error("{}", describe_command(command, outcome))]
    Command {
        command: &'static str,
        outcome: CommandOutcome,
    },
    /// The vehicle accepted a mode change but its heartbeat does not show it.
    #[error(
        "the vehicle accepted {wanted} but its heartbeat still says {reported} after {after_s} s"
    )]
    ModeNotReported {
        wanted: String,
        reported: String,
        after_s: f64,
    },
}

/// How a vehicle failed a request's command (what the API tells the operator), without the
/// link's own outcome type.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VehicleFailure {
    /// It did not answer in time.
    TimedOut,
    /// There is no link to it.
    NoLink,
    /// It answered no.
    Refused,
}

impl RequestError {
    /// `Some` when the vehicle (not the machine or the request) failed it.
    pub fn vehicle_failure(&self) -> Option<VehicleFailure> {
        let o = match self {
            RequestError::Vehicle(o) | RequestError::Command { outcome: o, .. } => o,
            _ => return None,
        };
        Some(match o.root() {
            CommandOutcome::TimedOut { .. } => VehicleFailure::TimedOut,
            CommandOutcome::NoLink => VehicleFailure::NoLink,
            _ => VehicleFailure::Refused,
        })
    }
}

/// Per-vehicle configuration of the loop.
#[derive(Clone, Debug)]
pub struct VehicleSetup {
    pub name: String,
    /// Its mocap body.
    pub body: String,
    pub flavour: Flavour,
    pub controller: ControllerKind,
    pub gains: Gains,
    pub safe: SafeParams,
    pub limits: Limits,
    pub timeouts: Timeouts,
    /// Other vehicles count as obstacles of this radius, m.
    pub vehicle_radius_m: f64,
    /// The lab's box geofence (`None`: none).
    pub fence: Option<crate::control::limits::Fence>,
    /// Where flight logs go (`None`: no logs).
    pub log_dir: Option<std::path::PathBuf>,
    /// Written into each log's metadata.
    pub log_meta: crate::flightlog::LogMeta,
    /// The session recording's channels for this vehicle (`None`: not recorded).
    pub rec: Option<VehicleRec>,
}

/// A vehicle's channels in the session recording: each control step (the flight log's row,
/// every step, flying or not) and each mode change.
#[derive(Clone)]
pub struct VehicleRec {
    pub step: crate::record::Chan,
    pub mode: crate::record::Chan,
    /// Gains applied on request (`POST …/gains`): `fieldpilot replay` applies them again at
    /// the same point.
    pub gains: crate::record::Chan,
    /// Each operator request the state machine took, with what it observed and decided:
    /// `fieldpilot replay` runs the machine again on them.
    pub machine: crate::record::Chan,
}

impl std::fmt::Debug for VehicleRec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VehicleRec")
            .field("step", &self.step.topic())
            .field("mode", &self.mode.topic())
            .field("gains", &self.gains.topic())
            .field("machine", &self.machine.topic())
            .finish()
    }
}

fn serialize_str<S: serde::Serializer>(s: &std::sync::Arc<str>, ser: S) -> Result<S::Ok, S::Error> {
    ser.serialize_str(s)
}

/// The published state of one vehicle (every tick).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct VehicleStatus {
    /// Shared, not copied: publishing the status every tick allocates nothing.
    #[serde(serialize_with = "serialize_str")]
    pub name: std::sync::Arc<str>,
    pub mode: Mode,
    /// Why the last failsafe fired (kept until the vehicle lands or is commanded again).
    pub failsafe: Option<Failsafe>,
    pub armed: bool,
    pub connected: bool,
    pub position_ned: Option<Vec3>,
    pub velocity_ned: Option<Vec3>,
    pub yaw_rad: Option<f64>,
    pub mocap_age_s: Option<f64>,
    pub goal: Option<Vec3>,
    pub setpoint: Option<Vec3>,
    pub heartbeat_age_s: Option<f64>,
    pub rx_age_s: Option<f64>,
    pub duplicate_messages: u64,
    /// A capped link's budget and what it held back (`radio_baud`).
    pub radio: Option<crate::link::session::RadioState>,
    /// Messages lost on the link, %.
    pub loss_pct: f64,
    pub battery_v: Option<f64>,
    /// How long the vehicle's own pose has been forwarded to it without a gap, s.
    pub pose_forwarded_s: Option<f64>,
    /// Link rejections: MAVLink from other systems, and bytes that were not MAVLink.
    pub foreign_messages: u64,
    /// MAVLink claiming the vehicle's system id from another address (dropped).
    pub spoofed_messages: u64,
    /// The vehicle's answers addressed to another ground station (set aside).
    pub for_other_stations: u64,
    /// Messages of the vehicle's other components (companion, camera), ignored.
    pub other_components: u64,
    /// Heartbeats of another ground station with our own MAVLink ids.
    pub same_id_stations: u64,
    pub garbage_bytes: u64,
    /// The link's local UDP address, if it has one.
    pub link_local_addr: Option<std::net::SocketAddr>,
    /// Where the vehicle's frames come from (the pinned address; UDP).
    pub link_peer_addr: Option<std::net::SocketAddr>,
    /// The mode in the vehicle's own heartbeat, by its name (`OFFBOARD`, `AUTO.LOITER`, `GUIDED`).
    pub vehicle_mode: Option<std::borrow::Cow<'static, str>>,
    /// Velocity setpoints the link has sent.
    pub setpoints_sent: u64,
    /// Control steps run for the vehicle (each writes one setpoint).
    pub control_steps: u64,
    /// The vehicle's clock − fieldpilot's (TIMESYNC), s, and the last round trip, ms.
    pub clock_offset_s: Option<f64>,
    pub timesync_rtt_ms: Option<f64>,
    /// The vehicle's TIMESYNC requests answered.
    pub timesync_answers: u64,
}

impl VehicleStatus {
    /// A vehicle as the loop starts it: disconnected, landed, nothing heard.
    pub fn disconnected(name: &str) -> VehicleStatus {
        VehicleStatus {
            name: name.into(),
            mode: Mode::Disconnected,
            failsafe: None,
            armed: false,
            connected: false,
            position_ned: None,
            velocity_ned: None,
            yaw_rad: None,
            mocap_age_s: None,
            goal: None,
            setpoint: None,
            heartbeat_age_s: None,
            rx_age_s: None,
            duplicate_messages: 0,
            radio: None,
            loss_pct: 0.0,
            battery_v: None,
            pose_forwarded_s: None,
            foreign_messages: 0,
            spoofed_messages: 0,
            for_other_stations: 0,
            other_components: 0,
            same_id_stations: 0,
            garbage_bytes: 0,
            link_local_addr: None,
            link_peer_addr: None,
            vehicle_mode: None,
            setpoints_sent: 0,
            control_steps: 0,
            clock_offset_s: None,
            timesync_rtt_ms: None,
            timesync_answers: 0,
        }
    }
}

struct Vehicle {
    setup: VehicleSetup,
    link: LinkHandle,
    machine: Machine,
    controller: Controller,
    track: Option<TrackSpec>,
    status: VehicleStatus,
    /// When the next pose forward is due (a deadline advanced by the period, so the rate is
    /// 30 Hz on average whatever the tick rate, not the tick quantised up to 25 Hz).
    next_pose_forward: f64,
    /// Since when the vehicle's own pose has been forwarded without a gap (its EKF needs a moment).
    forwarding_since: Option<f64>,
    /// The mocap timestamp of the sample its last control step used (the next step's `dt`).
    last_step_t_s: f64,
    /// Its index: the id of its flight logs on the log thread.
    index: usize,
    /// Where its body was in the last frame's list (a hint for [`body_of`]).
    body_slot: usize,
    /// A flight log is open (on the log thread) for the current flight.
    logging: bool,
    waypoints: Option<crate::control::goal::WaypointTracker>,
    /// Command batches: one at a time per vehicle, and a batch stops as soon as a later one
    /// exists (a hover's delayed OFFBOARD switch must never land after a later LAND).
    commands: std::sync::Arc<CommandQueue>,
    /// The state machine's inputs from the link as the last recorded step saw them (the
    /// recording holds them where they change), and what this step adds to its record: the
    /// link's view when it changed, the machine's actions when it took any.
    last_link: Option<LinkView>,
    machine_note: Option<Box<serde_json::Value>>,
    /// Steps recorded so far: an operator request is recorded after this many.
    steps_recorded: u64,
}

/// What the state machine sees of the link (its [`Observation`]'s vehicle-reported part): the
/// link session's state and whether commands are still running. `fieldpilot replay` takes it
/// from the recording, where it changed, and the rest of the observation from the world it
/// rebuilds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LinkView {
    pub connected: bool,
    pub armed: bool,
    pub on_ground: bool,
    pub vehicle_mode: Option<crate::link::flavour::FlightMode>,
    #[serde(with = "crate::supervisor::machine::age_json")]
    pub heartbeat_age_s: Option<f64>,
    pub commands_busy: bool,
}

impl Default for LinkView {
    /// A link not heard from yet: what the machine sees before the session's first state.
    fn default() -> LinkView {
        LinkView {
            connected: false,
            armed: false,
            on_ground: true,
            vehicle_mode: None,
            heartbeat_age_s: None,
            commands_busy: false,
        }
    }
}

#[derive(Default)]
struct CommandQueue {
    generation: std::sync::atomic::AtomicU64,
    running: tokio::sync::Mutex<()>,
}

/// The vehicle's own mocap pose goes to its EKF at this rate (PX4 wants 30–50 Hz).
pub const POSE_FORWARD_HZ: f64 = 30.0;

/// The next forward deadline after one at `due` was served at `now`: one period later, or one
/// period from now after a gap (no catching up in bursts).
pub fn next_forward(due: f64, now: f64) -> f64 {
    let period = 1.0 / POSE_FORWARD_HZ;
    if now - due > period {
        now + period
    } else {
        due + period
    }
}

/// How long the pose must have been forwarded before a take-off is accepted, s.
const POSE_SETTLE_S: f64 = 1.0;
/// A gap in the vehicle's pose longer than this restarts that second (an autopilot's EKF drops
/// external vision after about half a second).
const POSE_GAP_RESET_S: f64 = 0.5;

fn mode_name(m: Mode) -> &'static str {
    match m {
        Mode::Disconnected => "disconnected",
        Mode::Landed => "landed",
        Mode::TakingOff => "taking_off",
        Mode::Hovering => "hovering",
        Mode::Tracking => "tracking",
        Mode::Landing => "landing",
        Mode::Failsafe => "failsafe",
    }
}

fn close_log(v: &mut Vehicle, logs: Option<&crate::flightlog::LogWriter>) {
    if std::mem::take(&mut v.logging) {
        if let Some(l) = logs {
            l.close(v.index);
        }
    }
}

/// The reply to an operator request.
type Reply = oneshot::Sender<Result<(), RequestError>>;
/// An operator request on its way to the loop: vehicle, request, reply.
type Envelope = (String, Operator, Reply);

/// A handle to the running loop.
#[derive(Clone)]
pub struct Supervisor {
    /// The flight log thread (none if it could not start).
    pub logs: Option<std::sync::Arc<crate::flightlog::LogWriter>>,
    requests: mpsc::Sender<Envelope>,
    pub status: watch::Receiver<Vec<VehicleStatus>>,
    /// Virtual obstacles (no mocap body), avoided like real ones.
    pub virtual_obstacles: std::sync::Arc<watch::Sender<Vec<VirtualObstacle>>>,
    /// |actual tick period − nominal|, s.
    pub tick_jitter: std::sync::Arc<crate::timing::Samples>,
    /// Time spent in one tick (every vehicle's step), s.
    pub tick_busy: std::sync::Arc<crate::timing::Samples>,
    /// The loop thread's CPU time in one tick, s: `tick_busy` less the time it was preempted.
    pub tick_cpu: std::sync::Arc<crate::timing::Samples>,
    /// The threads the last step ran its vehicles on (0 before the first step).
    pub step_threads: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    /// Vehicle steps the loop thread's helpers ran (`step_threads` > 1), since the start.
    pub helper_steps: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// When the loop last finished a step ([`crate::link::timesync::now_ns`]; 0: not yet).
    last_step_ns: std::sync::Arc<std::sync::atomic::AtomicI64>,
    /// A drill (`POST /mock/faults` `loop_stall`): the loop thread blocks until then (ns).
    stall_until_ns: std::sync::Arc<std::sync::atomic::AtomicI64>,
    /// How late the clock thread woke after each deadline (the OS's part of the jitter), s.
    pub clock_lateness: std::sync::Arc<crate::timing::Samples>,
    /// The shortest control period, 1 / `rate_hz`, s.
    pub period_s: f64,
    /// The interval the steps run at now (the mocap's frame interval, at least `period_s`), s,
    /// as `f64` bits.
    step_interval_bits: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// Each vehicle's mocap → setpoint latency, by name.
    pub latency: std::sync::Arc<[(String, std::sync::Arc<crate::timing::Samples>)]>,
}

crate::api_type! {
    /// An obstacle the operator placed (`POST /obstacles`).
    #[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
    pub struct VirtualObstacle {
        pub id: u32,
        pub position_ned: [f64; 3],
        pub radius_m: f64,
    }
}

impl Supervisor {
    /// The interval the steps run at now, s: the mocap's frame interval (the loop steps on
    /// every frame), or `period_s` when the mocap is faster than `rate_hz` (decimated).
    pub fn step_interval_s(&self) -> f64 {
        f64::from_bits(
            self.step_interval_bits
                .load(std::sync::atomic::Ordering::Relaxed),
        )
    }

    /// Seconds since the loop last finished a step (`None` before the first).
    pub fn step_age_s(&self) -> Option<f64> {
        let last = self.last_step_ns.load(std::sync::atomic::Ordering::Relaxed);
        (last > 0).then(|| (crate::link::timesync::now_ns() - last) as f64 * 1e-9)
    }

    /// The `loop_stall` drill: the loop thread blocks for `duration_s` after its next step.
    pub fn stall_loop(&self, duration_s: f64) {
        let until = crate::link::timesync::now_ns() + (duration_s * 1e9) as i64;
        self.stall_until_ns
            .store(until, std::sync::atomic::Ordering::Relaxed);
    }

    /// Sends a request and waits until the state machine took it and, for take-off, land and
    /// emergency stop, the vehicle accepted the commands.
    pub async fn request(&self, vehicle: &str, op: Operator) -> Result<(), RequestError> {
        let (tx, rx) = oneshot::channel();
        if self
            .requests
            .send((vehicle.to_string(), op, tx))
            .await
            .is_err()
        {
            return Err(RequestError::Vehicle(CommandOutcome::NoLink));
        }
        rx.await
            .unwrap_or(Err(RequestError::Vehicle(CommandOutcome::NoLink)))
    }
}

/// What the machine sees of the vehicle; `body` is its body in `world` (from [`body_of`]: no
/// scan of the frame by name, which was O(vehicles²) a step in a swarm).
fn observe(
    v: &Vehicle,
    body: Option<&BodyState>,
    world: &WorldSnapshot,
    now_s: f64,
) -> Observation {
    observe_with(v, body, world, now_s, &link_view(v))
}

/// The link's part of the observation, now.
fn link_view(v: &Vehicle) -> LinkView {
    let link = v.link.state.borrow();
    LinkView {
        connected: link.connected,
        armed: link.telemetry.armed,
        on_ground: link.telemetry.landed == Landed::OnGround
            || (link.telemetry.landed == Landed::Unknown && !link.telemetry.armed),
        vehicle_mode: link.telemetry.mode,
        heartbeat_age_s: link.heartbeat_age_s,
        commands_busy: v.commands.running.try_lock().is_err(),
    }
}

/// The observation from the link's view `link` and the world (the vehicle's `body` in it).
fn observe_with(
    v: &Vehicle,
    body: Option<&BodyState>,
    world: &WorldSnapshot,
    now_s: f64,
    link: &LinkView,
) -> Observation {
    let target_age = match &v.track {
        Some(TrackSpec {
            target: Target::Body(name),
            ..
        }) => Some(world.body(name).map_or(f64::INFINITY, |b| b.age(now_s))),
        _ => None,
    };
    Observation {
        now_s,
        link_connected: link.connected,
        armed: link.armed,
        on_ground: link.on_ground,
        mocap_age_s: body.map(|b| b.age(now_s)),
        position: body.map(|b| b.pos),
        target_age_s: target_age,
        inside_fence: match (&v.setup.fence, body) {
            (Some(f), Some(b)) => f.contains(b.pos),
            _ => true,
        },
        fence_point: match (&v.setup.fence, body) {
            (Some(f), Some(b)) => Some(f.clamp_point(b.pos)),
            _ => None,
        },
        vehicle_mode: link.vehicle_mode,
        mode_age_s: link.heartbeat_age_s,
        commands_busy: link.commands_busy,
    }
}

/// Runs the actions of one transition; commands go to their own task, and `reply` (if any) is
/// answered with the vehicle's verdict on them.
fn execute(v: &Vehicle, actions: Vec<Action>, reply: Option<Reply>) {
    let link = v.link.clone();
    let flavour = v.setup.flavour;
    let cmds = commands_for(&link, flavour, actions);
    use std::sync::atomic::Ordering;
    let queue = v.commands.clone();
    let generation = queue.generation.fetch_add(1, Ordering::SeqCst) + 1;
    tokio::spawn(async move {
        let current = || queue.generation.load(Ordering::SeqCst) == generation;
        // An emergency stop never queues behind a batch waiting on its acknowledgement.
        let emergency = cmds
            .iter()
            .any(|c| matches!(c, VehicleCommand::Disarm { force: true }));
        let _one_at_a_time = if emergency {
            None
        } else {
            Some(queue.running.lock().await)
        };
        if !current() {
            return superseded(reply);
        }
        let starts_offboard = cmds.iter().any(|c| {
            matches!(
                c,
                VehicleCommand::SetMode {
                    mode: FlightMode::Offboard
                }
            )
        });
        if starts_offboard && flavour == Flavour::Px4 {
            // PX4 wants > 2 Hz of setpoints before OFFBOARD.
            tokio::time::sleep(Duration::from_millis(600)).await;
        }
        let done = run_commands(&link, flavour, cmds, &current).await;
        if let Some(r) = reply {
            let _ = r.send(done);
        }
    });
}

/// The vehicle commands for the machine's actions (the setpoint stream started or stopped
/// here, at once).
fn commands_for(link: &LinkHandle, flavour: Flavour, actions: Vec<Action>) -> Vec<VehicleCommand> {
    let mut cmds = Vec::new();
    for a in actions {
        match a {
            Action::StopSetpoints => link.stop_setpoints(),
            Action::StartOffboard => {
                // The stream must run before the mode switch (PX4); the tick keeps it updated.
                link.set_setpoint(Vec3::zeros(), 0.0);
                cmds.push(VehicleCommand::SetMode {
                    mode: FlightMode::Offboard,
                });
            }
            Action::Arm => {
                if flavour == Flavour::Ardupilot {
                    cmds.push(VehicleCommand::SetMode {
                        mode: FlightMode::Offboard,
                    });
                }
                cmds.push(VehicleCommand::Arm);
            }
            Action::Takeoff { altitude_m } => cmds.push(VehicleCommand::Takeoff { altitude_m }),
            Action::AutopilotHold => cmds.push(VehicleCommand::SetMode {
                mode: FlightMode::Hold,
            }),
            Action::Land => cmds.push(VehicleCommand::Land),
            Action::ForceDisarm => cmds.push(VehicleCommand::Disarm { force: true }),
        }
    }
    cmds
}

fn superseded(reply: Option<Reply>) {
    tracing::info!("supervisor commands superseded by a later request");
    if let Some(r) = reply {
        let _ = r.send(Err(RequestError::Superseded));
    }
}

/// Sends the commands one after the other while `current` (no later request superseded them):
/// each must be accepted, and a mode change shown in the vehicle's heartbeat. A take-off that
/// fails after arming disarms what it armed.
async fn run_commands(
    link: &LinkHandle,
    flavour: Flavour,
    cmds: Vec<VehicleCommand>,
    current: &impl Fn() -> bool,
) -> Result<(), RequestError> {
    let mut armed_here = false;
    for c in cmds {
        if !current() {
            tracing::info!("supervisor commands superseded by a later request");
            return Err(RequestError::Superseded);
        }
        let outcome = link.command(c).await;
        if outcome != CommandOutcome::Accepted {
            tracing::warn!(command = ?c, ?outcome, "supervisor command not accepted");
            let airborne = {
                let t = &link.state.borrow().telemetry;
                matches!(t.landed, Landed::InAir | Landed::TakingOff)
                    || t.vel_ned.is_some_and(|v| v.z < -0.1)
            };
            if armed_here && !airborne {
                // A refused or failed take-off must not leave the vehicle armed on the ground
                // (it is still there: it never took off; one that climbs is not disarmed).
                let undo = link.command(VehicleCommand::Disarm { force: false }).await;
                tracing::warn!(?undo, "take-off failed: disarming what it armed");
            }
            return Err(RequestError::Command {
                command: command_name(&c),
                outcome,
            });
        }
        if c == VehicleCommand::Arm {
            armed_here = true;
        }
        // An ACK says the command was taken; the heartbeat says what the vehicle did.
        if let VehicleCommand::SetMode { mode } = c {
            if let Err(e) = mode_reported(link, flavour, mode).await {
                tracing::warn!(%e, "mode change not confirmed by the vehicle's heartbeat");
                return Err(e);
            }
        }
    }
    Ok(())
}

/// How long a vehicle may take to show a mode it accepted in its heartbeat (1 Hz), s: six
/// heartbeats, of which a link losing 30 % loses all once in 1 400 tries (three: once in 37).
const MODE_REPORT_TIMEOUT_S: f64 = 6.0;

/// A heartbeat received this long after the ACK left the vehicle after the switch, s.
const MODE_REPORT_AFTER_S: f64 = 0.5;

/// Waits until the vehicle's heartbeat shows `mode`; fails on a heartbeat sent after the switch
/// that shows another mode, or after [`MODE_REPORT_TIMEOUT_S`] without one.
async fn mode_reported(
    link: &LinkHandle,
    flavour: Flavour,
    mode: FlightMode,
) -> Result<(), RequestError> {
    let mut st = link.state.clone();
    let asked = std::time::Instant::now();
    let shown = tokio::time::timeout(Duration::from_secs_f64(MODE_REPORT_TIMEOUT_S), async {
        loop {
            let verdict = {
                let s = st.borrow_and_update();
                let since = asked.elapsed().as_secs_f64();
                if s.telemetry.mode == Some(mode) {
                    Some(true)
                } else if s
                    .heartbeat_age_s
                    .is_some_and(|age| since - age >= MODE_REPORT_AFTER_S)
                {
                    Some(false) // a later heartbeat shows another mode
                } else {
                    None
                }
            };
            if let Some(v) = verdict {
                return v;
            }
            if st.changed().await.is_err() {
                return false;
            }
        }
    })
    .await
    .unwrap_or(false);
    if shown {
        return Ok(());
    }
    let t = &link.state.borrow().telemetry;
    Err(RequestError::ModeNotReported {
        wanted: crate::link::flavour::mode_name(
            flavour,
            crate::link::flavour::custom_mode(flavour, mode),
        )
        .into_owned(),
        reported: t.mode.map_or_else(
            || "nothing".into(),
            |_| crate::link::flavour::mode_name(flavour, t.custom_mode).into_owned(),
        ),
        after_s: (asked.elapsed().as_secs_f64() * 10.0).round() / 10.0,
    })
}

/// The loop's clock: its rate (control steps per second, phase-locked to the mocap frames; see
/// [`Trigger`]). `spin_s` is no longer used (the loop once spun before each deadline; nothing
/// spins now) and kept so that callers and older configurations still build and load.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TickClock {
    pub rate_hz: f64,
    pub spin_s: f64,
    /// The most threads a step runs its vehicles on (`step_threads`; 1: the loop thread only).
    pub step_threads: usize,
}

impl TickClock {
    /// `rate_hz` with the default spin (250 µs), on the loop thread only.
    pub fn at(rate_hz: f64) -> TickClock {
        TickClock {
            rate_hz,
            spin_s: 250e-6,
            step_threads: 1,
        }
    }
}

/// Why a control step runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepKind {
    /// A new mocap frame is in the world (the step runs at once: phase-locked to the mocap).
    Frame,
    /// No frame came in time: the deadline clock keeps the rate (and the setpoint stream) up.
    Deadline,
}

/// When the control steps run: on every mocap frame, at most `rate_hz` a second. A frame starts
/// a step when the next step is due within half a frame interval, so a stream faster than
/// `rate_hz` is decimated evenly (240 Hz for 100 Hz: every 2nd, 3rd, 2nd, … frame) and a slower
/// one is taken frame by frame; the due time advances by the period (not from the step time),
/// so a decimated rate is exact on average. When frames are missing (none for two and a half
/// frame intervals) the deadline clock runs a step, and then one a frame interval while none comes:
/// the setpoint stream and the failsafes keep going at the mocap's own rate, and no step runs
/// between frames without a new one. Before the first frames the deadline clock runs at
/// [`IDLE_STEP_HZ`] (or `rate_hz` if lower). **Pure**: time enters as arguments.
#[derive(Clone, Debug)]
pub struct Trigger {
    /// The shortest interval between steps, 1 / `rate_hz`.
    period: Duration,
    due: std::time::Instant,
    /// When the deadline clock runs a step if no frame comes first.
    deadline: std::time::Instant,
    last_deadline: std::time::Instant,
    /// When the loop last saw a new frame.
    last_frame: Option<std::time::Instant>,
    /// The mocap's frame interval as the loop sees it (filtered), s; at least the period.
    frame_interval_s: f64,
}

/// The deadline clock's rate before any mocap frame has come, Hz.
pub const IDLE_STEP_HZ: f64 = 50.0;

/// A gap between frames longer than this is a pause of the stream, not its interval, s.
const FRAME_GAP_S: f64 = 0.1;

impl Trigger {
    pub fn new(period_s: f64, now: std::time::Instant) -> Trigger {
        let period = Duration::from_secs_f64(period_s);
        let frame_interval_s = period_s.max(1.0 / IDLE_STEP_HZ);
        let deadline = now + Duration::from_secs_f64(frame_interval_s);
        Trigger {
            period,
            due: now + period,
            deadline,
            last_deadline: deadline,
            last_frame: None,
            frame_interval_s,
        }
    }

    /// When the deadline clock runs a step if no frame comes first.
    pub fn deadline(&self) -> std::time::Instant {
        self.deadline
    }

    /// The deadline the last deadline step was for (its wake-up lateness is measured from it).
    pub fn last_deadline(&self) -> std::time::Instant {
        self.last_deadline
    }

    /// The interval the steps run at now, s: the mocap's frame interval, or the period when
    /// the mocap is faster than `rate_hz`.
    pub fn step_interval_s(&self) -> f64 {
        self.frame_interval_s
    }

    /// Whether a step runs now, and why; `new_frame` says a mocap frame arrived since the last
    /// call, `mocap_hz` is the stream's rate (0 when unknown).
    pub fn decide(
        &mut self,
        now: std::time::Instant,
        new_frame: bool,
        mocap_hz: f64,
    ) -> Option<StepKind> {
        if new_frame {
            self.note_frame(now);
        }
        let half_frame = if mocap_hz > 0.0 && mocap_hz.is_finite() {
            Duration::from_secs_f64((0.5 / mocap_hz).min(self.period.as_secs_f64()))
        } else {
            Duration::ZERO
        };
        let interval = Duration::from_secs_f64(self.frame_interval_s);
        let kind = if new_frame && now + half_frame >= self.due {
            // The next frame is expected an interval from now: a deadline step only if it and
            // the one after it are missing (one frame missing is no reason for a step).
            self.deadline = (now + interval * 5 / 2).max(self.due + self.period * 2);
            StepKind::Frame
        } else if now >= self.deadline {
            self.last_deadline = self.deadline;
            self.deadline += interval;
            if self.deadline < now {
                self.deadline = now + interval; // a stall: no burst of steps to catch up
            }
            StepKind::Deadline
        } else {
            return None;
        };
        self.due += self.period;
        if self.due + self.period < now {
            // Far behind (a stream slower than the period, a stall, a gap): from now.
            self.due = now + self.period;
        }
        Some(kind)
    }

    /// Follows the frame interval: each gap between frames seen, bounded below by the period (a
    /// burst of frames is not a faster stream) and left out above [`FRAME_GAP_S`] (a pause).
    fn note_frame(&mut self, now: std::time::Instant) {
        if let Some(prev) = self.last_frame.replace(now) {
            let gap = now.saturating_duration_since(prev).as_secs_f64();
            if gap <= FRAME_GAP_S {
                let sample = gap.max(self.period.as_secs_f64());
                self.frame_interval_s = if self.frame_interval_s > 0.0 {
                    0.9 * self.frame_interval_s + 0.1 * sample
                } else {
                    sample
                };
            }
        }
    }
}

/// Buffers kept across steps: a step allocates nothing in steady state (but the list of its
/// parts when it steps on several threads).
#[derive(Default)]
struct Scratch {
    /// What every vehicle's step reads of this frame.
    frame: Frame,
    /// The loop thread's own buffers (each helper has its own).
    lane: Lane,
    /// The threads that step a large fleet's other parts ([`lanes_for`]).
    pool: super::pool::Pool<Lane>,
    /// The most threads a step runs on ([`TickClock::step_threads`]).
    threads: usize,
    /// The threads the last step ran on.
    ran_on: usize,
    /// Vehicle steps run on threads other than the loop thread, since the start.
    off_loop: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// The mocap frames counted when the last step ran ([`SourceStats::frames`]).
    ///
    /// [`SourceStats::frames`]: crate::mocap::world::SourceStats::frames
    stepped_frames: u64,
}

/// This frame's vehicles and obstacles, gathered once per step and read by every vehicle's.
#[derive(Default)]
struct Frame {
    /// Every vehicle the mocap has: its index, position and velocity (the others' obstacles).
    others: Vec<(usize, Vec3, Vec3)>,
    /// The same positions, indexed by place: a vehicle's obstacles are the vehicles within its
    /// controller's reach, so a step costs O(neighbours), not O(vehicles).
    grid: super::neighbours::Grid,
    /// The fastest of them, m/s (bounds the safety filter's reach).
    fastest: f64,
    /// This step's fresh mocap obstacles and the virtual ones: every vehicle's (one scan of
    /// the frame per step, not per vehicle).
    fixed: Vec<Obstacle>,
    /// Every mocap obstacle's position and radius, fresh or not (the flight log's nearest).
    obstacle_bodies: Vec<(Vec3, f64)>,
}

/// A stepping thread's own buffers for the vehicle it is stepping.
#[derive(Default)]
struct Lane {
    near: Vec<u32>,
    obstacles: Vec<Obstacle>,
}

/// Vehicles per stepping thread, at least: a thread started for fewer costs more than it saves
/// (starting and joining one is tens of microseconds; a vehicle's step a few).
const VEHICLES_PER_LANE: usize = 32;

/// How many threads step `vehicles` vehicles: one per [`VEHICLES_PER_LANE`], at most `threads`.
/// One vehicle, or a few dozen, step on the loop thread alone.
fn lanes_for(vehicles: usize, threads: usize) -> usize {
    (vehicles / VEHICLES_PER_LANE).clamp(1, threads.max(1))
}

/// What every vehicle's step reads.
struct StepContext<'a> {
    snapshot: &'a WorldSnapshot,
    now: f64,
    mocap_base: Instant,
    period: f64,
    virtual_obstacles: &'a [VirtualObstacle],
    /// The virtual obstacles as JSON when they changed since the last step (each vehicle's
    /// step record then carries them, for the replay): made once per change, shared.
    virtual_changed: Option<std::sync::Arc<serde_json::Value>>,
    logs: Option<&'a crate::flightlog::LogWriter>,
    /// When the first mocap frame since the previous step arrived (s on the mocap clock): a
    /// setpoint reflects it, and the frames the loop skipped after it (a loop slower than the
    /// mocap decimates it), as well as the frame it steps on.
    first_new_frame_s: Option<f64>,
}

/// Vehicles a stepping thread claims at a time: small enough that the threads finish within a
/// few vehicles' steps of each other, large enough that claiming costs nothing next to them.
const VEHICLES_PER_CLAIM: usize = 8;

/// One control step of every vehicle: observe → decide → plan the goal → gather obstacles →
/// control → command → record → publish.
fn step_all(vs: &mut [Vehicle], ctx: &StepContext, scratch: &mut Scratch) {
    scratch.frame.gather(vs, ctx);
    let helpers = lanes_for(vs.len(), scratch.threads) - 1;
    let (frame, mine) = (&scratch.frame, &mut scratch.lane);
    scratch.ran_on = 1;
    if helpers == 0 {
        return step_lane(vs, ctx, frame, mine);
    }
    // A large fleet steps on `step_threads` cores: the loop thread and its helpers (kept from
    // step to step, done before the step ends, so the step is still one step of every vehicle)
    // claim the vehicles a few at a time until none is left. A thread that wakes late, is
    // preempted or cannot start at all leaves its share to the others instead of holding the
    // step up.
    let claims: Vec<std::sync::Mutex<Option<&mut [Vehicle]>>> = vs
        .chunks_mut(VEHICLES_PER_CLAIM)
        .map(|c| std::sync::Mutex::new(Some(c)))
        .collect();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let claim_and_step = |lane: &mut Lane| -> u64 {
        let mut stepped = 0;
        loop {
            let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            let Some(slot) = claims.get(i) else {
                return stepped;
            };
            if let Some(part) = slot.lock().ok().and_then(|mut p| p.take()) {
                stepped += part.len() as u64;
                step_lane(part, ctx, frame, lane);
            }
        }
    };
    let ran = scratch.pool.run(helpers, &claim_and_step, mine);
    scratch.ran_on = ran.threads;
    scratch
        .off_loop
        .fetch_add(ran.helper_steps, std::sync::atomic::Ordering::Relaxed);
    if ran.panicked > 0 {
        // Logged at the 1st, 2nd, 4th, 8th, … step it happens in (not every step of a fault that
        // repeats).
        static PANICKED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = PANICKED.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
        if n.is_power_of_two() {
            tracing::error!(
                threads = ran.panicked,
                steps = n,
                "a stepping thread's step panicked: some vehicles missed this step"
            );
        }
    }
}

impl Frame {
    /// The frame's vehicles (indexed by place) and obstacles.
    fn gather(&mut self, vs: &mut [Vehicle], ctx: &StepContext) {
        self.others.clear();
        self.others.extend(vs.iter_mut().filter_map(|v| {
            let b = body_of(v, ctx.snapshot)?;
            Some((v.index, b.pos, b.vel))
        }));
        self.fastest = self.others.iter().map(|o| o.2.norm()).fold(0.0, f64::max);
        let cell = vs.first().map_or(super::neighbours::DEFAULT_CELL_M, |v| {
            v.controller.gains.p_star + v.setup.vehicle_radius_m
        });
        self.grid.rebuild(self.others.iter().map(|o| o.1), cell);
        let obstacles = ctx
            .snapshot
            .bodies
            .iter()
            .filter(|x| x.role == Some(Role::Obstacle));
        self.obstacle_bodies.clear();
        self.obstacle_bodies
            .extend(obstacles.clone().map(|x| (x.pos, x.radius_m)));
        self.fixed.clear();
        self.fixed.extend(
            obstacles
                .filter(|x| x.is_fresh(ctx.now, 1.0))
                .map(|x| Obstacle {
                    pos: x.pos,
                    vel: x.vel,
                    radius: x.radius_m,
                }),
        );
        self.fixed
            .extend(ctx.virtual_obstacles.iter().map(|o| Obstacle {
                pos: Vec3::from(o.position_ned),
                vel: Vec3::zeros(),
                radius: o.radius_m,
            }));
    }
}

/// One control step of each of `vs`: observe → decide → plan the goal → gather obstacles →
/// control → command → record → publish.
fn step_lane(vs: &mut [Vehicle], ctx: &StepContext, frame: &Frame, lane: &mut Lane) {
    let stepped_at = crate::link::timesync::now_ns();
    for v in vs.iter_mut() {
        v.link.note_step(stepped_at);
        decide(v, ctx);
        let me = body_of(v, ctx.snapshot);
        let pose = pose_due(v, me, ctx);
        let mut flown = None;
        let mut detail = None;
        if let (Some(b), true) = (me, v.machine.flies()) {
            let goal = plan_goal(v, b, ctx);
            gather_obstacles(v, b, frame, lane);
            let cmd = control(v, b, &goal, &lane.obstacles, ctx.period);
            command(v, reflected_from(b, ctx), &cmd, pose, ctx.mocap_base);
            v.status.control_steps += 1;
            flown = Some((goal.pos, cmd.vel_ned));
            detail = Some((goal, cmd));
        } else if let Some(p) = pose {
            v.link.try_forward_pose(p);
        }
        record(v, me, ctx, frame, &lane.near, flown, detail);
        publish(v, me, ctx.now, flown);
    }
}

/// The vehicle's body in this frame: where it was in the last one, else looked up by name (a
/// scan of the frame's bodies, once per vehicle while the frame's layout stays the same).
fn body_of<'a>(v: &mut Vehicle, snapshot: &'a WorldSnapshot) -> Option<&'a BodyState> {
    let bodies = &snapshot.bodies;
    if let Some(b) = bodies.get(v.body_slot).filter(|b| b.key == v.setup.body) {
        return Some(b);
    }
    let i = bodies.iter().position(|b| b.key == v.setup.body)?;
    v.body_slot = i;
    bodies.get(i)
}

/// Observe → the machine's transition → its actions (commands run in their own tasks); a
/// take-off opens the flight log, landing closes it.
fn decide(v: &mut Vehicle, ctx: &StepContext) {
    let me = body_of(v, ctx.snapshot);
    let link = link_view(v);
    let o = observe_with(v, me, ctx.snapshot, ctx.now, &link);
    let before = v.machine.mode;
    let actions = v.machine.tick(&o);
    if v.setup.rec.is_some() {
        note_machine(v, link, &actions);
    }
    if v.machine.mode != before {
        tracing::info!(vehicle = %v.setup.name, from = ?before, to = ?v.machine.mode, failsafe = ?v.machine.failsafe, "mode change");
    }
    if v.machine.mode == Mode::TakingOff && !v.logging {
        if let (Some(dir), Some(l)) = (&v.setup.log_dir, ctx.logs) {
            l.open(v.index, dir, &v.setup.name, &v.setup.log_meta);
            v.logging = true;
        }
    }
    if v.machine.mode != before && v.machine.mode == Mode::Landed {
        close_log(v, ctx.logs);
    }
    if !actions.is_empty() {
        execute(v, actions, None);
    }
}

/// What the step's record adds for the machine's replay: the link's view when it changed since
/// the last recorded step, and the actions the machine took (both rare: the view changes at the
/// link session's 20 Hz clock at most).
fn note_machine(v: &mut Vehicle, link: LinkView, actions: &[Action]) {
    let mut note = serde_json::Map::new();
    if v.last_link.as_ref() != Some(&link) {
        if let Ok(j) = serde_json::to_value(&link) {
            note.insert("link".into(), j);
        }
        v.last_link = Some(link);
    }
    if !actions.is_empty() {
        if let Ok(j) = serde_json::to_value(actions) {
            note.insert("actions".into(), j);
        }
    }
    v.machine_note = (!note.is_empty()).then(|| Box::new(serde_json::Value::Object(note)));
}

/// The step's time (`ctx.now`, s on the loop's clock) as an instant: the recording's log time.
fn loop_instant(ctx: &StepContext) -> std::time::Instant {
    ctx.mocap_base.into_std() + Duration::from_secs_f64(ctx.now.max(0.0))
}

/// The vehicle's own pose for its EKF when one is due ([`POSE_FORWARD_HZ`] while the mocap has
/// it), stamped with its capture time on fieldpilot's TIMESYNC clock (the body's
/// [`BodyState::captured_s`]: its arrival less the delay beyond the fastest frames and the rig's
/// reported latency, [`crate::mocap::capture`]; see [`crate::link::timesync`]).
fn pose_due(
    v: &mut Vehicle,
    me: Option<&BodyState>,
    ctx: &StepContext,
) -> Option<crate::link::session::VisionPose> {
    let now = ctx.now;
    let fresh = me.is_some_and(|b| b.is_fresh(now, v.setup.timeouts.mocap_timeout_s));
    // Forwards reach the vehicle only while its link is up: "forwarded for a second" (what a
    // take-off waits for) counts from then, or the vehicle could be asked to arm before its
    // first pose arrived.
    let linked = v.link.state.borrow().connected;
    if fresh && linked {
        v.forwarding_since.get_or_insert(now);
    } else if !linked || me.is_none_or(|b| !b.is_fresh(now, POSE_GAP_RESET_S)) {
        v.forwarding_since = None;
    }
    let b = me.filter(|_| fresh && now >= v.next_pose_forward)?;
    v.next_pose_forward = next_forward(v.next_pose_forward, now);
    let at = ctx.mocap_base.into_std() + Duration::from_secs_f64(b.captured_s.max(0.0));
    Some(crate::link::session::VisionPose {
        usec: (crate::link::timesync::instant_ns(at) / 1000) as u64,
        pos: b.pos,
        att: b.att,
        vel: b.vel,
    })
}

/// Where the vehicle is going: its track target (a body, a point, the current waypoint) or its
/// hover point.
fn plan_goal(v: &mut Vehicle, b: &BodyState, ctx: &StepContext) -> Goal {
    match (&v.track, v.machine.mode) {
        (Some(spec), Mode::Tracking) => {
            let (pos, vel) = match &spec.target {
                Target::Body(n) => ctx
                    .snapshot
                    .body(n)
                    .map_or((b.pos, Vec3::zeros()), |t| (t.pos, t.vel)),
                Target::Point(p) => (Vec3::from(*p), Vec3::zeros()),
                Target::Waypoints { .. } => {
                    let wp = v.waypoints.as_mut().map(|w| {
                        w.update(ctx.now, b.pos);
                        w.current()
                    });
                    (wp.flatten().unwrap_or(b.pos), Vec3::zeros())
                }
            };
            Goal {
                pos,
                vel,
                standoff_m: spec.standoff_m,
                yaw: if spec.face_target {
                    YawMode::FaceTarget
                } else {
                    YawMode::Hold(b.yaw)
                },
            }
        }
        _ => Goal::point(v.machine.hover_point.unwrap_or(b.pos), b.yaw),
    }
}

/// The obstacles this vehicle avoids: fresh mocap obstacles, the virtual ones, the other
/// vehicles.
fn gather_obstacles(v: &Vehicle, b: &BodyState, frame: &Frame, lane: &mut Lane) {
    let out = &mut lane.obstacles;
    out.clear();
    out.extend_from_slice(&frame.fixed);
    // The other vehicles within reach: the rest change nothing (`Controller::reach_m`).
    let radius = v.setup.vehicle_radius_m;
    let reach = v.controller.reach_m(b.vel.norm(), frame.fastest, radius);
    frame.grid.within(b.pos, reach, &mut lane.near);
    out.extend(
        lane.near
            .iter()
            .filter_map(|&k| frame.others.get(k as usize))
            .filter(|o| o.0 != v.index)
            .map(|&(_, pos, vel)| Obstacle { pos, vel, radius }),
    );
}

/// The controller's step, with `dt` from the mocap timestamps of the frames this step and the
/// last one used (the period when that is unknown or implausible).
fn control(
    v: &mut Vehicle,
    b: &BodyState,
    goal: &Goal,
    obstacles: &[Obstacle],
    period: f64,
) -> crate::control::Command {
    let dt = match b.t_s - v.last_step_t_s {
        d if d > 0.0 && d <= 3.0 * period => d,
        _ => period,
    };
    v.last_step_t_s = b.t_s;
    let state = VehicleState {
        pos: b.pos,
        vel: b.vel,
        yaw: b.yaw,
    };
    v.controller.step(&state, goal, obstacles, dt)
}

/// The arrival of the first mocap datagram a setpoint from `b` reflects (s on the mocap clock):
/// the first frame since the previous step when `b`'s sample is of it or later (the skipped
/// frames in between moved the vehicle's body, or its velocity estimate, too), else the
/// arrival of `b`'s own sample (a sample already reflected: the latency is not counted again).
fn reflected_from(b: &BodyState, ctx: &StepContext) -> f64 {
    ctx.first_new_frame_s
        .filter(|f| *f <= b.received_s)
        .unwrap_or(b.received_s)
}

/// The setpoint to the vehicle, at once (UDP: written from this thread, with the vision pose
/// when one is due in the same datagram), stamped with the arrival (`arrival_s`, s on the mocap
/// clock) of the first mocap datagram it reflects ([`reflected_from`]).
fn command(
    v: &Vehicle,
    arrival_s: f64,
    cmd: &crate::control::Command,
    pose: Option<crate::link::session::VisionPose>,
    mocap_base: Instant,
) {
    let arrival = mocap_base.into_std() + Duration::from_secs_f64(arrival_s.max(0.0));
    v.link
        .set_setpoint_with_pose(cmd.vel_ned, cmd.yaw_rate, Some(arrival), pose);
}

/// One flight-log row (queued to the log thread) while a flight is logged. The nearest
/// vehicle is found among those within the controller's reach when this step gathered them
/// (`flown`: nothing outside them is nearer), else among all.
fn record(
    v: &mut Vehicle,
    me: Option<&BodyState>,
    ctx: &StepContext,
    frame: &Frame,
    near: &[u32],
    flown: Option<(Vec3, Vec3)>,
    detail: Option<(Goal, crate::control::Command)>,
) {
    // A mode change since the last step (the loop's own, or an operator's request's).
    if let (Some(r), true) = (&v.setup.rec, v.status.mode != v.machine.mode) {
        r.mode.log(
            loop_instant(ctx),
            crate::record::Payload::Json(serde_json::json!({
                "t_s": ctx.now,
                "from": mode_name(v.status.mode),
                "to": mode_name(v.machine.mode),
                "failsafe": v.machine.failsafe.and_then(|f| serde_json::to_value(f).ok()),
            })),
        );
    }
    let log = ctx.logs.filter(|_| v.logging);
    if log.is_none() && v.setup.rec.is_none() {
        return;
    }
    let radius = v.setup.vehicle_radius_m;
    let others = &frame.others;
    let nearest = me.and_then(|b| {
        let dist = |o: Vec3, r: f64| (b.pos - o).norm() - r;
        let nearest_of = |vs: &mut dyn Iterator<Item = &(usize, Vec3, Vec3)>| {
            vs.filter(|o| o.0 != v.index)
                .map(|o| dist(o.1, radius))
                .min_by(f64::total_cmp)
        };
        let mut near = near.iter().filter_map(|&k| others.get(k as usize));
        let vehicle = flown
            .and_then(|_| nearest_of(&mut near))
            .or_else(|| nearest_of(&mut others.iter()));
        frame
            .obstacle_bodies
            .iter()
            .map(|&(o, r)| dist(o, r))
            .chain(vehicle)
            .min_by(f64::total_cmp)
    });
    let row = crate::flightlog::Row {
        t_s: ctx.now,
        mode: mode_name(v.machine.mode),
        pos: me.map(|b| b.pos),
        vel: me.map(|b| b.vel),
        yaw: me.map(|b| b.yaw),
        goal: flown.map(|f| f.0),
        setpoint: flown.map(|f| f.1),
        nearest_obstacle_m: nearest,
        mocap_age_s: me.map(|b| b.age(ctx.now)),
        link_connected: v.link.state.borrow().connected,
    };
    if let Some(r) = &v.setup.rec {
        r.step.log(
            loop_instant(ctx),
            crate::record::Payload::Step(Box::new(crate::record::StepRec {
                row: row.clone(),
                frames: ctx.snapshot.stats.frames,
                period_s: ctx.period,
                goal: detail.map(|d| d.0),
                cmd: detail.map(|d| d.1),
                virtual_obstacles: ctx.virtual_changed.clone(),
                machine: v.machine_note.take(),
            })),
        );
        v.steps_recorded += 1;
    }
    if let Some(l) = log {
        l.row(v.index, row);
    }
}

/// The vehicle's status for the API: the machine's state, the mocap's pose, the link's — the
/// vehicle's own — reports.
fn publish(v: &mut Vehicle, me: Option<&BodyState>, now: f64, flown: Option<(Vec3, Vec3)>) {
    let link = v.link.state.borrow();
    let t = &link.telemetry;
    let all = t.received + t.lost;
    v.status = VehicleStatus {
        name: v.status.name.clone(),
        mode: v.machine.mode,
        failsafe: v.machine.failsafe,
        armed: t.armed,
        connected: link.connected,
        position_ned: me.map(|b| b.pos),
        velocity_ned: me.map(|b| b.vel),
        yaw_rad: me.map(|b| b.yaw),
        mocap_age_s: me.map(|b| b.age(now)),
        goal: flown.map(|f| f.0),
        setpoint: flown.map(|f| f.1),
        heartbeat_age_s: link.heartbeat_age_s,
        rx_age_s: link.rx_age_s,
        duplicate_messages: link.duplicate_messages,
        radio: link.radio,
        loss_pct: if all > 0 {
            100.0 * t.lost as f64 / all as f64
        } else {
            0.0
        },
        battery_v: t.battery_v,
        pose_forwarded_s: v.forwarding_since.map(|s| now - s),
        foreign_messages: link.foreign_messages,
        spoofed_messages: link.spoofed_messages,
        for_other_stations: link.for_other_stations,
        other_components: link.other_components,
        same_id_stations: link.same_id_stations,
        garbage_bytes: link.garbage_bytes,
        link_local_addr: link.local_addr,
        link_peer_addr: link.peer_addr,
        setpoints_sent: link.setpoints_sent,
        control_steps: v.status.control_steps,
        clock_offset_s: link.clock.offset_ns.map(|o| o * 1e-9),
        timesync_rtt_ms: link.clock.rtt_ns.map(|r| r as f64 * 1e-6),
        timesync_answers: link.timesync_answers,
        vehicle_mode: t.mode.map(|_| {
            crate::link::flavour::mode_name(
                link.target.map_or(v.setup.flavour, |t| t.flavour),
                t.custom_mode,
            )
        }),
    };
}

/// A vehicle as the loop starts it: disconnected, landed, nothing logged.
fn new_vehicle(index: usize, setup: VehicleSetup, link: LinkHandle) -> Vehicle {
    Vehicle {
        controller: Controller::new(setup.controller, setup.gains, setup.limits)
            .with_safe(setup.safe)
            .with_fence(setup.fence),
        machine: Machine::new(setup.timeouts),
        status: VehicleStatus::disconnected(&setup.name),
        setup,
        link,
        track: None,
        next_pose_forward: f64::NEG_INFINITY,
        forwarding_since: None,
        last_step_t_s: f64::NEG_INFINITY,
        index,
        body_slot: 0,
        logging: false,
        waypoints: None,
        commands: Default::default(),
        last_link: None,
        machine_note: None,
        steps_recorded: 0,
    }
}

/// The vehicles' state, shared by the loop thread (one step at a time) and the request task
/// (one request at a time); each holds the lock for tens of microseconds.
type Shared = std::sync::Arc<std::sync::Mutex<Vec<Vehicle>>>;

/// What the loop thread owns.
struct Loop {
    shared: Shared,
    world: watch::Receiver<WorldSnapshot>,
    virtual_obstacles: watch::Receiver<Vec<VirtualObstacle>>,
    status: watch::Sender<Vec<VehicleStatus>>,
    logs: Option<std::sync::Arc<crate::flightlog::LogWriter>>,
    mocap_base: Instant,
    period: f64,
    /// [`Supervisor::step_interval_s`].
    step_interval_bits: std::sync::Arc<std::sync::atomic::AtomicU64>,
    jitter: std::sync::Arc<crate::timing::Samples>,
    busy: std::sync::Arc<crate::timing::Samples>,
    cpu: std::sync::Arc<crate::timing::Samples>,
    clock: std::sync::Arc<crate::timing::Samples>,
    /// [`TickClock::step_threads`].
    step_threads: usize,
    /// The threads the last step ran on.
    ran_on: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    /// [`Supervisor::helper_steps`].
    helper_steps: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// [`Supervisor::last_step_ns`].
    last_step_ns: std::sync::Arc<std::sync::atomic::AtomicI64>,
    /// [`Supervisor::stall_until_ns`].
    stall_until_ns: std::sync::Arc<std::sync::atomic::AtomicI64>,
    cancel: CancellationToken,
}

/// The loop thread's CPU time is measured for one step in this many
/// (`fieldpilot_tick_cpu_seconds`).
const CPU_SAMPLE_EVERY: u64 = 4;

impl Loop {
    /// The clock: wait until the world has a new mocap frame or the deadline clock is due, ask
    /// the [`Trigger`] whether a step runs, run it. Runs as a task of the mocap source's own
    /// runtime (one thread): a frame's step follows its datagram on the thread that read it,
    /// with no wake-up of another thread in between. Command batches are spawned onto `main`.
    async fn run(mut self, main: tokio::runtime::Handle) {
        let mut trigger = Trigger::new(self.period, std::time::Instant::now());
        let mut seen_frames = self.world.borrow().stats.frames;
        let mut scratch = Scratch {
            threads: self.step_threads,
            off_loop: self.helper_steps.clone(),
            stepped_frames: seen_frames,
            ..Scratch::default()
        };
        let mut last_step: Option<std::time::Instant> = None;
        let mut steps: u64 = 0;
        while !self.cancel.is_cancelled() {
            // Woken at least every 100 ms to see a cancel.
            let deadline = trigger
                .deadline()
                .min(std::time::Instant::now() + Duration::from_millis(100));
            let changed =
                tokio::time::timeout_at(Instant::from_std(deadline), self.world.changed())
                    .await
                    .map_or(Ok(false), |r| r.map(|()| true));
            if changed.is_err() {
                return; // the world is gone: shutting down
            }
            let now_i = std::time::Instant::now();
            let (frames, mocap_hz) = {
                let w = self.world.borrow_and_update();
                (w.stats.frames, w.stats.rate_hz)
            };
            let new_frame = frames != seen_frames;
            seen_frames = frames;
            let Some(kind) = trigger.decide(now_i, new_frame, mocap_hz) else {
                continue;
            };
            if kind == StepKind::Deadline {
                self.clock.record(
                    now_i
                        .saturating_duration_since(trigger.last_deadline())
                        .as_secs_f64(),
                );
            }
            let started = std::time::Instant::now();
            // The thread's CPU clock is a system call (no vDSO): read around one step in
            // `CPU_SAMPLE_EVERY`, not two more calls beside a frame's four (`epoll_wait`, two
            // `recvfrom`, `sendto`).
            steps += 1;
            let cpu_started = if steps % CPU_SAMPLE_EVERY == 1 {
                crate::timing::thread_cpu_s()
            } else {
                None
            };
            let interval = trigger.step_interval_s();
            if let Some(prev) = last_step.replace(started) {
                self.jitter
                    .record(((started - prev).as_secs_f64() - interval).abs());
            }
            self.step_interval_bits
                .store(interval.to_bits(), std::sync::atomic::Ordering::Relaxed);
            let stepped = {
                let _main = main.enter();
                self.step(&mut scratch, interval)
            };
            if !stepped {
                return;
            }
            self.busy.record(started.elapsed().as_secs_f64());
            self.last_step_ns.store(
                crate::link::timesync::now_ns(),
                std::sync::atomic::Ordering::Relaxed,
            );
            self.drill_stall();
            self.ran_on
                .store(scratch.ran_on, std::sync::atomic::Ordering::Relaxed);
            if let Some(a) = cpu_started {
                if let Some(b) = crate::timing::thread_cpu_s() {
                    self.cpu.record(b - a);
                }
            }
        }
    }

    /// The `loop_stall` drill: blocks the loop thread (mocap ingest, steps, setpoints, vision
    /// poses) until its end, as a hung step would.
    fn drill_stall(&self) {
        let until = self
            .stall_until_ns
            .swap(0, std::sync::atomic::Ordering::Relaxed);
        let left = until - crate::link::timesync::now_ns();
        if left > 0 {
            tracing::warn!(
                stall_s = left as f64 * 1e-9,
                "drill: the control loop stalls"
            );
            std::thread::sleep(Duration::from_nanos(left as u64));
        }
    }

    /// One step of every vehicle, `interval` s after the last (nominally), then the status list
    /// published; false if the state is gone.
    fn step(&mut self, scratch: &mut Scratch, interval: f64) -> bool {
        let Ok(mut guard) = self.shared.lock() else {
            tracing::error!("supervisor state poisoned: the loop stops");
            return false;
        };
        let vs: &mut Vec<Vehicle> = &mut guard;
        let snapshot = self.world.borrow();
        let virt = self.virtual_obstacles.borrow_and_update();
        // Made once per change, not per vehicle (a change is rare; a list holds up to 1000).
        let virtual_changed = virt
            .has_changed()
            .then(|| serde_json::to_value(&*virt).ok().map(std::sync::Arc::new))
            .flatten();
        let stats = &snapshot.stats;
        let first_new_frame_s = (stats.frames > scratch.stepped_frames)
            .then(|| stats.arrivals.of(scratch.stepped_frames + 1, stats.frames))
            .flatten();
        scratch.stepped_frames = stats.frames;
        let ctx = StepContext {
            snapshot: &snapshot,
            now: self.mocap_base.elapsed().as_secs_f64(),
            mocap_base: self.mocap_base,
            period: interval,
            virtual_obstacles: &virt,
            virtual_changed,
            logs: self.logs.as_deref(),
            first_new_frame_s,
        };
        step_all(vs, &ctx, scratch);
        drop((snapshot, virt));
        // In place: the list's storage is reused, and a status clone is a reference count on
        // the name.
        self.status.send_modify(|list: &mut Vec<VehicleStatus>| {
            list.clear();
            list.extend(vs.iter().map(|v| v.status.clone()));
        });
        true
    }
}

/// One operator request, with its reply.
type Queued = (String, Operator, oneshot::Sender<Result<(), RequestError>>);

/// The request task: one operator request at a time, validated by the machine and answered
/// (at once, or when the vehicle has acted on it); on cancel, every open flight log is closed.
async fn serve_requests(
    shared: Shared,
    mut requests: mpsc::Receiver<Queued>,
    world: watch::Receiver<WorldSnapshot>,
    mocap_base: Instant,
    logs: Option<std::sync::Arc<crate::flightlog::LogWriter>>,
    cancel: CancellationToken,
) {
    loop {
        tokio::select! {
            _ = cancel.cancelled() => {
                if let Ok(mut vs) = shared.lock() {
                    for v in vs.iter_mut() {
                        close_log(v, logs.as_deref());
                    }
                }
                return;
            }
            r = requests.recv() => {
                let Some((name, op, reply)) = r else { return };
                let Ok(mut guard) = shared.lock() else {
                    let _ = reply.send(Err(RequestError::Vehicle(CommandOutcome::NoLink)));
                    continue;
                };
                let snapshot = world.borrow().clone();
                let now = mocap_base.elapsed().as_secs_f64();
                match guard.iter_mut().find(|v| v.setup.name == name) {
                    Some(v) => handle_request(v, op, reply, &snapshot, now),
                    None => {
                        let _ = reply.send(Err(RequestError::UnknownVehicle(name)));
                    }
                }
            }
        }
    }
}

/// What an accepted request makes the vehicle follow: a track request's target (a waypoint
/// list starts its tracker at `now`), or nothing after a hover.
fn follow(v: &mut Vehicle, req: &Request, track: Option<TrackSpec>, now: f64) {
    if let Some(t) = track {
        v.waypoints = match &t.target {
            Target::Waypoints {
                points,
                dwell_s,
                looping,
            } => Some(crate::control::goal::WaypointTracker::new(
                points.iter().map(|p| Vec3::from(*p)).collect(),
                crate::control::goal::WaypointRules {
                    dwell_s: *dwell_s,
                    ..Default::default()
                },
                if *looping { 0 } else { 1 },
                now,
            )),
            _ => None,
        };
        v.track = Some(t);
    }
    if *req == Request::Hover {
        v.track = None;
    }
}

/// Records the request the machine took, when the session is recorded.
fn record_request(
    v: &Vehicle,
    req: &Request,
    o: &Observation,
    track: Option<&TrackSpec>,
    decided: &Result<Vec<Action>, Refusal>,
) {
    if let Some(r) = &v.setup.rec {
        r.machine.log(
            std::time::Instant::now(),
            crate::record::Payload::Json(machine_request_json(
                v.steps_recorded,
                req,
                o,
                track,
                decided,
            )),
        );
    }
}

/// An operator request as the state machine took it (`/vehicles/NAME/machine`): after how many
/// of the vehicle's recorded steps, what it observed, the track it would fly, and its verdict
/// (`"accepted"` with its actions, or the refusal).
pub fn machine_request_json(
    after_steps: u64,
    req: &Request,
    o: &Observation,
    track: Option<&TrackSpec>,
    decided: &Result<Vec<Action>, Refusal>,
) -> serde_json::Value {
    let (outcome, actions) = match decided {
        Ok(a) => (serde_json::json!("accepted"), serde_json::json!(a)),
        Err(e) => (serde_json::json!(e), serde_json::json!([])),
    };
    serde_json::json!({
        "t_s": o.now_s,
        "after_steps": after_steps,
        "request": req,
        "observation": o,
        "track": track,
        "outcome": outcome,
        "actions": actions,
    })
}

/// A request for one vehicle: the machine decides, the actions run, the reply is sent (by the
/// command batch when the request waits on the vehicle).
fn handle_request(
    v: &mut Vehicle,
    op: Operator,
    reply: oneshot::Sender<Result<(), RequestError>>,
    snapshot: &WorldSnapshot,
    now: f64,
) {
    let op = match op {
        // Not the machine's: the controller's parameters, under the same lock as a step.
        Operator::Tune(t) => {
            let _ = reply.send(tune(v, t, now));
            return;
        }
        op => op,
    };
    let me = body_of(v, snapshot);
    let mut o = observe(v, me, snapshot, now);
    let (req, track) = match op {
        Operator::Tune(_) => {
            let _ = reply.send(Err(RequestError::Refused(Refusal::Invalid(
                "gains are not a flight command".into(),
            ))));
            return;
        }
        Operator::Takeoff { altitude_m } => (Request::Takeoff { altitude_m }, None),
        Operator::Hover => (Request::Hover, None),
        Operator::Track(spec) => {
            if let Target::Body(b) = &spec.target {
                let Some(body) = snapshot.body(b) else {
                    let known = snapshot.bodies.iter().map(|x| x.key.clone()).collect();
                    let name = b.clone();
                    let _ = reply.send(Err(RequestError::Refused(Refusal::UnknownTarget {
                        name,
                        known,
                    })));
                    return;
                };
                o.target_age_s = Some(body.age(now));
            }
            (Request::Track, Some(spec))
        }
        Operator::Land => (Request::Land, None),
        Operator::EmergencyStop => (Request::EmergencyStop, None),
    };
    if let Err(e) = v.machine.validate(&req) {
        let _ = reply.send(Err(RequestError::Refused(e)));
        return;
    }
    if matches!(req, Request::Takeoff { .. })
        && v.machine.mode == Mode::Landed
        && v.forwarding_since.is_none_or(|t| now - t < POSE_SETTLE_S)
    {
        let _ = reply.send(Err(RequestError::Refused(Refusal::Settling {
            why: "the vehicle has not had its mocap pose for a second yet",
            retry_after_s: 1,
        })));
        return;
    }
    let decided = v.machine.request(req, &o);
    record_request(v, &req, &o, track.as_ref(), &decided);
    let actions = match decided {
        Ok(a) => a,
        Err(e) => {
            let _ = reply.send(Err(RequestError::Refused(e)));
            return;
        }
    };
    follow(v, &req, track, now);
    let waits = matches!(
        req,
        Request::Takeoff { .. } | Request::Land | Request::EmergencyStop
    );
    if waits {
        execute(v, actions, Some(reply));
    } else {
        execute(v, actions, None);
        let _ = reply.send(Ok(()));
    }
}

/// New gains for `v`'s `epfc-safe`, from the next step on: only while it is not flying a
/// manoeuvre (landed, hovering, or without a link), and recorded. The lock the loop steps under
/// is held here: the API logs the change once it is released.
fn tune(v: &mut Vehicle, t: Tuning, now: f64) -> Result<(), RequestError> {
    if v.setup.controller != crate::control::epfc::ControllerKind::EpfcSafe {
        return Err(RequestError::Refused(Refusal::Invalid(format!(
            "model-based gains are epfc-safe's; {} flies {}",
            v.setup.name,
            v.setup.controller.name()
        ))));
    }
    if !matches!(
        v.machine.mode,
        Mode::Landed | Mode::Hovering | Mode::Disconnected
    ) {
        return Err(RequestError::Refused(Refusal::WrongState {
            mode: v.machine.mode,
            why: "gains change only while landed or hovering",
        }));
    }
    t.validate()
        .map_err(|e| RequestError::Refused(Refusal::Invalid(e)))?;
    set_tuning(v, &t);
    if let Some(r) = &v.setup.rec {
        let mut j = serde_json::to_value(t).unwrap_or_default();
        j["t_s"] = serde_json::json!(now);
        r.gains
            .log(std::time::Instant::now(), crate::record::Payload::Json(j));
    }
    Ok(())
}

/// `t` into the vehicle's setup and its controller (the controller keeps its memory).
fn set_tuning(v: &mut Vehicle, t: &Tuning) {
    for (gains, safe) in [
        (&mut v.setup.gains, &mut v.setup.safe),
        (&mut v.controller.gains, &mut v.controller.safe),
    ] {
        gains.lambda1 = t.lambda1;
        if let Some(e) = t.eta3 {
            gains.eta3 = e;
        }
        safe.damping_ratio = Some(t.damping_ratio);
        safe.lag_s = t.lag_s;
        safe.plant_gain = t.plant_gain;
    }
}

/// Starts the loop on `clock` over `vehicles` (each with its link), reading `world`: the loop
/// (`Loop`, a task on `host`, the runtime of the thread that feeds `world`) and the request
/// task (`serve_requests`, on the caller's runtime).
pub fn spawn(
    vehicles: Vec<(VehicleSetup, LinkHandle)>,
    world: watch::Receiver<WorldSnapshot>,
    mocap_base: Instant,
    tick_clock: TickClock,
    host: &tokio::runtime::Handle,
    cancel: CancellationToken,
) -> Supervisor {
    let (req_tx, req_rx) = mpsc::channel::<Queued>(32);
    let vs: Vec<Vehicle> = vehicles
        .into_iter()
        .enumerate()
        .map(|(index, (setup, link))| new_vehicle(index, setup, link))
        .collect();
    let (status_tx, status_rx) = watch::channel(vs.iter().map(|v| v.status.clone()).collect());
    // Two seconds of every vehicle's rows, up to 32768 (4 MB: the queue is allocated whole; a
    // swarm of 500 logging at 100 Hz has a third of a second before rows are dropped, counted).
    let queue = (vs.len() as f64 * tick_clock.rate_hz.clamp(10.0, 500.0) * 2.0) as usize;
    let logs = match crate::flightlog::LogWriter::spawn(queue.clamp(256, 32_768)) {
        Ok(l) => Some(std::sync::Arc::new(l)),
        Err(e) => {
            tracing::error!(error = %e, "cannot start the flight log thread: no flight logs");
            None
        }
    };
    let (virt_tx, virt_rx) = watch::channel(Vec::<VirtualObstacle>::new());
    let period = 1.0 / tick_clock.rate_hz.clamp(10.0, 500.0);
    let tick_jitter = std::sync::Arc::new(crate::timing::Samples::default());
    let tick_busy = std::sync::Arc::new(crate::timing::Samples::default());
    let tick_cpu = std::sync::Arc::new(crate::timing::Samples::default());
    let step_threads = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let helper_steps = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let last_step_ns = std::sync::Arc::new(std::sync::atomic::AtomicI64::new(0));
    let stall_until_ns = std::sync::Arc::new(std::sync::atomic::AtomicI64::new(0));
    let step_interval_bits = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(
        period.max(1.0 / IDLE_STEP_HZ).to_bits(),
    ));
    let clock_lateness = std::sync::Arc::new(crate::timing::Samples::default());
    let latency = vs
        .iter()
        .map(|v| (v.setup.name.clone(), v.link.latency.clone()))
        .collect();
    let shared: Shared = std::sync::Arc::new(std::sync::Mutex::new(vs));
    let lp = Loop {
        shared: shared.clone(),
        world: world.clone(),
        virtual_obstacles: virt_rx,
        status: status_tx,
        logs: logs.clone(),
        mocap_base,
        period,
        step_interval_bits: step_interval_bits.clone(),
        jitter: tick_jitter.clone(),
        busy: tick_busy.clone(),
        cpu: tick_cpu.clone(),
        clock: clock_lateness.clone(),
        step_threads: tick_clock.step_threads.max(1),
        ran_on: step_threads.clone(),
        helper_steps: helper_steps.clone(),
        last_step_ns: last_step_ns.clone(),
        stall_until_ns: stall_until_ns.clone(),
        cancel: cancel.clone(),
    };
    // The loop runs on `host` (the mocap source's thread), woken by each new mocap frame (and
    // by its deadline clock when frames stop): the setpoint leaves within microseconds of the
    // frame that it reflects, and nothing spins.
    host.spawn(lp.run(tokio::runtime::Handle::current()));
    tokio::spawn(serve_requests(
        shared,
        req_rx,
        world,
        mocap_base,
        logs.clone(),
        cancel,
    ));
    Supervisor {
        logs,
        requests: req_tx,
        status: status_rx,
        virtual_obstacles: std::sync::Arc::new(virt_tx),
        tick_jitter,
        tick_busy,
        tick_cpu,
        step_threads,
        helper_steps,
        last_step_ns,
        stall_until_ns,
        clock_lateness,
        period_s: period,
        step_interval_bits,
        latency,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Forwards in 10 s of ticks at `rate_hz`.
    fn forwards(rate_hz: f64) -> u32 {
        let (mut due, mut n) = (f64::NEG_INFINITY, 0);
        for k in 0..(10.0 * rate_hz) as u32 {
            let now = f64::from(k) / rate_hz;
            if now >= due {
                due = next_forward(due, now);
                n += 1;
            }
        }
        n
    }

    /// Steps over 2 s of frames at `mocap_hz` (none after `stop_s`) with the loop at `rate_hz`:
    /// (frame steps, deadline steps, the frame gaps between frame steps).
    fn steps(rate_hz: f64, mocap_hz: f64, stop_s: f64) -> (u32, u32, Vec<u32>) {
        let t0 = std::time::Instant::now();
        let at = |s: f64| t0 + Duration::from_secs_f64(s);
        let mut trig = Trigger::new(1.0 / rate_hz, t0);
        let (mut frames, mut deadlines, mut gaps) = (0, 0, Vec::new());
        let mut since = 0u32;
        let mut k = 1u32;
        let mut t = 0.0;
        while t < 2.0 {
            let next_frame = f64::from(k) / mocap_hz;
            let frame_due = next_frame < stop_s;
            // The loop wakes at the next frame or at its deadline, whichever comes first.
            let deadline = trig.deadline().duration_since(t0).as_secs_f64();
            let (now, new_frame) = if frame_due && next_frame <= deadline {
                k += 1;
                since += 1;
                (next_frame, true)
            } else {
                (deadline, false)
            };
            t = now;
            match trig.decide(at(now), new_frame, mocap_hz) {
                Some(StepKind::Frame) => {
                    frames += 1;
                    gaps.push(since);
                    since = 0;
                }
                Some(StepKind::Deadline) => deadlines += 1,
                None => {}
            }
        }
        (frames, deadlines, gaps)
    }

    #[test]
    fn the_loop_steps_on_the_frames_at_its_own_rate() {
        // As fast as the mocap: every frame, no deadline steps.
        let (f, d, gaps) = steps(100.0, 100.0, 9.0);
        assert!((199..=200).contains(&f) && d == 0, "{f} {d}");
        assert!(gaps[1..].iter().all(|&g| g == 1), "{gaps:?}");
        // 240 Hz for 100 Hz: every 2nd or 3rd frame, 100 steps a second on average.
        let (f, d, gaps) = steps(100.0, 240.0, 9.0);
        assert!((198..=201).contains(&f) && d == 0, "{f} {d}");
        assert!(gaps[1..].iter().all(|&g| g == 2 || g == 3), "{gaps:?}");
        // 120 Hz for 50 Hz: every 2nd or 3rd frame.
        let (f, _, gaps) = steps(50.0, 120.0, 9.0);
        assert!((99..=101).contains(&f), "{f}");
        assert!(gaps[1..].iter().all(|&g| g == 2 || g == 3), "{gaps:?}");
        // A mocap slower than the loop's cap (the default, 250 Hz): every frame, and no step
        // between frames.
        for hz in [30.0, 100.0, 120.0, 240.0] {
            let (f, d, gaps) = steps(250.0, hz, 9.0);
            let want = (2.0 * hz) as u32;
            // (A rig slower than the idle rate gets one deadline step before its first frame.)
            let before_first = u32::from(hz < IDLE_STEP_HZ);
            assert!(
                (want - 1..=want).contains(&f) && d == before_first,
                "{hz} Hz: {f} {d}"
            );
            assert!(gaps[1..].iter().all(|&g| g == 1), "{hz} Hz: {gaps:?}");
        }
        // Faster than the cap: decimated to it.
        let (f, d, gaps) = steps(250.0, 360.0, 9.0);
        assert!((498..=501).contains(&f) && d == 0, "{f} {d}");
        assert!(gaps[1..].iter().all(|&g| g == 1 || g == 2), "{gaps:?}");
    }

    /// Steps over 2 s of 100 Hz frames, those `missing` leaves out, the loop capped at 250 Hz:
    /// (frame steps, deadline steps, the step interval at the end).
    fn steps_with_gaps(missing: impl Fn(u32) -> bool) -> (u32, u32, f64) {
        let t0 = std::time::Instant::now();
        let at = |s: f64| t0 + Duration::from_secs_f64(s);
        let mut trig = Trigger::new(1.0 / 250.0, t0);
        let (mut frames, mut deadlines) = (0, 0);
        let mut k = 1u32;
        let mut t = 0.0;
        while t < 2.0 {
            let next_frame = f64::from(k) / 100.0;
            let deadline = trig.deadline().duration_since(t0).as_secs_f64();
            let (now, new_frame) = if next_frame <= deadline {
                k += 1;
                (next_frame, !missing(k - 1))
            } else {
                (deadline, false)
            };
            t = now;
            match trig.decide(at(now), new_frame, 100.0) {
                Some(StepKind::Frame) => frames += 1,
                Some(StepKind::Deadline) => deadlines += 1,
                None => {}
            }
        }
        (frames, deadlines, trig.step_interval_s())
    }

    #[test]
    fn missing_frames_are_stepped_by_the_deadline_at_the_mocaps_rate() {
        // One frame in ten missing: the next frame comes before the deadline, no extra step.
        let (f, d, interval) = steps_with_gaps(|k| k % 10 == 5);
        assert!((179..=180).contains(&f) && d == 0, "{f} {d}");
        assert!((interval - 0.0105).abs() < 0.002, "{interval}");
        // 100 ms without frames (a dropout): deadline steps at the mocap's rate through it,
        // the first 25 ms after the last frame.
        let (f, d, _) = steps_with_gaps(|k| (101..111).contains(&k));
        assert!((189..=190).contains(&f), "{f}");
        assert!((8..=9).contains(&d), "{d}");
    }

    #[test]
    fn before_any_frame_the_deadline_clock_runs_at_the_idle_rate() {
        let (f, d, _) = steps(250.0, 100.0, 0.0);
        assert_eq!(f, 0);
        let want = (2.0 * IDLE_STEP_HZ) as u32;
        assert!((want - 2..=want).contains(&d), "{d}");
    }

    #[test]
    fn the_deadline_clock_takes_over_when_the_frames_stop() {
        // Frames for 1 s, then none: 100 frame steps, then ~100 deadline steps in the next second.
        let (f, d, _) = steps(100.0, 100.0, 1.0);
        assert!((99..=100).contains(&f), "{f}");
        assert!((97..=101).contains(&d), "{d}");
    }

    #[test]
    fn the_pose_goes_out_at_30_hz_whatever_the_tick_rate() {
        // Tick-quantised, 50 Hz ticks gave every second tick: 25 Hz.
        for rate in [50.0, 100.0, 120.0, 250.0] {
            let n = forwards(rate);
            assert!(
                (299..=301).contains(&n),
                "{rate} Hz ticks: {n} forwards in 10 s"
            );
        }
        // After a gap it starts again one period from now, no burst.
        assert_eq!(next_forward(1.0, 5.0), 5.0 + 1.0 / POSE_FORWARD_HZ);
    }
}

#[cfg(test)]
mod step_tests;

pub mod replay;
