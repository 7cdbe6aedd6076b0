//! The ROS 2 node from outside, as a lab would see it (#38): a mocap datagram → the pose sample
//! an Eclipse Cyclone DDS reader takes, p50 / p99, beside a Cyclone → Cyclone hop of the same
//! message at the same rate (the floor: what any DDS program pays on this machine); and the
//! daemon's CPU (of one core) publishing 50 bodies at 240 Hz with `[ros2]` on, against off.
//!
//! Processes: the daemon (`fieldpilot run`, no vehicles: the mocap → ROS 2 bridge), the
//! mocap sender and the Cyclone reader (each its own Python process, `benches/ros2_load.py`).
//! Both stamp CLOCK_MONOTONIC; a sample is matched to its datagram by body b0's position,
//! which moves 0.1 mm a frame. Runs inside a private network namespace it makes itself
//! (`unshare -rn`: DDS discovery's multicast stays in it).
//!
//! `cargo bench --bench ros2`; `FIELDPILOT_BENCH_SECONDS` (default 20) per run. Needs
//! `cyclonedds` in `FIELDPILOT_PEER_PYTHON` (else `FIELDPILOT_GCS_PYTHON`, else `python3`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[path = "../tests/common/mod.rs"]
mod common;

const IN_NS: &str = "FIELDPILOT_BENCH_IN_NETNS";
const HZ: f64 = 240.0;
const BODIES: usize = 50;

fn python() -> PathBuf {
    ["FIELDPILOT_PEER_PYTHON", "FIELDPILOT_GCS_PYTHON"]
        .iter()
        .find_map(std::env::var_os)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("python3"))
}

fn peer(py: &Path, args: &[&str]) -> (common::Killed, std::process::ChildStdout) {
    let mut c = Command::new(py)
        .arg(format!(
            "{}/benches/ros2_load.py",
            env!("CARGO_MANIFEST_DIR")
        ))
        .args(args)
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the peer");
    let mut out = c.stdout.take().expect("stdout");
    let mut line = String::new();
    use std::io::BufRead as _;
    let mut r = std::io::BufReader::new(&mut out);
    r.read_line(&mut line).expect("the peer's first line");
    assert_eq!(line.trim(), "ready", "{args:?}: {line}");
    (common::Killed(c), out)
}

fn rows(path: &Path) -> HashMap<i64, i64> {
    std::fs::read_to_string(path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| {
            let mut w = l.split_whitespace();
            Some((w.next()?.parse().ok()?, w.next()?.parse().ok()?))
        })
        .collect()
}

/// Latencies (ms) of every sample received whose send was recorded, sorted.
fn latencies(sent: &Path, got: &Path) -> (Vec<f64>, usize) {
    let s = rows(sent);
    let g = rows(got);
    let mut v: Vec<f64> = g
        .iter()
        .filter_map(|(k, t)| s.get(k).map(|t0| (t - t0) as f64 * 1e-6))
        .collect();
    v.sort_by(f64::total_cmp);
    (v, s.len())
}

fn q(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v[((v.len() - 1) as f64 * p).round() as usize]
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

struct Run {
    lat: Vec<f64>,
    sent: usize,
    cpu_pct: f64,
}

/// The daemon as a bridge, `ros2` on or off: 50 bodies at 240 Hz for `secs`.
fn bridge(py: &Path, ros2: bool, secs: f64, dir: &Path) -> Run {
    let port = free_udp_port();
    let cfg = format!(
        "[api]\nlisten = \"127.0.0.1:0\"\n\n[mocap.source]\nkind = \"json\"\n\
         bind = \"127.0.0.1:{port}\"\nallow = [\"127.0.0.1\"]\n\n[ros2]\nenabled = {ros2}\n"
    );
    let d = common::Daemon::with_config(&format!("ros2-bench-{ros2}.toml"), &cfg);
    let got = dir.join(format!("got-{ros2}.txt"));
    let sent = dir.join(format!("sent-{ros2}.txt"));
    let reader = ros2.then(|| {
        peer(
            py,
            &[
                "read",
                "rt/fieldpilot/bodies/b0/pose",
                &(secs + 8.0).to_string(),
                got.to_str().unwrap(),
            ],
        )
    });
    // A first datagram makes the body's topic; then discovery.
    let warm = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let _ = warm.send_to(
        br#"{"t": 0.0, "frame": 0, "axes": "ned", "bodies": [{"name": "b0", "pos": [0.0, 0.0, -1.0]}]}"#,
        ("127.0.0.1", port),
    );
    std::thread::sleep(Duration::from_secs(3));
    let pid = d.process.0.id();
    let (mut sender, _o) = peer(
        py,
        &[
            "send",
            &format!("127.0.0.1:{port}"),
            &HZ.to_string(),
            &secs.to_string(),
            &BODIES.to_string(),
            sent.to_str().unwrap(),
        ],
    );
    let (c0, t0) = (common::cpu_s(pid), Instant::now());
    let _ = sender.0.wait();
    let cpu_pct = 100.0 * (common::cpu_s(pid) - c0) / t0.elapsed().as_secs_f64();
    if let Some((mut r, _)) = reader {
        let _ = r.0.wait();
    }
    let (lat, n) = if ros2 {
        latencies(&sent, &got)
    } else {
        (Vec::new(), rows(&sent).len())
    };
    Run {
        lat,
        sent: n,
        cpu_pct,
    }
}

/// Cyclone → Cyclone, the same message at the same rate.
fn floor(py: &Path, secs: f64, dir: &Path) -> Run {
    let got = dir.join("got-floor.txt");
    let sent = dir.join("sent-floor.txt");
    let topic = "rt/bench/floor/pose";
    let (mut r, _ro) = peer(
        py,
        &[
            "read",
            topic,
            &(secs + 6.0).to_string(),
            got.to_str().unwrap(),
        ],
    );
    let (mut w, _wo) = peer(
        py,
        &[
            "write",
            topic,
            &HZ.to_string(),
            &secs.to_string(),
            sent.to_str().unwrap(),
        ],
    );
    let _ = w.0.wait();
    let _ = r.0.wait();
    let (lat, n) = latencies(&sent, &got);
    Run {
        lat,
        sent: n,
        cpu_pct: f64::NAN,
    }
}

fn in_namespace() -> bool {
    if std::env::var_os(IN_NS).is_some() {
        common::loopback_with_multicast();
        return true;
    }
    let exe = std::env::current_exe().expect("this bench");
    let s = Command::new("unshare")
        .arg("-rn")
        .arg(exe)
        .args(std::env::args().skip(1))
        .env(IN_NS, "1")
        .status()
        .expect("unshare -rn (util-linux) and unprivileged user namespaces");
    assert!(s.success(), "the bench inside the namespace: {s}");
    false
}

fn main() {
    // `cargo test --benches` passes no --bench: a short run that only shows it works.
    let quick = !std::env::args().any(|a| a == "--bench");
    if !in_namespace() {
        return;
    }
    let py = python();
    let secs: f64 = if quick {
        3.0
    } else {
        std::env::var("FIELDPILOT_BENCH_SECONDS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(20.0)
    };
    let dir = common::fresh_dir("ros2-bench");
    let on = bridge(&py, true, secs, &dir);
    let off = bridge(&py, false, secs, &dir);
    let fl = floor(&py, secs, &dir);
    println!(
        "ROS 2, {BODIES} bodies at {HZ} Hz, {secs} s a run (fieldpilot-json in, Cyclone DDS reader out)"
    );
    for (what, r) in [
        ("mocap datagram → Cyclone reader", &on),
        ("Cyclone → Cyclone (floor)", &fl),
    ] {
        println!(
            "  {what}: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms ({} of {} taken)",
            q(&r.lat, 0.5),
            q(&r.lat, 0.99),
            q(&r.lat, 1.0),
            r.lat.len(),
            r.sent
        );
    }
    println!(
        "  daemon CPU of one core: [ros2] on {:.1} %, off {:.1} %",
        on.cpu_pct, off.cpu_pct
    );
}
