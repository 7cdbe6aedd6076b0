//! The recorder: every session of `fieldpilot run` as one MCAP file (docs/recording.md).
//!
//! What arrives (each mocap datagram, each MAVLink datagram from a vehicle), what is sent (each
//! MAVLink datagram to a vehicle), what the operator asked (every API request that changes
//! state) and what the loop decided (each step's pose, goal and setpoint, each mode change) go
//! into the file as they happen, stamped on the loop's own clock (`Instant`, anchored once to
//! the wall clock: log time = wall time at start + monotonic time since). Foxglove's
//! well-known JSON channels ([`foxglove`]) show the lab as the page does.
//!
//! **Never in the loop's way.** A producer (the loop thread, a link's reader, the API) hands a
//! record to the writer thread through a bounded queue with `try_send`: no system call, no
//! formatting beyond a copy of the bytes; a full queue drops the record and counts it. The
//! writer thread alone formats, compresses (zstd chunks) and writes; it closes a chunk every
//! second, so a `kill -9` loses at most the last second, and the file reads up to its last
//! complete chunk ([`read`], `fieldpilot record recover`). A write that fails (a full or
//! read-only disk) stops the recording with one error line; the flight goes on, and
//! `/api/v1/health` and `/metrics` say so.

pub mod csv;
pub mod foxglove;
pub mod read;
pub mod tlog;
pub mod write;

use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime};

/// The MCAP profile of fieldpilot's recordings (the file header's `profile`).
pub const PROFILE: &str = "fieldpilot";
/// The version of the recording's layout (topics, encodings, metadata), in the `fieldpilot`
/// metadata record: a reader names both versions when they differ.
pub const FORMAT_VERSION: u32 = 1;

/// `[record]`: the session recording.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordConfig {
    /// Record every session (default: on).
    pub enabled: bool,
    /// Where recordings go (default: `$XDG_STATE_HOME/fieldpilot/recordings`, else
    /// `~/.local/state/fieldpilot/recordings`, else `./recordings`).
    pub dir: Option<PathBuf>,
    /// A file is closed and the next one started past this size, bytes (default 1 GiB; at
    /// least 64 KiB).
    pub max_bytes: u64,
    /// Records the writer may be behind by (default 65536, 1 024 to 16 777 216): it takes them
    /// every 50 ms, when a 500-vehicle fleet has queued about 8 000; a disk that stalls longer
    /// than the rest loses records (counted), never a step.
    pub queue: usize,
    /// Foxglove's scene channels (transforms, poses, the scene) at most this often, Hz
    /// (default 30, 1 to 500): the raw mocap is recorded whole whatever this says.
    pub scene_hz: f64,
    /// Also write each vehicle's MAVLink, both ways, live into `STEM-VEHICLE.tlog` beside the
    /// recording, as `fieldpilot export tlog` writes it (default off; `run --tlog`).
    pub tlog: bool,
}

impl Default for RecordConfig {
    fn default() -> Self {
        RecordConfig {
            enabled: true,
            dir: None,
            max_bytes: 1 << 30,
            queue: 1 << 16,
            scene_hz: 30.0,
            tlog: false,
        }
    }
}

impl RecordConfig {
    /// The directory in force.
    pub fn resolved_dir(&self) -> PathBuf {
        if let Some(d) = &self.dir {
            return d.clone();
        }
        let state = std::env::var_os("XDG_STATE_HOME")
            .filter(|s| !s.is_empty())
            .map(PathBuf::from)
            .or_else(|| {
                std::env::var_os("HOME")
                    .filter(|s| !s.is_empty())
                    .map(|h| PathBuf::from(h).join(".local/state"))
            });
        match state {
            Some(s) => s.join("fieldpilot/recordings"),
            None => PathBuf::from("recordings"),
        }
    }

    pub fn validate(&self) -> Result<(), crate::control::ParamError> {
        use crate::control::ParamError;
        if self.max_bytes < 64 * 1024 {
            return Err(ParamError::new("record.max_bytes", "at least 65536"));
        }
        if !(1024..=1 << 24).contains(&self.queue) {
            return Err(ParamError::new("record.queue", "1024 to 16777216"));
        }
        if !(self.scene_hz.is_finite() && (1.0..=500.0).contains(&self.scene_hz)) {
            return Err(ParamError::new("record.scene_hz", "1 to 500 Hz"));
        }
        Ok(())
    }
}

/// What a channel's messages are.
#[derive(Clone, Debug)]
pub struct Topic {
    pub name: String,
    /// The MCAP message encoding: `json`, or the raw protocol's name (`natnet`, `mavlink`, …).
    pub encoding: &'static str,
    /// Schema name and JSON schema (`jsonschema` encoding); none for raw bytes.
    pub schema: Option<(&'static str, &'static str)>,
    pub metadata: BTreeMap<String, String>,
}

impl Topic {
    /// Raw bytes of a protocol, as they crossed the wire.
    pub fn raw(name: impl Into<String>, protocol: &'static str) -> Topic {
        Topic {
            name: name.into(),
            encoding: protocol,
            schema: None,
            metadata: BTreeMap::new(),
        }
    }

    /// JSON messages of a named schema.
    pub fn json(name: impl Into<String>, schema_name: &'static str, schema: &'static str) -> Topic {
        Topic {
            name: name.into(),
            encoding: "json",
            schema: Some((schema_name, schema)),
            metadata: BTreeMap::new(),
        }
    }

    pub fn with(mut self, key: &str, value: impl Into<String>) -> Topic {
        self.metadata.insert(key.into(), value.into());
        self
    }
}

/// One control step of a vehicle: the flight log's row, and what `fieldpilot replay` needs to
/// run the controller again exactly: the frames the world had taken in, the whole goal, and the
/// controller's command (its yaw rate too).
#[derive(Clone, Debug)]
pub struct StepRec {
    pub row: crate::flightlog::Row,
    /// The world's frame count when the step read it (`WorldSnapshot::stats.frames`).
    pub frames: u64,
    /// The interval the loop stepped at (`StepContext::period`: the controller's `dt` when the
    /// frames' own is implausible), s.
    pub period_s: f64,
    pub goal: Option<crate::control::Goal>,
    pub cmd: Option<crate::control::Command>,
    /// The virtual obstacles (`POST /api/v1/obstacles`) as this step used them, when they
    /// changed since the step before (a JSON list of `{id, position_ned, radius_m}`).
    pub virtual_obstacles: Option<Arc<serde_json::Value>>,
    /// The state machine's inputs and outputs this step, where there are any: `link`, the
    /// link's view (connected, armed, on the ground, the heartbeat's mode and age, commands
    /// running) when it changed since the step before; `actions`, what the machine did.
    pub machine: Option<Box<serde_json::Value>>,
}

/// What a record carries; the writer thread turns it into bytes.
pub enum Payload {
    Bytes(Vec<u8>),
    Json(serde_json::Value),
    /// One control step of a vehicle (formatted by the writer, not the loop).
    Step(Box<StepRec>),
    /// A world snapshot for Foxglove's scene channels (formatted by the writer).
    Scene(Box<foxglove::SceneInput>),
}

enum Rec {
    Msg {
        topic: Arc<Topic>,
        log_ns: u64,
        payload: Payload,
    },
    Meta(String, BTreeMap<String, String>),
    Close(std::sync::mpsc::Sender<()>),
}

/// The recording's state, for `/api/v1/health` and `/metrics`.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RecordState {
    Off,
    Recording,
    /// Stopped by a failed write; the flight went on.
    Failed,
    Closed,
}

/// Counters the writer keeps, read by the API.
#[derive(Debug)]
struct Stats {
    state: Mutex<(RecordState, Option<String>)>,
    /// The file being written, and the ones closed before it (rotation).
    files: Mutex<Vec<PathBuf>>,
    per_topic: Mutex<BTreeMap<String, u64>>,
    written: AtomicU64,
    dropped: AtomicU64,
    bytes: AtomicU64,
}

/// A summary of the recording for the API.
#[derive(Clone, Debug, Serialize)]
pub struct RecordStatus {
    pub state: RecordState,
    /// The file being written (the last one, once closed).
    pub path: Option<PathBuf>,
    /// Files of this session, in order (a new one past `max_bytes`).
    pub files: Vec<PathBuf>,
    pub messages: u64,
    /// Records lost: the queue was full, or the recording had stopped.
    pub dropped: u64,
    /// Bytes written to the files so far (at the last chunk).
    pub bytes: u64,
    /// Why it stopped, when it failed.
    pub error: Option<String>,
}

struct Inner {
    tx: std::sync::mpsc::SyncSender<Rec>,
    base: Instant,
    wall_base_ns: u64,
    stats: Arc<Stats>,
    thread: Mutex<Option<std::thread::JoinHandle<()>>>,
}

/// The handle producers record through; cheap to clone.
#[derive(Clone)]
pub struct Recorder {
    inner: Arc<Inner>,
}

/// One channel of a [`Recorder`].
#[derive(Clone)]
pub struct Chan {
    rec: Recorder,
    topic: Arc<Topic>,
}

impl Chan {
    /// Records `payload` as received or sent at `at`.
    pub fn log(&self, at: Instant, payload: Payload) {
        self.rec.push(Rec::Msg {
            topic: self.topic.clone(),
            log_ns: self.rec.log_ns(at),
            payload,
        });
    }

    /// Records raw bytes at `at`.
    pub fn bytes(&self, at: Instant, data: &[u8]) {
        self.log(at, Payload::Bytes(data.to_vec()));
    }

    pub fn topic(&self) -> &str {
        &self.topic.name
    }
}

impl Recorder {
    /// Starts the writer thread on a new file in `cfg`'s directory named after the session's
    /// start (UTC). `base` is the loop's clock origin; `meta` goes into the file's `fieldpilot`
    /// metadata record (and each rotated file's). A directory that cannot be written is not an
    /// error here: the recording is `failed`, with the reason, and the daemon runs.
    pub fn start(
        cfg: &RecordConfig,
        base: Instant,
        meta: BTreeMap<String, String>,
    ) -> std::io::Result<Recorder> {
        let wall_base_ns = wall_ns_at(base);
        let (tx, rx) = std::sync::mpsc::sync_channel(cfg.queue);
        let stats = Arc::new(Stats {
            state: Mutex::new((RecordState::Recording, None)),
            files: Mutex::new(Vec::new()),
            per_topic: Mutex::new(BTreeMap::new()),
            written: AtomicU64::new(0),
            dropped: AtomicU64::new(0),
            bytes: AtomicU64::new(0),
        });
        let dir = cfg.resolved_dir();
        let stem = session_stem(wall_base_ns);
        let writer = Writer {
            dir,
            stem,
            part: 0,
            max_bytes: cfg.max_bytes,
            meta,
            stats: stats.clone(),
            out: None,
            channels: HashMap::new(),
            counts: Vec::new(),
            schemas: HashMap::new(),
            seq: 0,
            buf: Vec::with_capacity(4096),
            tlogs: cfg.tlog.then(BTreeMap::new),
        };
        // The file is there (or its failure is) before the daemon says it is up: the API and
        // the start-up log name it from the first request.
        let mut writer = writer;
        if let Err(e) = writer.open() {
            writer.fail(&e);
        }
        let thread = std::thread::Builder::new()
            .name("fieldpilot-rec".into())
            .spawn(move || writer.run(rx))?;
        Ok(Recorder {
            inner: Arc::new(Inner {
                tx,
                base,
                wall_base_ns,
                stats,
                thread: Mutex::new(Some(thread)),
            }),
        })
    }

    /// A channel on `topic` (its schema and metadata as given; the writer adds it to the file
    /// before its first message).
    pub fn channel(&self, topic: Topic) -> Chan {
        Chan {
            rec: self.clone(),
            topic: Arc::new(topic),
        }
    }

    /// The log time of `at`, ns: the wall clock at the loop's start + the monotonic time since.
    pub fn log_ns(&self, at: Instant) -> u64 {
        let since = at.saturating_duration_since(self.inner.base);
        self.inner
            .wall_base_ns
            .saturating_add(u64::try_from(since.as_nanos()).unwrap_or(u64::MAX))
    }

    /// The wall-clock time (ns since the Unix epoch) the loop's clock starts at.
    pub fn wall_base_ns(&self) -> u64 {
        self.inner.wall_base_ns
    }

    /// A metadata record (written in order with the messages).
    pub fn metadata(&self, name: &str, values: BTreeMap<String, String>) {
        self.push(Rec::Meta(name.into(), values));
    }

    fn push(&self, r: Rec) {
        match self.inner.tx.try_send(r) {
            Ok(()) => {}
            Err(std::sync::mpsc::TrySendError::Full(_)) => {
                let n = self.inner.stats.dropped.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_power_of_two() {
                    tracing::error!(
                        dropped = n,
                        "recording queue full (the disk is not keeping up): records dropped"
                    );
                }
            }
            Err(std::sync::mpsc::TrySendError::Disconnected(_)) => {
                self.inner.stats.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    pub fn status(&self) -> RecordStatus {
        let s = &self.inner.stats;
        let (state, error) = s
            .state
            .lock()
            .map(|g| g.clone())
            .unwrap_or((RecordState::Failed, Some("poisoned".into())));
        let files = s.files.lock().map(|f| f.clone()).unwrap_or_default();
        RecordStatus {
            state,
            path: files.last().cloned(),
            files,
            messages: s.written.load(Ordering::Relaxed),
            dropped: s.dropped.load(Ordering::Relaxed),
            bytes: s.bytes.load(Ordering::Relaxed),
            error,
        }
    }

    /// Messages written per topic so far.
    pub fn counts(&self) -> BTreeMap<String, u64> {
        self.inner
            .stats
            .per_topic
            .lock()
            .map(|c| c.clone())
            .unwrap_or_default()
    }

    /// Writes what is queued, the summary and the end of the file, and stops the writer
    /// (waits for it, at most `timeout`). Later records are dropped.
    pub fn close(&self, timeout: Duration) {
        let (ack_tx, ack_rx) = std::sync::mpsc::channel();
        // The close must not be lost to a full queue, nor wait past `timeout` for a writer
        // stuck on its disk.
        let deadline = Instant::now() + timeout;
        let mut close = Rec::Close(ack_tx);
        let sent = loop {
            match self.inner.tx.try_send(close) {
                Ok(()) => break true,
                Err(std::sync::mpsc::TrySendError::Full(back)) if Instant::now() < deadline => {
                    close = back;
                    std::thread::sleep(DRAIN_EVERY / 5);
                }
                Err(_) => break false,
            }
        };
        if !sent {
            tracing::error!("the recording did not close in time: its file lacks its summary (`fieldpilot record recover` makes it whole)");
            return;
        }
        if ack_rx
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .is_ok()
        {
            if let Some(t) = self.inner.thread.lock().ok().and_then(|mut t| t.take()) {
                let _ = t.join();
            }
        } else {
            tracing::error!("the recording did not finish its file in time: `fieldpilot record recover` makes it whole");
        }
    }
}

/// Wall-clock ns since the epoch at the monotonic instant `at` (read once, now).
fn wall_ns_at(at: Instant) -> u64 {
    let now_wall = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap_or_default();
    let ago = Instant::now().saturating_duration_since(at);
    u64::try_from(now_wall.saturating_sub(ago).as_nanos()).unwrap_or(0)
}

/// `fieldpilot-YYYYMMDD-HHMMSS` (UTC) of a wall time.
fn session_stem(wall_ns: u64) -> String {
    let secs = wall_ns / 1_000_000_000;
    let (days, rem) = (secs / 86_400, secs % 86_400);
    let (y, m, d) = civil_from_days(days as i64);
    format!(
        "fieldpilot-{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

/// Days since 1970-01-01 → (year, month, day), proleptic Gregorian (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

/// An error with its causes ("I/O error from writing…: No space left on device (os error 28)").
fn chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cause = c.source();
    }
    s
}

/// The writer takes what is queued this often.
const DRAIN_EVERY: Duration = Duration::from_millis(50);

/// Closes a chunk this often: a crash loses at most this much.
const FLUSH_EVERY: Duration = Duration::from_secs(1);

struct Writer {
    dir: PathBuf,
    stem: String,
    part: u32,
    max_bytes: u64,
    meta: BTreeMap<String, String>,
    stats: Arc<Stats>,
    out: Option<(write::McapWriter, PathBuf)>,
    /// Channel ids of the open file, by topic, with the topic's slot in `counts`.
    channels: HashMap<String, (u16, usize)>,
    /// Messages written per topic this session (into [`Stats::per_topic`] at each flush: no
    /// lock taken per message).
    counts: Vec<(String, u64)>,
    schemas: HashMap<&'static str, u16>,
    seq: u32,
    buf: Vec<u8>,
    /// The live tlogs by vehicle (`None`: `record.tlog` off).
    tlogs: Option<BTreeMap<String, tlog::Live>>,
}

impl Writer {
    /// Drains the queue every [`DRAIN_EVERY`] instead of waiting on it: a producer's
    /// `try_send` then never has a parked receiver to wake (a system call and a context switch
    /// for each record: it doubled the daemon's CPU for one vehicle at 240 Hz).
    fn run(mut self, rx: std::sync::mpsc::Receiver<Rec>) {
        let mut next_flush = Instant::now() + FLUSH_EVERY;
        loop {
            std::thread::sleep(DRAIN_EVERY);
            loop {
                match rx.try_recv() {
                    Ok(Rec::Close(ack)) => {
                        self.finish(RecordState::Closed);
                        let _ = ack.send(());
                        return;
                    }
                    Ok(r) => self.take(r),
                    Err(std::sync::mpsc::TryRecvError::Empty) => break,
                    Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                        self.finish(RecordState::Closed);
                        return;
                    }
                }
            }
            if Instant::now() >= next_flush {
                next_flush = Instant::now() + FLUSH_EVERY;
                if let Err(e) = self.flush() {
                    self.fail(&e);
                }
            }
        }
    }

    /// One queued record into the file.
    fn take(&mut self, r: Rec) {
        match r {
            Rec::Msg {
                topic,
                log_ns,
                payload,
            } => {
                if let (Some(t), Payload::Bytes(b)) = (self.tlogs.as_mut(), &payload) {
                    tlog::Live::take(t, &self.dir, &self.stem, &topic.name, log_ns, b);
                }
                if self.out.is_none() {
                    self.stats.dropped.fetch_add(1, Ordering::Relaxed);
                    return;
                }
                if let Err(e) = self.write(&topic, log_ns, payload) {
                    self.fail(&e);
                }
            }
            Rec::Meta(name, values) => {
                if let Some((w, _)) = self.out.as_mut() {
                    let r = w.write_metadata(&name, &values);
                    if let Err(e) = r {
                        self.fail(&chain(&e));
                    }
                }
            }
            Rec::Close(_) => {}
        }
    }

    fn path(&self) -> PathBuf {
        match self.part {
            0 => self.dir.join(format!("{}.mcap", self.stem)),
            n => self.dir.join(format!("{}-{n:03}.mcap", self.stem)),
        }
    }

    fn open(&mut self) -> Result<(), String> {
        std::fs::create_dir_all(&self.dir)
            .map_err(|e| format!("cannot create {}: {e}", self.dir.display()))?;
        let path = self.path();
        let file = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| format!("cannot create {}: {e}", path.display()))?;
        let spool = self.spool()?;
        let library = format!("fieldpilot {}", env!("CARGO_PKG_VERSION"));
        let mut w = write::McapWriter::create(file, spool, PROFILE, &library)
            .map_err(|e| format!("{}: {}", path.display(), chain(&e)))?;
        let mut meta = self.meta.clone();
        meta.insert("part".into(), self.part.to_string());
        w.write_metadata("fieldpilot", &meta)
            .map_err(|e| format!("{}: {}", path.display(), chain(&e)))?;
        if self.part == 0 {
            tracing::info!(path = %path.display(), "recording this session");
        } else {
            tracing::info!(path = %path.display(), part = self.part, "recording continues in a new file");
        }
        if let Ok(mut f) = self.stats.files.lock() {
            f.push(path.clone());
        }
        self.channels.clear();
        self.schemas.clear();
        self.out = Some((w, path));
        Ok(())
    }

    /// The file the open recording's chunk indexes wait in until its summary is written: in the
    /// recording's directory, unlinked at once (nothing is left behind, even by a `kill -9`).
    fn spool(&self) -> Result<std::fs::File, String> {
        let path = self
            .dir
            .join(format!(".{}-{}.chunk-index", self.stem, self.part));
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(&path)
            .map_err(|e| format!("cannot create {}: {e}", path.display()))?;
        std::fs::remove_file(&path)
            .map_err(|e| format!("cannot unlink {}: {e}", path.display()))?;
        Ok(file)
    }

    /// The topic's channel id in the open file (added on its first message) and its slot in
    /// `counts`.
    fn channel_id(&mut self, topic: &Topic) -> Result<(u16, usize), String> {
        if let Some(&c) = self.channels.get(&topic.name) {
            return Ok(c);
        }
        let Some((w, _)) = self.out.as_mut() else {
            return Err("no file".into());
        };
        let schema = match topic.schema {
            None => 0,
            Some((name, text)) => match self.schemas.get(name) {
                Some(&id) => id,
                None => {
                    let id = w
                        .add_schema(name, "jsonschema", text.as_bytes())
                        .map_err(|e| chain(&e))?;
                    self.schemas.insert(name, id);
                    id
                }
            },
        };
        let id = w
            .add_channel(schema, &topic.name, topic.encoding, &topic.metadata)
            .map_err(|e| chain(&e))?;
        let slot = match self.counts.iter().position(|(t, _)| *t == topic.name) {
            Some(k) => k,
            None => {
                self.counts.push((topic.name.clone(), 0));
                self.counts.len() - 1
            }
        };
        self.channels.insert(topic.name.clone(), (id, slot));
        Ok((id, slot))
    }

    fn write(&mut self, topic: &Topic, log_ns: u64, payload: Payload) -> Result<(), String> {
        match payload {
            Payload::Scene(s) => {
                // Several channels from one snapshot.
                for (t, bytes) in s.messages() {
                    self.write_bytes(&t, log_ns, &bytes)?;
                }
                Ok(())
            }
            Payload::Bytes(b) => self.write_bytes(topic, log_ns, &b),
            Payload::Json(v) => {
                let mut buf = std::mem::take(&mut self.buf);
                buf.clear();
                let r = serde_json::to_writer(&mut buf, &v).map_err(|e| chain(&e));
                let r = r.and_then(|_| self.write_bytes(topic, log_ns, &buf));
                self.buf = buf;
                r
            }
            Payload::Step(row) => {
                let mut buf = std::mem::take(&mut self.buf);
                buf.clear();
                let r = serde_json::to_writer(&mut buf, &step_json(&row)).map_err(|e| chain(&e));
                let r = r.and_then(|_| self.write_bytes(topic, log_ns, &buf));
                self.buf = buf;
                r
            }
        }
    }

    fn write_bytes(&mut self, topic: &Topic, log_ns: u64, data: &[u8]) -> Result<(), String> {
        let (id, slot) = self.channel_id(topic)?;
        let Some((w, _)) = self.out.as_mut() else {
            return Err("no file".into());
        };
        self.seq = self.seq.wrapping_add(1);
        w.write_message(id, self.seq, log_ns, data)
            .map_err(|e| chain(&e))?;
        self.stats.written.fetch_add(1, Ordering::Relaxed);
        if let Some(c) = self.counts.get_mut(slot) {
            c.1 += 1;
        }
        Ok(())
    }

    /// The per-topic counts, for the API and the closing log line.
    fn publish_counts(&self) {
        if let Ok(mut c) = self.stats.per_topic.lock() {
            c.clear();
            c.extend(self.counts.iter().cloned());
        }
    }

    /// Closes the chunk (a crash loses at most what came after it), and starts the next file
    /// past `max_bytes`.
    fn flush(&mut self) -> Result<(), String> {
        self.publish_counts();
        if let Some(t) = self.tlogs.as_mut() {
            tlog::Live::flush_all(t, false);
        }
        let Some((w, path)) = self.out.as_mut() else {
            return Ok(());
        };
        w.flush()
            .map_err(|e| format!("{}: {}", path.display(), chain(&e)))?;
        let len = std::fs::metadata(&*path).map(|m| m.len()).unwrap_or(0);
        let done: u64 = self.closed_bytes();
        self.stats.bytes.store(done + len, Ordering::Relaxed);
        if len >= self.max_bytes {
            self.finish_file()?;
            self.part += 1;
            self.open()?;
        }
        Ok(())
    }

    fn closed_bytes(&self) -> u64 {
        let files = self
            .stats
            .files
            .lock()
            .map(|f| f.clone())
            .unwrap_or_default();
        files
            .iter()
            .take(files.len().saturating_sub(1))
            .filter_map(|p| std::fs::metadata(p).ok())
            .map(|m| m.len())
            .sum()
    }

    fn finish_file(&mut self) -> Result<(), String> {
        let Some((w, path)) = self.out.take() else {
            return Ok(());
        };
        w.finish()
            .and_then(|f| f.sync_all())
            .map_err(|e| format!("{}: {}", path.display(), chain(&e)))?;
        Ok(())
    }

    fn finish(&mut self, state: RecordState) {
        self.publish_counts();
        if let Some(t) = self.tlogs.as_mut() {
            tlog::Live::flush_all(t, true);
        }
        let had = self.out.is_some();
        if let Err(e) = self.finish_file() {
            self.fail(&e);
            return;
        }
        let bytes = self.closed_bytes()
            + self
                .stats
                .files
                .lock()
                .ok()
                .and_then(|f| f.last().cloned())
                .and_then(|p| std::fs::metadata(p).ok())
                .map_or(0, |m| m.len());
        self.stats.bytes.store(bytes, Ordering::Relaxed);
        if let Ok(mut s) = self.stats.state.lock() {
            if s.0 == RecordState::Recording {
                s.0 = state;
            }
        }
        if had {
            let counts = self
                .stats
                .per_topic
                .lock()
                .map(|c| c.clone())
                .unwrap_or_default();
            tracing::info!(
                messages = self.stats.written.load(Ordering::Relaxed),
                dropped = self.stats.dropped.load(Ordering::Relaxed),
                bytes,
                counts = %serde_json::to_string(&counts).unwrap_or_default(),
                "recording closed"
            );
        }
    }

    /// Stops recording: one error line; later records are dropped and counted.
    fn fail(&mut self, why: &str) {
        let first = self
            .stats
            .state
            .lock()
            .map(|mut s| {
                let first = s.0 != RecordState::Failed;
                *s = (RecordState::Failed, Some(why.to_string()));
                first
            })
            .unwrap_or(true);
        if first {
            tracing::error!(error = %why, "recording stopped (the flight goes on)");
        }
        // The file as far as it got: its chunks before this one still read.
        self.out = None;
    }
}

/// One step's record as it is written (the flight log's row, every step, and the controller's
/// inputs and output for replay): serialised straight from the step, no JSON tree built.
#[derive(Serialize)]
struct StepJson<'a> {
    frames: u64,
    period_s: f64,
    goal: Option<GoalJson>,
    yaw_rate: Option<f64>,
    t_s: f64,
    mode: &'a str,
    position_ned: Option<[f64; 3]>,
    velocity_ned: Option<[f64; 3]>,
    yaw_rad: Option<f64>,
    goal_ned: Option<[f64; 3]>,
    setpoint_ned: Option<[f64; 3]>,
    nearest_obstacle_m: Option<f64>,
    mocap_age_s: Option<f64>,
    link_connected: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    virtual_obstacles: Option<&'a serde_json::Value>,
    #[serde(skip_serializing_if = "Option::is_none")]
    machine: Option<&'a serde_json::Value>,
}

#[derive(Serialize)]
struct GoalJson {
    pos: [f64; 3],
    vel: [f64; 3],
    standoff_m: f64,
    yaw: crate::control::YawMode,
}

fn step_json(s: &StepRec) -> StepJson<'_> {
    let r = &s.row;
    let v3 = |v: Option<crate::geometry::Vec3>| v.map(|v| [v.x, v.y, v.z]);
    StepJson {
        frames: s.frames,
        period_s: s.period_s,
        goal: s.goal.map(|g| GoalJson {
            pos: [g.pos.x, g.pos.y, g.pos.z],
            vel: [g.vel.x, g.vel.y, g.vel.z],
            standoff_m: g.standoff_m,
            yaw: g.yaw,
        }),
        yaw_rate: s.cmd.map(|c| c.yaw_rate),
        t_s: r.t_s,
        mode: r.mode,
        position_ned: v3(r.pos),
        velocity_ned: v3(r.vel),
        yaw_rad: r.yaw,
        goal_ned: v3(r.goal),
        setpoint_ned: v3(r.setpoint),
        nearest_obstacle_m: r.nearest_obstacle_m,
        mocap_age_s: r.mocap_age_s,
        link_connected: r.link_connected,
        virtual_obstacles: s.virtual_obstacles.as_deref(),
        machine: s.machine.as_deref(),
    }
}

/// The JSON schema of `step_json`.
pub const STEP_SCHEMA: &str = r#"{"type":"object","properties":{"frames":{"type":"integer"},"period_s":{"type":"number"},"goal":{"type":["object","null"]},"yaw_rate":{"type":["number","null"]},"t_s":{"type":"number"},"mode":{"type":"string"},"position_ned":{"type":["array","null"]},"velocity_ned":{"type":["array","null"]},"yaw_rad":{"type":["number","null"]},"goal_ned":{"type":["array","null"]},"setpoint_ned":{"type":["array","null"]},"nearest_obstacle_m":{"type":["number","null"]},"mocap_age_s":{"type":["number","null"]},"link_connected":{"type":"boolean"},"virtual_obstacles":{"type":"array","items":{"type":"object","properties":{"id":{"type":"integer"},"position_ned":{"type":"array"},"radius_m":{"type":"number"}}}},"machine":{"type":"object","properties":{"link":{"type":"object"},"actions":{"type":"array"}}}}}"#;

/// The JSON schema of a mode change.
pub const MODE_SCHEMA: &str = r#"{"type":"object","properties":{"t_s":{"type":"number"},"from":{"type":"string"},"to":{"type":"string"},"failsafe":{"type":["string","null"]}}}"#;

/// The JSON schema of a gains change (`POST /vehicles/{name}/gains`).
pub const GAINS_SCHEMA: &str = r#"{"type":"object","properties":{"t_s":{"type":"number"},"lambda1":{"type":"number"},"damping_ratio":{"type":"number"},"lag_s":{"type":"number"},"plant_gain":{"type":"number"},"eta3":{"type":"number"}}}"#;

/// The JSON schema of a state machine's request record (`/vehicles/NAME/machine`).
pub const MACHINE_SCHEMA: &str = r#"{"type":"object","properties":{"t_s":{"type":"number"},"after_steps":{"type":"integer"},"request":{"type":"object"},"observation":{"type":"object"},"track":{"type":["object","null"]},"outcome":{},"actions":{"type":"array"}}}"#;

/// The JSON schema of an API request record.
pub const REQUEST_SCHEMA: &str = r#"{"type":"object","properties":{"method":{"type":"string"},"path":{"type":"string"},"body":{"type":"string"},"status":{"type":"integer"},"response":{"type":"string"},"remote":{"type":"string"}}}"#;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn session_names_are_utc_dates() {
        // 2026-12-24 13:45:07 UTC.
        assert_eq!(
            session_stem(1_798_119_907 * 1_000_000_000),
            "fieldpilot-20261224-134507"
        );
        assert_eq!(session_stem(0), "fieldpilot-19700101-000000");
        assert_eq!(civil_from_days(59), (1970, 3, 1));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
    }
}
