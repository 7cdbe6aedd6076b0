//! One MAVLink session per vehicle (a task): the GCS heartbeat at 2 Hz, vehicle detection from
//! its heartbeat (the configured system id, or the first autopilot seen), the flavour from the
//! heartbeat (or the config), the command protocol with typed results, the setpoint stream, the
//! vehicle's own mocap pose forwarded to its EKF, and telemetry on a `watch`.
//!
//! Messages from any other system are counted and ignored; on UDP (the link's own transport,
//! [`super::udp`]) every byte that is not part of a valid frame is counted too, and setpoints
//! //! are written straight from the caller's thread. No message of the vehicle (of any kind, from
//! its pinned address, system and component) for `link_timeout_s` (3 s) → the link is reported
//! lost and setpoints stop; when its messages return it is reported up again (the supervisor
//! decides what to do: nothing by itself, the operator chooses).

use super::codec::{self, CommandOutcome, SetpointFrame, Target, Telemetry, VehicleCommand};
use super::command::{CommandTiming, Pending, Step};
use super::flavour::Flavour;
use crate::geometry::{Quat, Vec3, Vec3Ext};
use mavlink::dialects::common::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{AsyncMavConnection, MavHeader};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// Link configuration (`[[vehicles]]` will embed it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// A `mavlink` crate address: `udpin:0.0.0.0:14550`, `udpout:192.168.4.1:14555`,
    /// `tcpout:…`.
    pub address: String,
    /// Our ids (default 255/190).
    pub system_id: u8,
    pub component_id: u8,
    /// Talk to this vehicle only (default: the first autopilot heard).
    pub target_system: Option<u8>,
    /// Override the flavour read from the heartbeat.
    pub flavour: Option<Flavour>,
    pub setpoint_frame: SetpointFrame,
    /// Setpoint stream rate, Hz (PX4 needs > 2; ArduPilot times out after 3 s).
    pub setpoint_hz: f64,
    /// No message of the vehicle for this long = link lost, s.
    pub link_timeout_s: f64,
    /// How often a command is sent before it counts as timed out (0.5 s apart; 10 by default,
    /// enough for a Wi-Fi losing 30 % each way).
    pub command_attempts: u8,
    /// The EKF origin sent to ArduPilot at detection: latitude, longitude (degrees), altitude (m).
    pub origin: (f64, f64, f64),
    /// MAVLink 2 signing: a file holding the 32-byte secret key (raw, or 64 hex digits). With a
    /// key, outgoing messages are signed and unsigned incoming ones rejected.
    pub signing_key_file: Option<std::path::PathBuf>,
    /// The signing link id.
    pub signing_link_id: u8,
    /// Ask the vehicle for LOCAL_POSITION_NED and ATTITUDE at this rate, Hz
    /// (MAV_CMD_SET_MESSAGE_INTERVAL at detection and again after a lost link, until it
    /// acknowledges both); unset: the vehicle's own rates. The loop flies on mocap, not on
    /// these (they feed the API and the page): a swarm on one Wi-Fi can ask for less, and an
    /// ArduPilot whose `SRn_POSITION` and `SRn_EXTRA1` rates are zero gets them at all.
    pub telemetry_hz: Option<f64>,
    /// The rate of a telemetry radio behind this UDP link (a SiK or RFD900 bridged to the
    /// network), baud: what the link sends is paced to it, heartbeats and commands first, then
    /// the vision poses, then as many setpoints as fit, then the rest ([`super::udp::Priority`]).
    /// A serial link (`serial:PATH:BAUD`) is checked against its own baud rate instead.
    pub radio_baud: Option<u32>,
}

/// The telemetry `telemetry_hz` sets: LOCAL_POSITION_NED (32) and ATTITUDE (30).
pub const RATED_TELEMETRY: [u32; 2] = [32, 30];

/// Reads a signing key: 32 raw bytes, or 64 hexadecimal digits (whitespace ignored).
pub fn read_signing_key(path: &std::path::Path) -> std::io::Result<[u8; 32]> {
    let bytes = std::fs::read(path)?;
    let bad = || {
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!(
                "{}: a signing key is 32 bytes or 64 hex digits",
                path.display()
            ),
        )
    };
    if bytes.len() == 32 {
        let mut k = [0u8; 32];
        k.copy_from_slice(&bytes);
        return Ok(k);
    }
    let text: String = String::from_utf8(bytes)
        .map_err(|_| bad())?
        .split_whitespace()
        .collect();
    if text.len() != 64 {
        return Err(bad());
    }
    let mut k = [0u8; 32];
    for (i, slot) in k.iter_mut().enumerate() {
        *slot = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).map_err(|_| bad())?;
    }
    Ok(k)
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            address: "udpin:0.0.0.0:14550".into(),
            system_id: 255,
            component_id: 190,
            target_system: None,
            flavour: None,
            setpoint_frame: SetpointFrame::LocalNed,
            setpoint_hz: 20.0,
            link_timeout_s: 3.0,
            command_attempts: CommandTiming::default().max_attempts,
            origin: (0.0, 0.0, 0.0),
            signing_key_file: None,
            signing_link_id: 0,
            telemetry_hz: None,
            radio_baud: None,
        }
    }
}

/// What the session publishes.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LinkState {
    /// A message of the vehicle within the timeout.
    pub connected: bool,
    #[serde(skip)]
    pub target: Option<Target>,
    pub telemetry: Telemetry,
    /// Messages from systems other than the vehicle (or from addresses that are not the vehicle's).
    pub foreign_messages: u64,
    /// Messages claiming the vehicle's system id from another address than its pinned one
    /// (UDP): dropped.
    pub spoofed_messages: u64,
    /// The vehicle's messages addressed to another ground station or component (its
    /// COMMAND_ACKs and TIMESYNCs for a QGroundControl, MAVROS or router on the same vehicle:
    /// PX4 and ArduPilot address both to the asker), set aside: another station's refused
    /// command must not end ours.
    pub for_other_stations: u64,
    /// Messages of the vehicle's system from another component than its autopilot's (the one
    /// whose heartbeat detected it): a companion computer, a camera, a gimbal. Ignored.
    pub other_components: u64,
    /// Heartbeats of another ground station using our own system and component ids (the
    /// vehicle's answers to it would look like answers to us).
    pub same_id_stations: u64,
    /// Where the vehicle's frames come from (UDP: the pinned address or the `udpout` peer).
    #[serde(skip)]
    pub peer_addr: Option<std::net::SocketAddr>,
    /// ArduPilot confirmed the EKF origin we sent (GPS_GLOBAL_ORIGIN or HOME_POSITION); until
    /// then the origin is sent again every second.
    pub origin_confirmed: bool,
    /// Valid frames whose message the dialect could not parse.
    pub decode_errors: u64,
    /// Bytes that were not part of a valid frame: noise, bad CRCs, bad or missing signatures
    /// (UDP; the crate's TCP and serial readers skip them without telling).
    pub garbage_bytes: u64,
    /// The local address of the vehicle's UDP socket (where it must send; for firewalls).
    #[serde(skip)]
    pub local_addr: Option<std::net::SocketAddr>,
    /// Times the link was lost.
    pub outages: u64,
    /// The vehicle's frames that came twice (the same sequence number and message within
    /// [`DUPLICATE_WINDOW_S`]): the second dropped.
    pub duplicate_messages: u64,
    /// COMMAND_ACKs in frames the vehicle sent before the pending command of their kind was
    /// sent (late copies of an earlier one's): ignored.
    pub stale_acks: u64,
    /// Seconds since the vehicle's last heartbeat (updated every 50 ms).
    pub heartbeat_age_s: Option<f64>,
    /// Seconds since the vehicle's last message of any kind (updated every 50 ms): the link is
    /// connected while this is under `link_timeout_s`.
    pub rx_age_s: Option<f64>,
    pub setpoints_sent: u64,
    /// A capped link (`radio_baud`): its budget, B/s, and the messages held back to fit it —
    /// setpoints, vision poses, the rest (heartbeats and commands are never held).
    pub radio: Option<RadioState>,
    /// The vehicle's clock − fieldpilot's, from TIMESYNC (ns), and the last round trip.
    pub clock: super::timesync::ClockEstimate,
    /// TIMESYNC requests of the vehicle answered (PX4 learns our clock from them, to convert
    /// the vision stamps).
    pub timesync_answers: u64,
    /// The control loop has not stepped this vehicle for [`LOOP_STALL_S`]: the session holds it
    /// (zero velocity) and lands it after [`LOOP_STALL_LAND_S`].
    pub loop_stalled: bool,
    /// Times that happened.
    pub loop_stalls: u64,
}

/// The control loop steps every vehicle at `rate_hz` (10–500 Hz), frames or not: a vehicle it
/// has not stepped for this long is flown by nothing, and its stream would repeat the last
/// velocity. The session then streams zero velocity instead (the vehicle brakes and holds).
pub const LOOP_STALL_S: f64 = 0.5;
/// ... and after this long, with the vehicle armed, commands it to land (once a stall).
pub const LOOP_STALL_LAND_S: f64 = 2.0;

/// The velocity setpoint being streamed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StreamSetpoint {
    pub vel_ned: Vec3,
    pub yaw_rate: f64,
    /// When the mocap datagram this setpoint was computed from arrived (for the latency).
    pub mocap_arrival: Option<std::time::Instant>,
    /// Already written by the caller's thread (UDP): the session only keeps the rate up.
    pub sent: bool,
}

/// What a capped link held back ([`LinkConfig::radio_baud`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RadioState {
    pub bytes_per_s: f64,
    pub held_setpoints: u64,
    pub held_poses: u64,
    pub held_other: u64,
}

/// What [`Direct::send`] put on the wire.
#[derive(Clone, Copy, Debug, Default)]
struct DirectSent {
    setpoint: bool,
    pose: bool,
    /// The radio's budget held one back (`radio_baud`): the next step's goes when there is room.
    paced: bool,
}

/// Setpoints written from the caller's thread on a UDP link.
struct Direct {
    udp: Arc<super::udp::Udp>,
    header: MavHeader,
    frame: SetpointFrame,
    start: std::time::Instant,
    /// The vehicle while its link is up (kept by the session; read by the loop thread's every
    /// setpoint: priority-inheriting, see [`crate::sync`]).
    target: crate::sync::PiMutex<Option<Target>>,
    sent: std::sync::atomic::AtomicU64,
    last_arrival: std::sync::Mutex<Option<std::time::Instant>>,
    /// When the last setpoint went out from the caller's thread (TIMESYNC clock, ns): the
    /// stream timer stays quiet while these keep coming.
    last_send_ns: std::sync::atomic::AtomicI64,
}

impl Direct {
    /// Writes one setpoint now, and `pose` with it in the same datagram.
    fn send(
        &self,
        sp: &StreamSetpoint,
        pose: Option<&VisionPose>,
        latency: &crate::timing::Samples,
    ) -> DirectSent {
        let none = DirectSent::default();
        let Some(t) = self.target.lock().and_then(|t| *t) else {
            return none;
        };
        let ms = self.start.elapsed().as_millis() as u32;
        let Some(m) = codec::velocity_setpoint(&t, ms, sp.vel_ned, sp.yaw_rate, self.frame) else {
            return none;
        };
        let pose = pose.map(|p| p.message(t.flavour, self.udp.speaks_v1()));
        // Only this thread writes setpoints and poses while these come: a new hold is theirs.
        let held = || {
            self.udp
                .budget
                .as_ref()
                .map_or([0; 4], super::udp::Budget::held)
        };
        let before = held();
        let sent = match &pose {
            Some(p) => self.udp.send_all(self.header, &[&m, p]),
            None => self.udp.send(self.header, &m),
        };
        if !matches!(sent, Ok(n) if n > 0) {
            return none;
        }
        let after = held();
        let (sp_held, pose_held) = (
            after[super::udp::Priority::Setpoint as usize]
                != before[super::udp::Priority::Setpoint as usize],
            after[super::udp::Priority::Pose as usize]
                != before[super::udp::Priority::Pose as usize],
        );
        let out = DirectSent {
            setpoint: !sp_held,
            pose: pose.is_some() && !pose_held,
            paced: sp_held || pose_held,
        };
        if sp_held {
            return out;
        }
        self.sent.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.last_send_ns.store(
            super::timesync::now_ns(),
            std::sync::atomic::Ordering::Relaxed,
        );
        if let (Some(a), Ok(mut last)) = (sp.mocap_arrival, self.last_arrival.lock()) {
            // Only the first setpoint from a mocap sample counts for the latency.
            if *last != Some(a) {
                latency.record(a.elapsed().as_secs_f64());
                *last = Some(a);
            }
        }
        out
    }

    /// Writes the vehicle's mocap pose now (as the session would: ODOMETRY, or
    /// VISION_POSITION_ESTIMATE to PX4 and over MAVLink 1); true if it went out.
    fn send_pose(&self, pose: &VisionPose) -> bool {
        let Some(t) = self.target.lock().and_then(|t| *t) else {
            return false;
        };
        let m = pose.message(t.flavour, self.udp.speaks_v1());
        matches!(self.udp.send(self.header, &m), Ok(n) if n > 0)
    }
}

/// A vehicle's own mocap pose for its EKF (NED), stamped with its capture time on fieldpilot's
/// TIMESYNC clock, µs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VisionPose {
    pub usec: u64,
    pub pos: Vec3,
    pub att: Quat,
    pub vel: Vec3,
}

impl VisionPose {
    /// The pose as the vehicle's flavour fuses it. Over MAVLink 1 there is no ODOMETRY (id 331):
    /// ArduPilot also fuses VISION_POSITION_ESTIMATE (PROTOCOLS.md D4), PX4's own message.
    fn message(&self, flavour: Flavour, v1: bool) -> MavMessage {
        let as_flavour = if v1 { Flavour::Px4 } else { flavour };
        codec::external_pose(as_flavour, self.usec, self.pos, self.att, self.vel)
    }
}

enum Request {
    Command(VehicleCommand, oneshot::Sender<CommandOutcome>),
    /// PARAM_SET, done when a PARAM_VALUE shows the value.
    SetParam(&'static str, f32, oneshot::Sender<CommandOutcome>),
    Pose(VisionPose),
}

/// Talks to a running session.
#[derive(Clone)]
pub struct LinkHandle {
    requests: mpsc::Sender<Request>,
    setpoint: Arc<watch::Sender<Option<StreamSetpoint>>>,
    pub state: watch::Receiver<LinkState>,
    /// Mocap datagram arrival → the setpoint computed from it written to the socket, s.
    pub latency: Arc<crate::timing::Samples>,
    direct: Option<Arc<Direct>>,
    /// When the control loop last stepped this vehicle ([`super::timesync::now_ns`]; 0: never).
    loop_seen: Arc<std::sync::atomic::AtomicI64>,
}

impl LinkHandle {
    /// A handle with no session behind it (`fieldpilot replay`): what is written to it goes
    /// nowhere, its state is the default (disconnected).
    pub fn detached() -> LinkHandle {
        let (requests, _) = mpsc::channel(1);
        let (setpoint, _) = watch::channel(None);
        let (_, state) = watch::channel(LinkState::default());
        LinkHandle {
            requests,
            setpoint: Arc::new(setpoint),
            state,
            latency: Default::default(),
            direct: None,
            loop_seen: Default::default(),
        }
    }

    /// The control loop stepped this vehicle at `at_ns` ([`super::timesync::now_ns`]; every
    /// step, whatever its mode): the session's watchdog on the loop (see [`LOOP_STALL_S`])
    /// starts with the first.
    pub fn note_step(&self, at_ns: i64) {
        self.loop_seen
            .store(at_ns, std::sync::atomic::Ordering::Relaxed);
    }

    /// Sends a command and waits for its typed outcome.
    pub async fn command(&self, cmd: VehicleCommand) -> CommandOutcome {
        if let VehicleCommand::Takeoff { altitude_m } = cmd {
            let px4 = self
                .state
                .borrow()
                .target
                .is_some_and(|t| t.flavour == Flavour::Px4);
            if px4 {
                // PX4 takes the height from MIS_TAKEOFF_ALT (NAV_TAKEOFF's p7 would be AMSL).
                let name = "MIS_TAKEOFF_ALT";
                let set = self.set_param(name, altitude_m as f32).await;
                match set {
                    CommandOutcome::Accepted => {}
                    CommandOutcome::NoLink => return set,
                    other => {
                        return CommandOutcome::ParamNotSet {
                            name,
                            outcome: Box::new(other),
                        }
                    }
                }
            }
        }
        let (tx, rx) = oneshot::channel();
        if self.requests.send(Request::Command(cmd, tx)).await.is_err() {
            return CommandOutcome::NoLink;
        }
        rx.await.unwrap_or(CommandOutcome::NoLink)
    }

    /// Sets a REAL32 parameter: PARAM_SET, resent every 0.5 s (as many times as a command)
    /// until a PARAM_VALUE shows the value. `Denied` when the vehicle answers another value.
    pub async fn set_param(&self, name: &'static str, value: f32) -> CommandOutcome {
        let (tx, rx) = oneshot::channel();
        if self
            .requests
            .send(Request::SetParam(name, value, tx))
            .await
            .is_err()
        {
            return CommandOutcome::NoLink;
        }
        rx.await.unwrap_or(CommandOutcome::NoLink)
    }

    /// Starts (or changes) the setpoint stream. Non-finite setpoints are replaced by zero
    /// velocity: a NaN is never sent.
    pub fn set_setpoint(&self, vel_ned: Vec3, yaw_rate: f64) {
        self.set_setpoint_from(vel_ned, yaw_rate, None);
    }

    /// The same, computed from the mocap datagram that arrived at `mocap_arrival`: the setpoint
    /// goes out at once (the stream timer then only keeps the rate up when updates pause), and
    /// the arrival → send time is recorded in `latency`.
    pub fn set_setpoint_from(
        &self,
        vel_ned: Vec3,
        yaw_rate: f64,
        mocap_arrival: Option<std::time::Instant>,
    ) {
        self.set_setpoint_with_pose(vel_ned, yaw_rate, mocap_arrival, None);
    }

    /// The same, with the vehicle's vision pose when one is due: on UDP both in one datagram
    /// (the setpoint first), else the pose as [`LinkHandle::try_forward_pose`] sends it.
    pub fn set_setpoint_with_pose(
        &self,
        vel_ned: Vec3,
        yaw_rate: f64,
        mocap_arrival: Option<std::time::Instant>,
        pose: Option<VisionPose>,
    ) {
        let mut sp = if vel_ned.is_finite() && yaw_rate.is_finite() {
            StreamSetpoint {
                vel_ned,
                yaw_rate,
                mocap_arrival,
                sent: false,
            }
        } else {
            StreamSetpoint {
                vel_ned: Vec3::zeros(),
                yaw_rate: 0.0,
                mocap_arrival,
                sent: false,
            }
        };
        let out = match &self.direct {
            Some(d) => d.send(&sp, pose.as_ref(), &self.latency),
            None => DirectSent::default(),
        };
        sp.sent = out.setpoint;
        if out.setpoint || out.paced {
            // Already on the wire, or held for the radio (the stream timer sends it when there
            // is room): stored without waking the session (100–250 wake-ups a second of an
            // async task for nothing).
            self.setpoint.send_if_modified(|c| {
                *c = Some(sp);
                false
            });
        } else {
            self.setpoint.send_replace(Some(sp));
        }
        if let (Some(p), false, false) = (pose, out.pose, out.paced) {
            self.try_forward_pose(p);
        }
    }

    /// Stops the setpoint stream.
    pub fn stop_setpoints(&self) {
        self.setpoint.send_replace(None);
    }

    /// The same without waiting (the supervisor's thread): on UDP written at once, else queued
    /// for the session and dropped, false, if the session is behind by a whole queue.
    pub fn try_forward_pose(&self, pose: VisionPose) -> bool {
        // On UDP straight from the caller's thread, as the setpoints: no wake-up of the session
        // task (30 a second per vehicle), and a busy runtime cannot hold the vehicle's
        // position estimate back.
        if self.direct.as_ref().is_some_and(|d| d.send_pose(&pose)) {
            return true;
        }
        self.requests.try_send(Request::Pose(pose)).is_ok()
    }

    /// Forwards the vehicle's own mocap pose (NED) to its EKF.
    pub async fn forward_pose(&self, usec: u64, pos: Vec3, att: Quat, vel: Vec3) {
        let _ = self
            .requests
            .send(Request::Pose(VisionPose {
                usec,
                pos,
                att,
                vel,
            }))
            .await;
    }
}

/// Connects to `cfg.address` and runs the session until `cancel` fires. `udpin:`/`udpout:` use
/// the link's own UDP transport ([`super::udp`]); TCP and serial the crate's.
pub async fn spawn(cfg: LinkConfig, cancel: CancellationToken) -> std::io::Result<LinkHandle> {
    spawn_recorded(cfg, cancel, None).await
}

/// [`spawn`], recording the link's traffic into `rec` (from the vehicle, to it): raw datagrams
/// on UDP; on TCP and serial each frame as the crate parsed it or is given it, encoded again
/// (MAVLink 2, unsigned: the same bytes but for a signature).
pub async fn spawn_recorded(
    cfg: LinkConfig,
    cancel: CancellationToken,
    rec: Option<(crate::record::Chan, crate::record::Chan)>,
) -> std::io::Result<LinkHandle> {
    let signing = match &cfg.signing_key_file {
        Some(path) => Some(mavlink::SigningConfig::new(
            read_signing_key(path)?,
            cfg.signing_link_id,
            true,
            false,
        )),
        None => None,
    };
    if let Some(udp) = super::udp::Udp::open(
        &cfg.address,
        signing.clone().map(mavlink::SigningData::from_config),
    ) {
        let udp = udp?
            .with_recording(rec)
            .with_radio(cfg.radio_baud)
            .with_identity(
                cfg.target_system,
                Duration::from_secs_f64(cfg.link_timeout_s.max(0.1)),
            );
        return Ok(spawn_conn(cfg, Conn::Udp(Arc::new(udp)), cancel));
    }
    let conn = open_crate(&cfg.address, signing.clone()).await?;
    let reopening = Reopening {
        address: cfg.address.clone(),
        signing,
        current: std::sync::RwLock::new(Arc::new(conn)),
        rec,
    };
    Ok(spawn_conn(cfg, Conn::Crate(Arc::new(reopening)), cancel))
}

/// Runs a session on an open connection of the crate's (reopened from `cfg.address` if it
/// breaks).
pub fn spawn_on(
    cfg: LinkConfig,
    conn: mavlink::AsyncConnection<MavMessage>,
    cancel: CancellationToken,
) -> LinkHandle {
    let signing = cfg.signing_key_file.as_ref().and_then(|p| {
        read_signing_key(p)
            .ok()
            .map(|k| mavlink::SigningConfig::new(k, cfg.signing_link_id, true, false))
    });
    let reopening = Reopening {
        address: cfg.address.clone(),
        signing,
        current: std::sync::RwLock::new(Arc::new(conn)),
        rec: None,
    };
    spawn_conn(cfg, Conn::Crate(Arc::new(reopening)), cancel)
}

async fn open_crate(
    address: &str,
    signing: Option<mavlink::SigningConfig>,
) -> std::io::Result<mavlink::AsyncConnection<MavMessage>> {
    let mut conn = mavlink::connect_async::<MavMessage>(address).await?;
    if signing.is_some() {
        conn.setup_signing(signing);
    }
    Ok(conn)
}

/// A connection of the crate's (TCP, serial) that is reopened when it breaks: the vehicle's TCP
/// server restarted (a SITL relaunched, an autopilot rebooted behind a bridge), a USB radio
/// unplugged and plugged back.
struct Reopening {
    address: String,
    signing: Option<mavlink::SigningConfig>,
    current: std::sync::RwLock<Arc<mavlink::AsyncConnection<MavMessage>>>,
    /// The recording's channels (from the vehicle, to it).
    rec: Option<(crate::record::Chan, crate::record::Chan)>,
}

/// A frame encoded again for the recording (MAVLink 2, unsigned).
fn frame_bytes(header: &MavHeader, m: &MavMessage) -> Vec<u8> {
    let mut out = Vec::with_capacity(64);
    let _ = mavlink::write_versioned_msg(&mut out, mavlink::MavlinkVersion::V2, *header, m);
    out
}

impl Reopening {
    fn get(&self) -> Arc<mavlink::AsyncConnection<MavMessage>> {
        match self.current.read() {
            Ok(c) => c.clone(),
            Err(p) => p.into_inner().clone(),
        }
    }

    fn replace(&self, c: mavlink::AsyncConnection<MavMessage>) {
        match self.current.write() {
            Ok(mut g) => *g = Arc::new(c),
            Err(p) => *p.into_inner() = Arc::new(c),
        }
    }

    /// Opens the address again until it works (backing off to 2 s; each attempt bounded to
    /// 3 s) or `cancel` fires; false if cancelled.
    async fn reopen(&self, cancel: &CancellationToken) -> bool {
        let mut backoff = Duration::from_millis(100);
        loop {
            let attempt = tokio::time::timeout(
                Duration::from_secs(3),
                open_crate(&self.address, self.signing.clone()),
            );
            let r = tokio::select! {
                _ = cancel.cancelled() => return false,
                r = attempt => r,
            };
            match r {
                Ok(Ok(c)) => {
                    self.replace(c);
                    tracing::info!(address = %self.address, "vehicle connection reopened");
                    return true;
                }
                Ok(Err(e)) => {
                    tracing::debug!(address = %self.address, error = %e, "reopening failed")
                }
                Err(_) => tracing::debug!(address = %self.address, "reopening timed out"),
            }
            tokio::select! {
                _ = cancel.cancelled() => return false,
                _ = tokio::time::sleep(backoff) => {}
            }
            backoff = (backoff * 2).min(Duration::from_secs(2));
        }
    }
}

fn spawn_conn(cfg: LinkConfig, conn: Conn, cancel: CancellationToken) -> LinkHandle {
    let (req_tx, req_rx) = mpsc::channel(64);
    let (sp_tx, sp_rx) = watch::channel(None);
    let (state_tx, state_rx) = watch::channel(LinkState::default());
    let latency = Arc::new(crate::timing::Samples::default());
    let loop_seen = Arc::new(std::sync::atomic::AtomicI64::new(0));
    let direct = match &conn {
        Conn::Udp(u) => Some(Arc::new(Direct {
            udp: u.clone(),
            header: MavHeader {
                system_id: u32::from(cfg.system_id),
                component_id: cfg.component_id,
                sequence: 0,
            },
            frame: cfg.setpoint_frame,
            start: std::time::Instant::now(),
            target: crate::sync::PiMutex::new(None),
            sent: Default::default(),
            last_arrival: std::sync::Mutex::new(None),
            last_send_ns: std::sync::atomic::AtomicI64::new(0),
        })),
        Conn::Crate(_) => None,
    };
    tokio::spawn(run(
        cfg,
        conn,
        direct.clone(),
        req_rx,
        sp_rx,
        state_tx,
        (latency.clone(), loop_seen.clone()),
        cancel,
    ));
    LinkHandle {
        requests: req_tx,
        setpoint: Arc::new(sp_tx),
        state: state_rx,
        latency,
        direct,
        loop_seen,
    }
}

/// The other end of a handle with no session behind it ([`DetachedLink::new`]), for the
/// supervisor's unit tests: the link state the loop reads is the test's to set, and what the
/// loop writes to the link (setpoints, vision poses, commands) is the test's to read.
#[cfg(test)]
pub(crate) struct DetachedLink {
    pub state: watch::Sender<LinkState>,
    pub setpoint: watch::Receiver<Option<StreamSetpoint>>,
    requests: mpsc::Receiver<Request>,
}

#[cfg(test)]
impl DetachedLink {
    pub fn new() -> (LinkHandle, DetachedLink) {
        let (req_tx, req_rx) = mpsc::channel(64);
        let (sp_tx, sp_rx) = watch::channel(None);
        let (state_tx, state_rx) = watch::channel(LinkState::default());
        let handle = LinkHandle {
            requests: req_tx,
            setpoint: Arc::new(sp_tx),
            state: state_rx,
            latency: Default::default(),
            direct: None,
            loop_seen: Default::default(),
        };
        let link = DetachedLink {
            state: state_tx,
            setpoint: sp_rx,
            requests: req_rx,
        };
        (handle, link)
    }

    /// The vision poses handed to the session since the last call, in order.
    pub fn poses(&mut self) -> Vec<VisionPose> {
        std::iter::from_fn(|| self.requests.try_recv().ok())
            .filter_map(|r| match r {
                Request::Pose(p) => Some(p),
                _ => None,
            })
            .collect()
    }

    /// The next command sent to the vehicle, answered `outcome`; `None` if none comes within 2 s.
    pub async fn next_command(&mut self, outcome: CommandOutcome) -> Option<VehicleCommand> {
        let deadline = Instant::now() + Duration::from_secs(2);
        loop {
            match tokio::time::timeout_at(deadline, self.requests.recv()).await {
                Ok(Some(Request::Command(c, reply))) => {
                    let _ = reply.send(outcome);
                    return Some(c);
                }
                Ok(Some(_)) => {}
                Ok(None) | Err(_) => return None,
            }
        }
    }
}

/// The session's transport.
#[derive(Clone)]
enum Conn {
    Crate(Arc<Reopening>),
    Udp(Arc<super::udp::Udp>),
}

impl Conn {
    async fn send(&self, header: &MavHeader, m: &MavMessage) -> bool {
        match self {
            Conn::Crate(c) => {
                let sent = c.get().send(header, m).await.is_ok();
                if let (Some((_, tx)), true) = (&c.rec, sent) {
                    tx.bytes(std::time::Instant::now(), &frame_bytes(header, m));
                }
                sent
            }
            Conn::Udp(u) => u.send(*header, m).is_ok_and(|n| n > 0),
        }
    }
}

enum Incoming {
    Message(MavHeader, Box<MavMessage>),
    /// A frame the dialect could not parse.
    Undecodable,
    /// Bytes that were not MAVLink.
    Garbage(usize),
    /// Frames claiming the vehicle from another address, and frames of other systems from
    /// addresses that are not the vehicle's (UDP), dropped by the transport.
    Rejected {
        spoofed: usize,
        foreign: usize,
    },
    /// The transport pinned the vehicle at this address.
    Pinned(std::net::SocketAddr),
}

/// Sends one setpoint if there is a vehicle and a link; true when it went out.
async fn send_setpoint(
    conn: &Conn,
    header: &MavHeader,
    cfg: &LinkConfig,
    st: &LinkState,
    sp: &StreamSetpoint,
    now_s: f64,
) -> bool {
    let (Some(t), true) = (st.target, st.connected) else {
        return false;
    };
    let ms = (now_s * 1000.0) as u32;
    let Some(m) = codec::velocity_setpoint(&t, ms, sp.vel_ned, sp.yaw_rate, cfg.setpoint_frame)
    else {
        return false;
    };
    conn.send(header, &m).await
}

/// One parameter write in flight.
struct ParamWrite {
    name: &'static str,
    value: f32,
    /// Sends so far, and the last one's time (session clock, s).
    attempts: u8,
    last: f64,
    /// Another value the vehicle reported for it since: its refusal (PX4 and ArduPilot answer
    /// a write they refuse with the value they keep), or a PARAM_VALUE of the old value for
    /// another station's download (a PARAM_VALUE has no addressee). The write is sent again,
    /// and this is the answer only if no attempt confirms ours.
    seen: Option<f32>,
    reply: oneshot::Sender<CommandOutcome>,
}

impl ParamWrite {
    /// What the operator is told when the attempts are spent.
    fn outcome(&self) -> CommandOutcome {
        match self.seen {
            Some(v) => CommandOutcome::Denied {
                code: "PARAM_VALUE".into(),
                reason: Some(format!(
                    "{} is {v} after setting it to {}",
                    self.name, self.value
                )),
            },
            None => CommandOutcome::TimedOut {
                attempts: self.attempts,
            },
        }
    }
}

/// Where the session's frames come from.
enum Inbound {
    /// UDP: the socket's one reader (shared with the other vehicles on its port) hands this
    /// vehicle its own datagrams' frames and the counts of what it dropped, straight to the
    /// session (no task in between: one wake-up per datagram, not two).
    Udp(mpsc::Receiver<super::udp::Received>),
    /// A stream transport: its reader task, and what it read.
    Stream(tokio::task::JoinHandle<()>, mpsc::Receiver<Incoming>),
    /// The UDP socket could not be read (logged): nothing will come.
    Closed,
}

impl Inbound {
    fn open(conn: &Conn, cancel: CancellationToken) -> Inbound {
        match conn {
            Conn::Crate(c) => {
                let (in_tx, in_rx) = mpsc::channel::<Incoming>(512);
                Inbound::Stream(tokio::spawn(read_stream(c.clone(), in_tx, cancel)), in_rx)
            }
            Conn::Udp(udp) => match udp.subscribe() {
                Ok(inbox) => Inbound::Udp(inbox),
                Err(e) => {
                    tracing::error!(error = %e, "cannot receive on the vehicle's UDP socket");
                    Inbound::Closed
                }
            },
        }
    }

    /// What arrived next (cancel-safe); `None` once the transport is gone.
    async fn recv(&mut self) -> Option<Arrived> {
        match self {
            Inbound::Udp(rx) => rx.recv().await.map(Arrived::Datagram),
            Inbound::Stream(_, rx) => rx.recv().await.map(Arrived::One),
            Inbound::Closed => None,
        }
    }

    /// Waits for the stream reader to end (it ends with the session's cancellation).
    async fn close(self) {
        if let Inbound::Stream(task, _) = self {
            let _ = task.await;
        }
    }
}

enum Arrived {
    Datagram(super::udp::Received),
    One(Incoming),
}

impl Arrived {
    /// One datagram's frames and counts, or one stream frame, as the session takes them.
    fn items(self) -> impl Iterator<Item = Incoming> {
        let (got, one) = match self {
            Arrived::Datagram(got) => (got, None),
            Arrived::One(i) => (super::udp::Received::default(), Some(i)),
        };
        one.into_iter()
            .chain(
                got.messages
                    .into_iter()
                    .map(|(h, m)| Incoming::Message(h, Box::new(m))),
            )
            .chain((0..got.undecodable).map(|_| Incoming::Undecodable))
            .chain((got.garbage_bytes > 0).then_some(Incoming::Garbage(got.garbage_bytes)))
            .chain(
                (got.spoofed + got.foreign > 0).then_some(Incoming::Rejected {
                    spoofed: got.spoofed,
                    foreign: got.foreign,
                }),
            )
            .chain(got.pinned.map(Incoming::Pinned))
    }
}

/// A stream transport (TCP, serial) through the `mavlink` crate: read errors since the last good
/// read — a closed stream, or a second of errors — mean the connection is broken and is reopened.
async fn read_stream(
    conn: Arc<Reopening>,
    in_tx: mpsc::Sender<Incoming>,
    cancel: CancellationToken,
) {
    let mut failing_since: Option<Instant> = None;
    loop {
        let current = conn.get();
        let r = tokio::select! {
            _ = cancel.cancelled() => return,
            r = current.try_recv() => r,
        };
        let item = match r {
            Ok((h, m)) => {
                if let Some((rx, _)) = &conn.rec {
                    rx.bytes(std::time::Instant::now(), &frame_bytes(&h, &m));
                }
                Incoming::Message(h, Box::new(m))
            }
            Err(MessageReadError::Parse(_)) => Incoming::Undecodable,
            Err(MessageReadError::Io(e)) => {
                use std::io::ErrorKind as K;
                let closed = matches!(
                    e.kind(),
                    K::UnexpectedEof
                        | K::ConnectionReset
                        | K::ConnectionAborted
                        | K::BrokenPipe
                        | K::NotConnected
                );
                let since = *failing_since.get_or_insert_with(Instant::now);
                if closed || since.elapsed() > Duration::from_secs(1) {
                    tracing::warn!(address = %conn.address, error = %e, "vehicle connection broken: reopening it");
                    drop(current);
                    if !conn.reopen(&cancel).await {
                        return;
                    }
                    failing_since = None;
                } else {
                    tokio::time::sleep(Duration::from_millis(5)).await;
                }
                continue;
            }
        };
        failing_since = None;
        if in_tx.send(item).await.is_err() {
            return;
        }
    }
}

/// The session's state between events: the link state it publishes, the commands and the
/// parameter write in flight, and the counters. Each event of the loop in [`run`] is one method.
struct Session {
    cfg: LinkConfig,
    conn: Conn,
    header: MavHeader,
    direct: Option<Arc<Direct>>,
    state_tx: watch::Sender<LinkState>,
    latency: Arc<crate::timing::Samples>,
    start: Instant,
    timing: CommandTiming,
    st: LinkState,
    /// The vehicle's last STATUSTEXT and when it came (it explains a refusal that follows).
    last_text: Option<(f64, String)>,
    /// STATUSTEXT log rate limit: window start, logged in it, suppressed in it.
    text_window: (f64, u32, u64),
    pending: HashMap<u32, (Pending, oneshot::Sender<CommandOutcome>)>,
    /// Per pending command: the vehicle's newest frame index when it was first sent (its ACK
    /// comes in a later frame; one in an earlier frame answers an earlier command).
    acks_after: HashMap<u32, u64>,
    /// One parameter write at a time.
    param: Option<ParamWrite>,
    stream_period_s: f64,
    last_arrival: Option<std::time::Instant>,
    own_sent: u64,
    /// `telemetry_hz`: the message of [`RATED_TELEMETRY`] being asked for, one a second until
    /// its ACK (an ACK does not say which message it answers); `None` once the vehicle accepted
    /// them all or refused one (asked again only after a lost link).
    rates_next: Option<usize>,
    /// That message was asked for and its ACK has not come: one ACK advances (a duplicated
    /// one does not skip the next message).
    rates_awaiting: bool,
    /// [`LinkHandle::note_step`]'s clock.
    loop_seen: Arc<std::sync::atomic::AtomicI64>,
    /// This stall's land command was sent.
    stall_landing: bool,
    /// The vehicle's last frames, to drop a duplicate.
    recent: Recent,
    /// The link was lost since the last setpoint given: the stream's timer repeats nothing.
    stream_suspended: bool,
    /// Our heartbeats sent (2 Hz; the timer's other work on every other one).
    heartbeats: u64,
    /// A take-off's refusal, held until the deadline for the vehicle's reports to say whether
    /// an earlier attempt (or a copy) took off.
    takeoff_doubt: Option<(f64, CommandOutcome, oneshot::Sender<CommandOutcome>)>,
}

/// A frame that comes again within this long (the same sequence number and message) is a
/// duplicate, s: a Wi-Fi's or a router's copy comes within milliseconds of the first; the same
/// frame from a vehicle that does not number its frames (its sequence number stays 0) comes a
/// message period later, and a 1 Hz heartbeat is not mistaken for its own copy.
pub const DUPLICATE_WINDOW_S: f64 = 0.5;

/// How long a take-off's refusal waits for the vehicle to report itself climbing, s.
const TAKEOFF_DOUBT_S: f64 = 2.0;

/// The vehicle's last frames: sequence number, message id, a fingerprint of the payload
/// (FNV-1a of its bytes), arrival. 32 of them: a copy delayed by a jittery Wi-Fi (up to 0.2 s)
/// arrives after tens of the vehicle's other frames.
struct Recent {
    frames: [(u8, u32, u64, f64); 32],
    next: usize,
}

impl Default for Recent {
    fn default() -> Self {
        Recent {
            frames: [(0, 0, 0, f64::NEG_INFINITY); 32],
            next: 0,
        }
    }
}

impl Recent {
    /// Whether this frame came already within [`DUPLICATE_WINDOW_S`]; remembers it if not.
    fn seen(&mut self, seq: u8, msg: &MavMessage, now: f64) -> bool {
        use mavlink::Message;
        let id = msg.message_id();
        let mut payload = [0u8; 255];
        let n = msg.ser(mavlink::MavlinkVersion::V2, &mut payload);
        let print = payload[..n.min(payload.len())]
            .iter()
            .fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
                (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
            });
        let dup = self.frames.iter().any(|&(s, i, p, t)| {
            s == seq && i == id && p == print && now - t <= DUPLICATE_WINDOW_S
        });
        if !dup {
            self.frames[self.next] = (seq, id, print, now);
            self.next = (self.next + 1) % self.frames.len();
        }
        dup
    }
}

#[allow(clippy::too_many_arguments)]
async fn run(
    cfg: LinkConfig,
    conn: Conn,
    direct: Option<Arc<Direct>>,
    mut requests: mpsc::Receiver<Request>,
    mut setpoint: watch::Receiver<Option<StreamSetpoint>>,
    state_tx: watch::Sender<LinkState>,
    (latency, loop_seen): (
        Arc<crate::timing::Samples>,
        Arc<std::sync::atomic::AtomicI64>,
    ),
    cancel: CancellationToken,
) {
    let mut inbound = Inbound::open(&conn, cancel.clone());
    let mut s = Session::new(cfg, conn, direct, state_tx, latency);
    s.loop_seen = loop_seen;
    // Our heartbeat twice a second (the rest of the timer's work once): ArduPilot's GCS
    // failsafe listens to the ground station's heartbeats only (GCS_MAVLINK::handle_heartbeat
    // → sysid_myggcs_seen; FS_GCS_TIMEOUT 5 s), and at 30 % loss five 1 Hz heartbeats in a row
    // are lost about once in 400 five-second windows, ten 2 Hz ones once in 170 000.
    let mut heartbeat = tokio::time::interval(Duration::from_millis(500));
    let mut stream = tokio::time::interval(Duration::from_secs_f64(s.stream_period_s));
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    let mut setpoint_open = true;
    loop {
        tokio::select! {
            _ = cancel.cancelled() => break,
            _ = heartbeat.tick() => s.on_heartbeat_timer().await,
            changed = setpoint.changed(), if setpoint_open => {
                if changed.is_err() {
                    setpoint_open = false; // the handle is gone: the timer still streams the last one
                    continue;
                }
                let current = *setpoint.borrow_and_update();
                if let Some(sp) = current {
                    s.on_new_setpoint(&sp).await;
                    stream.reset();
                }
            }
            _ = stream.tick() => {
                let current = *setpoint.borrow();
                s.on_stream_timer(current).await;
            }
            _ = tick.tick() => s.on_clock().await,
            r = requests.recv() => {
                let Some(r) = r else { break };
                s.on_request(r).await;
            }
            got = inbound.recv() => {
                let Some(got) = got else { break };
                for m in got.items() {
                    if let Some((h, msg)) = s.note_transport(m) {
                        s.on_message(h, msg).await;
                    }
                }
            }
        }
    }
    for (_, (_, reply)) in s.pending.drain() {
        let _ = reply.send(CommandOutcome::NoLink);
    }
    inbound.close().await;
}

/// The fuzzing campaign's MAVLink target ([`crate::fuzzing::mavlink_session`]): `datagrams`,
/// all from one address, through a UDP link's pinning and parser into a session (its default
/// configuration: no system pinned yet), the session's timer after every eighth. Its answers
/// (TIMESYNC, heartbeats) go to that address on 127.0.0.1, where nothing listens.
#[doc(hidden)]
pub fn fuzz_datagrams(datagrams: &[&[u8]]) {
    let Ok(rt) = tokio::runtime::Builder::new_current_thread()
        .enable_time()
        .build()
    else {
        return;
    };
    let Some(Ok(udp)) = super::udp::Udp::open("udpin:127.0.0.1:0", None) else {
        return;
    };
    let udp = Arc::new(udp);
    let from: std::net::SocketAddr = ([127, 0, 0, 1], 9).into();
    let (state_tx, _state) = watch::channel(LinkState::default());
    let latency = Arc::new(crate::timing::Samples::new(16));
    let conn = Conn::Udp(udp.clone());
    let mut s = Session::new(LinkConfig::default(), conn, None, state_tx, latency);
    rt.block_on(async {
        for (i, d) in datagrams.iter().enumerate() {
            let got = udp.parse_at(d, from, std::time::Instant::now());
            for m in Arrived::Datagram(got).items() {
                if let Some((h, msg)) = s.note_transport(m) {
                    s.on_message(h, msg).await;
                }
            }
            if i % 8 == 7 {
                s.on_clock().await;
            }
        }
        s.on_clock().await;
    });
}

impl Session {
    fn new(
        cfg: LinkConfig,
        conn: Conn,
        direct: Option<Arc<Direct>>,
        state_tx: watch::Sender<LinkState>,
        latency: Arc<crate::timing::Samples>,
    ) -> Session {
        let header = MavHeader {
            system_id: u32::from(cfg.system_id),
            component_id: cfg.component_id,
            sequence: 0,
        };
        let timing = CommandTiming {
            max_attempts: cfg.command_attempts.max(1),
            ..CommandTiming::default()
        };
        let st = LinkState {
            local_addr: match &conn {
                Conn::Udp(u) => u.local_addr().ok(),
                Conn::Crate(_) => None,
            },
            peer_addr: match &conn {
                Conn::Udp(u) => u.peer(),
                Conn::Crate(_) => None,
            },
            ..LinkState::default()
        };
        let stream_period_s = 1.0 / cfg.setpoint_hz.clamp(1.0, 100.0);
        Session {
            cfg,
            conn,
            header,
            direct,
            state_tx,
            latency,
            start: Instant::now(),
            timing,
            st,
            last_text: None,
            recent: Recent::default(),
            stream_suspended: false,
            heartbeats: 0,
            takeoff_doubt: None,
            text_window: (f64::NEG_INFINITY, 0, 0),
            pending: HashMap::new(),
            acks_after: HashMap::new(),
            param: None,
            stream_period_s,
            last_arrival: None,
            own_sent: 0,
            rates_next: Some(0),
            rates_awaiting: false,
            loop_seen: Arc::default(),
            stall_landing: false,
        }
    }

    fn now_s(&self) -> f64 {
        self.start.elapsed().as_secs_f64()
    }

    async fn send(&self, m: &MavMessage) -> bool {
        self.conn.send(&self.header, m).await
    }

    /// The vehicle while its link is up.
    fn connected_target(&self) -> Option<Target> {
        self.st.target.filter(|_| self.st.connected)
    }

    /// Once a second: our heartbeat, our TIMESYNC question, and ArduPilot's origin until it is
    /// confirmed.
    async fn on_heartbeat_timer(&mut self) {
        let _ = self.send(&codec::gcs_heartbeat()).await;
        self.heartbeats = self.heartbeats.wrapping_add(1);
        if self.heartbeats.is_multiple_of(2) {
            return;
        }
        if let Some(t) = self.connected_target() {
            // Our own question: the vehicle's offset and the round trip, for the operator (only
            // an answer echoing one of these is taken).
            let ts1 = super::timesync::now_ns().max(1);
            self.st.clock.asking(ts1);
            let _ = self.send(&codec::timesync(&t, 0, ts1)).await;
        }
        // ArduPilot ignores an origin it already has and says nothing when it takes one but does
        // not answer (a lost datagram): send it again, and ask for it back, until the vehicle
        // reports it (PROTOCOLS.md D7; GCS_MAVLINK::set_ekf_origin answers with
        // GPS_GLOBAL_ORIGIN).
        if let Some(t) = self
            .connected_target()
            .filter(|t| t.flavour == Flavour::Ardupilot && !self.st.origin_confirmed)
        {
            let (lat, lon, alt) = self.cfg.origin;
            let _ = self.send(&codec::set_gps_origin(&t, lat, lon, alt)).await;
            let _ = self.send(&codec::request_message(&t, 49)).await;
        }
        // The telemetry rate asked for, a message at a time until the vehicle acknowledges it
        // (a lost command or ACK is simply asked again next second).
        if let (Some(t), Some(hz), Some(&id)) = (
            self.connected_target(),
            self.cfg.telemetry_hz,
            self.rates_next.and_then(|i| RATED_TELEMETRY.get(i)),
        ) {
            self.rates_awaiting = self.send(&codec::set_message_interval(&t, id, hz)).await;
        }
    }

    /// A new setpoint from the loop: sent now (unless the loop's thread wrote it already).
    async fn on_new_setpoint(&mut self, sp: &StreamSetpoint) {
        self.stream_suspended = false;
        if sp.sent {
            // Written by the caller's thread already: the stream's rate is kept from here.
            return;
        }
        if send_setpoint(
            &self.conn,
            &self.header,
            &self.cfg,
            &self.st,
            sp,
            self.now_s(),
        )
        .await
        {
            self.own_sent += 1;
            // Only the first setpoint from a mocap sample counts for the latency.
            if let Some(a) = sp.mocap_arrival.filter(|a| self.last_arrival != Some(*a)) {
                self.latency.record(a.elapsed().as_secs_f64());
                self.last_arrival = Some(a);
            }
        }
    }

    /// The setpoint stream's timer: the last setpoint again, unless the loop's thread is writing
    /// them itself while its updates keep coming.
    async fn on_stream_timer(&mut self, current: Option<StreamSetpoint>) {
        let direct_recent = self.direct.as_ref().is_some_and(|d| {
            let last = d.last_send_ns.load(std::sync::atomic::Ordering::Relaxed);
            last > 0 && (super::timesync::now_ns() - last) as f64 * 1e-9 < self.stream_period_s
        });
        // The loop stalled: the vehicle is held, not flown on its last velocity.
        let current = match current {
            Some(_) if self.st.loop_stalled => Some(StreamSetpoint {
                vel_ned: Vec3::zeros(),
                yaw_rate: 0.0,
                mocap_arrival: None,
                sent: false,
            }),
            c => c,
        };
        if self.stream_suspended {
            return;
        }
        if let Some(sp) = current.filter(|sp| !(sp.sent && direct_recent)) {
            if send_setpoint(
                &self.conn,
                &self.header,
                &self.cfg,
                &self.st,
                &sp,
                self.now_s(),
            )
            .await
            {
                self.own_sent += 1;
            }
        }
    }

    /// The watchdog on the control loop: a vehicle it has not stepped for [`LOOP_STALL_S`] is
    /// held at zero velocity; after [`LOOP_STALL_LAND_S`], armed, commanded to land (once).
    async fn check_loop(&mut self) {
        let seen = self.loop_seen.load(std::sync::atomic::Ordering::Relaxed);
        if seen == 0 {
            return; // not stepped yet: the loop is starting, or there is none (a bare link)
        }
        let age_s = (super::timesync::now_ns() - seen) as f64 * 1e-9;
        if age_s < LOOP_STALL_S {
            if self.st.loop_stalled {
                tracing::warn!(address = %self.cfg.address, "the control loop steps the vehicle again");
                self.st.loop_stalled = false;
                self.stall_landing = false;
            }
            return;
        }
        if !self.st.loop_stalled {
            self.st.loop_stalled = true;
            self.st.loop_stalls += 1;
            tracing::error!(address = %self.cfg.address, stalled_s = age_s, "the control loop has stopped stepping the vehicle: holding it at zero velocity");
        }
        let linked = self.connected_target().is_some();
        if age_s >= LOOP_STALL_LAND_S && !self.stall_landing && self.st.telemetry.armed && linked {
            self.stall_landing = true;
            tracing::error!(address = %self.cfg.address, stalled_s = age_s, "the control loop is still stalled: landing the vehicle");
            let (tx, _) = oneshot::channel();
            self.on_request(Request::Command(VehicleCommand::Land, tx))
                .await;
        }
    }

    /// Every 50 ms: the link's health, the parameter write's and the commands' clocks, and the
    /// published state.
    async fn on_clock(&mut self) {
        let now = self.now_s();
        self.check_link(now);
        self.check_loop().await;
        self.param_clock(now).await;
        self.command_clock(now).await;
        self.check_takeoff_doubt(now);
        if let Some(d) = &self.direct {
            if let Some(mut t) = d.target.lock() {
                *t = self.connected_target();
            }
        }
        self.st.setpoints_sent = self.own_sent
            + self
                .direct
                .as_ref()
                .map_or(0, |d| d.sent.load(std::sync::atomic::Ordering::Relaxed));
        if let Conn::Udp(u) = &self.conn {
            self.st.radio = u.budget.as_ref().map(|b| {
                let [_, poses, setpoints, other] = b.held();
                RadioState {
                    bytes_per_s: b.bytes_per_s,
                    held_setpoints: setpoints,
                    held_poses: poses,
                    held_other: other,
                }
            });
        }
        self.state_tx.send_replace(self.st.clone());
    }

    /// Connected while the vehicle's heartbeat is younger than the timeout; a lost link is
    /// counted and logged.
    fn check_link(&mut self, now: f64) {
        let st = &mut self.st;
        let was = st.connected;
        st.heartbeat_age_s = st.telemetry.heartbeat_s.map(|t| now - t);
        st.rx_age_s = st.telemetry.rx_s.map(|t| now - t);
        // Any message of the vehicle (authenticated: its pinned address, system and component)
        // is a sign of life, not its 1 Hz heartbeat alone: at 30 % loss three heartbeats in a
        // row are lost every half minute, every one of its 50 messages a second almost never.
        st.connected = st.target.is_some() && st.telemetry.rx_age(now) <= self.cfg.link_timeout_s;
        if let Conn::Udp(u) = &self.conn {
            // Only a link declared lost may follow its vehicle to a new address.
            u.set_lost(st.target.is_some() && !st.connected);
        }
        if was && !st.connected {
            st.outages += 1;
            st.origin_confirmed = false; // it may come back rebooted, without one
            st.clock = super::timesync::ClockEstimate::default(); // and with its clock from 0
            self.rates_next = Some(0); // and with its default rates
            self.rates_awaiting = false;
            // Nothing streams again on the link's return until a new setpoint is given (the
            // supervisor decides then): the last velocity is seconds old.
            self.stream_suspended = true;
            tracing::warn!(address = %self.cfg.address, timeout_s = self.cfg.link_timeout_s, "vehicle link lost: no message from the vehicle");
        }
    }

    /// The parameter write: sent again every 0.5 s until confirmed or out of attempts.
    async fn param_clock(&mut self, now: f64) {
        let Some(w) = self.param.as_mut() else {
            return;
        };
        if now - w.last < 0.5 {
            return;
        }
        if w.attempts >= self.timing.max_attempts {
            if let Some(w) = self.param.take() {
                let outcome = w.outcome();
                tracing::warn!(
                    param = w.name,
                    attempts = w.attempts,
                    ?outcome,
                    "parameter write not confirmed"
                );
                let _ = w.reply.send(outcome);
            }
        } else if let Some(t) = self.st.target {
            let (name, value) = (w.name, w.value);
            w.attempts += 1;
            w.last = now;
            let _ = self.send(&codec::param_set(&t, name, value)).await;
        }
    }

    /// The command protocol's clock: retries, and the commands that ran out of them.
    async fn command_clock(&mut self, now: f64) {
        let mut done = Vec::new();
        let mut resend = Vec::new();
        for (id, (p, _)) in self.pending.iter_mut() {
            match p.poll(&self.timing, now) {
                Step::Wait => {}
                Step::Send { confirmation } => resend.push((p.cmd, p.params, confirmation)),
                Step::Done(outcome) => done.push((*id, outcome)),
            }
        }
        if let Some(t) = self.st.target {
            for (cmd, params, confirmation) in resend {
                let _ = self
                    .send(&codec::command_long(&t, cmd, params, confirmation))
                    .await;
            }
        }
        for (id, outcome) in done {
            if let Some((p, reply)) = self.pending.remove(&id) {
                tracing::warn!(command = ?p.cmd, ?outcome, "vehicle command failed");
                let _ = reply.send(outcome);
            }
        }
    }

    /// A request from the supervisor: a command, a parameter write or a pose to forward.
    async fn on_request(&mut self, r: Request) {
        match r {
            Request::Command(cmd, reply) => {
                let Some(t) = self.connected_target() else {
                    let _ = reply.send(CommandOutcome::NoLink);
                    return;
                };
                let (mav_cmd, params) = cmd.encode(t.flavour);
                let id = mav_cmd as u32;
                if let Some((_, old)) = self.pending.remove(&id) {
                    // One command of a kind in flight: the newer one replaces it.
                    let _ = old.send(CommandOutcome::TimedOut { attempts: 0 });
                }
                let _ = self
                    .send(&codec::command_long(&t, mav_cmd, params, 0))
                    .await;
                let now = self.now_s();
                self.acks_after.insert(id, self.st.telemetry.newest_index);
                self.pending
                    .insert(id, (Pending::new(mav_cmd, params, now), reply));
            }
            Request::SetParam(name, value, reply) => {
                let Some(t) = self.connected_target() else {
                    let _ = reply.send(CommandOutcome::NoLink);
                    return;
                };
                if let Some(old) = self.param.take() {
                    let _ = old.reply.send(CommandOutcome::TimedOut { attempts: 0 });
                }
                let _ = self.send(&codec::param_set(&t, name, value)).await;
                self.param = Some(ParamWrite {
                    name,
                    value,
                    attempts: 1,
                    last: self.now_s(),
                    seen: None,
                    reply,
                });
            }
            Request::Pose(pose) => {
                if let Some(t) = self.st.target {
                    let v1 = matches!(&self.conn, Conn::Udp(u) if u.speaks_v1());
                    let _ = self.send(&pose.message(t.flavour, v1)).await;
                }
            }
        }
    }

    /// What the transport reports beside messages — undecodable frames, garbage, rejected
    /// senders, the pinned address — counted and logged (rate-limited); a message is handed on.
    fn note_transport(&mut self, m: Incoming) -> Option<(MavHeader, MavMessage)> {
        let st = &mut self.st;
        match m {
            Incoming::Undecodable => {
                st.decode_errors += 1;
                if st.decode_errors.is_power_of_two() {
                    tracing::warn!(
                        count = st.decode_errors,
                        "undecodable MAVLink frame ignored"
                    );
                }
            }
            Incoming::Garbage(n) => {
                let before = st.garbage_bytes;
                st.garbage_bytes += n as u64;
                // Logged when the total crosses a power of two: noise cannot flood the log.
                if before.leading_zeros() != st.garbage_bytes.leading_zeros() {
                    tracing::warn!(
                        bytes = n,
                        total = st.garbage_bytes,
                        "bytes that are not MAVLink (or fail their CRC or signature) ignored"
                    );
                }
            }
            Incoming::Rejected { spoofed, foreign } => {
                st.foreign_messages += foreign as u64;
                let before = st.spoofed_messages;
                st.spoofed_messages += spoofed as u64;
                if spoofed > 0 && before.leading_zeros() != st.spoofed_messages.leading_zeros() {
                    tracing::warn!(total = st.spoofed_messages, vehicle = ?st.peer_addr, "MAVLink claiming the vehicle's system id from another address ignored (spoofed, or a second vehicle with the same id)");
                }
                if foreign > 0 && st.foreign_messages.is_power_of_two() {
                    tracing::warn!(
                        count = st.foreign_messages,
                        "ignoring MAVLink from an address that is not the vehicle's"
                    );
                }
            }
            Incoming::Pinned(a) => {
                tracing::info!(address = %a, "vehicle pinned: replies go to this address only");
                st.peer_addr = Some(a);
            }
            Incoming::Message(h, m) => return Some((h, *m)),
        }
        None
    }

    /// The first vehicle heartbeat (of the configured system, if one is) chooses the vehicle.
    async fn choose_vehicle(&mut self, sys: u32, component_id: u8, msg: &MavMessage) {
        let MavMessage::HEARTBEAT(hb) = msg else {
            return;
        };
        let is_vehicle = codec::is_vehicle_heartbeat(msg);
        let wanted = self.cfg.target_system.is_none_or(|t| u32::from(t) == sys);
        if !(is_vehicle && wanted && sys <= 255) {
            return;
        }
        let flavour = self
            .cfg
            .flavour
            .or_else(|| Flavour::from_autopilot(hb.autopilot as u8))
            .unwrap_or(Flavour::Px4);
        let t = Target {
            system_id: sys as u8,
            component_id,
            flavour,
        };
        tracing::info!(system_id = sys, flavour = flavour.name(), address = %self.cfg.address, "vehicle detected");
        self.st.target = Some(t);
        self.st.telemetry.system_id = sys as u8;
        if flavour == Flavour::Ardupilot {
            // Without GPS, ArduPilot's EKF needs an origin before it estimates a position from
            // mocap (PROTOCOLS.md D7).
            let (lat, lon, alt) = self.cfg.origin;
            let _ = self.send(&codec::set_gps_origin(&t, lat, lon, alt)).await;
        }
    }

    /// A message from the link: only the vehicle's own are taken, into its telemetry and the
    /// protocols waiting on it.
    async fn on_message(&mut self, h: MavHeader, msg: MavMessage) {
        let now = self.now_s();
        let sys = h.system_id;
        if self.st.target.is_none() {
            self.choose_vehicle(sys, h.component_id, &msg).await;
        }
        // Before a vehicle is chosen, only a configured target makes others "foreign".
        let Some(t) = self.st.target else {
            if self
                .cfg
                .target_system
                .is_some_and(|want| u32::from(want) != sys)
            {
                self.st.foreign_messages += 1;
            }
            return;
        };
        if sys != u32::from(t.system_id) {
            self.st.foreign_messages += 1;
            if sys == u32::from(self.cfg.system_id)
                && h.component_id == self.cfg.component_id
                && matches!(msg, MavMessage::HEARTBEAT(_))
            {
                self.on_station_with_our_ids();
            }
            // Logged once per power of two, so a chatty neighbour cannot flood the log.
            if self.st.foreign_messages.is_power_of_two() {
                tracing::warn!(
                    from_system = sys,
                    vehicle = t.system_id,
                    count = self.st.foreign_messages,
                    "ignoring MAVLink from an unexpected system"
                );
            }
            return;
        }
        if h.component_id != t.component_id {
            // The drone's other components share its system id: a companion computer (MAVROS,
            // a router's own heartbeat), a camera, a gimbal, forwarded by the autopilot. Their
            // heartbeats say "disarmed" and another mode, their sequence numbers are their own,
            // and they keep beating while the autopilot reboots: none of it is the vehicle's.
            self.st.other_components += 1;
            if self.st.other_components.is_power_of_two() {
                tracing::info!(
                    system_id = sys,
                    component_id = h.component_id,
                    autopilot = t.component_id,
                    count = self.st.other_components,
                    "ignoring the vehicle's other components (only its autopilot's messages are taken)"
                );
            }
            return;
        }
        if self.duplicate(sys, h.sequence, &msg, now) {
            return;
        }
        self.st.telemetry.apply(h.sequence, &msg, now);
        if let Some(f) = self.cfg.flavour {
            self.st.telemetry.flavour = Some(f);
        }
        if !self.addressed_to_us(&msg) {
            self.st.for_other_stations += 1;
            if self.st.for_other_stations.is_power_of_two() {
                tracing::info!(
                    system_id = sys,
                    count = self.st.for_other_stations,
                    "the vehicle answers another ground station too (its acks and TIMESYNCs for it are set aside)"
                );
            }
            return;
        }
        match &msg {
            MavMessage::COMMAND_ACK(ack) => self.on_ack(ack, now),
            MavMessage::PARAM_VALUE(pv) => self.on_param_value(pv),
            MavMessage::TIMESYNC(ts) => self.on_timesync(&t, ts).await,
            MavMessage::GPS_GLOBAL_ORIGIN(_) | MavMessage::HOME_POSITION(_)
                if !self.st.origin_confirmed =>
            {
                self.st.origin_confirmed = true;
                tracing::info!(system_id = sys, "the vehicle confirmed its EKF origin");
            }
            MavMessage::STATUSTEXT(_) => self.on_statustext(sys, now),
            MavMessage::HEARTBEAT(_) => {
                let was = self.st.connected;
                self.st.connected = true;
                if !was {
                    if self.st.outages > 0 {
                        tracing::info!(system_id = sys, "vehicle link back");
                    }
                    self.state_tx.send_replace(self.st.clone());
                }
            }
            _ => {}
        }
    }

    /// A duplicate of a frame of the vehicle (a Wi-Fi's retry, a router's second path):
    /// counted, logged at 1, 2, 4, …, and dropped: its ACK must not end a command twice, nor its
    /// heartbeat bring back a mode the vehicle has left.
    fn duplicate(&mut self, sys: u32, seq: u8, msg: &MavMessage, now: f64) -> bool {
        if !self.recent.seen(seq, msg, now) {
            return false;
        }
        self.st.duplicate_messages += 1;
        if self.st.duplicate_messages.is_power_of_two() {
            tracing::info!(
                system_id = sys,
                count = self.st.duplicate_messages,
                "ignoring duplicated MAVLink from the vehicle (the same frame again)"
            );
        }
        true
    }

    /// Another ground station's heartbeat with our own system and component ids (both
    /// QGroundControl's and fieldpilot's defaults are 255/190) reaches the link, as behind a
    /// router: the vehicle's answers to it cannot be told from its answers to us. Counted, and
    /// logged at 1, 2, 4, … with what to do.
    fn on_station_with_our_ids(&mut self) {
        self.st.same_id_stations += 1;
        if self.st.same_id_stations.is_power_of_two() {
            tracing::warn!(
                system_id = self.cfg.system_id,
                component_id = self.cfg.component_id,
                count = self.st.same_id_stations,
                "another ground station uses fieldpilot's own MAVLink ids: the vehicle's answers to it look like answers to us; give one of them another system id ([vehicles.link] system_id)"
            );
        }
    }

    /// Whether an answer of the vehicle is for us: a COMMAND_ACK or TIMESYNC addressed to our
    /// system and component, or to everyone (0: MAVLink 1 has no target fields, TIMESYNC v1
    /// none either). PX4 addresses its acks to the command's sender
    /// (`MavlinkReceiver::acknowledge`, `answer_command`: `target_system = source_system`) and
    /// its TIMESYNC answers to the asker (`mavlink_timesync.cpp`), ArduPilot its acks too
    /// (`GCS_MAVLINK::handle_command_long`: `msg.sysid, msg.compid`); the TIMESYNC protocol v2
    /// says to ignore answers addressed elsewhere, and a question addressed elsewhere is not
    /// ours to answer. Other messages are the vehicle's reports to everyone.
    fn addressed_to_us(&self, msg: &MavMessage) -> bool {
        let (system, component) = match msg {
            MavMessage::COMMAND_ACK(a) => (a.target_system, a.target_component),
            MavMessage::TIMESYNC(t) => (t.target_system, t.target_component),
            _ => return true,
        };
        (system == 0 || system == self.cfg.system_id)
            && (component == 0 || component == self.cfg.component_id)
    }

    /// A COMMAND_ACK ends (or advances) the command it answers.
    fn on_ack(&mut self, ack: &mavlink::dialects::common::COMMAND_ACK_DATA, now: f64) {
        use mavlink::dialects::common::{MavCmd, MavResult};
        if ack.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL {
            // Ours, from the heartbeat timer (no one waits for them).
            if let (Some(i), true) = (self.rates_next, std::mem::take(&mut self.rates_awaiting)) {
                if ack.result == MavResult::MAV_RESULT_ACCEPTED {
                    let next = i + 1;
                    self.rates_next = (next < RATED_TELEMETRY.len()).then_some(next);
                    if self.rates_next.is_none() {
                        tracing::info!(address = %self.cfg.address, hz = ?self.cfg.telemetry_hz, "the vehicle sends its position and attitude at the rate asked for");
                    }
                } else if matches!(
                    ack.result,
                    MavResult::MAV_RESULT_TEMPORARILY_REJECTED | MavResult::MAV_RESULT_IN_PROGRESS
                ) {
                    // Not now: the next round asks again.
                } else {
                    self.rates_next = None;
                    tracing::warn!(address = %self.cfg.address, result = ?ack.result, "the vehicle refused the telemetry rate asked for (telemetry_hz): it keeps its own");
                }
            }
            return;
        }
        let id = ack.command as u32;
        let Some((p, _)) = self.pending.get_mut(&id) else {
            return;
        };
        let t = &self.st.telemetry;
        if t.frame_index < t.newest_index
            && self
                .acks_after
                .get(&id)
                .is_some_and(|&sent| t.frame_index <= sent)
        {
            // Sent by the vehicle before our command could reach it: a late copy of the ACK
            // of an earlier command of the same kind (a reordering Wi-Fi), not this one's.
            self.st.stale_acks += 1;
            tracing::info!(command = ?ack.command, count = self.st.stale_acks, "ignoring a stale COMMAND_ACK (sent before the command it would answer)");
            return;
        }
        // The vehicle explains a refusal in a STATUSTEXT sent just before it.
        let reason = self
            .last_text
            .as_ref()
            .filter(|(t, _)| now - t <= 1.0)
            .map(|(_, text)| text.clone());
        let takeoff = p.cmd == MavCmd::MAV_CMD_NAV_TAKEOFF;
        if let Step::Done(outcome) = p.on_ack(ack.result, reason, now) {
            let Some((_, reply)) = self.pending.remove(&id) else {
                return;
            };
            let refused = matches!(
                ack.result,
                MavResult::MAV_RESULT_DENIED | MavResult::MAV_RESULT_FAILED
            );
            if refused && takeoff {
                // A take-off refused: maybe because an earlier attempt, or a copy of this one
                // (a Wi-Fi duplicates datagrams; autopilots run each COMMAND_LONG they get),
                // took off and its ACK was lost (ArduCopter's Mode::do_user_takeoff refuses one
                // once airborne, "can't takeoff again"). The vehicle's own reports decide.
                tracing::info!(?outcome, "a take-off was refused: is the vehicle climbing (an earlier attempt or a copy taken, its ACK lost)?");
                if let Some((_, earlier, waiting)) =
                    self.takeoff_doubt
                        .replace((now + TAKEOFF_DOUBT_S, outcome, reply))
                {
                    let _ = waiting.send(earlier); // a newer take-off's refusal replaces it
                }
                return;
            }
            if outcome != CommandOutcome::Accepted {
                tracing::warn!(command = ?ack.command, ?outcome, "vehicle refused a command");
            }
            let _ = reply.send(outcome);
        }
    }

    /// A take-off's refusal held back ([`Session::on_ack`]): accepted once the vehicle
    /// reports itself in the air or climbing, the refusal after [`TAKEOFF_DOUBT_S`].
    fn check_takeoff_doubt(&mut self, now: f64) {
        let Some((until, _, _)) = &self.takeoff_doubt else {
            return;
        };
        let t = &self.st.telemetry;
        let airborne = matches!(t.landed, codec::Landed::InAir | codec::Landed::TakingOff)
            || t.vel_ned.is_some_and(|v| v.z < -0.1);
        if !airborne && now < *until {
            return;
        }
        if let Some((_, outcome, reply)) = self.takeoff_doubt.take() {
            let outcome = if airborne {
                tracing::info!(
                    "the vehicle is climbing: an earlier take-off attempt was taken (its ACK lost)"
                );
                CommandOutcome::Accepted
            } else {
                tracing::warn!(?outcome, "vehicle refused a command (take-off)");
                outcome
            };
            let _ = reply.send(outcome);
        }
    }

    /// A PARAM_VALUE of the parameter being written confirms (or refuses) the write.
    fn on_param_value(&mut self, pv: &mavlink::dialects::common::PARAM_VALUE_DATA) {
        let id = pv
            .param_id
            .to_str()
            .unwrap_or("")
            .trim_end_matches('\0')
            .to_string();
        let Some(w) = self.param.as_mut().filter(|w| w.name == id) else {
            return;
        };
        let close = (pv.param_value - w.value).abs() <= 1e-4 * w.value.abs().max(1.0);
        if !close {
            // Not (yet) ours: kept as the answer should the attempts run out (see `seen`).
            w.seen = Some(pv.param_value);
            return;
        }
        if let Some(w) = self.param.take() {
            let _ = w.reply.send(CommandOutcome::Accepted);
        }
    }

    /// TIMESYNC: the vehicle's question is answered at once (its round-trip limit is 10 ms);
    /// the answer to ours updates the clock offset.
    async fn on_timesync(&mut self, t: &Target, ts: &mavlink::dialects::common::TIMESYNC_DATA) {
        let now_ns = super::timesync::now_ns();
        if ts.tc1 == 0 {
            let (tc1, ts1) = super::timesync::answer(ts.ts1, now_ns);
            let _ = self.send(&codec::timesync(t, tc1, ts1)).await;
            self.st.timesync_answers += 1;
        } else {
            self.st.clock.on_answer(ts.tc1, ts.ts1, now_ns);
        }
    }

    /// The vehicle's text: kept (it explains a refusal), logged at most 10 a second (a chatty or
    /// hostile vehicle cannot flood the log); the rest are counted and summed up.
    fn on_statustext(&mut self, sys: u32, now: f64) {
        self.last_text = self.st.telemetry.last_statustext.clone().map(|t| (now, t));
        let Some((_, text)) = &self.last_text else {
            return;
        };
        let w = &mut self.text_window;
        if now - w.0 >= 1.0 {
            if w.2 > 0 {
                tracing::warn!(
                    system_id = sys,
                    suppressed = w.2,
                    "vehicle messages not logged (more than 10 a second)"
                );
            }
            *w = (now, 0, 0);
        }
        if w.1 < 10 {
            w.1 += 1;
            tracing::info!(system_id = sys, "vehicle says: {text}");
        } else {
            w.2 += 1;
        }
    }
}
