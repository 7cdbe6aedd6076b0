//! Flight logs: one CSV per vehicle per flight (take-off → landed), a row every supervisor tick,
//! plus a JSON metadata file. The daemon writes them on a thread of their own ([`LogWriter`]):
//! rows are flushed at least every half second, on landing and at shutdown, so a `kill -9` loses
//! at most the last second.

use crate::geometry::{Vec3, Vec3Ext};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};

/// The CSV header; `fieldpilot report` reads files with it.
pub const HEADER: &str =
    "time_s,mode,pos_n,pos_e,pos_d,vel_n,vel_e,vel_d,yaw_rad,goal_n,goal_e,goal_d,\
sp_n,sp_e,sp_d,nearest_obstacle_m,mocap_age_s,link_connected";

/// One tick of a flight.
#[derive(Clone, Debug, PartialEq)]
pub struct Row {
    pub t_s: f64,
    pub mode: &'static str,
    pub pos: Option<Vec3>,
    pub vel: Option<Vec3>,
    pub yaw: Option<f64>,
    pub goal: Option<Vec3>,
    pub setpoint: Option<Vec3>,
    pub nearest_obstacle_m: Option<f64>,
    pub mocap_age_s: Option<f64>,
    pub link_connected: bool,
}

#[derive(Serialize)]
struct Metadata<'a> {
    vehicle: &'a str,
    started_unix_s: u64,
    fieldpilot_version: &'static str,
    csv: String,
    config: &'a serde_json::Value,
}

/// An open flight log.
pub struct FlightLog {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
    last_flush_s: f64,
    rows: u64,
}

fn opt(v: Option<f64>) -> String {
    v.map_or_else(String::new, |x| format!("{x:.4}"))
}

fn vec3(v: Option<Vec3>) -> String {
    v.map_or_else(
        || ",,".to_string(),
        |p| format!("{:.4},{:.4},{:.4}", p.x, p.y, p.z),
    )
}

impl FlightLog {
    /// Creates `DIR/VEHICLE-UNIXTIME.csv` and its `.json` metadata.
    pub fn create(
        dir: &Path,
        vehicle: &str,
        config: &serde_json::Value,
    ) -> std::io::Result<FlightLog> {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        FlightLog::create_at(dir, vehicle, now, config)
    }

    /// The same for a flight that started at `now` (Unix seconds): a recording's flight,
    /// exported, is named by when it flew.
    pub fn create_at(
        dir: &Path,
        vehicle: &str,
        now: u64,
        config: &serde_json::Value,
    ) -> std::io::Result<FlightLog> {
        std::fs::create_dir_all(dir)?;
        let mut stem = format!("{vehicle}-{now}");
        let mut k = 1;
        while dir.join(format!("{stem}.csv")).exists() {
            stem = format!("{vehicle}-{now}-{k}");
            k += 1;
        }
        let path = dir.join(format!("{stem}.csv"));
        let meta = Metadata {
            vehicle,
            started_unix_s: now,
            fieldpilot_version: env!("CARGO_PKG_VERSION"),
            csv: path.display().to_string(),
            config,
        };
        std::fs::write(
            dir.join(format!("{stem}.json")),
            serde_json::to_vec_pretty(&meta).map_err(std::io::Error::other)?,
        )?;
        let mut out = std::io::BufWriter::new(std::fs::File::create(&path)?);
        writeln!(out, "{HEADER}")?;
        out.flush()?;
        Ok(FlightLog {
            path,
            out,
            last_flush_s: f64::NEG_INFINITY,
            rows: 0,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Writes what is buffered to the file.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    /// Appends a row; flushes when the last flush is a second old (by the rows' clock; the
    /// daemon's [`LogWriter`] also flushes by the wall clock).
    pub fn row(&mut self, r: &Row) -> std::io::Result<()> {
        writeln!(
            self.out,
            "{:.4},{},{},{},{},{},{},{},{},{}",
            r.t_s,
            r.mode,
            vec3(r.pos),
            vec3(r.vel),
            opt(r.yaw),
            vec3(r.goal),
            vec3(r.setpoint),
            opt(r.nearest_obstacle_m),
            opt(r.mocap_age_s),
            u8::from(r.link_connected)
        )?;
        self.rows += 1;
        if r.t_s - self.last_flush_s >= 1.0 {
            self.out.flush()?;
            self.last_flush_s = r.t_s;
        }
        Ok(())
    }

    /// Flushes and syncs (landing, shutdown).
    pub fn close(mut self) -> std::io::Result<PathBuf> {
        self.out.flush()?;
        self.out.get_ref().sync_all()?;
        Ok(self.path.clone())
    }
}

/// What a flight log's metadata says: the vehicle's own part, and the part every vehicle
/// shares (the rate, the mocap configuration with every body: one copy for the whole swarm, or
/// 500 vehicles would hold 500 copies of a 500-body list).
#[derive(Clone, Debug, Default)]
pub struct LogMeta {
    pub own: serde_json::Value,
    pub shared: std::sync::Arc<serde_json::Value>,
}

impl LogMeta {
    /// The metadata as written: the shared object's keys, then the vehicle's own.
    pub fn json(&self) -> serde_json::Value {
        let mut all = match self.shared.as_ref() {
            serde_json::Value::Object(m) => m.clone(),
            _ => serde_json::Map::new(),
        };
        if let serde_json::Value::Object(own) = &self.own {
            all.extend(own.iter().map(|(k, v)| (k.clone(), v.clone())));
        }
        serde_json::Value::Object(all)
    }
}

impl From<serde_json::Value> for LogMeta {
    fn from(own: serde_json::Value) -> LogMeta {
        LogMeta {
            own,
            shared: Default::default(),
        }
    }
}

/// A message to the log thread.
enum LogMsg {
    Open {
        id: usize,
        dir: PathBuf,
        vehicle: String,
        meta: serde_json::Value,
    },
    Row {
        id: usize,
        row: Row,
    },
    Close {
        id: usize,
    },
    /// Everything before this is written and flushed: then tell the sender.
    Sync(std::sync::mpsc::Sender<()>),
    Shutdown,
}

/// Flight logs written on a thread of their own: the supervisor's tick only queues a row (no
/// formatting, no system call, no allocation); the thread formats, writes, and flushes every
/// open log at least every half second, and closes (flush + fsync) on landing and shutdown.
pub struct LogWriter {
    tx: std::sync::mpsc::SyncSender<LogMsg>,
    /// Rows (or open/close requests) dropped because the queue was full.
    pub dropped: std::sync::Arc<std::sync::atomic::AtomicU64>,
    /// What the disk did with the last writes (`GET /health`'s `flight_logs`).
    pub health: std::sync::Arc<std::sync::Mutex<LogHealth>>,
    thread: std::sync::Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl LogWriter {
    /// `queue` messages fit in the queue (the daemon sizes it for two seconds of rows, at least
    /// 256; the queue is allocated up front, ~230 bytes a row): a disk that stalls longer loses
    /// rows (counted in `dropped`), never the control loop's time.
    pub fn spawn(queue: usize) -> std::io::Result<LogWriter> {
        let (tx, rx) = std::sync::mpsc::sync_channel(queue.max(1));
        let health = std::sync::Arc::new(std::sync::Mutex::new(LogHealth::default()));
        let h = health.clone();
        let thread = std::thread::Builder::new()
            .name("fieldpilot-log".into())
            .spawn(move || write_logs(rx, &h))?;
        Ok(LogWriter {
            tx,
            dropped: Default::default(),
            health,
            thread: std::sync::Mutex::new(Some(thread)),
        })
    }

    fn send(&self, m: LogMsg) -> bool {
        match self.tx.try_send(m) {
            Ok(()) => true,
            Err(std::sync::mpsc::TrySendError::Full(_)) => {
                let n = self
                    .dropped
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed)
                    + 1;
                if n.is_power_of_two() {
                    tracing::error!(
                        dropped = n,
                        "flight log queue full (the disk is not keeping up): rows dropped"
                    );
                }
                false
            }
            Err(std::sync::mpsc::TrySendError::Disconnected(_)) => false,
        }
    }

    /// Starts log `id` (a vehicle's flight) as `DIR/VEHICLE-UNIXTIME.csv` + `.json`.
    pub fn open(&self, id: usize, dir: &Path, vehicle: &str, meta: &LogMeta) {
        self.send(LogMsg::Open {
            id,
            dir: dir.to_path_buf(),
            vehicle: vehicle.to_string(),
            meta: meta.json(),
        });
    }

    /// Queues a row of log `id` (ignored if it is not open).
    pub fn row(&self, id: usize, row: Row) {
        self.send(LogMsg::Row { id, row });
    }

    /// Closes log `id`: flushed and synced.
    pub fn close(&self, id: usize) {
        self.send(LogMsg::Close { id });
    }

    /// Waits (up to `timeout`) until everything queued so far is written and flushed.
    pub fn sync(&self, timeout: std::time::Duration) -> bool {
        let (tx, rx) = std::sync::mpsc::channel();
        self.tx.send(LogMsg::Sync(tx)).is_ok() && rx.recv_timeout(timeout).is_ok()
    }

    /// Writes what is queued, closes every open log and stops the thread (shutdown).
    pub fn finish(&self) {
        let _ = self.tx.send(LogMsg::Shutdown);
        let handle = self.thread.lock().ok().and_then(|mut h| h.take());
        if let Some(h) = handle {
            if h.join().is_err() {
                tracing::error!("the flight log thread panicked");
            }
        }
    }
}

/// What the log directory did with the last writes: a full, read-only or failing disk shows
/// here (and in `GET /health`), the flight goes on.
#[derive(Clone, Debug, Default)]
pub struct LogHealth {
    /// Opens, writes, flushes and closes that failed.
    pub failures: u64,
    /// The last failure: what failed, and the system's error.
    pub error: Option<String>,
    /// The last operation failed (a later one that works clears it).
    pub failing: bool,
}

/// Notes the outcome of one operation on the log directory; a failure is logged at the 1st,
/// 2nd, 4th, 8th… time (a disk that fails every row would otherwise log 100 lines a second).
fn note<T>(
    health: &std::sync::Mutex<LogHealth>,
    vehicle: &str,
    what: &str,
    r: std::io::Result<T>,
) -> Option<T> {
    let Ok(mut h) = health.lock() else {
        return r.ok();
    };
    match r {
        Ok(v) => {
            h.failing = false;
            Some(v)
        }
        Err(e) => {
            h.failures += 1;
            h.failing = true;
            h.error = Some(format!("{what} failed ({vehicle}): {e}"));
            if h.failures.is_power_of_two() {
                tracing::error!(vehicle, error = %e, failures = h.failures, "flight log: {what} failed (the flight goes on; the session recording keeps it)");
            }
            None
        }
    }
}

fn close_one(health: &std::sync::Mutex<LogHealth>, vehicle: &str, log: FlightLog) {
    if let Some(p) = note(health, vehicle, "closing a flight log", log.close()) {
        tracing::info!(vehicle, log = %p.display(), "flight log closed");
    }
}

/// The log thread: formats and writes rows, flushes every `FLUSH` at the latest.
fn write_logs(rx: std::sync::mpsc::Receiver<LogMsg>, health: &std::sync::Mutex<LogHealth>) {
    const FLUSH: std::time::Duration = std::time::Duration::from_millis(500);
    let mut open: Vec<(usize, String, FlightLog, std::time::Instant)> = Vec::new();
    let flush_due = |open: &mut Vec<(usize, String, FlightLog, std::time::Instant)>| {
        for (_, vehicle, log, last) in open.iter_mut() {
            if last.elapsed() >= FLUSH {
                *last = std::time::Instant::now();
                note(health, vehicle, "flushing a flight log", log.flush());
            }
        }
    };
    loop {
        let m = match rx.recv_timeout(FLUSH / 2) {
            Ok(m) => m,
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                flush_due(&mut open);
                continue;
            }
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => LogMsg::Shutdown,
        };
        match m {
            LogMsg::Open {
                id,
                dir,
                vehicle,
                meta,
            } => {
                if let Some(i) = open.iter().position(|o| o.0 == id) {
                    let (_, name, log, _) = open.swap_remove(i);
                    close_one(health, &name, log);
                }
                let created = FlightLog::create(&dir, &vehicle, &meta);
                if let Some(l) = note(health, &vehicle, "opening a flight log", created) {
                    tracing::info!(vehicle = %vehicle, log = %l.path().display(), "flight log opened");
                    open.push((id, vehicle, l, std::time::Instant::now()));
                }
            }
            LogMsg::Row { id, row } => {
                if let Some((_, vehicle, log, _)) = open.iter_mut().find(|o| o.0 == id) {
                    note(health, vehicle, "writing a flight log", log.row(&row));
                }
                flush_due(&mut open);
            }
            LogMsg::Close { id } => {
                if let Some(i) = open.iter().position(|o| o.0 == id) {
                    let (_, name, log, _) = open.swap_remove(i);
                    close_one(health, &name, log);
                }
            }
            LogMsg::Sync(done) => {
                for (_, vehicle, log, last) in open.iter_mut() {
                    *last = std::time::Instant::now();
                    note(health, vehicle, "flushing a flight log", log.flush());
                }
                let _ = done.send(());
            }
            LogMsg::Shutdown => {
                for (_, name, log, _) in open.drain(..) {
                    close_one(health, &name, log);
                }
                return;
            }
        }
    }
}

/// What `fieldpilot report` computes from a flight log.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Report {
    pub rows: usize,
    pub duration_s: f64,
    /// While tracking or hovering: distance to the goal, RMS and maximum, m.
    pub goal_error_rms_m: Option<f64>,
    pub goal_error_max_m: Option<f64>,
    pub min_obstacle_distance_m: Option<f64>,
    pub max_mocap_age_s: Option<f64>,
    pub link_lost_ticks: usize,
    pub modes: Vec<(String, f64)>,
    /// The sim's step metrics for every jump of the goal (≥ 5 cm between two ticks: a new
    /// waypoint, a new hover point, a new tracked point), measured until the next jump.
    pub steps: Vec<StepReport>,
}

/// One goal step: where it went, the worst overshoot and the slowest settling over its axes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StepReport {
    pub t_start_s: f64,
    pub from: [f64; 3],
    pub to: [f64; 3],
    pub overshoot_pct: f64,
    /// Into the 2 % band on every evaluated axis; `None`: not settled before the next step.
    pub settling_s: Option<f64>,
}

/// Parsed rows of a log: (time, mode, pos, goal, nearest obstacle, mocap age, link).
type Parsed = (
    f64,
    String,
    Option<Vec3>,
    Option<Vec3>,
    Option<f64>,
    Option<f64>,
    bool,
);

fn parse_rows(text: &str) -> Result<Vec<Parsed>, String> {
    let mut lines = text.lines();
    if lines.next() != Some(HEADER) {
        return Err("not a fieldpilot flight log (header differs)".into());
    }
    let f = |s: &str| -> Option<f64> { s.parse().ok() };
    let mut out = Vec::new();
    for (i, line) in lines.enumerate() {
        let c: Vec<&str> = line.split(',').collect();
        if c.len() != 18 {
            // A torn last line after a kill -9: stop there.
            if i > 0 {
                break;
            }
            return Err(format!("line {}: {} fields", i + 2, c.len()));
        }
        let v = |a: usize| match (f(c[a]), f(c[a + 1]), f(c[a + 2])) {
            (Some(x), Some(y), Some(z)) => Some(Vec3::new(x, y, z)),
            _ => None,
        };
        let Some(t) = f(c[0]) else { break };
        out.push((
            t,
            c[1].to_string(),
            v(2),
            v(9),
            f(c[15]),
            f(c[16]),
            c[17] == "1",
        ));
    }
    Ok(out)
}

/// A flight's track: time, position and goal, NED.
pub type Track = Vec<(f64, Vec3, Option<Vec3>)>;

/// Reads a flight log and computes its report.
pub fn report(path: &Path) -> Result<(Report, Track), String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let rows = parse_rows(&text)?;
    let t0 = rows.first().map_or(0.0, |r| r.0);
    let t1 = rows.last().map_or(0.0, |r| r.0);
    let errs: Vec<f64> = rows
        .iter()
        .filter(|r| r.1 == "tracking" || r.1 == "hovering")
        .filter_map(|r| Some((r.2? - r.3?).norm()))
        .collect();
    let rms = crate::control::metrics::rms_max(errs.iter().copied());
    let mut modes: Vec<(String, f64)> = Vec::new();
    for w in rows.windows(2) {
        let dt = w[1].0 - w[0].0;
        match modes.iter_mut().find(|(m, _)| *m == w[0].1) {
            Some((_, d)) => *d += dt,
            None => modes.push((w[0].1.clone(), dt)),
        }
    }
    let track: Track = rows.iter().filter_map(|r| Some((r.0, r.2?, r.3))).collect();
    let steps = goal_steps(&rows, &track);
    Ok((
        Report {
            rows: rows.len(),
            duration_s: t1 - t0,
            goal_error_rms_m: rms.map(|r| r.0),
            goal_error_max_m: rms.map(|r| r.1),
            min_obstacle_distance_m: rows.iter().filter_map(|r| r.4).min_by(f64::total_cmp),
            max_mocap_age_s: rows.iter().filter_map(|r| r.5).max_by(f64::total_cmp),
            link_lost_ticks: rows.iter().filter(|r| !r.6).count(),
            modes,
            steps,
        },
        track,
    ))
}

/// Goal jumps of at least [`MIN_STEP_M`](crate::control::metrics::MIN_STEP_M), with the sim's
/// metrics over the positions that follow each.
fn goal_steps(rows: &[Parsed], track: &Track) -> Vec<StepReport> {
    use crate::control::metrics::{step_metrics, Switch, MIN_STEP_M};
    let switches: Vec<Switch> = rows
        .windows(2)
        .filter_map(|w| {
            let (a, b) = (w[0].3?, w[1].3?);
            ((b - a).norm() >= MIN_STEP_M).then_some(Switch {
                t_s: w[1].0,
                from: a,
                to: b,
            })
        })
        .collect();
    let trace: Vec<(f64, Vec3)> = track.iter().map(|(t, p, _)| (*t, *p)).collect();
    step_metrics(&trace, &switches)
        .into_iter()
        .map(|m| {
            let axes: Vec<_> = m.axes.iter().flatten().collect();
            StepReport {
                t_start_s: m.t_start_s,
                from: m.from.to_array(),
                to: m.to.to_array(),
                overshoot_pct: axes.iter().map(|a| a.overshoot_pct).fold(0.0, f64::max),
                settling_s: axes
                    .iter()
                    .map(|a| a.settling_s)
                    .try_fold(0.0f64, |acc, s| s.map(|s| acc.max(s))),
            }
        })
        .collect()
}

/// Writes `LOG.error.svg` (position minus goal per axis against time, as `sim`'s `error.svg`)
/// next to the log.
pub fn plot_error(path: &Path, track: &[(f64, Vec3, Option<Vec3>)]) -> anyhow::Result<PathBuf> {
    let out = path.with_extension("error.svg");
    let errs: Vec<(f64, Vec3)> = track
        .iter()
        .filter_map(|(t, p, g)| Some((*t, *p - (*g)?)))
        .collect();
    crate::plot::error_series(
        &out,
        &format!("{} — position error against the goal", path.display()),
        &errs,
    )?;
    Ok(out)
}

/// Writes `top.svg` (path and goal seen from above, north up) next to the log's name.
pub fn plot(path: &Path, track: &[(f64, Vec3, Option<Vec3>)]) -> anyhow::Result<PathBuf> {
    use plotters::prelude::*;
    let out = path.with_extension("top.svg");
    let root = SVGBackend::new(&out, (700, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    let pts: Vec<Vec3> = track
        .iter()
        .flat_map(|(_, p, g)| std::iter::once(*p).chain(*g))
        .collect();
    let (mut lo, mut hi) = (Vec3::new(-1.0, -1.0, 0.0), Vec3::new(1.0, 1.0, 0.0));
    for p in &pts {
        lo = Vec3::new(lo.x.min(p.x), lo.y.min(p.y), 0.0);
        hi = Vec3::new(hi.x.max(p.x), hi.y.max(p.y), 0.0);
    }
    let span = (hi.x - lo.x).max(hi.y - lo.y) + 1.0;
    let (cx, cy) = (0.5 * (lo.x + hi.x), 0.5 * (lo.y + hi.y));
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{} — top view, north up", path.display()),
            ("sans-serif", 16),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(
            (cy - span / 2.0)..(cy + span / 2.0),
            (cx - span / 2.0)..(cx + span / 2.0),
        )?;
    chart
        .configure_mesh()
        .x_desc("east (m)")
        .y_desc("north (m)")
        .draw()?;
    chart
        .draw_series(LineSeries::new(
            track.iter().map(|(_, p, _)| (p.y, p.x)),
            BLUE.stroke_width(2),
        ))?
        .label("vehicle")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    chart
        .draw_series(LineSeries::new(
            track.iter().filter_map(|(_, _, g)| g.map(|g| (g.y, g.x))),
            GREEN.stroke_width(1),
        ))?
        .label("goal")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREEN));
    crate::plot::legend_and_present(&mut chart, &root)?;
    drop(chart);
    drop(root);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn report_measures_each_goal_step_like_the_sim() {
        let dir = std::env::temp_dir().join(format!("fieldpilot-steps-{}", std::process::id()));
        let mut log = FlightLog::create(&dir, "drone1", &serde_json::json!({})).unwrap();
        // Hover at x = 0, then the goal jumps to x = 1 at t = 1 s: the vehicle overshoots to
        // 1.1 m at t = 2 s and is within 2 cm from t = 3 s on.
        for k in 0..250 {
            let t = k as f64 * 0.02;
            let x = if t < 1.0 {
                0.0
            } else if t < 2.0 {
                1.1 * (t - 1.0)
            } else if t < 3.0 {
                1.1 - 0.1 * (t - 2.0)
            } else {
                1.0
            };
            log.row(&Row {
                t_s: t,
                mode: "hovering",
                pos: Some(Vec3::new(x, 0.0, -1.0)),
                vel: None,
                yaw: None,
                goal: Some(Vec3::new(if t < 1.0 { 0.0 } else { 1.0 }, 0.0, -1.0)),
                setpoint: None,
                nearest_obstacle_m: None,
                mocap_age_s: None,
                link_connected: true,
            })
            .unwrap();
        }
        let path = log.close().unwrap();
        let (r, _) = report(&path).unwrap();
        assert_eq!(r.steps.len(), 1, "{:?}", r.steps);
        let s = &r.steps[0];
        assert!((s.t_start_s - 1.0).abs() < 1e-9);
        assert_eq!((s.from, s.to), ([0.0, 0.0, -1.0], [1.0, 0.0, -1.0]));
        assert!((s.overshoot_pct - 10.0).abs() < 0.5, "{}", s.overshoot_pct);
        let settle = s.settling_s.unwrap();
        assert!((1.8..=2.05).contains(&settle), "{settle}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn write_flush_and_report_round_trip() {
        let dir = std::env::temp_dir().join(format!("fieldpilot-log-{}", std::process::id()));
        let mut log =
            FlightLog::create(&dir, "drone1", &serde_json::json!({"rate_hz": 50})).unwrap();
        for k in 0..200 {
            let t = k as f64 * 0.02;
            log.row(&Row {
                t_s: t,
                mode: if k < 50 { "taking_off" } else { "tracking" },
                pos: Some(Vec3::new(0.01 * k as f64, 0.0, -1.0)),
                vel: Some(Vec3::new(0.5, 0.0, 0.0)),
                yaw: Some(0.0),
                goal: Some(Vec3::new(0.01 * k as f64 + 0.1, 0.0, -1.0)),
                setpoint: Some(Vec3::zeros()),
                nearest_obstacle_m: Some(2.0 - 0.005 * k as f64),
                mocap_age_s: Some(0.008),
                link_connected: k != 10,
            })
            .unwrap();
        }
        // More than a second of rows has been flushed before closing.
        let on_disk = std::fs::read_to_string(log.path()).unwrap();
        assert!(on_disk.lines().count() > 50);
        let path = log.close().unwrap();
        let (r, track) = report(&path).unwrap();
        assert_eq!(r.rows, 200);
        assert!((r.duration_s - 3.98).abs() < 1e-9);
        assert!((r.goal_error_rms_m.unwrap() - 0.1).abs() < 1e-6);
        assert!((r.min_obstacle_distance_m.unwrap() - 1.005).abs() < 1e-9);
        assert_eq!(r.link_lost_ticks, 1);
        assert_eq!(r.modes.len(), 2);
        assert!(path.with_extension("json").exists());
        let svg = plot(&path, &track).unwrap();
        assert!(std::fs::read_to_string(svg).unwrap().contains("<svg"));
        let err = plot_error(&path, &track).unwrap();
        assert!(std::fs::read_to_string(err).unwrap().contains("<svg"));
        // The goal moved smoothly (1 cm a tick): no steps.
        assert!(r.steps.is_empty(), "{:?}", r.steps);
        // A torn last line (kill -9 mid-write) is ignored, not an error.
        std::fs::write(&path, format!("{on_disk}12.3,track")).unwrap();
        assert!(report(&path).is_ok());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
