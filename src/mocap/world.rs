//! The world model: which tracked body is what (a vehicle, a target, an obstacle with a radius),
//! each body's latest pose, its velocity from a filter over the **mocap** timestamps, and why any
//! sample was refused. **Pure**: time enters as arguments (`received_s` is the caller's
//! monotonic clock, used for ages; the mocap timestamp is used for velocities).
//!
//! Rejected — counted by reason, never fatal: non-finite values, untracked bodies, duplicated
//! or out-of-order frames and samples, and jumps faster than `max_speed`.

use super::{BodySample, MocapFrame};
use crate::control::estimate::{Update, VelocityFilter};
use crate::geometry::{Quat, QuatExt, Vec3, Vec3Ext};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// What a body is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// A vehicle's own body (its pose is also forwarded to the vehicle).
    Vehicle,
    Target,
    Obstacle,
}

/// One configured body (`[[mocap.bodies]]`): matched by name, or by streaming id.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodyConfig {
    #[serde(default)]
    pub name: Option<String>,
    #[serde(default)]
    pub id: Option<i32>,
    pub role: Role,
    /// Obstacle radius, m.
    #[serde(default)]
    pub radius_m: f64,
    /// VRPN: the tracker (sender) streaming this body, when its name is not `name`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tracker: Option<String>,
}

/// World-model parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    pub bodies: Vec<BodyConfig>,
    /// A sample implying a faster motion than this is a jump and rejected, m/s.
    pub max_speed: f64,
    /// A body not seen for longer than this is stale, s.
    pub timeout_s: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            bodies: Vec::new(),
            max_speed: 10.0,
            timeout_s: 0.25,
        }
    }
}

impl WorldConfig {
    pub fn validate(&self, prefix: &str) -> Result<(), crate::control::ParamError> {
        use crate::control::{check_nonneg, ParamError};
        check_nonneg(&format!("{prefix}.max_speed"), self.max_speed, true)?;
        check_nonneg(&format!("{prefix}.timeout_s"), self.timeout_s, true)?;
        for (i, b) in self.bodies.iter().enumerate() {
            if b.name.is_none() && b.id.is_none() {
                return Err(ParamError::new(
                    format!("{prefix}.bodies[{i}]"),
                    "needs a name or an id",
                ));
            }
            check_nonneg(&format!("{prefix}.bodies[{i}].radius_m"), b.radius_m, false)?;
        }
        Ok(())
    }
}

/// Why a sample or frame was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Reject {
    NonFinite,
    Untracked,
    DuplicateFrame,
    OutOfOrderFrame,
    OutOfOrderSample,
    Jump,
}

/// One body's current state.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BodyState {
    /// The name, or `id:N` when the source gave no name.
    pub key: String,
    pub id: Option<i32>,
    /// `None`: seen but not configured (kept, unused).
    pub role: Option<Role>,
    pub radius_m: f64,
    /// NED, m.
    pub pos: Vec3,
    /// NED, m/s (filtered over mocap timestamps).
    pub vel: Vec3,
    #[serde(skip)]
    pub att: Quat,
    /// NED heading, rad.
    pub yaw: f64,
    /// The latest sample of this body was tracked (false while its markers are occluded: the
    /// pose is then the last tracked one and ages).
    pub tracked: bool,
    /// Mocap time of the last accepted sample, s.
    pub t_s: f64,
    /// Caller's clock when the last accepted sample arrived, s.
    pub received_s: f64,
    /// When the last accepted sample was captured, on the caller's clock, s: its arrival less
    /// the delay it had beyond the fastest frames, judged from the source's own timestamps
    /// ([`super::capture`]: QTM's, VRPN's, fieldpilot-json's `t` if it keeps time, NatNet's
    /// transmit time), and less the rig's reported exposure → transmit latency (NatNet); the
    /// arrival when neither is known. The vision pose sent to the vehicle's EKF is stamped with it.
    #[serde(skip)]
    pub captured_s: f64,
}

impl BodyState {
    /// Seconds since the last accepted sample, on the caller's clock.
    pub fn age(&self, now_s: f64) -> f64 {
        now_s - self.received_s
    }

    pub fn is_fresh(&self, now_s: f64, timeout_s: f64) -> bool {
        self.age(now_s) <= timeout_s
    }
}

/// Per-source statistics.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SourceStats {
    pub frames: u64,
    /// Frame rate, Hz (smoothed over arrival times).
    pub rate_hz: f64,
    pub decode_errors: u64,
    /// Datagrams from a sender that is not the configured source (another host, another port).
    pub foreign_datagrams: u64,
    pub rejected: BTreeMap<Reject, u64>,
    /// Latest mocap latency (mid-exposure → transmit), s, when the source reports it.
    pub latency_s: Option<f64>,
    /// Times the source restarted (frame counter or clock jumped back far).
    pub restarts: u64,
    /// Frames missing from the source's frame counter (lost datagrams or dropped frames).
    pub dropped_frames: u64,
    /// Why the source is not streaming, while it is not (QTM, VRPN: "cannot connect to …",
    /// "QTM refused …"); `None` once frames flow.
    pub problem: Option<String>,
    /// When the last few frames arrived (the control loop's reaction is timed from the first
    /// frame since its previous step).
    #[serde(skip)]
    pub arrivals: FrameArrivals,
}

/// The arrival of the last [`FrameArrivals::HELD`] accepted frames, by their count
/// ([`SourceStats::frames`]), s on the caller's clock.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrameArrivals([f64; FrameArrivals::HELD]);

impl FrameArrivals {
    /// 16 frames: 67 ms at 240 Hz, more than a control step waits for a frame it skipped.
    pub const HELD: usize = 16;

    fn note(&mut self, frame: u64, received_s: f64) {
        self.0[(frame % Self::HELD as u64) as usize] = received_s;
    }

    /// When frame `frame` arrived, `frames` having been counted: `None` if it has not; the
    /// oldest held if it is older than those (a lower bound on its age).
    pub fn of(&self, frame: u64, frames: u64) -> Option<f64> {
        if frame == 0 || frame > frames {
            return None;
        }
        let held = frames.saturating_sub(Self::HELD as u64 - 1).max(1);
        Some(self.0[(frame.max(held) % Self::HELD as u64) as usize])
    }
}

/// What the world model publishes.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct WorldSnapshot {
    /// Incremented on every published change.
    pub seq: u64,
    pub bodies: Vec<BodyState>,
    pub stats: SourceStats,
}

impl WorldSnapshot {
    pub fn body(&self, key: &str) -> Option<&BodyState> {
        self.bodies.iter().find(|b| b.key == key)
    }
}

struct Track {
    state: BodyState,
    /// The source gave no name: matched by streaming id.
    named_by_id: bool,
    filter: VelocityFilter,
    last_t: f64,
    /// The streaming id its `state.role` was looked up for (`None`: not yet).
    role_for: Option<Option<i32>>,
}

/// The world model.
pub struct World {
    cfg: WorldConfig,
    tracks: Vec<Track>,
    last_frame: Option<(i64, f64)>,
    last_arrival: Option<f64>,
    /// The frames' mean arrival interval (an exponential mean), s.
    interval_s: f64,
    snapshot: WorldSnapshot,
    /// How long each datagram waited in the source's socket before it was read, s.
    read_waits: Option<std::sync::Arc<crate::timing::Samples>>,
    /// Datagrams that waited over [`World::LONG_READ_WAIT_S`].
    long_read_waits: u64,
    /// The source's clock against the caller's, for the capture times of sources that report
    /// no latency.
    capture: super::capture::Clock,
    /// How much later than the fastest frames each frame arrived, by the source's own clock
    /// (while it is believed), s.
    arrival_jitter: Option<std::sync::Arc<crate::timing::Samples>>,
    /// Where the source's raw bytes are recorded, as received (the session recording).
    raw: Option<crate::record::Chan>,
    /// Where a connected source's session events are recorded ([`World::record_session`]).
    session: Option<crate::record::Chan>,
}

/// When a frame arrived and when it was captured, both on the caller's clock, s.
#[derive(Clone, Copy, Debug)]
struct Arrival {
    received_s: f64,
    captured_s: f64,
}

/// A reported exposure → transmit latency beyond this is not believed, s.
const MAX_LATENCY_S: f64 = 1.0;

/// A frame counter or clock that goes back by more than this is a restarted source.
const RESTART_FRAMES: i64 = 1000;
const RESTART_SECONDS: f64 = 5.0;

impl World {
    pub fn new(cfg: WorldConfig) -> World {
        World {
            cfg,
            tracks: Vec::new(),
            last_frame: None,
            last_arrival: None,
            interval_s: 0.0,
            snapshot: WorldSnapshot::default(),
            read_waits: None,
            long_read_waits: 0,
            capture: super::capture::Clock::default(),
            arrival_jitter: None,
            raw: None,
            session: None,
        }
    }

    /// The same, recording the source's raw bytes into `raw` (each datagram, or each read of a
    /// stream, as received: [`World::record_raw`]).
    pub fn with_recording(mut self, raw: Option<crate::record::Chan>) -> World {
        self.raw = raw;
        self
    }

    /// The same, recording a connected source's session events into `session` (QTM, VRPN:
    /// [`World::record_session`]).
    pub fn with_session_recording(mut self, session: Option<crate::record::Chan>) -> World {
        self.session = session;
        self
    }

    /// Records what a connected source's session decided, between its raw messages (a new
    /// connection, QTM's body names): what `fieldpilot replay` needs besides the raw bytes to
    /// decode them as the source did ([`crate::mocap::session`]).
    pub fn record_session(&self, event: &crate::mocap::session::SessionEvent) {
        if let Some(c) = &self.session {
            c.log(
                std::time::Instant::now(),
                crate::record::Payload::Json(event.to_json()),
            );
        }
    }

    /// Records bytes the source received at `at` (the session recording; nothing without one).
    pub fn record_raw(&self, at: std::time::Instant, bytes: &[u8]) {
        if let Some(c) = &self.raw {
            c.bytes(at, bytes);
        }
    }

    /// The same, recording each datagram's wait in its socket ([`World::note_read_wait`]) into
    /// `waits` (`fieldpilot_mocap_read_wait_seconds`).
    pub fn with_read_waits(mut self, waits: std::sync::Arc<crate::timing::Samples>) -> World {
        self.read_waits = Some(waits);
        self
    }

    /// The same, recording into `jitter` how much later than the fastest frames of the last two
    /// seconds each frame arrived, judged by the source's own timestamps and taken out of its
    /// capture time ([`super::capture`]; `fieldpilot_mocap_arrival_jitter_seconds`).
    pub fn with_arrival_jitter(mut self, jitter: std::sync::Arc<crate::timing::Samples>) -> World {
        self.arrival_jitter = Some(jitter);
        self
    }

    /// A datagram of the source waited this long in its socket before its thread read it (the
    /// kernel's stamp → the read; `None`: the socket gives no stamp).
    /// Returns how many datagrams have waited over [`World::LONG_READ_WAIT_S`] (counted only
    /// then: the caller says so, rate-limited).
    pub fn note_read_wait(&mut self, waited: Option<std::time::Duration>) -> Option<u64> {
        let w = waited?.as_secs_f64();
        if let Some(s) = &self.read_waits {
            s.record(w);
        }
        (w > Self::LONG_READ_WAIT_S).then(|| {
            self.long_read_waits += 1;
            self.long_read_waits
        })
    }

    /// A datagram that waited longer than this in its socket was late to be read: a whole
    /// control period at 100 Hz.
    pub const LONG_READ_WAIT_S: f64 = 0.010;

    pub fn config(&self) -> &WorldConfig {
        &self.cfg
    }

    fn reject(&mut self, r: Reject) {
        *self.snapshot.stats.rejected.entry(r).or_insert(0) += 1;
    }

    /// The source reconnected (a restarted server): its frame counter and clock start again, so
    /// forget the last frame and restart every velocity filter.
    pub fn source_restarted(&mut self) {
        self.snapshot.stats.restarts += 1;
        self.last_frame = None;
        self.capture = super::capture::Clock::default();
        for t in &mut self.tracks {
            t.filter.reset();
            t.last_t = f64::NEG_INFINITY;
        }
    }

    /// Says why the source is not streaming (`None`: it is).
    pub fn set_problem(&mut self, why: Option<&str>) {
        if self.snapshot.stats.problem.as_deref() != why {
            self.snapshot.stats.problem = why.map(str::to_string);
        }
    }

    /// Counts a datagram that could not be decoded.
    pub fn decode_error(&mut self) {
        self.snapshot.stats.decode_errors += 1;
    }

    /// Counts a datagram from a sender that is not the source; returns the new total (for
    /// rate-limited logging).
    pub fn foreign_datagram(&mut self) -> u64 {
        self.snapshot.stats.foreign_datagrams += 1;
        self.snapshot.stats.foreign_datagrams
    }

    fn role_of(&self, name: Option<&str>, id: Option<i32>) -> Option<&BodyConfig> {
        self.cfg
            .bodies
            .iter()
            .find(|b| b.name.is_some() && b.name.as_deref() == name)
            .or_else(|| {
                self.cfg
                    .bodies
                    .iter()
                    .find(|b| b.name.is_none() && b.id.is_some() && b.id == id)
            })
    }

    /// Ingests one decoded frame that arrived at `received_s`. Returns how many body samples
    /// were accepted.
    pub fn ingest(&mut self, frame: &MocapFrame, received_s: f64) -> usize {
        if !self.accept_frame(frame, received_s) {
            return 0;
        }
        let latency = frame
            .latency_s
            .filter(|l| (0.0..=MAX_LATENCY_S).contains(l));
        // NatNet: its transmit time on its clock judges the network's delay, and its latency
        // reaches back from the transmit to the exposure (a latency out of reason is left out,
        // and the clock still judges by the transmit time: one time base per source, not two
        // taking turns and restarting it). NatNet 2 (no transmit time): the arrival less the
        // latency. The others: their timestamp is the capture itself, judging the rig PC's
        // delay and the network's together.
        let captured_s = match (frame.sent_s, latency) {
            (Some(sent), l) => self.delivered(Some(sent), received_s) - l.unwrap_or(0.0),
            (None, Some(l)) => received_s - l,
            (None, None) => self.delivered(Some(frame.timestamp_s), received_s),
        };
        let at = Arrival {
            received_s,
            captured_s,
        };
        let mut accepted = 0;
        for (k, b) in frame.bodies.iter().enumerate() {
            if self.ingest_body(k, b, frame.timestamp_s, at) {
                accepted += 1;
            }
        }
        accepted
    }

    /// The frame as a whole: a finite timestamp, not a repeat or older than the last (a source
    /// that restarted starts again), dropped frames counted; the rate and latency noted.
    fn accept_frame(&mut self, frame: &MocapFrame, received_s: f64) -> bool {
        if !frame.timestamp_s.is_finite() {
            self.reject(Reject::NonFinite);
            return false;
        }
        if let (Some(n), Some((last_n, last_t))) = (frame.frame_number, self.last_frame) {
            let restarted =
                n < last_n - RESTART_FRAMES || frame.timestamp_s < last_t - RESTART_SECONDS;
            if restarted {
                self.source_restarted();
            } else if n == last_n {
                self.reject(Reject::DuplicateFrame);
                return false;
            } else if n < last_n {
                self.reject(Reject::OutOfOrderFrame);
                return false;
            } else {
                self.snapshot.stats.dropped_frames += (n - last_n - 1) as u64;
            }
        }
        if let Some(n) = frame.frame_number {
            self.last_frame = Some((n, frame.timestamp_s));
        }
        let stats = &mut self.snapshot.stats;
        stats.frames += 1;
        stats.arrivals.note(stats.frames, received_s);
        if let Some(prev) = self.last_arrival {
            // The mean interval, not the mean of 1/interval: two frames bunched by a busy
            // machine or a jittery network (1 ms, then 19 ms) are still 100 Hz, not 500.
            let dt = received_s - prev;
            if dt >= 0.0 {
                self.interval_s = if self.interval_s > 0.0 {
                    0.95 * self.interval_s + 0.05 * dt
                } else {
                    dt
                };
                if self.interval_s > 0.0 {
                    stats.rate_hz = 1.0 / self.interval_s;
                }
            }
        }
        self.last_arrival = Some(received_s);
        if frame.latency_s.is_some() {
            stats.latency_s = frame.latency_s;
        }
        true
    }

    /// When a frame the source stamped `stamp_s` on its own clock left it (its stamp's moment),
    /// on the caller's clock: its arrival less the delay it had beyond the fastest frames,
    /// which is recorded; the arrival while the source's clock is not believed.
    fn delivered(&mut self, stamp_s: Option<f64>, received_s: f64) -> f64 {
        match stamp_s.and_then(|t| self.capture.captured(t, received_s)) {
            Some(c) => {
                if let Some(j) = &self.arrival_jitter {
                    j.record(received_s - c);
                }
                c
            }
            None => received_s,
        }
    }

    /// The track of a body (the `k`-th of its frame), without building a key (no allocation
    /// per frame). Sources list their bodies in the same order frame after frame: the track at
    /// the body's own place is tried first, so a frame of n bodies costs O(n), not O(n²).
    fn find_track(&mut self, k: usize, name: Option<&str>, id: Option<i32>) -> Option<usize> {
        let is_it = |t: &Track| match name {
            Some(n) => t.state.key == n,
            None => t.named_by_id && t.state.id == id,
        };
        let found = match self.tracks.get(k) {
            Some(t) if is_it(t) => Some(k),
            _ => self.tracks.iter().position(is_it),
        };
        let (None, Some(n)) = (found, name) else {
            return found;
        };
        // The name arrived (NatNet MODELDEF) after frames keyed by id: the `id:N` track becomes
        // the named one instead of lingering beside it.
        let i = self
            .tracks
            .iter()
            .position(|t| t.named_by_id && id.is_some() && t.state.id == id)?;
        let (role, radius) = self
            .role_of(Some(n), id)
            .map_or((None, 0.0), |c| (Some(c.role), c.radius_m));
        let t = &mut self.tracks[i];
        t.named_by_id = false;
        t.role_for = None;
        t.state.key = n.to_string();
        t.state.role = role;
        t.state.radius_m = radius;
        Some(i)
    }

    /// One body of a frame: untracked and non-finite samples refused, its track found (or
    /// started), then updated. True when the sample was taken.
    fn ingest_body(&mut self, k: usize, b: &BodySample, frame_t: f64, at: Arrival) -> bool {
        let name = b.name.as_deref().filter(|n| !n.is_empty());
        if name.is_none() && b.id.is_none() {
            self.reject(Reject::NonFinite);
            return false;
        }
        let found = self.find_track(k, name, b.id);
        if !b.tracked {
            if let Some(i) = found {
                self.tracks[i].state.tracked = false;
            }
            self.reject(Reject::Untracked);
            return false;
        }
        let att_ok = b.att.w.is_finite()
            && b.att.i.is_finite()
            && b.att.j.is_finite()
            && b.att.k.is_finite();
        if !b.pos.is_finite() || !att_ok {
            self.reject(Reject::NonFinite);
            return false;
        }
        // The configured role, looked up once per track (a scan of the configured bodies).
        let cached = found
            .map(|i| &self.tracks[i])
            .filter(|t| t.role_for == Some(b.id))
            .map(|t| (t.state.role, t.state.radius_m));
        let (role, radius) = cached.unwrap_or_else(|| {
            self.role_of(name, b.id)
                .map_or((None, 0.0), |c| (Some(c.role), c.radius_m))
        });
        let idx = match found {
            Some(i) => i,
            None => self.new_track(name, b, role, radius, at),
        };
        self.update_track(idx, b, frame_t, (role, radius), at)
    }

    fn new_track(
        &mut self,
        name: Option<&str>,
        b: &BodySample,
        role: Option<Role>,
        radius_m: f64,
        at: Arrival,
    ) -> usize {
        let key = match (name, b.id) {
            (Some(n), _) => n.to_string(),
            (None, id) => format!("id:{}", id.unwrap_or_default()),
        };
        self.tracks.push(Track {
            named_by_id: name.is_none(),
            state: BodyState {
                key,
                id: b.id,
                role,
                radius_m,
                pos: b.pos,
                vel: Vec3::zeros(),
                att: b.att,
                yaw: b.att.yaw(),
                tracked: true,
                t_s: f64::NEG_INFINITY,
                received_s: at.received_s,
                captured_s: at.captured_s,
            },
            filter: VelocityFilter::default(),
            last_t: f64::NEG_INFINITY,
            role_for: None,
        });
        self.tracks.len() - 1
    }

    /// A track takes a sample newer than its last and within `max_speed` of it (a jump is a
    /// mislabelled marker set, refused); its velocity comes from the filter.
    fn update_track(
        &mut self,
        idx: usize,
        b: &BodySample,
        frame_t: f64,
        (role, radius): (Option<Role>, f64),
        at: Arrival,
    ) -> bool {
        let max_speed = self.cfg.max_speed;
        let t = &mut self.tracks[idx];
        let rejected = &mut self.snapshot.stats.rejected;
        if frame_t <= t.last_t {
            *rejected.entry(Reject::OutOfOrderSample).or_insert(0) += 1;
            return false;
        }
        if t.last_t.is_finite() {
            let dt = frame_t - t.last_t;
            if (b.pos - t.state.pos).norm() > max_speed * dt + 1e-3 {
                *rejected.entry(Reject::Jump).or_insert(0) += 1;
                return false;
            }
        }
        match t.filter.update(frame_t, b.pos) {
            Update::Accepted | Update::Initialised => {}
            Update::NotNewer | Update::NotFinite => return false,
        }
        let vel = t.filter.estimate().map_or(Vec3::zeros(), |(_, _, v)| v);
        t.last_t = frame_t;
        t.state.id = b.id.or(t.state.id);
        t.state.role = role;
        t.state.radius_m = radius;
        t.role_for = Some(b.id);
        t.state.pos = b.pos;
        t.state.vel = vel;
        t.state.att = b.att;
        t.state.yaw = b.att.yaw();
        t.state.t_s = frame_t;
        t.state.received_s = at.received_s;
        t.state.captured_s = at.captured_s;
        t.state.tracked = true;
        true
    }

    /// The current snapshot (bodies in first-seen order), with `seq` advanced.
    pub fn publish(&mut self) -> WorldSnapshot {
        let mut out = WorldSnapshot::default();
        self.publish_into(&mut out);
        out
    }

    /// Writes the snapshot into `out` in place, reusing its allocations (with
    /// `watch::Sender::send_modify` nothing is allocated per frame in steady state).
    pub fn publish_into(&mut self, out: &mut WorldSnapshot) {
        self.snapshot.seq += 1;
        out.seq = self.snapshot.seq;
        out.bodies.truncate(self.tracks.len());
        for (i, t) in self.tracks.iter().enumerate() {
            match out.bodies.get_mut(i) {
                Some(dst) => {
                    let src = &t.state;
                    dst.key.clone_from(&src.key);
                    dst.id = src.id;
                    dst.role = src.role;
                    dst.radius_m = src.radius_m;
                    dst.pos = src.pos;
                    dst.vel = src.vel;
                    dst.att = src.att;
                    dst.yaw = src.yaw;
                    dst.tracked = src.tracked;
                    dst.t_s = src.t_s;
                    dst.received_s = src.received_s;
                    dst.captured_s = src.captured_s;
                }
                None => out.bodies.push(t.state.clone()),
            }
        }
        let st = &self.snapshot.stats;
        out.stats.frames = st.frames;
        out.stats.rate_hz = st.rate_hz;
        out.stats.decode_errors = st.decode_errors;
        out.stats.foreign_datagrams = st.foreign_datagrams;
        out.stats.latency_s = st.latency_s;
        out.stats.restarts = st.restarts;
        out.stats.dropped_frames = st.dropped_frames;
        out.stats.arrivals = st.arrivals;
        if out.stats.problem != st.problem {
            out.stats.problem.clone_from(&st.problem);
        }
        if out.stats.rejected != st.rejected {
            out.stats.rejected.clone_from(&st.rejected);
        }
    }

    /// Statistics so far.
    pub fn stats(&self) -> &SourceStats {
        &self.snapshot.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mocap::BodySample;

    fn sample(name: &str, pos: Vec3) -> BodySample {
        BodySample {
            id: None,
            name: Some(name.into()),
            pos,
            att: Quat::identity(),
            tracked: true,
        }
    }

    fn frame(n: i64, t: f64, bodies: Vec<BodySample>) -> MocapFrame {
        MocapFrame {
            frame_number: Some(n),
            timestamp_s: t,
            latency_s: None,
            sent_s: None,
            bodies,
        }
    }

    fn cfg() -> WorldConfig {
        WorldConfig {
            bodies: vec![
                BodyConfig {
                    name: Some("cf1".into()),
                    id: None,
                    role: Role::Vehicle,
                    radius_m: 0.0,
                    tracker: None,
                },
                BodyConfig {
                    name: None,
                    id: Some(9),
                    role: Role::Obstacle,
                    radius_m: 0.3,
                    tracker: None,
                },
            ],
            ..WorldConfig::default()
        }
    }

    #[test]
    fn a_datagram_late_to_be_read_is_recorded_and_a_long_wait_counted() {
        let waits = std::sync::Arc::new(crate::timing::Samples::default());
        let mut w = World::new(cfg()).with_read_waits(waits.clone());
        let ms = |m: u64| Some(std::time::Duration::from_millis(m));
        assert_eq!(w.note_read_wait(ms(1)), None, "a millisecond is not late");
        assert_eq!(w.note_read_wait(None), None, "no stamp: nothing known");
        assert_eq!(w.note_read_wait(ms(25)), Some(1));
        assert_eq!(w.note_read_wait(ms(11)), Some(2));
        let s = waits.summary();
        assert_eq!(s.count, 3);
        assert!((s.max_ever - 0.025).abs() < 1e-12, "{s:?}");
    }

    #[test]
    fn a_body_is_captured_by_the_rigs_latency_or_by_its_clock() {
        let mut w = World::new(cfg());
        let body = |w: &mut World| w.publish().body("cf1").cloned().unwrap();
        // A source with timestamps on its own clock (QTM, VRPN): 100 Hz, 3 ms on the way; after
        // two seconds a frame 12 ms late is timed at its capture plus those 3 ms.
        for n in 1..=200i64 {
            let t = n as f64 / 100.0;
            w.ingest(
                &frame(n, 500.0 + t, vec![sample("cf1", Vec3::zeros())]),
                t + 0.003,
            );
            let b = body(&mut w);
            assert!((b.captured_s - b.received_s).abs() < 1e-9, "{b:?}");
        }
        w.ingest(
            &frame(201, 502.01, vec![sample("cf1", Vec3::zeros())]),
            2.01 + 0.003 + 0.012,
        );
        let b = body(&mut w);
        assert!((b.received_s - 2.025).abs() < 1e-9);
        assert!((b.captured_s - 2.013).abs() < 1e-9, "{b:?}");
        // A frame that reports its latency (NatNet) is captured that long before its arrival;
        // one out of reason (NaN, over a second) is not believed.
        let mut f = frame(202, 502.02, vec![sample("cf1", Vec3::zeros())]);
        f.latency_s = Some(0.020);
        w.ingest(&f, 2.023);
        assert!((body(&mut w).captured_s - 2.003).abs() < 1e-9);
        for (n, bad) in [(203, f64::NAN), (204, 5.0), (205, -0.1)] {
            let t = n as f64 / 100.0;
            let mut f = frame(n, 500.0 + t, vec![sample("cf1", Vec3::zeros())]);
            f.latency_s = Some(bad);
            w.ingest(&f, t + 0.003);
            let b = body(&mut w);
            assert!((b.captured_s - b.received_s).abs() < 1e-9, "{bad}: {b:?}");
        }
    }

    #[test]
    fn a_natnet_frame_late_on_the_network_is_captured_by_its_transmit_time() {
        let mut w = World::new(cfg());
        let natnet = |n: i64, t: f64| {
            let mut f = frame(n, t, vec![sample("cf1", Vec3::zeros())]);
            // 6 ms from mid-exposure to transmit; transmitted on Motive's clock at t + 70 s.
            f.latency_s = Some(0.006);
            f.sent_s = Some(70.0 + t);
            f
        };
        for n in 1..=200i64 {
            let t = n as f64 / 100.0;
            w.ingest(&natnet(n, t), t + 0.001);
        }
        let b = w.publish().body("cf1").cloned().unwrap();
        assert!((b.captured_s - (2.001 - 0.006)).abs() < 1e-9, "{b:?}");
        // The next one 8 ms late between Motive's send and ours.
        w.ingest(&natnet(201, 2.01), 2.01 + 0.001 + 0.008);
        let b = w.publish().body("cf1").cloned().unwrap();
        assert!((b.captured_s - (2.011 - 0.006)).abs() < 1e-9, "{b:?}");
        // One whose latency is out of reason, 3 ms late: timed by its transmit time alone, and
        // the clock keeps its time base (the next is still judged by it, not by the arrival).
        let mut f = natnet(202, 2.02);
        f.latency_s = Some(5.0);
        w.ingest(&f, 2.02 + 0.001 + 0.003);
        let b = w.publish().body("cf1").cloned().unwrap();
        assert!((b.captured_s - 2.021).abs() < 1e-9, "{b:?}");
        w.ingest(&natnet(203, 2.03), 2.03 + 0.001 + 0.004);
        let b = w.publish().body("cf1").cloned().unwrap();
        assert!((b.captured_s - (2.031 - 0.006)).abs() < 1e-9, "{b:?}");
    }

    #[test]
    fn the_arrival_of_each_of_the_last_frames_is_kept_by_its_count() {
        let mut w = World::new(cfg());
        let at = |w: &World, k: u64| w.stats().arrivals.of(k, w.stats().frames);
        assert_eq!(at(&w, 1), None, "no frame yet");
        for n in 1..=40i64 {
            // Frame n arrives at n ms; a duplicate is not a frame.
            w.ingest(
                &frame(n, n as f64 / 100.0, vec![sample("cf1", Vec3::zeros())]),
                n as f64 * 1e-3,
            );
            w.ingest(
                &frame(n, n as f64 / 100.0, vec![sample("cf1", Vec3::zeros())]),
                1.0,
            );
        }
        assert_eq!(w.stats().frames, 40);
        assert_eq!(at(&w, 40), Some(0.040));
        assert_eq!(at(&w, 25), Some(0.025), "the 16th latest");
        assert_eq!(
            at(&w, 3),
            Some(0.025),
            "older than those held: the oldest held"
        );
        assert_eq!(at(&w, 41), None, "not yet counted");
        assert_eq!(at(&w, 0), None);
        // And as the world publishes them.
        let mut published = WorldSnapshot::default();
        w.publish_into(&mut published);
        assert_eq!(
            published.stats.arrivals.of(40, published.stats.frames),
            Some(0.040)
        );
    }

    #[test]
    fn a_name_arriving_after_frames_keyed_by_id_renames_the_track() {
        let mut w = World::new(cfg());
        let by_id = |n: i64, name: Option<&str>| {
            frame(
                n,
                n as f64 / 100.0,
                vec![BodySample {
                    id: Some(1),
                    name: name.map(str::to_string),
                    ..sample("", Vec3::new(0.0, 0.0, -1.0))
                }],
            )
        };
        w.ingest(&by_id(0, None), 1.0);
        assert!(w.publish().body("id:1").is_some());
        w.ingest(&by_id(1, Some("cf1")), 1.01);
        let s = w.publish();
        let keys: Vec<&str> = s.bodies.iter().map(|b| b.key.as_str()).collect();
        assert_eq!(keys, ["cf1"]);
        assert_eq!(s.body("cf1").map(|b| b.role), Some(Some(Role::Vehicle)));
    }

    /// The track at a body's own place is only a first guess: a source that reorders its
    /// bodies (a body added, one dropped) still gets each sample on its own track and role.
    #[test]
    fn bodies_that_change_places_keep_their_tracks_and_roles() {
        let mut w = World::new(cfg());
        let obstacle = |x: f64| BodySample {
            id: Some(9),
            name: None,
            ..sample("", Vec3::new(x, 0.0, -1.0))
        };
        let cf1 = |x: f64| sample("cf1", Vec3::new(x, 1.0, -1.0));
        for k in 0..20 {
            let t = k as f64 / 100.0;
            let (a, b) = (cf1(0.5 * t), obstacle(2.0 - 0.5 * t));
            let bodies = if k % 2 == 0 { vec![a, b] } else { vec![b, a] };
            assert_eq!(w.ingest(&frame(k, t, bodies), 100.0 + t), 2);
        }
        let s = w.publish();
        assert_eq!(s.bodies.len(), 2);
        let (c, o) = (s.body("cf1").unwrap(), s.body("id:9").unwrap());
        assert!(
            (c.pos.x - 0.095).abs() < 1e-9 && c.pos.y == 1.0,
            "{:?}",
            c.pos
        );
        assert!(
            (o.pos.x - 1.905).abs() < 1e-9 && o.pos.y == 0.0,
            "{:?}",
            o.pos
        );
        assert!((c.vel.x - 0.5).abs() < 0.01 && (o.vel.x + 0.5).abs() < 0.01);
        assert_eq!(
            (c.role, o.role, o.radius_m),
            (Some(Role::Vehicle), Some(Role::Obstacle), 0.3)
        );
        assert!(s.stats.rejected.is_empty(), "{:?}", s.stats.rejected);
    }

    #[test]
    fn roles_velocity_and_age() {
        let mut w = World::new(cfg());
        for k in 0..120 {
            let t = k as f64 / 120.0;
            let mut f = frame(k, t, vec![sample("cf1", Vec3::new(0.5 * t, 0.0, -1.0))]);
            f.bodies.push(BodySample {
                id: Some(9),
                name: None,
                ..sample("", Vec3::new(2.0, 0.0, -1.0))
            });
            f.bodies.push(sample("wand", Vec3::zeros()));
            assert_eq!(w.ingest(&f, 100.0 + t), 3);
        }
        let s = w.publish();
        let cf1 = s.body("cf1").unwrap();
        assert_eq!(cf1.role, Some(Role::Vehicle));
        assert!((cf1.vel.x - 0.5).abs() < 0.01, "{:?}", cf1.vel);
        let obst = s.body("id:9").unwrap();
        assert_eq!((obst.role, obst.radius_m), (Some(Role::Obstacle), 0.3));
        assert_eq!(s.body("wand").unwrap().role, None);
        assert!(cf1.is_fresh(101.0, 0.25));
        assert!(!cf1.is_fresh(101.3, 0.25));
        assert!((s.stats.rate_hz - 120.0).abs() < 1.0);
        assert_eq!(s.stats.frames, 120);
    }

    #[test]
    fn rejections_are_counted_by_reason() {
        let mut w = World::new(cfg());
        let p = Vec3::new(0.0, 0.0, -1.0);
        assert_eq!(w.ingest(&frame(1, 0.0, vec![sample("cf1", p)]), 0.0), 1);
        // Duplicate and out-of-order frames.
        assert_eq!(w.ingest(&frame(1, 0.0, vec![sample("cf1", p)]), 0.01), 0);
        assert_eq!(w.ingest(&frame(0, 0.0, vec![sample("cf1", p)]), 0.01), 0);
        // NaN, untracked, a 5 m jump in 8 ms.
        let mut nan = sample("cf1", p);
        nan.pos.x = f64::NAN;
        let mut untracked = sample("cf1", p);
        untracked.tracked = false;
        assert_eq!(w.ingest(&frame(2, 0.008, vec![nan, untracked]), 0.02), 0);
        assert_eq!(
            w.ingest(
                &frame(3, 0.016, vec![sample("cf1", p + 5.0 * Vec3::x())]),
                0.03
            ),
            0
        );
        // A good sample is still accepted afterwards; frame 5 never came.
        assert_eq!(w.ingest(&frame(4, 0.024, vec![sample("cf1", p)]), 0.04), 1);
        assert_eq!(w.ingest(&frame(6, 0.040, vec![sample("cf1", p)]), 0.05), 1);
        assert_eq!(w.stats().dropped_frames, 1);
        let r = &w.stats().rejected;
        assert_eq!(r.get(&Reject::DuplicateFrame), Some(&1));
        assert_eq!(r.get(&Reject::OutOfOrderFrame), Some(&1));
        assert_eq!(r.get(&Reject::NonFinite), Some(&1));
        assert_eq!(r.get(&Reject::Untracked), Some(&1));
        assert_eq!(r.get(&Reject::Jump), Some(&1));
        // A restarted source (frame counter back to 0 from 5000) is accepted, not rejected.
        assert_eq!(w.ingest(&frame(5000, 50.0, vec![sample("cf1", p)]), 1.0), 1);
        let dropped = w.stats().dropped_frames;
        assert_eq!(w.ingest(&frame(0, 0.0, vec![sample("cf1", p)]), 2.0), 1);
        assert_eq!(w.stats().restarts, 1);
        assert_eq!(w.stats().dropped_frames, dropped, "a restart is not a drop");
    }

    #[test]
    fn bad_config_is_named() {
        let mut c = cfg();
        c.bodies.push(BodyConfig {
            name: None,
            id: None,
            role: Role::Target,
            radius_m: 0.0,
            tracker: None,
        });
        assert_eq!(c.validate("mocap").unwrap_err().key, "mocap.bodies[2]");
    }
}
