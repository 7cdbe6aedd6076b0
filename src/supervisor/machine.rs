//! The per-vehicle state machine and its failsafes (DESIGN.md), **pure**: it is fed the latest
//! observations and the operator's requests with the time as an argument, and answers with the
//! actions for the link. The fixed-rate tick owns the I/O around it.
//!
//! ```text
//! disconnected → landed → taking_off → hovering ⇄ tracking → landing → landed,   and failsafe
//! ```
//!
//! - Mocap lost for the vehicle (age > `mocap_timeout_s`, 0.25 s) → `failsafe`: the autopilot's
//!   hold mode; still lost after `mocap_land_after_s` (2 s) → `landing`. Mocap back before that →
//!   `hovering` (never back to tracking silently).
//! - The tracked target lost → `hovering`.
//! - Link lost (no message of the vehicle for 3 s) → `disconnected`: stop commanding, report.
//!   On reconnect → `failsafe` `link_lost` if airborne: the vehicle flew its own failsafe, and
//!   nothing is commanded until the operator asks (hover takes it back, land lands it);
//!   `landed` if on the ground.
//! - Outside the geofence → `hovering` at the nearest point inside it.
//! - **The vehicle's own mode is the truth** (its HEARTBEAT, PROTOCOLS.md D7b): while fieldpilot
//!   flies it in offboard (hovering, tracking), a vehicle that is not in OFFBOARD/GUIDED
//!   `mode_switch_timeout_s` after the switch, or that leaves it (an RC mode switch, its own
//!   failsafe, a stale setpoint stream) → `failsafe` `vehicle_mode`: setpoints stop and nothing is
//!   commanded until the operator asks (hover takes it back, land lands it). During take-off a
//!   manual mode is the same; while landing, a vehicle not in its LAND mode after the timeout too.
//! - A take-off the vehicle refused (or never armed for) → back to `landed` once it is seen on
//!   the ground disarmed `takeoff_grace_s` after the request.
//! - Landing that has not ended (the vehicle's landed/disarmed report) within
//!   `landing_timeout_s` → `failsafe` `landing_timeout`, reported, for the operator.
//! - An operator request that the current state does not allow is refused with the state and the
//!   reason (the API turns it into 409), and nothing changes.

use crate::geometry::{Vec3, Vec3Ext};
use crate::link::flavour::FlightMode;
use serde::Serialize;

/// The vehicle's mode as the operator sees it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Disconnected,
    Landed,
    TakingOff,
    Hovering,
    Tracking,
    Landing,
    Failsafe,
}

/// Why the vehicle is in `failsafe` (or why a failsafe fired).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Failsafe {
    MocapLost,
    TargetLost,
    /// The vehicle is not in the mode fieldpilot flies it in (its own heartbeat says so).
    VehicleMode,
    /// Landing did not end within `landing_timeout_s`.
    LandingTimeout,
    LinkLost,
    Geofence,
}

/// Thresholds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Timeouts {
    pub mocap_timeout_s: f64,
    pub mocap_land_after_s: f64,
    pub target_timeout_s: f64,
    /// Take-off is done at this fraction of the requested altitude.
    pub takeoff_done_fraction: f64,
    /// Allowed take-off altitudes, m.
    pub min_altitude_m: f64,
    pub max_altitude_m: f64,
    /// How long the vehicle may take to report a mode fieldpilot switched it to, s (its
    /// heartbeat comes once a second).
    pub mode_switch_timeout_s: f64,
    /// A take-off not armed (refused) after this long ends back in `landed`, s.
    pub takeoff_grace_s: f64,
    /// A landing that has not ended after this long is a failsafe, s.
    pub landing_timeout_s: f64,
}

impl Default for Timeouts {
    fn default() -> Self {
        Timeouts {
            mocap_timeout_s: 0.25,
            mocap_land_after_s: 2.0,
            target_timeout_s: 0.5,
            takeoff_done_fraction: 0.9,
            min_altitude_m: 0.2,
            max_altitude_m: 10.0,
            mode_switch_timeout_s: 3.0,
            takeoff_grace_s: 5.0,
            landing_timeout_s: 60.0,
        }
    }
}

/// What the supervisor observed this tick. It is recorded with each operator request
/// (`/vehicles/NAME/machine`), so `fieldpilot replay` runs the request again on it; an age may
/// be infinite (a tracked body gone), which JSON cannot hold: [`age_json`] writes it `"inf"`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
pub struct Observation {
    pub now_s: f64,
    pub link_connected: bool,
    pub armed: bool,
    /// The autopilot says it is on the ground.
    pub on_ground: bool,
    /// The vehicle's own mocap body: age of its last sample, s (`None`: never seen).
    #[serde(with = "age_json")]
    pub mocap_age_s: Option<f64>,
    /// Mocap position, NED.
    pub position: Option<Vec3>,
    /// Age of the tracked target body, s (`None` when not tracking a body).
    #[serde(with = "age_json")]
    pub target_age_s: Option<f64>,
    /// The position is inside the geofence (true without a fence).
    pub inside_fence: bool,
    /// The nearest point inside the fence (for the hover point on a breach).
    pub fence_point: Option<Vec3>,
    /// The mode in the vehicle's latest heartbeat (`None`: not known yet).
    pub vehicle_mode: Option<crate::link::flavour::FlightMode>,
    /// How old that heartbeat is, s: only a heartbeat that left the vehicle after a switch
    /// fieldpilot asked for says whether the vehicle made it.
    #[serde(with = "age_json")]
    pub mode_age_s: Option<f64>,
    /// Commands fieldpilot sent are still being retried or confirmed (a take-off's arm on a
    /// lossy link may take longer than `takeoff_grace_s`).
    pub commands_busy: bool,
}

/// An optional age in JSON: a number, `null`, or `"inf"` / `"-inf"` / `"nan"` for what JSON's
/// numbers cannot hold (serde_json writes those as `null`, which would read back as `None`).
pub mod age_json {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Option<f64>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            None => s.serialize_none(),
            Some(x) if x.is_finite() => s.serialize_some(x),
            Some(x) if x.is_nan() => s.serialize_some("nan"),
            Some(x) if *x > 0.0 => s.serialize_some("inf"),
            Some(_) => s.serialize_some("-inf"),
        }
    }

    #[derive(Deserialize)]
    #[serde(untagged)]
    enum Age {
        Number(f64),
        Word(String),
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<f64>, D::Error> {
        match Option::<Age>::deserialize(d)? {
            None => Ok(None),
            Some(Age::Number(x)) => Ok(Some(x)),
            Some(Age::Word(w)) => match w.as_str() {
                "inf" => Ok(Some(f64::INFINITY)),
                "-inf" => Ok(Some(f64::NEG_INFINITY)),
                "nan" => Ok(Some(f64::NAN)),
                _ => Err(serde::de::Error::custom(format!("an age, not {w:?}"))),
            },
        }
    }
}

/// A heartbeat received this long after a mode switch was asked for left the vehicle after it
/// (a link's delay is well under it), s.
const MODE_NEWS_AFTER_S: f64 = 0.5;

/// What the supervisor tells the link to do.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "action")]
pub enum Action {
    Arm,
    /// Climb to this height above the take-off point, m.
    Takeoff {
        altitude_m: f64,
    },
    /// Start streaming controller setpoints, then switch to the offboard/guided mode.
    StartOffboard,
    /// Stop streaming setpoints.
    StopSetpoints,
    /// The autopilot's own position hold.
    AutopilotHold,
    Land,
    ForceDisarm,
}

/// An operator request.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case", tag = "request")]
pub enum Request {
    Takeoff { altitude_m: f64 },
    Hover,
    Track,
    Land,
    EmergencyStop,
}

/// Why a request was refused.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, thiserror::Error)]
pub enum Refusal {
    /// Not allowed in the current mode (HTTP 409).
    #[error("not allowed while {mode:?}: {why}")]
    WrongState { mode: Mode, why: &'static str },
    /// The request itself is invalid (HTTP 422).
    #[error("invalid: {0}")]
    Invalid(String),
    /// There is no link to the vehicle (HTTP 409 `no_link`): the vehicle's state, not the
    /// daemon's.
    #[error("no link to the vehicle")]
    NoLink,
    /// The mocap has no fresh pose of the vehicle (HTTP 409 `no_mocap`).
    #[error("no fresh mocap pose for the vehicle")]
    NoMocap,
    /// The track target is a body the mocap knows but does not track now (HTTP 409
    /// `target_not_tracked`).
    #[error("the target is not tracked by the mocap now")]
    TargetNotTracked,
    /// The track target names no body the mocap knows (HTTP 422 `unknown_target`).
    #[error("no body {name:?} in the mocap; known bodies: {}", known_list(.known))]
    UnknownTarget { name: String, known: Vec<String> },
    /// The daemon's own passing state (HTTP 503 with `Retry-After`): e.g. the vehicle's pose has
    /// not been forwarded long enough for its EKF to take it.
    #[error("{why}; try again in {retry_after_s} s")]
    Settling {
        why: &'static str,
        retry_after_s: u32,
    },
}

/// `"a", "b"`, `none`, or the first 20 and how many more (an unknown target's message).
fn known_list(known: &[String]) -> String {
    const SHOWN: usize = 20;
    if known.is_empty() {
        return "none".into();
    }
    let mut s = known
        .iter()
        .take(SHOWN)
        .map(|k| format!("{k:?}"))
        .collect::<Vec<_>>()
        .join(", ");
    if known.len() > SHOWN {
        s.push_str(&format!(" and {} more", known.len() - SHOWN));
    }
    s
}

/// One vehicle's supervisor state.
#[derive(Clone, Debug, PartialEq)]
pub struct Machine {
    pub mode: Mode,
    /// Since when (s) the machine is in `mode`.
    pub since_s: f64,
    pub failsafe: Option<Failsafe>,
    /// Where hovering holds, NED.
    pub hover_point: Option<Vec3>,
    /// Take-off target height and the ground height it is measured from.
    takeoff: Option<(f64, f64)>,
    /// When fieldpilot last switched the vehicle to offboard, and whether its heartbeat has
    /// shown offboard since.
    offboard_since: Option<f64>,
    offboard_seen: bool,
    /// When the climb reached its height and the vehicle was switched to offboard: still
    /// `TakingOff` until its heartbeat shows the switch (PX4 stays in AUTO.TAKEOFF until then).
    climbed_s: Option<f64>,
    /// This take-off's heartbeats have shown the vehicle taking off (AUTO.TAKEOFF, or the
    /// guided/loiter mode it climbs and ends in): from then on a manual mode is a pilot's.
    takeoff_seen: bool,
    /// Since when the commands of this mode (a take-off's arm, mode and take-off; a landing's
    /// land; a switch to offboard) have all been answered or given up, `None` while one is
    /// still being sent: only a heartbeat sent after that tells what the vehicle made of them
    /// (on a lossy link a command can take seconds of retries to arrive).
    commands_done_s: Option<f64>,
    pub timeouts: Timeouts,
}

impl Machine {
    pub fn new(timeouts: Timeouts) -> Machine {
        Machine {
            mode: Mode::Disconnected,
            since_s: 0.0,
            failsafe: None,
            hover_point: None,
            takeoff: None,
            offboard_since: None,
            offboard_seen: false,
            climbed_s: None,
            takeoff_seen: false,
            commands_done_s: None,
            timeouts,
        }
    }

    fn enter(&mut self, mode: Mode, now_s: f64) {
        if self.mode != mode {
            self.mode = mode;
            self.since_s = now_s;
            if mode != Mode::TakingOff {
                self.climbed_s = None;
            }
            self.takeoff_seen = false;
            self.commands_done_s = None;
        }
    }

    /// Whether the controller flies the vehicle now (its setpoints stream): hovering, tracking,
    /// and at the end of a take-off while the vehicle's switch to offboard is awaited.
    pub fn flies(&self) -> bool {
        matches!(self.mode, Mode::Hovering | Mode::Tracking)
            || (self.mode == Mode::TakingOff && self.climbed_s.is_some())
    }

    fn mocap_fresh(&self, o: &Observation) -> bool {
        o.mocap_age_s
            .is_some_and(|a| a <= self.timeouts.mocap_timeout_s)
    }

    /// Hovers where the vehicle is; the switch to offboard is asked for unless the vehicle is
    /// flown in it already ([`Machine::in_offboard`]).
    fn hover_here(&mut self, o: &Observation, now_s: f64) -> Vec<Action> {
        let already = self.in_offboard(o);
        self.hover_point = o.position.or(self.hover_point);
        self.failsafe = None;
        self.enter(Mode::Hovering, now_s);
        if already {
            vec![]
        } else {
            self.start_offboard(now_s)
        }
    }

    /// The controller flies the vehicle and its latest heartbeat shows offboard, as it has
    /// since the switch: a new goal needs no mode change (none is sent, so none can land after
    /// a pilot's RC switch and undo it).
    fn in_offboard(&self, o: &Observation) -> bool {
        use crate::link::flavour::FlightMode;
        matches!(self.mode, Mode::Hovering | Mode::Tracking)
            && self.offboard_seen
            && o.vehicle_mode == Some(FlightMode::Offboard)
    }

    /// The switch to offboard: from now on the vehicle's heartbeat must show it.
    fn start_offboard(&mut self, now_s: f64) -> Vec<Action> {
        self.offboard_since = Some(now_s);
        self.offboard_seen = false;
        vec![Action::StartOffboard]
    }

    /// Stops commanding a vehicle that is not in the mode fieldpilot flies it in.
    fn vehicle_mode_failsafe(&mut self, now_s: f64) -> Vec<Action> {
        self.failsafe = Some(Failsafe::VehicleMode);
        self.offboard_since = None;
        self.takeoff = None;
        self.enter(Mode::Failsafe, now_s);
        vec![Action::StopSetpoints]
    }

    /// The vehicle's mode as its heartbeats tell it since `asked_s`, when fieldpilot asked for
    /// a switch: `None` while no heartbeat that left the vehicle after the request has come
    /// (on a lossy link it may take a few seconds).
    fn mode_since(o: &Observation, asked_s: f64) -> Option<crate::link::flavour::FlightMode> {
        let age = o.mode_age_s?;
        if o.now_s - age >= asked_s + MODE_NEWS_AFTER_S {
            o.vehicle_mode
        } else {
            None
        }
    }

    /// The vehicle's mode as its heartbeats tell it since the command asked for at `asked_s`
    /// has been answered: `None` while a command is still being sent, and until a heartbeat
    /// that left the vehicle after both comes. A heartbeat received after the request but sent
    /// before the retried command arrived still shows the old mode (a PX4 run of
    /// tests/impairment.rs at 30 % loss in bursts: the land command's retries took over 2.5 s,
    /// the vehicle landed, and the heartbeat from before it, still OFFBOARD, made a
    /// vehicle-mode failsafe).
    fn mode_after_commands(&self, o: &Observation, asked_s: f64) -> Option<FlightMode> {
        let done = self.commands_done_s?;
        Self::mode_since(o, asked_s.max(done))
    }

    /// Follows the link's command queue: when its commands were last all answered.
    fn note_commands(&mut self, o: &Observation, now_s: f64) {
        if o.commands_busy {
            self.commands_done_s = None;
        } else if self.commands_done_s.is_none() {
            self.commands_done_s = Some(now_s);
        }
    }

    /// A switch asked for at `asked_s` has failed: `mode_switch_timeout_s` later a heartbeat
    /// sent after the request shows another mode than `ok`, or none has come for twice that
    /// (the heartbeats a loss allows: at 30 % loss, six in a row are lost once in 1 400 tries).
    fn switch_failed(
        &self,
        o: &Observation,
        asked_s: f64,
        ok: impl Fn(FlightMode) -> bool,
    ) -> bool {
        let waited = o.now_s - asked_s;
        let t = self.timeouts.mode_switch_timeout_s;
        let Some(done) = self.commands_done_s else {
            // The switch's command is still being retried or its report awaited (the link
            // judges that one itself).
            return false;
        };
        if waited < t {
            return false;
        }
        match self.mode_after_commands(o, asked_s) {
            Some(m) => !ok(m),
            None => o.now_s - asked_s.max(done) >= 2.0 * t,
        }
    }

    /// Whether the vehicle's heartbeat contradicts offboard flight (see the module's doc).
    fn left_offboard(&mut self, o: &Observation, _now_s: f64) -> bool {
        let Some(vm) = o.vehicle_mode else {
            return false;
        };
        if vm == FlightMode::Offboard {
            self.offboard_seen = true;
            return false;
        }
        self.offboard_seen
            || self
                .offboard_since
                .is_some_and(|t| self.switch_failed(o, t, |m| m == FlightMode::Offboard))
    }

    /// Checks a request's own values (not the state): what makes it invalid whatever the mode.
    pub fn validate(&self, r: &Request) -> Result<(), Refusal> {
        if let Request::Takeoff { altitude_m } = *r {
            let t = &self.timeouts;
            if !altitude_m.is_finite()
                || altitude_m < t.min_altitude_m
                || altitude_m > t.max_altitude_m
            {
                return Err(Refusal::Invalid(format!(
                    "altitude_m must be {} to {} m, got {altitude_m}",
                    t.min_altitude_m, t.max_altitude_m
                )));
            }
        }
        Ok(())
    }

    /// An operator request, at `o.now_s`.
    pub fn request(&mut self, r: Request, o: &Observation) -> Result<Vec<Action>, Refusal> {
        self.validate(&r)?;
        let now = o.now_s;
        if !o.link_connected && r != Request::EmergencyStop {
            return Err(Refusal::NoLink);
        }
        let wrong = |mode, why| Err(Refusal::WrongState { mode, why });
        match r {
            Request::EmergencyStop => {
                self.takeoff = None;
                self.failsafe = None;
                self.enter(Mode::Landed, now);
                Ok(vec![Action::StopSetpoints, Action::ForceDisarm])
            }
            Request::Takeoff { altitude_m } => {
                // (The altitude's range was checked by `validate` above.)
                if self.mode != Mode::Landed {
                    return wrong(self.mode, "take-off needs the vehicle landed");
                }
                if !self.mocap_fresh(o) {
                    return Err(Refusal::NoMocap);
                }
                let ground = o.position.map_or(0.0, |p| -p.z);
                self.takeoff = Some((altitude_m, ground));
                self.hover_point = o.position.map(|p| p.with_z(-(ground + altitude_m)));
                self.enter(Mode::TakingOff, now);
                Ok(vec![Action::Arm, Action::Takeoff { altitude_m }])
            }
            Request::Hover => match self.mode {
                Mode::Hovering | Mode::Tracking => {
                    if !self.mocap_fresh(o) {
                        return Err(Refusal::NoMocap);
                    }
                    Ok(self.hover_here(o, now))
                }
                Mode::Failsafe if self.mocap_fresh(o) => Ok(self.hover_here(o, now)),
                m => wrong(m, "hover needs the vehicle flying"),
            },
            Request::Track => match self.mode {
                Mode::Hovering | Mode::Tracking => {
                    if !self.mocap_fresh(o) {
                        return Err(Refusal::NoMocap);
                    }
                    if o.target_age_s
                        .is_some_and(|a| a > self.timeouts.target_timeout_s)
                    {
                        return Err(Refusal::TargetNotTracked);
                    }
                    let already = self.in_offboard(o);
                    self.enter(Mode::Tracking, now);
                    Ok(if already {
                        vec![]
                    } else {
                        self.start_offboard(now)
                    })
                }
                m => wrong(m, "tracking needs the vehicle hovering or tracking"),
            },
            Request::Land => match self.mode {
                Mode::TakingOff | Mode::Hovering | Mode::Tracking | Mode::Failsafe => {
                    self.enter(Mode::Landing, now);
                    Ok(vec![Action::StopSetpoints, Action::Land])
                }
                m => wrong(m, "the vehicle is not flying"),
            },
        }
    }

    /// One tick: failsafes and progress. Returns the actions to take now.
    pub fn tick(&mut self, o: &Observation) -> Vec<Action> {
        let now = o.now_s;
        // Link.
        if !o.link_connected {
            if self.mode != Mode::Disconnected {
                self.enter(Mode::Disconnected, now);
                self.failsafe = Some(Failsafe::LinkLost);
                // The stream ends here: a link that comes back must not resume the last
                // velocity before the machine has seen it back.
                return vec![Action::StopSetpoints];
            }
            return vec![];
        }
        if self.mode == Mode::Disconnected {
            return self.link_back(o, now);
        }
        self.note_commands(o, now);
        let flying = matches!(self.mode, Mode::Hovering | Mode::Tracking | Mode::TakingOff);
        // Mocap for the vehicle.
        if flying && !self.mocap_fresh(o) {
            self.failsafe = Some(Failsafe::MocapLost);
            self.enter(Mode::Failsafe, now);
            return vec![Action::StopSetpoints, Action::AutopilotHold];
        }
        let left_offboard =
            matches!(self.mode, Mode::Tracking | Mode::Hovering) && self.left_offboard(o, now);
        match self.mode {
            Mode::Failsafe => self.tick_failsafe(o, now),
            Mode::TakingOff => self.tick_taking_off(o, now),
            Mode::Tracking | Mode::Hovering if left_offboard => self.vehicle_mode_failsafe(now),
            Mode::Tracking => {
                if o.target_age_s
                    .is_some_and(|a| a > self.timeouts.target_timeout_s)
                {
                    // Already in offboard: just hold here with the controller.
                    self.hover_point = o.position.or(self.hover_point);
                    self.failsafe = Some(Failsafe::TargetLost);
                    self.enter(Mode::Hovering, now);
                    return vec![];
                }
                if !o.inside_fence {
                    self.hover_point = o.fence_point.or(o.position);
                    self.failsafe = Some(Failsafe::Geofence);
                    self.enter(Mode::Hovering, now);
                }
                vec![]
            }
            Mode::Hovering => {
                if !o.inside_fence {
                    self.hover_point = o.fence_point.or(self.hover_point);
                    self.failsafe = Some(Failsafe::Geofence);
                }
                vec![]
            }
            Mode::Landing => self.tick_landing(o, now),
            Mode::Landed => {
                if o.armed && !o.on_ground && self.mocap_fresh(o) {
                    // Someone else flew it (RC): treat as airborne, hover here.
                    return self.hover_here(o, now);
                }
                vec![]
            }
            Mode::Disconnected => vec![],
        }
    }

    /// The link is back: what the vehicle says now decides (it may have landed itself during
    /// the outage); the message that brought the link back may not carry the armed flag, the
    /// next heartbeat does. Airborne, the vehicle has flown its own failsafe through the outage
    /// (PX4 leaves offboard `COM_OF_LOSS_T` after the last setpoint for `COM_OBL_RC_ACT`;
    /// ArduCopter's guided targets stop after 3 s, its GCS failsafe lands): fieldpilot does
    /// not take it back by itself. It stays `failsafe` `link_lost`, streaming nothing, until
    /// the operator asks (hover takes it back, land lands it); landed, it is `landed`.
    fn link_back(&mut self, o: &Observation, now: f64) -> Vec<Action> {
        let airborne = o.armed && !o.on_ground;
        if airborne {
            self.failsafe = Some(Failsafe::LinkLost);
            self.offboard_since = None;
            self.takeoff = None;
            self.enter(Mode::Failsafe, now);
            return vec![Action::StopSetpoints];
        }
        self.failsafe = None;
        self.enter(Mode::Landed, now);
        vec![]
    }

    /// In a failsafe: a vehicle-mode, landing-timeout or returned link's failsafe waits for
    /// the operator (a vehicle that landed itself is landed); a mocap failsafe hovers when the
    /// pose is back and lands after `mocap_land_after_s`.
    fn tick_failsafe(&mut self, o: &Observation, now: f64) -> Vec<Action> {
        if matches!(
            self.failsafe,
            Some(Failsafe::VehicleMode | Failsafe::LandingTimeout | Failsafe::LinkLost)
        ) {
            if o.on_ground && !o.armed {
                self.failsafe = None;
                self.enter(Mode::Landed, now);
            }
            return vec![];
        }
        if self.mocap_fresh(o) {
            // The pose is back; what the vehicle did meanwhile decides. Landing by its own
            // failsafe (its estimate lost with the mocap): it lands, followed, not fought by a
            // setpoint stream asking it up. In a manual mode: a pilot has it.
            return match o.vehicle_mode {
                Some(FlightMode::Land) => {
                    self.enter(Mode::Landing, now);
                    vec![]
                }
                Some(FlightMode::Other) if o.armed => self.vehicle_mode_failsafe(now),
                _ => self.hover_here(o, now),
            };
        }
        if now - self.since_s >= self.timeouts.mocap_land_after_s {
            self.enter(Mode::Landing, now);
            return vec![Action::Land];
        }
        vec![]
    }

    /// Taking off: at `takeoff_done_fraction` of the altitude, offboard is asked for, and the
    /// take-off is over (hovering) when the vehicle's heartbeat shows it (a vehicle-mode
    /// failsafe if it does not within `mode_switch_timeout_s`); refused or disarmed on the
    /// ground, landed; in a manual or landing mode, someone else has it.
    fn tick_taking_off(&mut self, o: &Observation, now: f64) -> Vec<Action> {
        use crate::link::flavour::FlightMode;
        let t = self.timeouts;
        // Once its heartbeats have shown it taking off, a manual or landing mode means someone
        // else has the vehicle. Before that it may still show the mode it stood in: on a lossy
        // link the take-off command itself may take seconds of retries to arrive.
        if matches!(
            Self::mode_since(o, self.since_s),
            Some(FlightMode::Takeoff | FlightMode::Offboard | FlightMode::Hold)
        ) {
            self.takeoff_seen = true;
        }
        if o.armed
            && self.takeoff_seen
            && matches!(o.vehicle_mode, Some(FlightMode::Other | FlightMode::Land))
        {
            return self.vehicle_mode_failsafe(now);
        }
        // A heartbeat sent after the commands were done: the arm's may have been lost (at 30 %
        // loss, three 1 Hz heartbeats in a row are lost once in 37 tries), and the last one
        // received still says "disarmed" while the vehicle climbs.
        let news = self.commands_done_s.is_some_and(|done| {
            o.mode_age_s
                .is_some_and(|age| o.now_s - age >= done + MODE_NEWS_AFTER_S)
        });
        if !o.armed && o.on_ground && news && now - self.since_s >= t.takeoff_grace_s {
            // Refused, or disarmed again: it never left the ground.
            self.takeoff = None;
            self.enter(Mode::Landed, now);
            return vec![Action::StopSetpoints];
        }
        if let Some(climbed) = self.climbed_s {
            // The climb is done and offboard asked for: hovering once the vehicle's own
            // heartbeat shows it (an API that said `hovering` while PX4 still flies
            // AUTO.TAKEOFF would be saying what it asked for, not what the vehicle does).
            if o.vehicle_mode == Some(FlightMode::Offboard) {
                self.offboard_seen = true;
                self.takeoff = None;
                self.enter(Mode::Hovering, now);
            } else if self.switch_failed(o, climbed, |m| m == FlightMode::Offboard) {
                return self.vehicle_mode_failsafe(now);
            }
            return vec![];
        }
        let (alt, ground) = self.takeoff.unwrap_or((0.0, 0.0));
        let height = o.position.map_or(0.0, |p| -p.z - ground);
        if height >= t.takeoff_done_fraction * alt {
            self.climbed_s = Some(now);
            return self.start_offboard(now);
        }
        vec![]
    }

    /// Landing: landed when on the ground and disarmed; out of the landing mode, someone else
    /// has it; too long, a landing-timeout failsafe.
    fn tick_landing(&mut self, o: &Observation, now: f64) -> Vec<Action> {
        use crate::link::flavour::FlightMode;
        let t = self.timeouts;
        if o.on_ground && !o.armed {
            self.failsafe = None;
            self.enter(Mode::Landed, now);
            return vec![];
        }
        let elapsed = now - self.since_s;
        if elapsed >= t.mode_switch_timeout_s
            && self
                .mode_after_commands(o, self.since_s)
                .is_some_and(|m| m != FlightMode::Land)
        {
            return self.vehicle_mode_failsafe(now);
        }
        if elapsed >= t.landing_timeout_s {
            self.failsafe = Some(Failsafe::LandingTimeout);
            self.enter(Mode::Failsafe, now);
        }
        vec![]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(now_s: f64) -> Observation {
        Observation {
            now_s,
            link_connected: true,
            armed: false,
            on_ground: true,
            mocap_age_s: Some(0.01),
            position: Some(Vec3::zeros()),
            target_age_s: None,
            inside_fence: true,
            fence_point: None,
            vehicle_mode: None,
            mode_age_s: Some(0.0),
            commands_busy: false,
        }
    }

    /// What a request record holds reads back as the machine saw it: an infinite age (a
    /// tracked body gone) too, which plain JSON numbers cannot hold.
    #[test]
    fn an_observation_reads_back_from_its_json_exactly() {
        let mut o = obs(12.345_678_9);
        o.target_age_s = Some(f64::INFINITY);
        o.mocap_age_s = Some(1.0 / 3.0);
        o.position = Some(Vec3::new(0.1, -2.0 / 3.0, -1.0));
        o.vehicle_mode = Some(crate::link::flavour::FlightMode::Offboard);
        let j = serde_json::to_value(o).unwrap();
        assert_eq!(j["target_age_s"], "inf", "{j}");
        let back: Observation = serde_json::from_value(j.clone()).unwrap();
        assert_eq!(back, o, "{j}");
        let r = Request::Takeoff { altitude_m: 1.25 };
        let rj = serde_json::to_value(r).unwrap();
        assert_eq!(
            rj,
            serde_json::json!({"request": "takeoff", "altitude_m": 1.25})
        );
        assert_eq!(serde_json::from_value::<Request>(rj).unwrap(), r);
        let mut bad = j;
        bad["mode_age_s"] = serde_json::json!("soon");
        assert!(serde_json::from_value::<Observation>(bad).is_err());
    }

    fn airborne(m: &mut Machine) -> Observation {
        let mut o = obs(0.0);
        m.tick(&o);
        assert_eq!(m.mode, Mode::Landed);
        m.request(Request::Takeoff { altitude_m: 1.0 }, &o).unwrap();
        o.now_s = 3.0;
        o.armed = true;
        o.on_ground = false;
        o.position = Some(Vec3::new(0.0, 0.0, -0.95));
        assert_eq!(m.tick(&o), vec![Action::StartOffboard]);
        // Still taking off until the vehicle's heartbeat shows offboard.
        assert_eq!(m.mode, Mode::TakingOff);
        assert!(m.flies());
        o.vehicle_mode = Some(crate::link::flavour::FlightMode::Offboard);
        assert!(m.tick(&o).is_empty());
        assert_eq!(m.mode, Mode::Hovering);
        o
    }

    #[test]
    fn the_vehicle_leaving_offboard_stops_commanding_and_waits_for_the_operator() {
        use crate::link::flavour::FlightMode;
        let mut m = Machine::new(Timeouts::default());
        let mut o = airborne(&mut m);
        // The switch is seen, then an RC switch to hold.
        o.vehicle_mode = Some(FlightMode::Offboard);
        o.now_s = 3.5;
        assert_eq!(m.tick(&o), vec![]);
        m.request(Request::Track, &o).unwrap();
        o.now_s = 4.0;
        m.tick(&o);
        assert_eq!(m.mode, Mode::Tracking);
        o.vehicle_mode = Some(FlightMode::Hold);
        o.now_s = 4.1;
        assert_eq!(m.tick(&o), vec![Action::StopSetpoints]);
        assert_eq!(
            (m.mode, m.failsafe),
            (Mode::Failsafe, Some(Failsafe::VehicleMode))
        );
        // It stays put (no automatic hover or landing) until the operator asks.
        o.now_s = 20.0;
        assert_eq!(m.tick(&o), vec![]);
        assert_eq!(m.mode, Mode::Failsafe);
        assert_eq!(
            m.request(Request::Hover, &o).unwrap(),
            vec![Action::StartOffboard]
        );
        assert_eq!((m.mode, m.failsafe), (Mode::Hovering, None));
        // The next tick finds the switch's command answered.
        o.now_s = 20.01;
        assert_eq!(m.tick(&o), vec![]);
        // A switch the vehicle never shows: failsafe after the timeout, not before.
        o.now_s = 22.9;
        assert_eq!(m.tick(&o), vec![]);
        o.now_s = 23.1;
        assert_eq!(m.tick(&o), vec![Action::StopSetpoints]);
        assert_eq!(m.failsafe, Some(Failsafe::VehicleMode));
        // Land from there; a vehicle that lands by itself is landed.
        let mut m2 = Machine::new(Timeouts::default());
        let mut o2 = airborne(&mut m2);
        // (Its heartbeat showed offboard at the end of the take-off: another mode now is a
        // failsafe at once; a switch never shown is tested with the take-off.)
        o2.vehicle_mode = Some(FlightMode::Other);
        o2.now_s = 3.2;
        assert_eq!(m2.tick(&o2), vec![Action::StopSetpoints]);
        assert_eq!(m2.failsafe, Some(Failsafe::VehicleMode));
        o2.on_ground = true;
        o2.armed = false;
        o2.now_s = 9.0;
        m2.tick(&o2);
        assert_eq!((m2.mode, m2.failsafe), (Mode::Landed, None));
    }

    /// At 30 % loss the heartbeats that would show the vehicle armed can all be lost while it
    /// climbs: the last one received still says disarmed on the ground. Only a heartbeat sent
    /// after the take-off's commands were answered ends the take-off as refused (an ArduCopter
    /// run of tests/impairment.rs went `taking_off` → `landed` → `hovering` at 0.3 m).
    #[test]
    fn a_stale_disarmed_heartbeat_does_not_end_a_take_off() {
        let mut m = Machine::new(Timeouts::default());
        let mut o = obs(0.0);
        m.tick(&o);
        m.request(Request::Takeoff { altitude_m: 1.0 }, &o).unwrap();
        o.commands_busy = true;
        o.now_s = 2.0;
        m.tick(&o);
        // Commands done at 3 s; the newest heartbeat received left the vehicle at 1.5 s.
        o.commands_busy = false;
        for k in 0..40 {
            o.now_s = 3.0 + 0.1 * k as f64;
            o.mode_age_s = Some(o.now_s - 1.5);
            m.tick(&o);
            assert_eq!(m.mode, Mode::TakingOff, "at {} s", o.now_s);
        }
        // A heartbeat from after the commands: still disarmed on the ground → refused.
        o.now_s = 7.5;
        o.mode_age_s = Some(0.1);
        assert_eq!(m.tick(&o), vec![Action::StopSetpoints]);
        assert_eq!(m.mode, Mode::Landed);
    }

    #[test]
    fn a_refused_takeoff_ends_landed_and_a_stuck_landing_is_reported() {
        use crate::link::flavour::FlightMode;
        let mut m = Machine::new(Timeouts::default());
        let mut o = obs(0.0);
        m.tick(&o);
        m.request(Request::Takeoff { altitude_m: 1.0 }, &o).unwrap();
        // Its commands answered at 1 s; the heartbeats since say disarmed on the ground.
        o.now_s = 1.0;
        assert_eq!(m.tick(&o), vec![]);
        o.now_s = 4.9;
        assert_eq!(m.tick(&o), vec![]);
        assert_eq!(m.mode, Mode::TakingOff);
        o.now_s = 5.1;
        assert_eq!(m.tick(&o), vec![Action::StopSetpoints]);
        assert_eq!(m.mode, Mode::Landed);
        // Landing: the vehicle acknowledges LAND but keeps loitering → vehicle_mode failsafe;
        // one in LAND that never reports landed → landing_timeout.
        let mut o = airborne(&mut m);
        m.request(Request::Land, &o).unwrap();
        o.vehicle_mode = Some(FlightMode::Hold);
        o.now_s = 5.0;
        assert_eq!(m.tick(&o), vec![]);
        o.now_s = 6.1;
        m.tick(&o);
        assert_eq!(m.failsafe, Some(Failsafe::VehicleMode));
        let mut m = Machine::new(Timeouts::default());
        let mut o = airborne(&mut m);
        m.request(Request::Land, &o).unwrap();
        o.vehicle_mode = Some(FlightMode::Land);
        o.now_s = 62.9;
        m.tick(&o);
        assert_eq!(m.mode, Mode::Landing);
        o.now_s = 63.1;
        m.tick(&o);
        assert_eq!(
            (m.mode, m.failsafe),
            (Mode::Failsafe, Some(Failsafe::LandingTimeout))
        );
    }

    /// On a lossy link the land command can be retried for seconds; heartbeats received
    /// meanwhile, and the first after its answer, left the vehicle before it landed and still
    /// show offboard. They are no verdict: only one sent after the answer is.
    #[test]
    fn a_landing_waits_for_a_heartbeat_sent_after_its_command() {
        use crate::link::flavour::FlightMode;
        let t = Timeouts::default().mode_switch_timeout_s;
        let mut m = Machine::new(Timeouts::default());
        let mut o = airborne(&mut m);
        let t0 = o.now_s;
        m.request(Request::Land, &o).unwrap();
        // The land command is retried for 2 t; heartbeats keep coming, showing offboard.
        o.commands_busy = true;
        for k in 1..=20 {
            o.now_s = t0 + 0.1 * t * f64::from(k);
            o.mode_age_s = Some(0.05);
            assert!(m.tick(&o).is_empty());
            assert_eq!(m.mode, Mode::Landing, "at {} s", o.now_s - t0);
        }
        // Answered; the heartbeat received just after left the vehicle before.
        let done = o.now_s + 0.1;
        o.commands_busy = false;
        for k in 1..=4 {
            o.now_s = done + 0.1 * f64::from(k);
            o.mode_age_s = Some(0.1 * f64::from(k));
            assert!(m.tick(&o).is_empty());
            assert_eq!(m.mode, Mode::Landing, "at {} s", o.now_s - t0);
        }
        // One sent after the answer shows LAND: landing goes on.
        o.vehicle_mode = Some(FlightMode::Land);
        o.now_s = done + 1.0;
        o.mode_age_s = Some(0.05);
        assert!(m.tick(&o).is_empty());
        assert_eq!((m.mode, m.failsafe), (Mode::Landing, None));
        // Had it shown offboard, the vehicle ignored the landing: vehicle-mode failsafe.
        o.vehicle_mode = Some(FlightMode::Offboard);
        assert_eq!(m.tick(&o), vec![Action::StopSetpoints]);
        assert_eq!(
            (m.mode, m.failsafe),
            (Mode::Failsafe, Some(Failsafe::VehicleMode))
        );
    }

    #[test]
    fn a_takeoff_whose_offboard_switch_is_never_shown_is_a_vehicle_mode_failsafe() {
        use crate::link::flavour::FlightMode;
        let mut m = Machine::new(Timeouts::default());
        let mut o = obs(0.0);
        m.tick(&o);
        m.request(Request::Takeoff { altitude_m: 1.0 }, &o).unwrap();
        (o.armed, o.on_ground, o.now_s) = (true, false, 2.0);
        o.position = Some(Vec3::new(0.0, 0.0, -0.95));
        o.vehicle_mode = Some(FlightMode::Takeoff);
        assert_eq!(m.tick(&o), vec![Action::StartOffboard]);
        o.now_s = 4.9;
        assert!(m.tick(&o).is_empty());
        assert_eq!(m.mode, Mode::TakingOff);
        o.now_s = 5.0;
        assert_eq!(m.tick(&o), vec![Action::StopSetpoints]);
        assert_eq!(
            (m.mode, m.failsafe),
            (Mode::Failsafe, Some(Failsafe::VehicleMode))
        );
        assert!(!m.flies());
    }

    #[test]
    fn connect_takeoff_hover_track_land() {
        let mut m = Machine::new(Timeouts::default());
        assert_eq!(m.mode, Mode::Disconnected);
        let mut o = obs(0.0);
        o.link_connected = false;
        assert!(m.request(Request::Takeoff { altitude_m: 1.0 }, &o).is_err());
        o.link_connected = true;
        m.tick(&o);
        assert_eq!(m.mode, Mode::Landed);
        let a = m.request(Request::Takeoff { altitude_m: 1.0 }, &o).unwrap();
        assert_eq!(a, vec![Action::Arm, Action::Takeoff { altitude_m: 1.0 }]);
        assert_eq!(m.mode, Mode::TakingOff);
        // Climbing: not yet 90 %.
        o.armed = true;
        o.on_ground = false;
        o.position = Some(Vec3::new(0.0, 0.0, -0.5));
        assert!(m.tick(&o).is_empty());
        o.position = Some(Vec3::new(0.0, 0.0, -0.95));
        assert_eq!(m.tick(&o), vec![Action::StartOffboard]);
        assert_eq!(m.mode, Mode::TakingOff);
        o.vehicle_mode = Some(crate::link::flavour::FlightMode::Takeoff);
        assert!(m.tick(&o).is_empty());
        assert_eq!(m.mode, Mode::TakingOff, "PX4 still in AUTO.TAKEOFF");
        o.vehicle_mode = Some(crate::link::flavour::FlightMode::Offboard);
        assert!(m.tick(&o).is_empty());
        assert_eq!(m.mode, Mode::Hovering);
        assert_eq!(m.hover_point, Some(Vec3::new(0.0, 0.0, -1.0)));
        // Already in offboard, as its heartbeat says: no mode change is sent for a new goal.
        assert_eq!(m.request(Request::Track, &o).unwrap(), vec![]);
        assert_eq!(m.mode, Mode::Tracking);
        assert_eq!(m.request(Request::Hover, &o).unwrap(), vec![]);
        assert_eq!(m.mode, Mode::Hovering);
        // Its heartbeat says otherwise (the switch not shown yet): the switch is asked for.
        o.vehicle_mode = Some(crate::link::flavour::FlightMode::Hold);
        assert_eq!(
            m.request(Request::Track, &o).unwrap(),
            vec![Action::StartOffboard]
        );
        assert_eq!(m.mode, Mode::Tracking);
        o.vehicle_mode = Some(crate::link::flavour::FlightMode::Offboard);
        assert_eq!(
            m.request(Request::Hover, &o).unwrap(),
            vec![Action::StartOffboard]
        );
        assert_eq!(
            m.hover_point,
            Some(Vec3::new(0.0, 0.0, -0.95)),
            "hover holds where commanded"
        );
        assert_eq!(
            m.request(Request::Land, &o).unwrap(),
            vec![Action::StopSetpoints, Action::Land]
        );
        assert_eq!(m.mode, Mode::Landing);
        o.on_ground = true;
        o.armed = false;
        m.tick(&o);
        assert_eq!(m.mode, Mode::Landed);
    }

    #[test]
    fn requests_in_the_wrong_state_change_nothing() {
        let mut m = Machine::new(Timeouts::default());
        let o = obs(0.0);
        m.tick(&o);
        let before = m.clone();
        for r in [Request::Hover, Request::Track, Request::Land] {
            assert!(matches!(
                m.request(r, &o),
                Err(Refusal::WrongState {
                    mode: Mode::Landed,
                    ..
                })
            ));
            assert_eq!(m, before);
        }
        // Out-of-range and NaN altitudes are invalid, not state errors.
        for alt in [0.0, 50.0, f64::NAN, -1.0] {
            assert!(matches!(
                m.request(Request::Takeoff { altitude_m: alt }, &o),
                Err(Refusal::Invalid(_))
            ));
            assert_eq!(m, before);
        }
        // No mocap: take-off is unavailable.
        let mut stale = o;
        stale.mocap_age_s = Some(1.0);
        assert!(matches!(
            m.request(Request::Takeoff { altitude_m: 1.0 }, &stale),
            Err(Refusal::NoMocap)
        ));
        let mut flying = Machine::new(Timeouts::default());
        let o = airborne(&mut flying);
        let before = flying.clone();
        assert!(matches!(
            flying.request(Request::Takeoff { altitude_m: 1.0 }, &o),
            Err(Refusal::WrongState { .. })
        ));
        assert_eq!(flying, before);
    }

    #[test]
    fn mocap_loss_holds_then_lands_and_recovery_hovers() {
        let mut m = Machine::new(Timeouts::default());
        let mut o = airborne(&mut m);
        m.request(Request::Track, &o).unwrap();
        o.now_s = 4.0;
        o.mocap_age_s = Some(0.3);
        assert_eq!(
            m.tick(&o),
            vec![Action::StopSetpoints, Action::AutopilotHold]
        );
        assert_eq!(
            (m.mode, m.failsafe),
            (Mode::Failsafe, Some(Failsafe::MocapLost))
        );
        // Back within 2 s: hovering, not tracking.
        o.now_s = 5.0;
        o.mocap_age_s = Some(0.01);
        assert_eq!(m.tick(&o), vec![Action::StartOffboard]);
        assert_eq!(m.mode, Mode::Hovering);
        // Lost for good: land after 2 s.
        o.now_s = 6.0;
        o.mocap_age_s = None;
        m.tick(&o);
        o.now_s = 7.9;
        assert!(m.tick(&o).is_empty());
        o.now_s = 8.0;
        assert_eq!(m.tick(&o), vec![Action::Land]);
        assert_eq!(m.mode, Mode::Landing);
        // Back after the vehicle's own failsafe began landing it (its estimate went with the
        // mocap): it is followed landing, not asked up again.
        let mut n = Machine::new(Timeouts::default());
        let mut o = airborne(&mut n);
        o.now_s = 4.0;
        o.mocap_age_s = Some(0.3);
        n.tick(&o);
        o.now_s = 5.0;
        o.mocap_age_s = Some(0.01);
        o.vehicle_mode = Some(FlightMode::Land);
        assert!(
            n.tick(&o).is_empty(),
            "no offboard switch against its landing"
        );
        assert_eq!(n.mode, Mode::Landing);
        o.armed = false;
        o.on_ground = true;
        n.tick(&o);
        assert_eq!(n.mode, Mode::Landed);
    }

    #[test]
    fn link_loss_and_reconnect_never_resume_tracking() {
        let mut m = Machine::new(Timeouts::default());
        let mut o = airborne(&mut m);
        m.request(Request::Track, &o).unwrap();
        o.link_connected = false;
        assert_eq!(m.tick(&o), vec![Action::StopSetpoints], "the stream ends");
        assert!(m.tick(&o).is_empty(), "no commands while the link is down");
        assert_eq!(
            (m.mode, m.failsafe),
            (Mode::Disconnected, Some(Failsafe::LinkLost))
        );
        assert!(matches!(m.request(Request::Land, &o), Err(Refusal::NoLink)));
        o.link_connected = true;
        // Back: the vehicle flew its own failsafe meanwhile; nothing is taken back by itself.
        assert_eq!(m.tick(&o), vec![Action::StopSetpoints]);
        assert_eq!(
            (m.mode, m.failsafe),
            (Mode::Failsafe, Some(Failsafe::LinkLost))
        );
        o.now_s += 30.0;
        assert!(m.tick(&o).is_empty(), "it waits for the operator");
        assert_eq!(m.mode, Mode::Failsafe);
        // The operator's hover takes it back.
        assert_eq!(
            m.request(Request::Hover, &o).unwrap(),
            vec![Action::StartOffboard]
        );
        assert_eq!((m.mode, m.failsafe), (Mode::Hovering, None));
        // On the ground when the link returns: landed.
        let mut g = Machine::new(Timeouts::default());
        let mut o = obs(0.0);
        g.tick(&o);
        o.link_connected = false;
        g.tick(&o);
        o.link_connected = true;
        g.tick(&o);
        assert_eq!(g.mode, Mode::Landed);
        // Airborne when the link went, but it landed itself meanwhile (no position over a
        // dead Wi-Fi): landed, not hovering on the floor.
        let mut h = Machine::new(Timeouts::default());
        let mut o = airborne(&mut h);
        o.link_connected = false;
        h.tick(&o);
        o.link_connected = true;
        o.armed = false;
        o.on_ground = true;
        o.position = Some(Vec3::zeros());
        assert!(h.tick(&o).is_empty());
        assert_eq!((h.mode, h.failsafe), (Mode::Landed, None));
    }

    /// On a lossy link the heartbeat that shows the switch may come seconds late: a heartbeat
    /// from before the switch is no verdict, the first one after it is, and without any the
    /// switch fails at twice the timeout.
    #[test]
    fn a_mode_switch_waits_for_a_heartbeat_sent_after_it() {
        let t = Timeouts::default().mode_switch_timeout_s;
        let mut m = Machine::new(Timeouts::default());
        let mut o = airborne(&mut m);
        // Out of offboard by an outage, taken back by the operator at `t0`.
        let t0 = o.now_s;
        m.offboard_seen = false;
        m.offboard_since = Some(t0);
        o.vehicle_mode = Some(FlightMode::Hold);
        // Its last heartbeat is from before the switch, and every one since is lost.
        for k in 1..=4 {
            o.now_s = t0 + t * 0.45 * f64::from(k);
            o.mode_age_s = Some(o.now_s - (t0 - 0.2));
            assert!(m.tick(&o).is_empty(), "no verdict at {} s", o.now_s - t0);
            assert_eq!(m.mode, Mode::Hovering);
        }
        // A heartbeat sent after the switch shows offboard: flying.
        o.vehicle_mode = Some(FlightMode::Offboard);
        o.mode_age_s = Some(0.1);
        assert!(m.tick(&o).is_empty());
        assert!(m.offboard_seen);
        // Another switch, and no heartbeat at all after it: failed at twice the timeout.
        let t1 = o.now_s;
        m.offboard_seen = false;
        m.offboard_since = Some(t1);
        o.vehicle_mode = Some(FlightMode::Hold);
        o.now_s = t1 + 2.0 * t - 0.01;
        o.mode_age_s = Some(o.now_s - t1);
        assert!(m.tick(&o).is_empty());
        o.now_s = t1 + 2.0 * t;
        o.mode_age_s = Some(o.now_s - t1);
        assert_eq!(m.tick(&o), vec![Action::StopSetpoints]);
        assert_eq!(
            (m.mode, m.failsafe),
            (Mode::Failsafe, Some(Failsafe::VehicleMode))
        );
    }

    #[test]
    fn target_loss_hovers_and_geofence_breach_hovers_at_the_fence() {
        let mut m = Machine::new(Timeouts::default());
        let mut o = airborne(&mut m);
        o.target_age_s = Some(0.1);
        m.request(Request::Track, &o).unwrap();
        o.target_age_s = Some(0.6);
        m.tick(&o);
        assert_eq!(
            (m.mode, m.failsafe),
            (Mode::Hovering, Some(Failsafe::TargetLost))
        );
        // Tracking refused while the target is lost.
        assert!(matches!(
            m.request(Request::Track, &o),
            Err(Refusal::TargetNotTracked)
        ));
        o.target_age_s = Some(0.1);
        m.request(Request::Track, &o).unwrap();
        o.inside_fence = false;
        o.fence_point = Some(Vec3::new(3.0, 0.0, -1.0));
        m.tick(&o);
        assert_eq!(
            (m.mode, m.failsafe),
            (Mode::Hovering, Some(Failsafe::Geofence))
        );
        assert_eq!(m.hover_point, Some(Vec3::new(3.0, 0.0, -1.0)));
    }

    #[test]
    fn emergency_stop_from_anywhere() {
        let mut m = Machine::new(Timeouts::default());
        let mut o = airborne(&mut m);
        o.link_connected = false;
        assert_eq!(
            m.request(Request::EmergencyStop, &o).unwrap(),
            vec![Action::StopSetpoints, Action::ForceDisarm]
        );
        assert_eq!(m.mode, Mode::Landed);
    }
}
