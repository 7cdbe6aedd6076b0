//! `fieldpilot run`'s configuration: the TOML file's tables (`[api]`, `[[vehicles]]`, `[mock]`,
//! `[mocap]`, `[geofence]`, `[waypoints]`) as validated types. Every error names its key.

use super::{parse_toml, ConfigError};
use crate::control::limits::Fence;
use crate::control::{check_nonneg, ControllerKind, Gains, Limits, ParamError, SafeParams};
use crate::geometry::Vec3;
use crate::link::flavour::Flavour;
use crate::link::session::LinkConfig;
use crate::mocap::MocapConfig;
use crate::mock::vehicle::PositionSource;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;

/// `[api]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApiConfig {
    pub listen: SocketAddr,
    /// Bearer token for mutating endpoints (or `FIELDPILOT_API_TOKEN`).
    pub token: Option<String>,
    /// DNS names this daemon is reached by, besides IP addresses and `localhost` (requests with
    /// another `Host` are refused: DNS rebinding).
    pub allowed_hosts: Vec<String>,
    /// Web origins besides the daemon's own page allowed to call the API
    /// (`"http://dashboard.lab:3000"`); they get CORS headers.
    pub allowed_origins: Vec<String>,
    /// Open HTTP connections at most; one more is answered 503.
    pub max_connections: usize,
    /// `/api/v1/events` streams at most; one more is answered 503.
    pub max_event_streams: usize,
}

impl Default for ApiConfig {
    fn default() -> Self {
        ApiConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            token: None,
            allowed_hosts: Vec::new(),
            allowed_origins: Vec::new(),
            max_connections: 64,
            max_event_streams: 32,
        }
    }
}

impl ApiConfig {
    /// The token in force: `token` from the file, else `FIELDPILOT_API_TOKEN`. An empty one is an
    /// error (it would "protect" the API with the empty string).
    pub fn resolve_token(&self) -> Result<Option<String>, ParamError> {
        if let Some(t) = &self.token {
            if t.trim().is_empty() {
                return Err(ParamError::new(
                    "api.token",
                    "is empty: set a real token or remove the key",
                ));
            }
            return Ok(Some(t.clone()));
        }
        match std::env::var("FIELDPILOT_API_TOKEN") {
            Ok(t) if t.trim().is_empty() => Err(ParamError::new(
                "api.token",
                "FIELDPILOT_API_TOKEN is set but empty: set a real token or unset it",
            )),
            Ok(t) => Ok(Some(t)),
            Err(_) => Ok(None),
        }
    }

    fn validate(&self) -> Result<(), ParamError> {
        for h in &self.allowed_hosts {
            check_host_entry(h).map_err(|e| ParamError::new("api.allowed_hosts", e))?;
        }
        for o in &self.allowed_origins {
            check_origin_entry(o).map_err(|e| ParamError::new("api.allowed_origins", e))?;
        }
        if !(1..=100_000).contains(&self.max_connections) {
            return Err(ParamError::new("api.max_connections", "1 to 100000"));
        }
        if !(1..=10_000).contains(&self.max_event_streams) {
            return Err(ParamError::new("api.max_event_streams", "1 to 10000"));
        }
        let token = self.resolve_token()?;
        if !self.listen.ip().to_canonical().is_loopback() && token.is_none() {
            return Err(ParamError::new(
                "api.listen",
                "refusing to listen on a non-loopback address without an API token",
            ));
        }
        Ok(())
    }
}

/// One vehicle (`[[vehicles]]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleEntry {
    pub name: String,
    /// Its mocap body (default: its name).
    #[serde(default)]
    pub body: Option<String>,
    #[serde(default)]
    pub link: LinkConfig,
    #[serde(default = "default_flavour")]
    pub flavour: Flavour,
    #[serde(default = "default_controller")]
    pub controller: ControllerKind,
    #[serde(default = "quad_gains")]
    pub gains: Gains,
    #[serde(default = "quad_safe")]
    pub safe: SafeParams,
    #[serde(default = "lab_limits")]
    pub limits: Limits,
    /// Radius other vehicles keep from this one, m.
    #[serde(default = "default_radius")]
    pub radius_m: f64,
}

fn default_flavour() -> Flavour {
    Flavour::Px4
}
fn default_controller() -> ControllerKind {
    ControllerKind::EpfcSafe
}
/// The gains that fly a vehicle with its own velocity loop (config/safe-quadrotor.toml).
fn quad_gains() -> Gains {
    Gains {
        lambda1: 1.2,
        eta3: 0.3,
        ..Gains::default()
    }
}
fn quad_safe() -> SafeParams {
    SafeParams {
        lag_s: 0.4,
        damping_ratio: Some(0.8),
        r_safe: 0.4,
        ..SafeParams::default()
    }
}
fn lab_limits() -> Limits {
    Limits {
        max_speed_xy: 1.5,
        max_speed_z: 1.0,
        ..Limits::default()
    }
}
fn default_radius() -> f64 {
    0.2
}

/// The mock wand's path.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WandPath {
    Rectangle,
    Irregular,
}

/// `[mock]`: the in-process mock lab.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MockConfig {
    pub enabled: bool,
    pub flavour: Flavour,
    /// The wand's speed on its 3 m × 2 m rectangle, m/s (0 = still at the rectangle's first
    /// corner, (1.5, −1.0, −1.0)).
    pub wand_speed: f64,
    /// The wand's path: `rectangle` (3 m × 2 m at 1 m height) or `irregular` (a smooth, bounded
    /// sum of sinusoids within about ±2 m × ±1.6 m at 1 m height; `wand_speed` > 0 moves it).
    pub wand_path: WandPath,
    /// The mock vehicles' position estimate: `external` (the mocap the daemon forwards, like a
    /// real lab: without it they hold, then land) or `simulated` (their own, so they keep
    /// flying through a link outage).
    pub position_source: PositionSource,
    /// A static obstacle: centre (NED, m) and radius (m).
    pub obstacle: Option<([f64; 3], f64)>,
    /// `[mock.plant]`: what the mock vehicles fly, one of the simulator's plants with its
    /// parameters (`kind`, `[mock.plant.lag]` …, as `fieldpilot sim`'s `[plant]`); the
    /// quadrotor by default.
    pub plant: crate::sim::plant::PlantParams,
}

impl Default for MockConfig {
    fn default() -> Self {
        MockConfig {
            enabled: false,
            flavour: Flavour::Px4,
            wand_speed: 0.3,
            wand_path: WandPath::Rectangle,
            position_source: PositionSource::External,
            obstacle: Some(([-1.5, 1.5, -1.0], 0.15)),
            plant: crate::mock::vehicle::VehicleConfig::new(Flavour::Px4).plant,
        }
    }
}

crate::api_type! {
    /// `[waypoints]`: the lab's waypoint list, offered by the web page's Track button (and
    /// usable as `{"target": {"waypoints": …}}` through the API).
    #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct WaypointPlan {
        /// NED, m.
        pub points: Vec<[f64; 3]>,
        /// Wait at each waypoint, s.
        #[serde(default)]
        pub dwell_s: f64,
        /// Start again at the first after the last.
        #[serde(default, rename = "loop")]
        pub looping: bool,
    }
}

/// Above this many vehicles, `config check` warns that recording everything costs the loop
/// (measured at 500 on the 2-core CI machine: docs/performance.md).
pub const RECORD_WHOLE_FLEET: usize = 100;

/// `rate_hz` by default: every frame of a 100, 120 or 240 Hz rig is stepped.
pub const DEFAULT_RATE_HZ: f64 = 250.0;

/// The daemon's whole configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DaemonConfig {
    pub api: ApiConfig,
    /// The most control steps a second, Hz (10–500; default 250): the loop steps on every mocap
    /// frame up to this rate, and decimates a faster rig evenly to it. Lower it below the rig's
    /// rate only to save CPU: a pose change in a skipped frame waits for the next stepped one.
    pub rate_hz: f64,
    /// No longer used (0–2000 still accepted so older files load): the loop once spun this long
    /// before each tick; it is now woken by each mocap frame and nothing spins.
    pub tick_spin_us: f64,
    /// `SCHED_FIFO` priority (1–99) for the loop's thread (mocap in → setpoints out), so that
    /// no other program of the machine delays a step; none: normal scheduling. Needs
    /// `CAP_SYS_NICE` or an `RLIMIT_RTPRIO` at least this high (systemd `LimitRTPRIO=`); when
    /// the OS refuses, the daemon says so and runs at normal priority.
    pub realtime_priority: Option<u8>,
    /// The most threads a control step runs its vehicles on (1–64; default: the machine's cores,
    /// at most 64): a fleet of at least 64 is split in equal parts of at least 32, the first on
    /// the loop thread, each other on a thread of the step's own, joined before the step ends.
    /// A smaller fleet steps on the loop thread alone whatever this says.
    pub step_threads: Option<u8>,
    pub mocap: MocapConfig,
    pub vehicles: Vec<VehicleEntry>,
    pub mock: MockConfig,
    /// Flight logs go here (one CSV + JSON per vehicle per flight); none without it.
    pub log_dir: Option<std::path::PathBuf>,
    /// The session recording (MCAP): on by default.
    pub record: crate::record::RecordConfig,
    /// The ROS 2 node (off by default).
    pub ros2: super::ros2::Ros2Config,
    /// The lab's box geofence, NED (m), shared by every vehicle: the controller brakes at its
    /// walls and a vehicle found outside it hovers at the nearest point inside.
    pub geofence: Option<Fence>,
    /// The configured waypoint list.
    pub waypoints: Option<WaypointPlan>,
}

impl Default for DaemonConfig {
    fn default() -> Self {
        DaemonConfig {
            api: ApiConfig::default(),
            rate_hz: DEFAULT_RATE_HZ,
            tick_spin_us: 250.0,
            realtime_priority: None,
            step_threads: None,
            mocap: MocapConfig::default(),
            vehicles: Vec::new(),
            mock: MockConfig::default(),
            log_dir: None,
            record: crate::record::RecordConfig::default(),
            ros2: super::ros2::Ros2Config::default(),
            geofence: None,
            waypoints: None,
        }
    }
}

impl DaemonConfig {
    /// The built-in demo: one PX4 mock vehicle, the mock rig, a moving wand, one obstacle.
    pub fn demo() -> DaemonConfig {
        DaemonConfig {
            mock: MockConfig {
                enabled: true,
                ..MockConfig::default()
            },
            vehicles: vec![VehicleEntry {
                name: "drone1".into(),
                body: None,
                link: LinkConfig::default(),
                flavour: Flavour::Px4,
                controller: default_controller(),
                gains: quad_gains(),
                safe: quad_safe(),
                limits: lab_limits(),
                radius_m: default_radius(),
            }],
            geofence: Some(Fence {
                min: Vec3::new(-3.5, -3.5, -2.5),
                max: Vec3::new(3.5, 3.5, 0.5),
                gain: 1.0,
            }),
            // Four waypoints round the lab; the first leg runs straight through the obstacle.
            waypoints: Some(WaypointPlan {
                points: vec![
                    [1.5, 1.5, -1.0],
                    [-2.5, 1.5, -1.0],
                    [-2.5, -1.5, -1.0],
                    [1.5, -1.5, -1.0],
                ],
                dwell_s: 1.0,
                looping: true,
            }),
            ..DaemonConfig::default()
        }
    }

    pub fn from_toml_str(src: &str) -> Result<DaemonConfig, ConfigError> {
        let cfg: DaemonConfig = parse_toml(src)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Vehicles on one `udpin` port (behind a router, or drones that all report to one
    /// ground-station port) are told apart by system id only: each must name its
    /// `target_system`, no two the same, and they share one signing key (one socket reads them).
    fn check_shared_ports(&self) -> Result<(), ParamError> {
        let udpin = |a: &str| {
            a.strip_prefix("udpin:")
                .filter(|hp| !hp.ends_with(":0"))
                .map(str::to_string)
        };
        for (i, v) in self.vehicles.iter().enumerate() {
            let Some(addr) = udpin(&v.link.address) else {
                continue;
            };
            let others: Vec<_> = self
                .vehicles
                .iter()
                .enumerate()
                .filter(|(j, o)| *j != i && udpin(&o.link.address).as_deref() == Some(&addr))
                .collect();
            if others.is_empty() {
                continue;
            }
            let k = format!("vehicles[{i}].link");
            let Some(sys) = v.link.target_system else {
                return Err(ParamError::new(
                    format!("{k}.target_system"),
                    format!("vehicles sharing udpin:{addr} are told apart by system id: give each its target_system"),
                ));
            };
            if let Some((j, _)) = others
                .iter()
                .find(|(_, o)| o.link.target_system == Some(sys))
            {
                return Err(ParamError::new(
                    format!("{k}.target_system"),
                    format!("system {sys} is also vehicles[{j}]'s on udpin:{addr}"),
                ));
            }
            if others
                .iter()
                .any(|(_, o)| o.link.signing_key_file != v.link.signing_key_file)
            {
                return Err(ParamError::new(
                    format!("{k}.signing_key_file"),
                    format!("vehicles sharing udpin:{addr} share one socket and one signing key"),
                ));
            }
        }
        Ok(())
    }

    /// The loop's keys: its rate, its thread's priority, its step threads.
    fn check_loop(&self) -> Result<(), ParamError> {
        check_nonneg("rate_hz", self.rate_hz, true)?;
        if !(10.0..=500.0).contains(&self.rate_hz) {
            return Err(ParamError::new("rate_hz", "must be 10 to 500 Hz"));
        }
        if self
            .realtime_priority
            .is_some_and(|p| !(1..=99).contains(&p))
        {
            return Err(ParamError::new(
                "realtime_priority",
                "must be 1 to 99 (SCHED_FIFO), or left out for normal scheduling",
            ));
        }
        if self.step_threads.is_some_and(|n| !(1..=64).contains(&n)) {
            return Err(ParamError::new("step_threads", "must be 1 to 64"));
        }
        if !(0.0..=2000.0).contains(&self.tick_spin_us) {
            return Err(ParamError::new("tick_spin_us", "must be 0 to 2000 µs"));
        }
        Ok(())
    }

    /// `step_threads`, or the machine's cores (at most 64) when it is not set.
    pub fn step_threads(&self) -> usize {
        self.step_threads.map_or_else(
            || std::thread::available_parallelism().map_or(1, |n| n.get().min(64)),
            usize::from,
        )
    }

    /// What a valid configuration may still get wrong, one sentence each: a serial link whose
    /// baud rate cannot carry the setpoints (up to one a control step) and the vision poses
    /// (30 Hz), with what fits; a fleet too large to record whole on a small machine.
    /// `config check` prints them; the daemon logs them at start.
    pub fn warnings(&self) -> Vec<String> {
        let mut w: Vec<String> = self
            .vehicles
            .iter()
            .filter_map(|v| serial_budget_warning(&v.name, v, self.rate_hz))
            .collect();
        if self.record.enabled && self.vehicles.len() > RECORD_WHOLE_FLEET {
            w.push(format!(
                "[record] is on for {} vehicles: on a 2-core machine the recording of 500 doubled the control step's p99 (5.2 → 11.5 ms) and lost 13 % of its records (docs/performance.md); lower record.scene_hz, or set record.enabled = false",
                self.vehicles.len()
            ));
        }
        w
    }

    /// `[mock.plant]`, its keys named under `mock.`.
    /// `[ros2]`: its names as ROS 2 checks them, and each vehicle's name, which becomes a
    /// namespace of its topics and services.
    fn check_ros2(&self) -> Result<(), ParamError> {
        self.ros2
            .check()
            .map_err(|(k, e)| ParamError::new(format!("ros2.{k}"), e))?;
        if self.ros2.enabled {
            for (i, v) in self.vehicles.iter().enumerate() {
                super::ros2::check_token(&v.name).map_err(|e| {
                    ParamError::new(
                        format!("vehicles[{i}].name"),
                        format!("with [ros2] enabled a vehicle's name is a ROS 2 name: {e}"),
                    )
                })?;
            }
        }
        Ok(())
    }

    fn check_mock(&self) -> Result<(), ParamError> {
        self.mock
            .plant
            .validate()
            .map_err(|e| ParamError::new(format!("mock.{}", e.key), e.message.clone()))
    }

    pub fn validate(&self) -> Result<(), ParamError> {
        self.check_loop()?;
        self.mocap.validate()?;
        self.record.validate()?;
        self.check_mock()?;
        self.check_ros2()?;
        // No [[vehicles]] is a daemon of the world alone (a mocap bridge, a rig check): the
        // world, the page, the API and the metrics, nothing to fly.
        for (i, v) in self.vehicles.iter().enumerate() {
            let k = format!("vehicles[{i}]");
            if v.name.is_empty()
                || !v
                    .name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
            {
                return Err(ParamError::new(
                    format!("{k}.name"),
                    "letters, digits, - and _ only",
                ));
            }
            if self.vehicles[..i].iter().any(|o| o.name == v.name) {
                return Err(ParamError::new(
                    format!("{k}.name"),
                    "duplicate vehicle name",
                ));
            }
            v.gains.validate(&format!("{k}.gains"))?;
            v.safe.validate(&format!("{k}.safe"))?;
            v.limits.validate(&format!("{k}.limits"))?;
            check_nonneg(&format!("{k}.radius_m"), v.radius_m, false)?;
            if v.link
                .telemetry_hz
                .is_some_and(|hz| !(0.2..=500.0).contains(&hz))
            {
                return Err(ParamError::new(
                    format!("{k}.link.telemetry_hz"),
                    "must be 0.2 to 500 Hz",
                ));
            }
            if let Some(baud) = v.link.radio_baud {
                if !(1200..=10_000_000).contains(&baud) {
                    return Err(ParamError::new(
                        format!("{k}.link.radio_baud"),
                        "must be 1200 to 10000000 baud",
                    ));
                }
                if !v.link.address.starts_with("udp") {
                    return Err(ParamError::new(
                        format!("{k}.link.radio_baud"),
                        "paces a UDP link (a radio bridged to the network); a serial link is checked against its own baud rate",
                    ));
                }
            }
            // Against a real rig the vehicle's body must be one the world knows (the mock lab
            // configures its own bodies): a typo would otherwise be a vehicle that never gets
            // a pose.
            let body = v.body.as_deref().unwrap_or(&v.name);
            let known = self.mocap.world.bodies.iter().any(|b| {
                b.name.as_deref() == Some(body)
                    || (b.name.is_none() && b.id.is_some_and(|id| format!("id:{id}") == body))
            });
            if !self.mock.enabled && !known {
                return Err(ParamError::new(
                    format!("{k}.body"),
                    format!(
                        "{body:?} is not one of the [[mocap.world.bodies]] (names: {})",
                        self.mocap
                            .world
                            .bodies
                            .iter()
                            .filter_map(|b| b.name.clone())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                ));
            }
        }
        if !self.mock.enabled {
            // (the mock lab gives each of its vehicles a port of its own)
            self.check_shared_ports()?;
        }
        check_nonneg("mock.wand_speed", self.mock.wand_speed, false)?;
        if let Some(f) = &self.geofence {
            f.validate("geofence")?;
        }
        if let Some(w) = &self.waypoints {
            if w.points.is_empty() || w.points.len() > 1000 {
                return Err(ParamError::new("waypoints.points", "1 to 1000 points"));
            }
            if w.points.iter().flatten().any(|c| !c.is_finite()) {
                return Err(ParamError::new(
                    "waypoints.points",
                    "must be finite numbers",
                ));
            }
            check_nonneg("waypoints.dwell_s", w.dwell_s, false)?;
        }
        self.api.validate()
    }
}

/// The baud rate of a `serial:PATH:BAUD` link address.
pub fn serial_baud(address: &str) -> Option<u32> {
    let rest = address.strip_prefix("serial:")?;
    rest.rsplit_once(':')?.1.trim().parse().ok()
}

/// A capped link's budget — a serial link at its baud rate, or a UDP link with a radio behind it
/// (`radio_baud`): 8N1 carries baud / 10 bytes a second, 90 % of it usable (the link's pacing,
/// [`crate::link::udp::Budget`]); the setpoints (one a step, at most `rate_hz` a second), the
/// vision poses (30 Hz) and heartbeats, TIMESYNC and commands (about 60 B/s) must fit in it.
/// `None` when it fits or the link is not capped.
fn serial_budget_warning(name: &str, v: &VehicleEntry, rate_hz: f64) -> Option<String> {
    use crate::link::codec::{external_pose_frame_len, setpoint_frame_len};
    let (baud, what) = match (serial_baud(&v.link.address), v.link.radio_baud) {
        (Some(b), _) => (b, "serial link"),
        (None, Some(b)) => (b, "radio (radio_baud)"),
        (None, None) => return None,
    };
    let signed = v.link.signing_key_file.is_some();
    let flavour = v.link.flavour.unwrap_or(v.flavour);
    let capacity = f64::from(baud) / 10.0 * 0.9;
    let setpoint = setpoint_frame_len(signed) as f64;
    let pose_hz = crate::supervisor::tick::POSE_FORWARD_HZ;
    let pose = external_pose_frame_len(flavour, signed) as f64 * pose_hz;
    let control = CONTROL_BYTES_PER_S;
    let need = setpoint * rate_hz + pose + control;
    if need <= capacity {
        return None;
    }
    let fits = ((capacity - pose - control) / setpoint).floor().max(0.0);
    let advice = if fits >= 10.0 {
        format!("it sends heartbeats and commands first, then every vision pose, then about {fits} setpoints a second; set rate_hz to at most {fits} (the rig is then decimated to it) or raise the baud rate")
    } else {
        let min_baud = ((setpoint * 10.0 + pose + control) / 0.9 * 10.0).ceil();
        format!(
            "it sends heartbeats and commands first, then the vision poses, and {fits} setpoints a second are left: raise the baud rate to at least {min_baud} (for 10 setpoints a second)"
        )
    };
    Some(format!(
        "vehicles {name:?}: its {what} at {baud} baud carries about {capacity:.0} B/s, but the setpoints at up to {rate_hz} Hz ({setpoint:.0} B each), the {flavour:?} vision poses at {pose_hz} Hz and the heartbeats and TIMESYNC need up to {need:.0} B/s: {advice}"
    ))
}

/// What a link sends besides setpoints and poses, B/s: two heartbeats (21 B), TIMESYNC at
/// up to 2 Hz (25 B), a command now and then.
const CONTROL_BYTES_PER_S: f64 = 60.0;

/// Why a configured host or origin is not usable.
fn check_host_entry(h: &str) -> Result<(), String> {
    if h.is_empty() || h.contains(['/', ':', ' ']) {
        return Err(format!(
            "{h:?}: a host name without scheme or port, e.g. \"fieldpilot.lab\""
        ));
    }
    Ok(())
}

fn check_origin_entry(o: &str) -> Result<(), String> {
    let ok = o
        .strip_prefix("http://")
        .or_else(|| o.strip_prefix("https://"))
        .is_some_and(|rest| !rest.is_empty() && !rest.contains('/'));
    if ok {
        Ok(())
    } else {
        Err(format!(
            "{o:?}: an origin as a browser sends it, scheme://host[:port] without a path, e.g. \"http://dashboard.lab:3000\""
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configured_entries_are_checked() {
        assert!(check_host_entry("fieldpilot.lab").is_ok());
        for bad in ["", "http://x", "x:80", "a b"] {
            assert!(check_host_entry(bad).is_err(), "{bad}");
        }
        assert!(check_origin_entry("http://dash.lab:3000").is_ok());
        for bad in ["dash.lab", "http://", "http://x/path", "ftp://x"] {
            assert!(check_origin_entry(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn a_large_fleet_recorded_whole_is_warned_about() {
        let mut cfg = DaemonConfig::demo();
        assert!(cfg.warnings().is_empty(), "{:?}", cfg.warnings());
        let one = cfg.vehicles[0].clone();
        cfg.vehicles = (0..=RECORD_WHOLE_FLEET)
            .map(|i| VehicleEntry {
                name: format!("d{i}"),
                ..one.clone()
            })
            .collect();
        let w = cfg.warnings();
        assert!(
            w.iter()
                .any(|w| w.contains("[record] is on for 101 vehicles")),
            "{w:?}"
        );
        cfg.record.enabled = false;
        assert!(cfg.warnings().is_empty());
    }
}
