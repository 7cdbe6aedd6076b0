//! The soak: hours of flying, as a lab's long day is. The real binary (`fieldpilot run`, the
//! default configuration: a step on every mocap frame) flies 10 PX4-flavour vehicles of a
//! separate mock process (`fieldpilot mock --vehicles 10 --rate 100 --scenario square`, the
//! vehicles' position from the mocap poses the daemon forwards), every one tracking the mock's
//! `target` (going round a 3 m × 2 m rectangle at 0.5 m/s, seamlessly: the paper course's
//! replay teleports it back to its start when it loops, which the world refuses as a jump and
//! the vehicles call `target_lost`) past two virtual obstacles on its path (`POST
//! /api/v1/obstacles`) at a standoff of its own (1.0, 1.4, … 4.6 m), with the
//! page's event stream open four times, `GET /api/v1/vehicles` every 100 ms, the session
//! recording on and flight logs written (`--log-dir`). The window is cut into flights: every
//! vehicle lands and takes off again between them.
//!
//! Every 10 s it samples the daemon's RSS and the steps each vehicle got against the rig's
//! frames; at the end it lands, stops the daemon with SIGINT and checks what a lab keeps:
//!
//! - missed steps: the frames the loop took in (`fieldpilot_mocap_frames_total`) that a
//!   tracking vehicle got no control step for (`link.control_steps`), the worst vehicle, %;
//! - RSS growth: the last sample against the first one after the first flight's take-off (the
//!   first minutes fill the bounded buffers: rings, the queues, the allocator's arenas), and the
//!   peak;
//! - every flight log (`VEHICLE-UNIXTIME.csv` + `.json`) there, one per vehicle and flight, with
//!   the rows its flight's steps wrote, none dropped (`fieldpilot_flight_log_dropped_total`);
//! - the recording complete (`fieldpilot record info --json`), none of its records dropped, and
//!   its flights, exported as flight logs (`fieldpilot export csv`), byte for byte the daemon's;
//! - the vehicles that left tracking in the window (a failsafe), the API's latency p50/p99/max,
//!   the longest gap between events on the four streams, the daemon's CPU.
//!
//! `cargo bench --bench soak` runs an hour (`FIELDPILOT_SOAK_S`, s) in 4 flights
//! (`FIELDPILOT_SOAK_FLIGHTS`); `FIELDPILOT_BENCH_RECORD=0` turns the recording off. Targets (issue 41): missed steps ≤ 0.1 %, RSS growth ≤ 1 MB,
//! every flight log and recording complete.

use serde_json::Value;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[path = "../tests/common/mod.rs"]
mod common;

const VEHICLES: usize = 10;

fn env_f64(var: &str, default: f64) -> f64 {
    std::env::var(var)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn vehicles(addr: &str) -> Vec<Value> {
    let (_, body) = common::http_text(addr, "GET", "/api/v1/vehicles", None);
    serde_json::from_str::<Value>(&body)
        .ok()
        .and_then(|v| v.as_array().cloned())
        .unwrap_or_default()
}

fn metric(addr: &str, name: &str) -> f64 {
    let (_, m) = common::http_text(addr, "GET", "/api/v1/metrics", None);
    m.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' '))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(f64::NAN)
}

fn wait(what: &str, secs: u64, f: impl FnMut() -> bool) {
    common::wait_until(what, secs, Duration::from_millis(250), f)
}

/// Reads `/api/v1/events` until told to stop: (events, the longest gap between them, s).
fn sse(addr: String, stop: Arc<AtomicBool>) -> (u64, f64) {
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    write!(
        s,
        "GET /api/v1/events HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n"
    )
    .unwrap();
    let mut r = BufReader::new(s);
    let (mut last, mut worst, mut n) = (None::<Instant>, 0.0f64, 0u64);
    let mut line = String::new();
    while !stop.load(Ordering::Relaxed) {
        line.clear();
        match r.read_line(&mut line) {
            Ok(0) | Err(_) => break,
            Ok(_) => {}
        }
        if line.starts_with("data:") {
            n += 1;
            let now = Instant::now();
            if let Some(t) = last.replace(now) {
                worst = worst.max((now - t).as_secs_f64());
            }
        }
    }
    let _ = r.get_mut().read(&mut [0u8; 1]);
    (n, worst)
}

fn post(addr: &str, path: &str, body: &str) {
    let (code, text) = common::http_text(addr, "POST", path, Some(body));
    assert_eq!(code, 200, "{path}: {text}");
}

/// Every vehicle off the ground and tracking the target at its own standoff.
fn take_off_and_track(addr: &str) {
    wait("every vehicle landed, its pose forwarded", 120, || {
        let v = vehicles(addr);
        v.len() == VEHICLES
            && v.iter().all(|v| {
                v["mode"] == "landed" && v["mocap"]["forwarded_s"].as_f64().is_some_and(|t| t > 1.2)
            })
    });
    for i in 1..=VEHICLES {
        post(
            addr,
            &format!("/api/v1/vehicles/drone{i}/takeoff"),
            r#"{"altitude_m": 1.0}"#,
        );
    }
    wait("every vehicle hovering", 120, || {
        vehicles(addr).iter().all(|v| v["mode"] == "hovering")
    });
    for i in 1..=VEHICLES {
        let standoff = 1.0 + 0.4 * (i - 1) as f64;
        post(
            addr,
            &format!("/api/v1/vehicles/drone{i}/track"),
            &format!(r#"{{"target": {{"body": "target"}}, "standoff_m": {standoff:.1}}}"#),
        );
    }
}

fn land(addr: &str) {
    for i in 1..=VEHICLES {
        post(addr, &format!("/api/v1/vehicles/drone{i}/land"), "{}");
    }
    wait("every vehicle landed", 120, || {
        vehicles(addr).iter().all(|v| v["mode"] == "landed")
    });
}

/// Each vehicle's control steps, by index.
fn steps(v: &[Value]) -> Vec<f64> {
    v.iter()
        .map(|v| v["link"]["control_steps"].as_f64().unwrap_or(0.0))
        .collect()
}

/// A 10 s sample's tally: frames, the worst vehicle's steps short of them, and the vehicles not
/// tracking at its end.
struct Tally {
    frames: f64,
    short: f64,
    strays: Vec<String>,
}

fn sample(addr: &str, last: &mut (f64, Vec<f64>)) -> Tally {
    let frames = metric(addr, "fieldpilot_mocap_frames_total");
    let v = vehicles(addr);
    let now = steps(&v);
    let df = frames - last.0;
    let short = now
        .iter()
        .zip(&last.1)
        .map(|(s1, s0)| (df - (s1 - s0)).max(0.0))
        .fold(0.0, f64::max);
    let strays = v
        .iter()
        .filter(|v| v["mode"] != "tracking")
        .map(|v| format!("{} {} (failsafe {})", v["name"], v["mode"], v["failsafe"]))
        .collect();
    *last = (frames, now);
    Tally {
        frames: df,
        short,
        strays,
    }
}

fn fieldpilot(args: &[&str]) -> std::process::Output {
    std::process::Command::new(common::BIN)
        .args(args)
        .output()
        .expect("run fieldpilot")
}

/// `DIR`'s flight logs: (CSV files sorted by name, JSON summaries).
fn logs_in(dir: &Path) -> (Vec<PathBuf>, usize) {
    let mut csv: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(Result::ok).map(|e| e.path()).collect())
        .unwrap_or_default();
    let json = csv
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
        .count();
    csv.retain(|p| p.extension().is_some_and(|e| e == "csv"));
    csv.sort();
    (csv, json)
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let window_s = env_f64("FIELDPILOT_SOAK_S", 3600.0);
    let flights = env_f64("FIELDPILOT_SOAK_FLIGHTS", 4.0).max(1.0) as usize;
    let dir = common::fresh_dir("soak");
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let lab = common::MockLab::start(
        VEHICLES,
        &[
            "--position-source",
            "external",
            "--rate",
            "100",
            "--scenario",
            "square",
        ],
    );
    let mock_pid = lab.process.0.id();
    let mut cfg = format!(
        "[mocap.source]\nkind = \"natnet\"\nserver = \"{}\"\nbind = \"127.0.0.1:0\"\nup_axis = \"y\"\n\
         [[mocap.world.bodies]]\nname = \"target\"\nrole = \"target\"\n",
        lab.natnet
    );
    for i in 1..=VEHICLES {
        cfg.push_str(&format!(
            "[[mocap.world.bodies]]\nname = \"drone{i}\"\nrole = \"vehicle\"\n"
        ));
    }
    for (i, a) in lab.links.iter().enumerate() {
        cfg.push_str(&format!(
            "[[vehicles]]\nname = \"drone{}\"\n[vehicles.link]\naddress = \"udpout:{a}\"\ntarget_system = {}\n",
            i + 1,
            i + 1
        ));
    }
    // One file for the hour (~1 GB): a flight split across two files would export as two.
    // FIELDPILOT_BENCH_RECORD=0: no recording, to tell its share of the memory.
    match common::record_table_from_env() {
        "" => cfg.push_str("[record]\nmax_bytes = 8589934592\n"),
        off => cfg.push_str(off),
    }
    let path = dir.join("soak.toml");
    std::fs::write(&path, cfg).unwrap();
    let daemon = common::Daemon::start_with_env(
        &[
            "--config",
            path.to_str().unwrap(),
            "--log-dir",
            logs.to_str().unwrap(),
        ],
        None,
        &[("FIELDPILOT_LOG", "warn")],
    );
    let pid = daemon.process.0.id();
    let addr = daemon.addr.clone();
    println!(
        "soak: {VEHICLES} vehicles, {window_s:.0} s in {flights} flights, 4 event streams, the API at 10 Hz, {}",
        common::record_label()
    );
    // Two obstacles on the target's rectangle (x ±1.5 m, y ±1 m, 1 m up), as the page adds them.
    for p in ["[1.5, 0.0, -1.0]", "[0.0, -1.0, -1.0]"] {
        let (code, text) = common::http_text(
            &addr,
            "POST",
            "/api/v1/obstacles",
            Some(&format!(r#"{{"position_ned": {p}, "radius_m": 0.2}}"#)),
        );
        assert_eq!(code, 201, "{text}");
    }
    let stop = Arc::new(AtomicBool::new(false));
    let streams: Vec<_> = (0..4)
        .map(|_| {
            let (a, s) = (addr.clone(), stop.clone());
            std::thread::spawn(move || sse(a, s))
        })
        .collect();
    let poller = {
        let (a, s) = (addr.clone(), stop.clone());
        std::thread::spawn(move || {
            let mut lat = Vec::new();
            while !s.load(Ordering::Relaxed) {
                let t = Instant::now();
                let (code, _) = common::http_text(&a, "GET", "/api/v1/vehicles", None);
                lat.push((code, t.elapsed().as_secs_f64()));
                std::thread::sleep(Duration::from_millis(100));
            }
            lat
        })
    };
    let (c0, t0) = (common::cpu_s(pid), Instant::now());
    let (mut rss, mut frames, mut short) = (Vec::new(), 0.0, 0.0f64);
    let mut strays: Vec<String> = Vec::new();
    for f in 0..flights {
        take_off_and_track(&addr);
        // Let the vehicles reach their standoff before their steps are counted.
        std::thread::sleep(Duration::from_secs(5));
        let mut last = (
            metric(&addr, "fieldpilot_mocap_frames_total"),
            steps(&vehicles(&addr)),
        );
        let end = window_s * (f + 1) as f64 / flights as f64;
        while t0.elapsed().as_secs_f64() < end {
            std::thread::sleep(Duration::from_secs(10));
            let t = sample(&addr, &mut last);
            if t.strays.is_empty() {
                frames += t.frames;
                short += t.short;
            } else {
                strays.extend(t.strays);
                break;
            }
            rss.push((t0.elapsed().as_secs_f64(), common::rss_mb(pid)));
        }
        land(&addr);
        println!(
            "flight {}: {:.0} s in, RSS {:.2} MB",
            f + 1,
            t0.elapsed().as_secs_f64(),
            common::rss_mb(pid)
        );
        if !strays.is_empty() {
            break;
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    let cpu = 100.0 * (common::cpu_s(pid) - c0) / wall;
    let mock_rss = common::rss_mb(mock_pid);
    let log_dropped = metric(&addr, "fieldpilot_flight_log_dropped_total");
    let rec_dropped = metric(&addr, "fieldpilot_record_dropped_total");
    stop.store(true, Ordering::Relaxed);
    let lat = poller.join().unwrap_or_default();
    let (events, gap) = streams
        .into_iter()
        .map(|t| t.join().unwrap_or((0, f64::NAN)))
        .fold((0, 0.0f64), |a, b| (a.0 + b.0, a.1.max(b.1)));
    // SIGINT: the daemon closes its logs and the recording, and exits.
    let _ = std::process::Command::new("kill")
        .args(["-INT", &pid.to_string()])
        .status();
    let mut process = daemon.process;
    let t = Instant::now();
    let exit = loop {
        if let Ok(Some(s)) = process.0.try_wait() {
            break Some(s);
        }
        if t.elapsed() > Duration::from_secs(30) {
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let failed = lat.iter().filter(|(c, _)| *c != 200).count();
    let mut secs: Vec<f64> = lat.iter().map(|x| x.1 * 1e3).collect();
    secs.sort_by(f64::total_cmp);
    let q = |p: f64| {
        secs.get(((secs.len().max(1) - 1) as f64 * p).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    let first = rss.first().copied().unwrap_or((0.0, f64::NAN));
    let lastr = rss.last().copied().unwrap_or((0.0, f64::NAN));
    let peak = rss.iter().map(|x| x.1).fold(0.0, f64::max);
    println!(
        "missed steps {:.4} % of {frames:.0} frames (the worst vehicle) | RSS {:.2} MB at {:.0} s → {:.2} MB at {:.0} s: growth {:+.2} MB, peak {peak:.2} MB | daemon CPU {cpu:.1} % | mock RSS {mock_rss:.1} MB",
        100.0 * short / frames.max(1.0),
        first.1,
        first.0,
        lastr.1,
        lastr.0,
        lastr.1 - first.1,
    );
    println!(
        "API: {} requests, {failed} not 200, p50/p99/max {:.2}/{:.2}/{:.2} ms | 4 event streams: {events} events, the longest gap {gap:.3} s",
        secs.len(),
        q(0.5),
        q(0.99),
        q(1.0)
    );
    println!(
        "daemon exit on SIGINT: {exit:?} | flight-log rows dropped {log_dropped} | recording records dropped {rec_dropped}"
    );
    if !strays.is_empty() {
        println!("left tracking: {}", strays.join(", "));
    }
    // What a lab keeps: the flight logs, and the recording.
    let (csv, json) = logs_in(&logs);
    let rows: Vec<usize> = csv
        .iter()
        .map(|p| {
            std::fs::read_to_string(p)
                .map(|t| t.lines().count())
                .unwrap_or(0)
        })
        .collect();
    println!(
        "flight logs: {} CSV + {json} JSON (expected {} each), rows {}…{}",
        csv.len(),
        VEHICLES * flights,
        rows.iter().min().unwrap_or(&0),
        rows.iter().max().unwrap_or(&0)
    );
    let recs: Vec<PathBuf> = std::fs::read_dir(daemon.state.join("fieldpilot/recordings"))
        .map(|d| d.filter_map(Result::ok).map(|e| e.path()).collect())
        .unwrap_or_default();
    if recs.len() != 1 {
        println!("recordings: {} files, {recs:?}", recs.len());
    }
    for r in &recs {
        let rp = r.to_str().unwrap();
        let info = fieldpilot(&["record", "info", rp, "--json"]);
        let v: Value = serde_json::from_slice(&info.stdout).unwrap_or(Value::Null);
        let size = std::fs::metadata(r).map_or(0, |m| m.len());
        println!(
            "recording {}: {:.1} MB, complete {}, {} messages",
            r.file_name().and_then(|n| n.to_str()).unwrap_or(""),
            size as f64 / 1e6,
            v["complete"],
            v["messages"]
        );
        let out = dir.join("exported");
        let e = fieldpilot(&["export", "csv", rp, "--out", out.to_str().unwrap()]);
        let (exported, _) = logs_in(&out);
        // In name order (vehicle, then take-off time) both ways; the names' seconds come from
        // two clocks (the recording's and the log thread's), which may straddle a second.
        let same = exported
            .iter()
            .zip(&csv)
            .filter(|(a, b)| std::fs::read(a).ok() == std::fs::read(b).ok())
            .count();
        let named = exported
            .iter()
            .zip(&csv)
            .filter(|(a, b)| a.file_name() == b.file_name())
            .count();
        println!(
            "  exported as flight logs: {} CSV{}, {same} byte for byte the daemon's, {named} with its name",
            exported.len(),
            match String::from_utf8_lossy(&e.stderr).trim() {
                "" => String::new(),
                err => format!(" ({err})"),
            }
        );
    }
}
