//! A swarm on one machine: the real binary (`fieldpilot run`, 100 Hz) flying N vehicles of a
//! separate mock process (`fieldpilot mock --vehicles N`: a NatNet rig at 120 Hz streaming every
//! vehicle's true pose, and N PX4-flavour mock vehicles, each on its own loopback port; system
//! ids 1…255 and again from 1, since a MAVLink network holds 255 systems). Every vehicle takes
//! off and hovers 1 m up, 1 m from its neighbours in a line (so each has other vehicles within
//! P* = 5 m), then over a window:
//!
//! - the loop's work per step (`fieldpilot_tick_busy_seconds`, its last 2000 steps; and the loop
//!   thread's CPU time in them, `fieldpilot_tick_cpu_seconds`: the difference is the time it
//!   was preempted) and the
//!   mocap → setpoint of drone1 (`fieldpilot_mocap_to_setpoint_seconds`: the kernel's arrival of
//!   the first frame a setpoint reflects → its write), and the frames' wait in the socket before
//!   the loop's thread read them (`fieldpilot_mocap_read_wait_seconds`);
//! - the control steps per second a vehicle got (the median vehicle; 100 when the loop keeps up);
//! - every vehicle's setpoints written vs its control steps (`link.setpoints_sent` and
//!   `control_steps` of `GET /vehicles`, differences over the window): the worst vehicle's ratio;
//! - `GET /api/v1/vehicles` from a client thread every 50 ms while an SSE client reads
//!   `/api/v1/events`: request latency p50/p99/max (request sent → whole response read, as
//!   curl's `time_total`), the API thread's CPU share, and the longest gap between SSE events;
//! - CPU (of one core) and RSS of the daemon and of the mock process, from `/proc`, and the
//!   share of the machine's time the hypervisor stole (`/proc/stat`: a loaded host makes every
//!   figure worse);
//! - the vehicles that were not hovering at the end (a failsafe in the window), by name.
//!
//! `cargo bench --bench swarm [N …]` (default 100 250 500); `FIELDPILOT_BENCH_WINDOW_S` sets the
//! window (default 20 s); the mock runs `SCHED_BATCH` ([`below_the_daemon`]) unless
//! `FIELDPILOT_BENCH_MOCK_BATCH=0`; `FIELDPILOT_BENCH_TELEMETRY_HZ` gives every vehicle that
//! `telemetry_hz` (default: the mock's own 30 Hz position, 50 Hz attitude);
//! `FIELDPILOT_BENCH_REALTIME=N` runs the daemon's loop thread `SCHED_FIFO` at N
//! (`realtime_priority`; needs the privilege, the bench prints what it got);
//! `FIELDPILOT_BENCH_STEP_THREADS=N` steps the fleet on up to N threads (`step_threads`);
//! `FIELDPILOT_BENCH_SSE_CLIENTS=N` opens N event streams (pages) instead of one;
//! `FIELDPILOT_BENCH_MOCAP_HZ=N` runs the rig at N Hz (default 120) and
//! `FIELDPILOT_BENCH_RATE_HZ=N` the loop at `rate_hz = N` (default 100; `default` leaves it to
//! the daemon: a step on every frame, up to 250 Hz) — the default configuration at 100 Hz is
//! `FIELDPILOT_BENCH_MOCAP_HZ=100 FIELDPILOT_BENCH_RATE_HZ=default`;
//! `FIELDPILOT_BENCH_RECORD=0` turns the session recording off (`[record] enabled = false`);
//! `FIELDPILOT_BENCH_ROS2=1` turns the ROS 2 node on (`[ros2] enabled = true`: every body and
//! vehicle published) — DDS discovery multicasts on every interface, so the bench then refuses
//! to run outside a private network namespace (`unshare -rn`, docs/performance.md);
//! `FIELDPILOT_BENCH_SHARED_PORT=1` puts every vehicle on one ground-station port (the daemon's
//! `udpin`, each vehicle's own `target_system`; the mock vehicles report to it, as drones behind
//! a router do; at most 255 vehicles, one MAVLink network). Targets (issue
//! 17): 500 vehicles with step work p99 ≤ 2 ms, RSS ≤ 150 MB, every vehicle ≥ 99 % of its
//! steps' setpoints, GET /vehicles p99 ≤ 20 ms.
//!
//! `cargo bench --bench swarm -- floor N …` runs the sending floor instead of the daemon
//! ([`floor`]: this binary as its own process, one setpoint to each mock vehicle every 10 ms
//! and nothing else, on `FIELDPILOT_BENCH_STEP_THREADS` threads, `SCHED_FIFO` with
//! `FIELDPILOT_BENCH_REALTIME`; `FIELDPILOT_BENCH_FLOOR_CONNECTED=1` connects its sockets;
//! `FIELDPILOT_BENCH_FLOOR_BATCHED=1` sends each claim of eight in one `sendmmsg` from one
//! shared socket): what
//! the writes alone cost a round on this machine, beside the daemon's step work in the same
//! sitting.

use serde_json::Value;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

#[path = "../tests/common/mod.rs"]
mod common;

fn get(addr: &str, path: &str) -> Value {
    let (_, body) = common::http_text(addr, "GET", path, None);
    serde_json::from_str(&body).unwrap_or(Value::Null)
}

fn vehicles(addr: &str) -> Vec<Value> {
    get(addr, "/api/v1/vehicles")
        .as_array()
        .cloned()
        .unwrap_or_default()
}

fn wait(what: &str, secs: u64, f: impl FnMut() -> bool) {
    common::wait_until(what, secs, Duration::from_millis(250), f)
}

fn metric(text: &str, name_and_labels: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name_and_labels))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(f64::NAN)
}

/// The machine's CPU time so far, in ticks: (all, stolen by the hypervisor), from `/proc/stat`.
fn machine_ticks() -> (f64, f64) {
    let stat = std::fs::read_to_string("/proc/stat").unwrap_or_default();
    let f: Vec<f64> = stat
        .lines()
        .next()
        .unwrap_or("")
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    (f.iter().take(8).sum(), f.get(7).copied().unwrap_or(0.0))
}

fn quantiles(mut v: Vec<f64>) -> [f64; 3] {
    v.sort_by(f64::total_cmp);
    let q = |p: f64| {
        v.get(((v.len() as f64 - 1.0) * p).round() as usize)
            .copied()
            .unwrap_or(f64::NAN)
    };
    [q(0.5), q(0.99), q(1.0)]
}

/// Each vehicle's (setpoints_sent, control_steps), by name.
fn counts(addr: &str) -> Vec<(String, f64, f64)> {
    counts_of(&vehicles(addr))
}

fn counts_of(vehicles: &[Value]) -> Vec<(String, f64, f64)> {
    vehicles
        .iter()
        .map(|v| {
            (
                v["name"].as_str().unwrap_or("").to_string(),
                v["link"]["setpoints_sent"].as_f64().unwrap_or(0.0),
                v["link"]["control_steps"].as_f64().unwrap_or(0.0),
            )
        })
        .collect()
}

/// `fieldpilot_tick_helper_vehicle_steps_total`: the vehicle steps run off the loop thread.
fn helper_steps(addr: &str) -> f64 {
    let m = common::http_text(addr, "GET", "/api/v1/metrics", None).1;
    metric(&m, "fieldpilot_tick_helper_vehicle_steps_total ")
}

/// Reads `/api/v1/events` until told to stop; returns the longest gap between events, s.
fn sse_gaps(addr: String, stop: std::sync::Arc<std::sync::atomic::AtomicBool>) -> f64 {
    let mut s = TcpStream::connect(&addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    write!(
        s,
        "GET /api/v1/events HTTP/1.1\r\nHost: {addr}\r\nAccept: text/event-stream\r\n\r\n"
    )
    .unwrap();
    let mut r = BufReader::new(s);
    let (mut last, mut worst) = (None::<Instant>, 0.0f64);
    let mut line = String::new();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        line.clear();
        match r.read_line(&mut line) {
            Ok(0) | Err(_) => break,
            Ok(_) => {}
        }
        if line.starts_with("data:") {
            let now = Instant::now();
            if let Some(t) = last.replace(now) {
                worst = worst.max((now - t).as_secs_f64());
            }
        }
    }
    let _ = r.get_mut().read(&mut [0u8; 1]);
    worst
}

/// Makes every thread of the mock process `SCHED_BATCH` (`chrt -b -a -p 0`): its wake-ups then
/// never preempt the daemon's running threads (the kernel's fair scheduler lets no batch thread
/// preempt on wake-up), though it keeps its fair share of the cores. In a lab the vehicles
/// compute on their own hardware; here 500 of them share the daemon's two cores, and without
/// this the mock's threads preempted the daemon's loop ~3000 times a second (its
/// `nonvoluntary_ctxt_switches`), ~440 with it. True if it took.
fn below_the_daemon(pid: u32) -> bool {
    std::process::Command::new("chrt")
        .args(["-b", "-a", "-p", "0", &pid.to_string()])
        .stdout(std::process::Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// Whether loopback is this process's network namespace's only interface (`/proc/net/dev`,
/// which, unlike `/sys/class/net`, follows the namespace without a remount).
fn only_loopback() -> bool {
    std::fs::read_to_string("/proc/net/dev").is_ok_and(|t| {
        t.lines()
            .skip(2)
            .filter_map(|l| l.split(':').next())
            .all(|name| name.trim() == "lo")
    })
}

fn run(n: usize, window_s: f64) {
    let dir = std::env::temp_dir().join(format!("fieldpilot-swarm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // FIELDPILOT_BENCH_SHARED_PORT: one ground-station port for all (a free one, chosen first:
    // the mock vehicles report to it before the daemon is up, as drones do).
    let shared = std::env::var("FIELDPILOT_BENCH_SHARED_PORT").is_ok_and(|v| v == "1");
    if shared && n > 255 {
        println!("{n:>4} | skipped: one port holds one MAVLink network, 255 vehicles at most");
        return;
    }
    let port = shared.then(|| {
        std::net::UdpSocket::bind("127.0.0.1:0")
            .and_then(|s| s.local_addr())
            .expect("a free port")
    });
    // FIELDPILOT_BENCH_MOCAP_HZ: the rig's rate (default the mock's 120 Hz).
    let mocap_hz = std::env::var("FIELDPILOT_BENCH_MOCAP_HZ").ok();
    let mut external = vec!["--position-source", "external"];
    if let Some(hz) = &mocap_hz {
        external.extend(["--rate", hz.as_str()]);
    }
    let lab = match port {
        Some(p) => common::MockLab::start_reporting_to(&p.to_string(), n, &external),
        None => common::MockLab::start(n, &external),
    };
    let mock_pid = lab.process.0.id();
    let mock_batch = std::env::var("FIELDPILOT_BENCH_MOCK_BATCH").map_or(true, |v| v != "0")
        && below_the_daemon(mock_pid);
    // FIELDPILOT_BENCH_REALTIME=N: the loop thread SCHED_FIFO at N (`realtime_priority`).
    let realtime = common::config_line_from_env("FIELDPILOT_BENCH_REALTIME", "realtime_priority");
    // FIELDPILOT_BENCH_STEP_THREADS=N: a step on up to N threads (`step_threads`).
    let threads = common::config_line_from_env("FIELDPILOT_BENCH_STEP_THREADS", "step_threads");
    // FIELDPILOT_BENCH_RATE_HZ: the loop's `rate_hz` (default 100; `default`: the daemon's own,
    // a step on every frame up to 250 Hz).
    let rate = match std::env::var("FIELDPILOT_BENCH_RATE_HZ").as_deref() {
        Ok("default") => String::new(),
        Ok(hz) => format!("rate_hz = {hz}\n"),
        Err(_) => "rate_hz = 100.0\n".to_string(),
    };
    let mut cfg = format!(
        "{rate}{realtime}{threads}[mocap.source]\nkind = \"natnet\"\nserver = \"{}\"\nbind = \"127.0.0.1:0\"\nup_axis = \"y\"\n",
        lab.natnet
    );
    for i in 1..=n {
        cfg.push_str(&format!(
            "[[mocap.world.bodies]]\nname = \"drone{i}\"\nrole = \"vehicle\"\n"
        ));
    }
    // FIELDPILOT_BENCH_TELEMETRY_HZ: every vehicle's `telemetry_hz` (default: their own rates).
    let telemetry = std::env::var("FIELDPILOT_BENCH_TELEMETRY_HZ")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(String::new(), |hz| format!("telemetry_hz = {hz:?}\n"));
    let addresses: Vec<String> = match port {
        Some(p) => vec![format!("udpin:{p}"); n],
        None => lab.links.iter().map(|a| format!("udpout:{a}")).collect(),
    };
    for (i, a) in addresses.iter().enumerate() {
        cfg.push_str(&format!(
            "[[vehicles]]\nname = \"drone{}\"\n[vehicles.link]\naddress = \"{a}\"\ntarget_system = {}\n{telemetry}",
            i + 1,
            1 + i % 255
        ));
    }
    cfg.push_str(common::record_table_from_env());
    if std::env::var("FIELDPILOT_BENCH_ROS2").is_ok_and(|v| v == "1") {
        assert!(
            only_loopback(),
            "FIELDPILOT_BENCH_ROS2=1 outside a private network namespace: DDS discovery would \
             multicast on this machine's interfaces (run it under `unshare -rn`)"
        );
        cfg.push_str("\n[ros2]\nenabled = true\n");
    }
    let path = dir.join(format!("swarm-{n}.toml"));
    std::fs::write(&path, cfg).unwrap();
    // The daemon logs warnings only (to stderr), unless FIELDPILOT_LOG says otherwise.
    let log = std::env::var("FIELDPILOT_LOG").unwrap_or_else(|_| "warn".into());
    let daemon = common::Daemon::start_with_env(
        &["--config", path.to_str().unwrap()],
        None,
        &[("FIELDPILOT_LOG", log.as_str())],
    );
    let pid = daemon.process.0.id();
    let addr = daemon.addr.clone();
    wait(
        "every vehicle linked, landed, its pose forwarded",
        180,
        || {
            let v = vehicles(&addr);
            v.len() == n
                && v.iter().all(|v| {
                    v["mode"] == "landed"
                        && v["mocap"]["forwarded_s"].as_f64().is_some_and(|t| t > 1.2)
                })
        },
    );
    // Take-offs from 8 client threads (each request is answered once the vehicle took it).
    let next = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|s| {
        for _ in 0..8 {
            s.spawn(|| loop {
                let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if i >= n {
                    return;
                }
                let (code, body) = common::http_text(
                    &addr,
                    "POST",
                    &format!("/api/v1/vehicles/drone{}/takeoff", i + 1),
                    Some(r#"{"altitude_m": 1.0}"#),
                );
                assert_eq!(code, 200, "drone{}: {body}", i + 1);
            });
        }
    });
    wait("every vehicle hovering", 180, || {
        vehicles(&addr).iter().all(|v| v["mode"] == "hovering")
    });
    // Let the step-work window (the last 2000 steps) fill with hovering steps only.
    std::thread::sleep(Duration::from_secs(3));
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    // FIELDPILOT_BENCH_SSE_CLIENTS: as many pages open at once (default 1).
    let pages = std::env::var("FIELDPILOT_BENCH_SSE_CLIENTS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .unwrap_or(1)
        .max(1);
    let sse: Vec<_> = (0..pages)
        .map(|_| {
            let (a, s) = (addr.clone(), stop.clone());
            std::thread::spawn(move || sse_gaps(a, s))
        })
        .collect();
    let before = counts(&addr);
    let helped0 = helper_steps(&addr);
    let (c0, m0, t0) = (common::cpu_s(pid), common::cpu_s(mock_pid), Instant::now());
    let api0 = common::threads_cpu_s(pid, "fieldpilot-api");
    let ticks0 = machine_ticks();
    let mut api = Vec::new();
    while t0.elapsed().as_secs_f64() < window_s {
        // The request's latency as a client sees it (curl's time_total): request sent → the
        // whole response read; the bench's own parse of the 370 kB body comes after.
        let t = Instant::now();
        let (code, body) = common::http_text(&addr, "GET", "/api/v1/vehicles", None);
        api.push(t.elapsed().as_secs_f64());
        assert_eq!(code, 200);
        let v: Value = serde_json::from_str(&body).unwrap_or(Value::Null);
        assert_eq!(v.as_array().map_or(0, Vec::len), n);
        std::thread::sleep(Duration::from_millis(50));
    }
    let wall = t0.elapsed().as_secs_f64();
    let ticks1 = machine_ticks();
    let steal = 100.0 * (ticks1.1 - ticks0.1) / (ticks1.0 - ticks0.0).max(1.0);
    let api_cpu = 100.0 * (common::threads_cpu_s(pid, "fieldpilot-api") - api0) / wall;
    let (cpu, mock_cpu) = (
        100.0 * (common::cpu_s(pid) - c0) / wall,
        100.0 * (common::cpu_s(mock_pid) - m0) / wall,
    );
    let end = vehicles(&addr);
    let after = counts_of(&end);
    // A vehicle that left hovering in the window (a failsafe, a lost link) has no steps to
    // count: name them, with what the daemon says about them.
    let strays: Vec<String> = end
        .iter()
        .filter(|v| v["mode"] != "hovering")
        .map(|v| format!("{} {} (failsafe {})", v["name"], v["mode"], v["failsafe"]))
        .collect();
    let (rss, mock_rss) = (common::rss_mb(pid), common::rss_mb(mock_pid));
    let m = common::http_text(&addr, "GET", "/api/v1/metrics", None).1;
    // The share of the window's vehicle steps the loop thread's helpers ran (step_threads > 1).
    let helped = {
        let steps: f64 = before.iter().zip(&after).map(|(b, a)| a.2 - b.2).sum();
        let d = metric(&m, "fieldpilot_tick_helper_vehicle_steps_total ") - helped0;
        (d > 0.0).then(|| {
            format!(
                ", {:.0} % of them on the helper threads",
                100.0 * d / steps.max(1.0)
            )
        })
    };
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let sse_gap = sse
        .into_iter()
        .map(|t| t.join().unwrap_or(f64::NAN))
        .fold(0.0, f64::max);
    let q = |name: &str| {
        ["0.5", "0.99", "1"].map(|p| 1e3 * metric(&m, &format!("{name}{{quantile=\"{p}\"}} ")))
    };
    let busy = q("fieldpilot_tick_busy_seconds");
    let step_cpu = q("fieldpilot_tick_cpu_seconds");
    let jitter = q("fieldpilot_tick_jitter_seconds");
    let read_wait = q("fieldpilot_mocap_read_wait_seconds");
    let lat = ["0.5", "0.99", "1"].map(|p| {
        1e3 * metric(
            &m,
            &format!(
                "fieldpilot_mocap_to_setpoint_seconds{{vehicle=\"drone1\",quantile=\"{p}\"}} "
            ),
        )
    });
    // Every vehicle's mocap → setpoint p99: the worst (the last vehicles a step reaches wait for
    // every one before them).
    let worst_lat = m
        .lines()
        .filter(|l| {
            l.starts_with("fieldpilot_mocap_to_setpoint_seconds{")
                && l.contains("quantile=\"0.99\"")
        })
        .filter_map(|l| {
            let name = l.split("vehicle=\"").nth(1)?.split('"').next()?.to_string();
            let v: f64 = l.rsplit(' ').next()?.parse().ok()?;
            Some((v * 1e3, name))
        })
        .fold((f64::NAN, String::new()), |a, b| {
            if a.0.is_nan() || b.0 > a.0 {
                b
            } else {
                a
            }
        });
    let mut worst = (f64::INFINITY, String::new(), 0.0, 0.0);
    for ((name, s0, k0), (_, s1, k1)) in before.iter().zip(&after) {
        let (ds, dk) = (s1 - s0, k1 - k0);
        let r = if dk > 0.0 { ds / dk } else { 0.0 };
        if r < worst.0 {
            worst = (r, name.clone(), ds, dk);
        }
    }
    // The control steps a vehicle got per second (the median vehicle): 100 when the loop keeps
    // up; less when a step takes longer than the period.
    let rate = {
        let mut r: Vec<f64> = before
            .iter()
            .zip(&after)
            .map(|((_, _, k0), (_, _, k1))| (k1 - k0) / wall)
            .collect();
        r.sort_by(f64::total_cmp);
        r.get(r.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let requests = api.len();
    let api = quantiles(api).map(|x| x * 1e3);
    println!(
        "{n:>4} | step work {:.3}/{:.3}/{:.3} ms (its CPU time {:.3}/{:.3}/{:.3}) | jitter {:.3}/{:.3}/{:.3} ms | drone1 mocap→setpoint {:.3}/{:.3}/{:.3} ms (the frames' wait to be read {:.3}/{:.3}/{:.3}); the worst vehicle's p99 {:.3} ms ({})",
        busy[0], busy[1], busy[2], step_cpu[0], step_cpu[1], step_cpu[2], jitter[0], jitter[1], jitter[2], lat[0], lat[1], lat[2], read_wait[0], read_wait[1], read_wait[2], worst_lat.0, worst_lat.1
    );
    println!(
        "     | daemon CPU {cpu:.1} % RSS {rss:.1} MB ({:.0} kB/vehicle incl. the base){} | mock CPU {mock_cpu:.1} % RSS {mock_rss:.1} MB{} | stolen {steal:.1} % of the machine",
        rss * 1024.0 / n as f64,
        match metric(&m, "fieldpilot_loop_realtime_priority ") {
            p if p > 0.0 => format!(", loop SCHED_FIFO {p}"),
            _ => String::new(),
        },
        if mock_batch { " (SCHED_BATCH)" } else { "" }
    );
    println!(
        "     | control steps {rate:.1}/s a vehicle (median){} | worst setpoints/steps {:.4} ({}: {} of {}) | GET /vehicles {:.1}/{:.1}/{:.1} ms ({} requests; the API thread {api_cpu:.1} % CPU) | longest SSE gap {:.0} ms ({pages} stream{})",
        helped.unwrap_or_default(),
        worst.0,
        worst.1,
        worst.2,
        worst.3,
        api[0],
        api[1],
        api[2],
        requests,
        sse_gap * 1e3,
        if pages == 1 { "" } else { "s" }
    );
    let (_, h) = common::http(&addr, "GET", "/health", None);
    let r = &h["recording"];
    println!(
        "     | {}: {} messages, {:.1} MB, {} dropped",
        common::record_label(),
        r["messages"],
        r["bytes"].as_f64().unwrap_or(0.0) / 1e6,
        r["dropped"]
    );
    if !strays.is_empty() {
        println!(
            "     | not hovering at the end: {} of {n}: {}",
            strays.len(),
            strays
                .iter()
                .take(5)
                .cloned()
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
}

/// Set in the environment of this binary run as the sending floor: `ADDRESSES,THREADS,PRIORITY,WINDOW_S`
/// (`ADDRESSES`: a file of the mock vehicles' addresses, one a line; `PRIORITY` 0: normal).
const FLOOR_ENV: &str = "FIELDPILOT_BENCH_SWARM_FLOOR";

/// The sending floor for N vehicles: what a 100 Hz step of the fleet costs on this machine before
/// any control — every 10 ms, one SET_POSITION_TARGET_LOCAL_NED (MAVLink 2, the `mavlink`
/// crate) to each mock vehicle from its own socket, unconnected (as the daemon's `udpout`),
/// the vehicles claimed 8 at a time by `THREADS` threads woken on a barrier (as the daemon's
/// step helpers), `SCHED_FIFO` at `PRIORITY` when asked; one more thread (normal priority)
/// drains the vehicles' telemetry with `epoll`, so their sockets never fill. No mocap, no
/// control, no checks, no flight state: a lower bound. After 3 s it times `WINDOW_S` seconds
/// of rounds (wake → every vehicle's datagram written) and prints them; then it exits.
fn floor(spec: &str) -> ! {
    let f: Vec<&str> = spec.split(',').collect();
    let [path, threads, priority, window] = f[..] else {
        panic!("{FLOOR_ENV}: ADDRESSES,THREADS,PRIORITY,WINDOW_S");
    };
    let dests: Vec<std::net::SocketAddr> = std::fs::read_to_string(path)
        .expect("the addresses")
        .lines()
        .map(|l| l.parse().expect("an address"))
        .collect();
    let (threads, priority): (usize, u8) = (threads.parse().unwrap(), priority.parse().unwrap());
    let window_s: f64 = window.parse().unwrap();
    // FIELDPILOT_BENCH_FLOOR_CONNECTED=1: each socket `connect`ed to its vehicle (the route
    // looked up once, not every write; the daemon does not, to count foreign datagrams).
    let connected = std::env::var("FIELDPILOT_BENCH_FLOOR_CONNECTED").is_ok_and(|v| v == "1");
    let socks: Vec<std::net::UdpSocket> = dests
        .iter()
        .map(|d| {
            let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
            s.set_nonblocking(true).unwrap();
            if connected {
                s.connect(d).unwrap();
            }
            s
        })
        .collect();
    let stop = std::sync::atomic::AtomicBool::new(false);
    let received = std::sync::atomic::AtomicU64::new(0);
    let seqs: Vec<std::sync::Mutex<u8>> = dests.iter().map(|_| std::sync::Mutex::new(0)).collect();
    let next = std::sync::atomic::AtomicUsize::new(0);
    let (start, end) = (
        std::sync::Barrier::new(threads),
        std::sync::Barrier::new(threads),
    );
    // FIELDPILOT_BENCH_FLOOR_BATCHED=1: each claim's eight datagrams leave in one `sendmmsg`
    // from one shared socket (what a daemon with one socket for every vehicle could do).
    let batched = std::env::var("FIELDPILOT_BENCH_FLOOR_BATCHED").is_ok_and(|v| v == "1");
    let send_claims = || loop {
        let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed) * 8;
        if i >= dests.len() {
            return;
        }
        let claim = i..(i + 8).min(dests.len());
        let mut frames: Vec<Vec<u8>> = Vec::with_capacity(8);
        for j in claim.clone() {
            let mut frame = Vec::with_capacity(64);
            let mut seq = seqs[j].lock().unwrap();
            let _ = floor_setpoint(&mut frame, *seq, 1 + (j % 255) as u8);
            *seq = seq.wrapping_add(1);
            if batched {
                frames.push(frame);
                continue;
            }
            let _ = if connected {
                socks[j].send(&frame)
            } else {
                socks[j].send_to(&frame, dests[j])
            };
        }
        if batched {
            send_batch(&socks[0], &frames, &dests[claim]);
        }
    };
    let out = std::thread::scope(|s| {
        s.spawn(|| drain(&socks, &stop, &received));
        s.spawn(|| {
            if priority > 0 {
                fieldpilot::timing::set_realtime(priority).expect("SCHED_FIFO for the floor");
            }
            for _ in 1..threads {
                s.spawn(|| loop {
                    start.wait();
                    if stop.load(std::sync::atomic::Ordering::Relaxed) {
                        return;
                    }
                    send_claims();
                    end.wait();
                });
            }
            println!("ready");
            let t0 = Instant::now();
            let (mut wall, mut cpu) = (Vec::new(), Vec::new());
            let mut due = t0;
            while t0.elapsed().as_secs_f64() < 3.0 + window_s {
                due += Duration::from_millis(10);
                std::thread::sleep(due.saturating_duration_since(Instant::now()));
                let (woke, c0) = (Instant::now(), fieldpilot::timing::thread_cpu_s());
                next.store(0, std::sync::atomic::Ordering::Relaxed);
                start.wait();
                send_claims();
                end.wait();
                if t0.elapsed().as_secs_f64() > 3.0 {
                    wall.push(woke.elapsed().as_secs_f64());
                    let c1 = fieldpilot::timing::thread_cpu_s();
                    cpu.push(c1.zip(c0).map_or(f64::NAN, |(b, a)| b - a));
                }
            }
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            start.wait();
            (wall, cpu)
        })
        .join()
        .unwrap()
    });
    let (w, c) = (quantiles(out.0), quantiles(out.1));
    println!(
        "rounds {:.3} {:.3} {:.3} cpu {:.3} {:.3} {:.3} received {}",
        w[0] * 1e3,
        w[1] * 1e3,
        w[2] * 1e3,
        c[0] * 1e3,
        c[1] * 1e3,
        c[2] * 1e3,
        received.load(std::sync::atomic::Ordering::Relaxed)
    );
    std::process::exit(0)
}

/// One hover setpoint (zero velocity) to `system`, MAVLink 2.
fn floor_setpoint(frame: &mut Vec<u8>, sequence: u8, system: u8) -> bool {
    use mavlink::dialects::common::{
        MavFrame, MavMessage, PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA,
    };
    let msg = MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        target_system: system,
        target_component: 1,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        type_mask: PositionTargetTypemask::from_bits_truncate(0x05C7),
        ..Default::default()
    });
    let header = mavlink::MavHeader {
        system_id: 255,
        component_id: 190,
        sequence,
    };
    mavlink::write_versioned_msg(frame, mavlink::MavlinkVersion::V2, header, &msg).is_ok()
}

/// One `sendmmsg` of `frames[k]` to `dests[k]` (IPv4) from `sock`.
fn send_batch(sock: &std::net::UdpSocket, frames: &[Vec<u8>], dests: &[std::net::SocketAddr]) {
    use std::os::fd::AsRawFd;
    let addrs: Vec<libc::sockaddr_in> = dests
        .iter()
        .map(|d| {
            let std::net::SocketAddr::V4(v4) = d else {
                panic!("IPv4 vehicles only");
            };
            libc::sockaddr_in {
                sin_family: libc::AF_INET as libc::sa_family_t,
                sin_port: v4.port().to_be(),
                sin_addr: libc::in_addr {
                    s_addr: u32::from(*v4.ip()).to_be(),
                },
                sin_zero: [0; 8],
            }
        })
        .collect();
    let mut iovs: Vec<libc::iovec> = frames
        .iter()
        .map(|f| libc::iovec {
            iov_base: f.as_ptr() as *mut libc::c_void,
            iov_len: f.len(),
        })
        .collect();
    let mut msgs: Vec<libc::mmsghdr> = (0..frames.len())
        .map(|k| {
            // SAFETY: an all-zero msghdr is valid (no name, no control data); the fields set
            // below point into `addrs` and `iovs`, which outlive the call.
            let mut h: libc::msghdr = unsafe { std::mem::zeroed() };
            h.msg_name = std::ptr::addr_of!(addrs[k]) as *mut libc::c_void;
            h.msg_namelen = std::mem::size_of::<libc::sockaddr_in>() as libc::socklen_t;
            h.msg_iov = std::ptr::addr_of_mut!(iovs[k]);
            h.msg_iovlen = 1;
            libc::mmsghdr {
                msg_hdr: h,
                msg_len: 0,
            }
        })
        .collect();
    // SAFETY: `msgs` holds `msgs.len()` valid headers whose buffers and addresses live until the
    // call returns; the socket is open.
    let _ = unsafe {
        libc::sendmmsg(
            sock.as_raw_fd(),
            msgs.as_mut_ptr(),
            msgs.len() as libc::c_uint,
            0,
        )
    };
}

/// Reads every datagram that arrives on `socks` until `stop`, counting them.
fn drain(
    socks: &[std::net::UdpSocket],
    stop: &std::sync::atomic::AtomicBool,
    received: &std::sync::atomic::AtomicU64,
) {
    use std::os::fd::AsRawFd;
    // SAFETY: a plain syscall with no pointer arguments.
    let ep = unsafe { libc::epoll_create1(0) };
    assert!(ep >= 0, "epoll_create1");
    for (i, s) in socks.iter().enumerate() {
        let mut ev = libc::epoll_event {
            events: libc::EPOLLIN as u32,
            u64: i as u64,
        };
        // SAFETY: `ep` and the socket's descriptor are open for the whole call; `ev` is a
        // valid event the call only reads.
        let rc = unsafe { libc::epoll_ctl(ep, libc::EPOLL_CTL_ADD, s.as_raw_fd(), &mut ev) };
        assert_eq!(rc, 0, "epoll_ctl");
    }
    let mut events = vec![libc::epoll_event { events: 0, u64: 0 }; 64];
    let mut buf = [0u8; 2048];
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        // SAFETY: `events` is valid and writable for the 64 entries the call may write.
        let n = unsafe { libc::epoll_wait(ep, events.as_mut_ptr(), 64, 100) };
        for e in events.iter().take(n.max(0) as usize) {
            while socks[e.u64 as usize].recv(&mut buf).is_ok() {
                received.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        }
    }
    // SAFETY: `ep` is this function's own descriptor, closed once.
    unsafe { libc::close(ep) };
}

/// The sending floor beside the daemon's step (`cargo bench --bench swarm -- floor N`): the
/// same mock process, [`floor`] as its own process in the daemon's place.
fn floor_run(n: usize, window_s: f64) {
    let dir = std::env::temp_dir().join(format!("fieldpilot-swarm-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let lab = common::MockLab::start(n, &["--position-source", "external"]);
    let mock_pid = lab.process.0.id();
    let mock_batch = std::env::var("FIELDPILOT_BENCH_MOCK_BATCH").map_or(true, |v| v != "0")
        && below_the_daemon(mock_pid);
    let path = dir.join(format!("floor-{n}.txt"));
    std::fs::write(&path, lab.links.join("\n")).unwrap();
    let env = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_string());
    let (threads, priority) = (
        env("FIELDPILOT_BENCH_STEP_THREADS", "1"),
        env("FIELDPILOT_BENCH_REALTIME", "0"),
    );
    let mut child = common::Killed(
        std::process::Command::new(std::env::current_exe().expect("the bench's own path"))
            .env(
                FLOOR_ENV,
                format!("{},{threads},{priority},{window_s}", path.display()),
            )
            .stdout(std::process::Stdio::piped())
            .spawn()
            .expect("start the floor"),
    );
    let pid = child.0.id();
    let mut lines = BufReader::new(child.0.stdout.take().unwrap()).lines();
    assert_eq!(lines.next().and_then(Result::ok).as_deref(), Some("ready"));
    std::thread::sleep(Duration::from_secs(3));
    let (c0, m0, t0) = (common::cpu_s(pid), common::cpu_s(mock_pid), Instant::now());
    let ticks0 = machine_ticks();
    let result = lines.next().and_then(Result::ok).unwrap_or_default();
    let wall = t0.elapsed().as_secs_f64();
    let ticks1 = machine_ticks();
    let steal = 100.0 * (ticks1.1 - ticks0.1) / (ticks1.0 - ticks0.0).max(1.0);
    let (cpu, mock_cpu) = (
        100.0 * (common::cpu_s(pid) - c0) / wall,
        100.0 * (common::cpu_s(mock_pid) - m0) / wall,
    );
    let v: Vec<f64> = result
        .split_whitespace()
        .filter_map(|x| x.parse().ok())
        .collect();
    let [w50, w99, wmax, c50, c99, cmax, rx] = v[..] else {
        panic!("the floor printed {result:?}");
    };
    println!(
        "{n:>4} | floor: sends alone {w50:.3}/{w99:.3}/{wmax:.3} ms a round (its CPU time {c50:.3}/{c99:.3}/{cmax:.3}) on {threads} thread(s){}{}",
        if priority == "0" { String::new() } else { format!(", SCHED_FIFO {priority}") },
        if std::env::var("FIELDPILOT_BENCH_FLOOR_CONNECTED").is_ok_and(|v| v == "1") {
            ", sockets connected"
        } else if std::env::var("FIELDPILOT_BENCH_FLOOR_BATCHED").is_ok_and(|v| v == "1") {
            ", sendmmsg of 8 from one socket"
        } else {
            ""
        }
    );
    println!(
        "     | floor CPU {cpu:.1} % | mock CPU {mock_cpu:.1} %{} | telemetry drained {:.0} datagrams/s | stolen {steal:.1} % of the machine",
        if mock_batch { " (SCHED_BATCH)" } else { "" },
        rx / (3.0 + window_s)
    );
}

fn main() {
    if let Ok(spec) = std::env::var(FLOOR_ENV) {
        floor(&spec);
    }
    let floor_only = std::env::args().skip(1).any(|a| a == "floor");
    let ns: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let ns = if ns.is_empty() {
        vec![100, 250, 500]
    } else {
        ns
    };
    let window_s: f64 = std::env::var("FIELDPILOT_BENCH_WINDOW_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20.0);
    let ports = if std::env::var("FIELDPILOT_BENCH_SHARED_PORT").is_ok_and(|v| v == "1") {
        "all on one ground-station port"
    } else {
        "a port each"
    };
    if floor_only {
        println!("swarm bench, the sending floor: a setpoint to each of `fieldpilot mock --vehicles N` every 10 ms and nothing else, {window_s} s window, a socket each");
    } else {
        println!("swarm bench: real binary at 100 Hz vs `fieldpilot mock --vehicles N` (120 Hz NatNet), every vehicle hovering, {window_s} s window, vehicles on {ports}");
    }
    println!("step work / jitter / latency: p50/p99/max");
    for n in ns {
        if floor_only {
            floor_run(n, window_s);
        } else {
            run(n, window_s);
        }
    }
}
