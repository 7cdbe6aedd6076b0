//! The daemon's own timing and footprint: the real binary (`fieldpilot run`) against a separate
//! mock lab (`fieldpilot mock`: NatNet rig at 120 Hz plus PX4-flavour mock vehicles flying on the
//! mocap the daemon forwards), all on loopback with OS-chosen ports.
//!
//! For 50, 100 and 250 Hz with one vehicle hovering, and 100 Hz with 50 vehicles linked (one
//! hovering, 49 landed; every one's pose forwarded at 30 Hz): tick period jitter and mocap
//! datagram → setpoint datagram latency (the daemon's own `/metrics` summaries over its last
//! 2000 samples: from the UDP receive of the mocap datagram to the write of the MAVLink
//! setpoint computed from it), and the daemon process's CPU (of one core) and RSS from `/proc`
//! over a 20 s window.
//!
//! `cargo bench --bench daemon` (`FIELDPILOT_BENCH_WINDOW_S` changes the window,
//! `FIELDPILOT_BENCH_SPIN_US` the clock's `tick_spin_us`). Run it on an
//! idle machine: on a loaded 2-core box the scheduler's time slices show up as ~100 ms stalls.

use serde_json::Value;
use std::time::{Duration, Instant};

#[path = "../tests/common/mod.rs"]
mod common;

fn http(addr: &str, method: &str, path: &str, body: &str) -> (u16, String) {
    // `path` is the full path (`/api/v1/...`).
    let body = (!body.is_empty()).then_some(body);
    common::http_text(addr, method, path, body)
}

fn vehicles(addr: &str) -> Vec<Value> {
    let (_, body) = http(addr, "GET", "/api/v1/vehicles", "");
    serde_json::from_str::<Value>(&body)
        .ok()
        .and_then(|v| v.as_array().cloned())
        .unwrap_or_default()
}

fn wait(what: &str, secs: u64, f: impl FnMut() -> bool) {
    common::wait_until(what, secs, Duration::from_millis(100), f)
}

fn metric(text: &str, name_and_labels: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name_and_labels))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(f64::NAN)
}

struct Row {
    rate: u32,
    n: usize,
    jitter: [f64; 3],
    clock: [f64; 3],
    latency: [f64; 3],
    latency_count: f64,
    cpu_pct: f64,
    mock_cpu_pct: f64,
    rss_mb: f64,
    hwm_mb: f64,
}

fn run(rate: u32, n: usize, window_s: f64) -> Row {
    let dir = std::env::temp_dir().join(format!("fieldpilot-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let lab = common::MockLab::start(n, &["--position-source", "external"]);
    let mock_pid = lab.process.0.id();
    let links = &lab.links;
    // `FIELDPILOT_BENCH_SPIN_US` overrides the clock's spin (default: the daemon's, 250 µs).
    let spin: f64 = std::env::var("FIELDPILOT_BENCH_SPIN_US")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(250.0);
    let mut cfg = format!(
        "rate_hz = {rate}.0\ntick_spin_us = {spin}\n[mocap.source]\nkind = \"natnet\"\nserver = \"{}\"\nbind = \"127.0.0.1:0\"\nup_axis = \"y\"\n",
        lab.natnet
    );
    for i in 1..=n {
        cfg.push_str(&format!(
            "[[mocap.world.bodies]]\nname = \"drone{i}\"\nrole = \"vehicle\"\n"
        ));
    }
    for (i, a) in links.iter().enumerate() {
        cfg.push_str(&format!(
            "[[vehicles]]\nname = \"drone{}\"\n[vehicles.link]\naddress = \"udpout:{a}\"\ntarget_system = {}\n",
            i + 1,
            i + 1
        ));
    }
    let path = dir.join(format!("bench-{rate}-{n}.toml"));
    std::fs::write(&path, cfg).unwrap();
    let daemon = common::Daemon::start_with_env(
        &["--config", path.to_str().unwrap()],
        None,
        &[("FIELDPILOT_LOG", "warn")],
    );
    let pid = daemon.process.0.id();
    let addr = daemon.addr.clone();
    wait("every vehicle linked and landed", 60, || {
        let v = vehicles(&addr);
        v.len() == n && v.iter().all(|v| v["mode"] == "landed")
    });
    wait("drone1's pose forwarded for a second", 30, || {
        vehicles(&addr)
            .first()
            .and_then(|v| v["mocap"]["forwarded_s"].as_f64())
            .is_some_and(|t| t > 1.2)
    });
    let (code, body) = http(
        &addr,
        "POST",
        "/api/v1/vehicles/drone1/takeoff",
        r#"{"altitude_m": 1.0}"#,
    );
    assert_eq!(code, 200, "{body}");
    wait("drone1 hovering", 60, || {
        vehicles(&addr)
            .first()
            .is_some_and(|v| v["mode"] == "hovering")
    });
    let (c0, m0, t0) = (common::cpu_s(pid), common::cpu_s(mock_pid), Instant::now());
    std::thread::sleep(Duration::from_secs_f64(window_s));
    let wall = t0.elapsed().as_secs_f64();
    let cpu_pct = 100.0 * (common::cpu_s(pid) - c0) / wall;
    let mock_cpu_pct = 100.0 * (common::cpu_s(mock_pid) - m0) / wall;
    let rss_mb = common::status_kb(pid, "VmRSS:") / 1024.0;
    let hwm_mb = common::status_kb(pid, "VmHWM:") / 1024.0;
    let (_, m) = http(&addr, "GET", "/api/v1/metrics", "");
    let q = |name: &str, labels: &str| {
        let sep = if labels.is_empty() { "" } else { "," };
        ["0.5", "0.99", "1"]
            .map(|p| metric(&m, &format!("{name}{{{labels}{sep}quantile=\"{p}\"}} ")))
    };
    Row {
        rate,
        n,
        jitter: q("fieldpilot_tick_jitter_seconds", ""),
        clock: q("fieldpilot_tick_clock_lateness_seconds", ""),
        latency: q("fieldpilot_mocap_to_setpoint_seconds", "vehicle=\"drone1\""),
        latency_count: metric(
            &m,
            "fieldpilot_mocap_to_setpoint_seconds_count{vehicle=\"drone1\"} ",
        ),
        cpu_pct,
        mock_cpu_pct,
        rss_mb,
        hwm_mb,
    }
}

fn main() {
    // `cargo bench` passes `--bench`; a filter argument selects runs by "RATE" or "RATExN".
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let window_s: f64 = std::env::var("FIELDPILOT_BENCH_WINDOW_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20.0);
    println!(
        "daemon bench: real binary vs `fieldpilot mock` on loopback, {window_s} s window per run"
    );
    println!(
        "{:>5} {:>4} | {:>27} | {:>36} | {:>6} {:>8} {:>8} | {:>10}",
        "Hz",
        "veh",
        "tick jitter p50/p99/max ms",
        "mocap→setpoint p50/p99/max ms (n)",
        "CPU %",
        "RSS MB",
        "peak MB",
        "mock CPU %"
    );
    for (rate, n) in [(50, 1), (100, 1), (250, 1), (100, 50)] {
        let key = format!("{rate}x{n}");
        if filter.as_deref().is_some_and(|f| !key.starts_with(f)) {
            continue;
        }
        let r = run(rate, n, window_s);
        let ms = |v: [f64; 3]| format!("{:.3}/{:.3}/{:.3}", v[0] * 1e3, v[1] * 1e3, v[2] * 1e3);
        println!(
            "{:>5} {:>4} | {:>27} | {:>28} ({:>5}) | {:>6.2} {:>8.1} {:>8.1} | {:>10.1}",
            r.rate,
            r.n,
            ms(r.jitter),
            ms(r.latency),
            r.latency_count,
            r.cpu_pct,
            r.rss_mb,
            r.hwm_mb,
            r.mock_cpu_pct
        );
        println!(
            "               of which the clock thread's own wake-up lateness p50/p99/max: {} ms",
            ms(r.clock)
        );
        let period_ms = 1e3 / f64::from(r.rate);
        println!(
            "               targets: jitter p99 <= 0.5 ms at 100 Hz; latency p99 <= {:.3} ms (1 tick + 0.2 ms); 1 vehicle at 100 Hz <= 5 % CPU, <= 30 MB",
            period_ms + 0.2
        );
    }
}
