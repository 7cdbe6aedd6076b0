//! Reaction latency measured from outside the daemon, as a lab would: a step in the drone's mocap
//! pose → the first velocity setpoint that reflects it, on the wire.
//!
//! Processes: the daemon (`fieldpilot run`), a PX4-flavour mock vehicle (`fieldpilot mock`), and
//! this bench, whose threads are the mocap emitter (fieldpilot-json datagrams of the drone at the
//! mocap rate, the pose stepping ±2 cm north of the hover point every 200 ms) and the
//! vehicle-side tap (a UDP relay between the daemon and the mock vehicle that stamps every
//! SET_POSITION_TARGET_LOCAL_NED as it arrives). Both stamp the same clock (CLOCK_MONOTONIC,
//! `Instant`), neither is the daemon. A step's reaction = the tap's stamp of the first setpoint
//! whose north velocity has the new sign − the emitter's stamp of the first datagram with the
//! new pose. The daemon's CPU (of one core) and RSS come from `/proc` over the measured steps
//! (and by thread: each thread's CPU, wake-ups a second and CPU per wake-up, the baselines' too);
//! beside them, the daemon's own figure for the same path (`fieldpilot_mocap_to_setpoint_seconds`
//! from `/metrics`: the kernel's arrival of the first datagram a setpoint reflects → the
//! setpoint's write, without the two loopback hops).
//!
//! The same harness runs a minimal event-driven bridge (`benches/bridge.py`: pymavlink, one
//! setpoint per mocap datagram, as a lab's Python glue does) for the ratio, when a Python with
//! pymavlink is found (`FIELDPILOT_GCS_PYTHON`, else `python3`), and the floor: the same loop
//! in Rust (this bench binary again, as its own process: a blocking socket, `serde_json`, the
//! `mavlink` crate, [`relay`]) — what any program that reads a datagram and writes one takes on
//! this machine, the two loopback hops and their wake-ups.
//!
//! `cargo bench --bench reaction [-- FILTER]` (FILTER: `RATExMOCAP`, e.g. `100x240`, `bridge`
//! or `relay`); `FIELDPILOT_BENCH_STEPS` (default 100) steps per run; `FIELDPILOT_BENCH_REALTIME=N`
//! runs the daemon's loop thread `SCHED_FIFO` at N (`realtime_priority`; needs the privilege);
//! `FIELDPILOT_BENCH_TELEMETRY_HZ=N` asks the vehicle for its telemetry at N Hz (`telemetry_hz`);
//! `FIELDPILOT_BENCH_RECORD=0` turns the session recording off (`[record] enabled = false`).

use fieldpilot::link::udp::Udp;
use mavlink::dialects::common::MavMessage;
use std::net::{SocketAddr, UdpSocket};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[path = "../tests/common/mod.rs"]
mod common;

/// `FIELDPILOT_BENCH_REALTIME=N`: the daemon's `realtime_priority = N` (its loop thread
/// `SCHED_FIFO`), as a config line; none by default.
fn realtime() -> String {
    common::config_line_from_env("FIELDPILOT_BENCH_REALTIME", "realtime_priority")
}

/// `FIELDPILOT_BENCH_TELEMETRY_HZ=N`: the vehicle's `telemetry_hz = N` (the daemon asks the mock
/// vehicle for its position and attitude at N Hz instead of its own 30 and 50 Hz: the bridge
/// reads none of it), as a config line; none by default.
fn telemetry() -> String {
    std::env::var("FIELDPILOT_BENCH_TELEMETRY_HZ")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
        .map_or(String::new(), |hz| format!("telemetry_hz = {hz:?}\n"))
}

/// The pose steps between ±this, m (small enough for the world's jump filter at 240 Hz:
/// 4 cm in 4.2 ms is under its 10 m/s).
const STEP_M: f64 = 0.02;

/// The vehicle-side tap: relays between whoever sends setpoints (the daemon or the bridge) and
/// the mock vehicle, stamping each setpoint's north velocity on arrival.
struct Tap {
    addr: SocketAddr,
    stamps: Arc<Mutex<Vec<(Instant, f32)>>>,
}

impl Tap {
    fn start(vehicle: SocketAddr) -> Tap {
        let gcs_side = UdpSocket::bind("127.0.0.1:0").unwrap();
        let to_vehicle = UdpSocket::bind("127.0.0.1:0").unwrap();
        to_vehicle.connect(vehicle).unwrap();
        let addr = gcs_side.local_addr().unwrap();
        let stamps: Arc<Mutex<Vec<(Instant, f32)>>> = Arc::default();
        let gcs: Arc<Mutex<Option<SocketAddr>>> = Arc::default();
        {
            let (g, v, stamps, gcs) = (
                gcs_side.try_clone().unwrap(),
                to_vehicle.try_clone().unwrap(),
                stamps.clone(),
                gcs.clone(),
            );
            std::thread::spawn(move || {
                let mut buf = [0u8; 2048];
                let mut parser: Option<Udp> = None;
                while let Ok((n, from)) = g.recv_from(&mut buf) {
                    let t = Instant::now();
                    if parser.is_none() {
                        parser = Udp::open(&format!("udpout:{from}"), None).and_then(Result::ok);
                        *gcs.lock().unwrap() = Some(from);
                    }
                    if let Some(p) = &parser {
                        for (_, m) in p.parse(&buf[..n], from).messages {
                            if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) = m {
                                stamps.lock().unwrap().push((t, s.vx));
                            }
                        }
                    }
                    let _ = v.send(&buf[..n]);
                }
            });
        }
        std::thread::spawn(move || {
            let mut buf = [0u8; 2048];
            while let Ok(n) = to_vehicle.recv(&mut buf) {
                if let Some(g) = *gcs.lock().unwrap() {
                    let _ = gcs_side.send_to(&buf[..n], g);
                }
            }
        });
        Tap { addr, stamps }
    }
}

/// Streams the drone's pose at `hz` to `to`; `steps` receives the stamp of every step's first
/// datagram. Steps start when `go` is set; after `n` steps `done` is set.
struct Emitter {
    steps: Arc<Mutex<Vec<(Instant, f64)>>>,
    /// The drone's down coordinate (f64 bits): on the floor until it "took off".
    z: Arc<std::sync::atomic::AtomicU64>,
    go: Arc<std::sync::atomic::AtomicBool>,
    done: Arc<std::sync::atomic::AtomicBool>,
}

impl Emitter {
    fn start(to: SocketAddr, hz: f64, n: usize) -> Emitter {
        use std::sync::atomic::{AtomicBool, Ordering};
        let e = Emitter {
            steps: Arc::default(),
            z: Arc::new(std::sync::atomic::AtomicU64::new(0f64.to_bits())),
            go: Arc::new(AtomicBool::new(false)),
            done: Arc::new(AtomicBool::new(false)),
        };
        let (steps, go, done, z) = (e.steps.clone(), e.go.clone(), e.done.clone(), e.z.clone());
        std::thread::spawn(move || {
            let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
            let period = Duration::from_secs_f64(1.0 / hz);
            let t0 = Instant::now();
            let mut next = t0;
            let (mut k, mut x, mut last_step) = (0u64, 0.0f64, t0);
            loop {
                next += period;
                if let Some(d) = next.checked_duration_since(Instant::now()) {
                    std::thread::sleep(d);
                }
                k += 1;
                let stepping = go.load(Ordering::Relaxed) && !done.load(Ordering::Relaxed);
                let mut stepped = false;
                if stepping && last_step.elapsed() >= Duration::from_millis(200) {
                    x = if x > 0.0 { -STEP_M } else { STEP_M };
                    stepped = true;
                    last_step = Instant::now();
                }
                let d = format!(
                    "{{\"t\": {:.6}, \"frame\": {k}, \"axes\": \"ned\", \"bodies\": [{{\"name\": \"drone1\", \"pos\": [{x}, 0.0, {}]}}]}}",
                    t0.elapsed().as_secs_f64(),
                    f64::from_bits(z.load(Ordering::Relaxed))
                );
                let t = Instant::now();
                let _ = sock.send_to(d.as_bytes(), to);
                if stepped {
                    let mut s = steps.lock().unwrap();
                    s.push((t, x));
                    if s.len() >= n {
                        done.store(true, Ordering::Relaxed);
                    }
                }
            }
        });
        e
    }
}

/// Reactions (s) of every step: the first setpoint after the step whose vx has the sign that
/// moves the drone back (x = +2 cm → vx < 0).
fn reactions(steps: &[(Instant, f64)], stamps: &[(Instant, f32)]) -> Vec<f64> {
    steps
        .iter()
        .filter_map(|(t, x)| {
            stamps
                .iter()
                .find(|(s, vx)| s >= t && (f64::from(*vx) * x) < 0.0)
                .map(|(s, _)| (*s - *t).as_secs_f64())
        })
        .collect()
}

fn percentiles(v: &mut [f64]) -> [f64; 3] {
    v.sort_by(f64::total_cmp);
    let at = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
    if v.is_empty() {
        return [f64::NAN; 3];
    }
    [at(0.5), at(0.99), at(1.0)]
}

struct Row {
    what: String,
    latency: [f64; 3],
    n: usize,
    cpu_pct: f64,
    rss_mb: f64,
    /// The daemon's own `fieldpilot_mocap_to_setpoint_seconds` p50 / p99 after the run (its
    /// last 2000 setpoints: the first datagram each reflects arrived → it was written), to set
    /// beside the outside figure (which adds the two loopback hops).
    own: Option<[f64; 2]>,
    /// The CPU % of one core by thread name over the measured steps, busiest first, and the
    /// wake-ups a second of those threads.
    threads: Vec<(String, f64, f64)>,
}

/// A PX4-flavour mock vehicle waiting on `udpin` (no rig: the bench is the mocap).
fn mock_vehicle() -> (common::Killed, SocketAddr) {
    use std::io::BufRead;
    let mut child = std::process::Command::new(common::BIN)
        .args(["mock", "--mavlink", "udpin:127.0.0.1:0", "--flavour", "px4"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("start the mock vehicle");
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let addr = lines
        .by_ref()
        .map_while(Result::ok)
        .find_map(|l| {
            l.split("MAVLink udpin ")
                .nth(1)
                .map(|a| a.trim().to_string())
        })
        .expect("the mock vehicle's address");
    std::thread::spawn(move || lines.for_each(drop));
    (common::Killed(child), addr.parse().unwrap())
}

fn free_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn wait(what: &str, secs: u64, f: impl FnMut() -> bool) {
    common::wait_until(what, secs, Duration::from_millis(50), f)
}

fn measure(what: String, emitter: &Emitter, tap: &Tap, pid: u32, n: usize) -> Row {
    use std::sync::atomic::Ordering;
    tap.stamps.lock().unwrap().clear();
    let (c0, t0) = (common::cpu_s(pid), Instant::now());
    let by0 = common::cpu_by_thread_name(pid);
    emitter.go.store(true, Ordering::Relaxed);
    wait("the steps", 10 + n as u64, || {
        emitter.done.load(Ordering::Relaxed)
    });
    std::thread::sleep(Duration::from_millis(100));
    let wall = t0.elapsed().as_secs_f64();
    let cpu_pct = 100.0 * (common::cpu_s(pid) - c0) / wall;
    let mut threads: Vec<(String, f64, f64)> = common::cpu_by_thread_name(pid)
        .into_iter()
        .map(|(name, (s, sleeps))| {
            let (s0, sleeps0) = by0.get(&name).copied().unwrap_or((0.0, 0));
            let pct = 100.0 * (s - s0) / wall;
            (name, pct, (sleeps - sleeps0.min(sleeps)) as f64 / wall)
        })
        .filter(|(_, pct, _)| *pct >= 0.005)
        .collect();
    threads.sort_by(|a, b| b.1.total_cmp(&a.1));
    let steps = emitter.steps.lock().unwrap().clone();
    let stamps = tap.stamps.lock().unwrap().clone();
    let mut r = reactions(&steps, &stamps);
    Row {
        what,
        n: r.len(),
        latency: percentiles(&mut r),
        cpu_pct,
        rss_mb: common::rss_mb(pid),
        own: None,
        threads,
    }
}

/// The daemon's own reaction figure for drone1 (p50, p99, s) from `/metrics`.
fn own_latency(d: &common::Daemon) -> Option<[f64; 2]> {
    let (_, text) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    let q = |p: &str| {
        let key =
            format!("fieldpilot_mocap_to_setpoint_seconds{{vehicle=\"drone1\",quantile=\"{p}\"}} ");
        text.lines()
            .find_map(|l| l.strip_prefix(key.as_str()))
            .and_then(|v| v.trim().parse::<f64>().ok())
    };
    Some([q("0.5")?, q("0.99")?])
}

/// The daemon at `rate` Hz with mocap at `mocap` Hz.
fn daemon_run(rate: u32, mocap: u32, n: usize) -> Row {
    let (_mock, vehicle) = mock_vehicle();
    let tap = Tap::start(vehicle);
    let json_port = free_port();
    let cfg = format!(
        "rate_hz = {rate}.0\n{}[mocap.source]\nkind = \"json\"\nbind = \"127.0.0.1:{json_port}\"\n[[mocap.world.bodies]]\nname = \"drone1\"\nrole = \"vehicle\"\n[[vehicles]]\nname = \"drone1\"\nflavour = \"px4\"\n[vehicles.link]\naddress = \"udpout:{}\"\ntarget_system = 1\n{}",
        realtime(),
        tap.addr,
        telemetry()
    ) + common::record_table_from_env();
    let path = common::temp_file(&format!("reaction-{rate}-{mocap}.toml"), &cfg);
    let d = common::Daemon::start_with_env(
        &["--config", path.to_str().unwrap()],
        None,
        &[("FIELDPILOT_LOG", "warn")],
    );
    let emitter = Emitter::start(
        SocketAddr::from(([127, 0, 0, 1], json_port)),
        f64::from(mocap),
        n,
    );
    let state = |k: &str| {
        let (_, v) = d.http("GET", "/vehicles/drone1", None);
        v[k].clone()
    };
    wait("landed with its pose forwarded", 30, || {
        state("mode") == "landed"
            && state("mocap")["forwarded_s"]
                .as_f64()
                .is_some_and(|t| t > 1.2)
    });
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/takeoff",
        Some(r#"{"altitude_m": 1.0}"#),
    );
    assert_eq!(code, 200, "{e}");
    // It climbs (the mock vehicle flies its own simulation; the bench is its mocap).
    emitter
        .z
        .store((-1.0f64).to_bits(), std::sync::atomic::Ordering::Relaxed);
    let t0 = Instant::now();
    while state("mode") != "hovering" {
        let (_, v) = d.http("GET", "/vehicles/drone1", None);
        assert!(t0.elapsed() < Duration::from_secs(30), "not hovering: {v}");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_secs(1));
    let mut row = measure(
        format!(
            "fieldpilot {rate} Hz / mocap {mocap} Hz, {}",
            common::record_label()
        ),
        &emitter,
        &tap,
        d.process.0.id(),
        n,
    );
    row.own = own_latency(&d);
    row
}

/// The pymavlink bridge with mocap at `mocap` Hz (it has no rate of its own).
fn bridge_run(py: &std::path::Path, mocap: u32, n: usize) -> Row {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/bridge.py");
    baseline_run(
        &format!("pymavlink bridge / mocap {mocap} Hz"),
        |listen, tap| {
            let mut c = std::process::Command::new(py);
            c.args([script, listen, tap]);
            c
        },
        mocap,
        n,
    )
}

/// The floor ([`relay`]) with mocap at `mocap` Hz.
fn relay_run(mocap: u32, n: usize) -> Row {
    baseline_run(
        &format!("Rust relay (floor) / mocap {mocap} Hz"),
        |listen, tap| {
            let exe = std::env::current_exe().expect("the bench's own path");
            let mut c = std::process::Command::new(exe);
            c.env(RELAY_ENV, format!("{listen},{tap}"));
            c
        },
        mocap,
        n,
    )
}

/// A baseline program (`command(LISTEN, VEHICLE)`; it prints a line once it listens) between
/// the emitter and the tap, measured as the daemon is.
fn baseline_run(
    what: &str,
    command: impl FnOnce(&str, &str) -> std::process::Command,
    mocap: u32,
    n: usize,
) -> Row {
    let (_mock, vehicle) = mock_vehicle();
    let tap = Tap::start(vehicle);
    let json_port = free_port();
    let child = command(&format!("127.0.0.1:{json_port}"), &tap.addr.to_string())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("start the baseline");
    let mut child = common::Killed(child);
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.0.stdout.take().unwrap()),
        &mut line,
    )
    .unwrap();
    let emitter = Emitter::start(
        SocketAddr::from(([127, 0, 0, 1], json_port)),
        f64::from(mocap),
        n,
    );
    std::thread::sleep(Duration::from_secs(2));
    measure(what.to_string(), &emitter, &tap, child.0.id(), n)
}

/// Set in the environment of this binary run as the floor: `LISTEN,VEHICLE`.
const RELAY_ENV: &str = "FIELDPILOT_BENCH_RELAY";

/// The floor: `benches/bridge.py`'s loop in Rust — a blocking receive of each fieldpilot-json
/// datagram, the same P controller on the first body, one SET_POSITION_TARGET_LOCAL_NED
/// (MAVLink 2, the bridge's type mask) written at once. Nothing else: no telemetry read, no
/// heartbeat, no checks. Runs until killed.
fn relay(spec: &str) -> ! {
    use mavlink::dialects::common::{
        MavFrame, PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA,
    };
    let (listen, vehicle) = spec.split_once(',').expect("LISTEN,VEHICLE");
    let sock = UdpSocket::bind(listen).expect("bind the relay");
    let out = UdpSocket::bind("127.0.0.1:0").expect("the relay's sending socket");
    out.connect(vehicle).expect("connect to the vehicle");
    println!("ready");
    let hover = [0.0, 0.0, -1.0];
    let (mut buf, mut frame) = (vec![0u8; 65536], Vec::with_capacity(64));
    let t0 = Instant::now();
    for sequence in (0..=255u8).cycle() {
        let Ok(n) = sock.recv(&mut buf) else { continue };
        let Ok(v) = serde_json::from_slice::<serde_json::Value>(&buf[..n]) else {
            continue;
        };
        let p = |i: usize| v["bodies"][0]["pos"][i].as_f64().unwrap_or(hover[i]);
        let vel = [hover[0] - p(0), hover[1] - p(1), hover[2] - p(2)];
        let msg = MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms: t0.elapsed().as_millis() as u32,
            target_system: 1,
            target_component: 1,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            type_mask: PositionTargetTypemask::from_bits_truncate(0x05C7),
            vx: vel[0] as f32,
            vy: vel[1] as f32,
            vz: vel[2] as f32,
            ..Default::default()
        });
        let header = mavlink::MavHeader {
            system_id: 255,
            component_id: 190,
            sequence,
        };
        frame.clear();
        if mavlink::write_versioned_msg(&mut frame, mavlink::MavlinkVersion::V2, header, &msg)
            .is_ok()
        {
            let _ = out.send(&frame);
        }
    }
    unreachable!("the sequence cycles forever")
}

fn main() {
    if let Ok(spec) = std::env::var(RELAY_ENV) {
        relay(&spec);
    }
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let n: usize = std::env::var("FIELDPILOT_BENCH_STEPS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100);
    println!("reaction bench: mocap pose step → setpoint datagram, measured outside the daemon, {n} steps per run");
    println!(
        "{:<36} | {:>28} | {:>5} | {:>6} {:>7} | {:>17}",
        "", "reaction p50/p99/max ms", "n", "CPU %", "RSS MB", "own p50/p99 ms"
    );
    let show = |r: Row| {
        let own = r.own.map_or("—".to_string(), |[p50, p99]| {
            format!("{:>8.3} {:>8.3}", p50 * 1e3, p99 * 1e3)
        });
        println!(
            "{:<36} | {:>8.3} {:>8.3} {:>9.3} | {:>5} | {:>6.2} {:>7.1} | {:>17}",
            r.what,
            r.latency[0] * 1e3,
            r.latency[1] * 1e3,
            r.latency[2] * 1e3,
            r.n,
            r.cpu_pct,
            r.rss_mb,
            own
        );
        if !r.threads.is_empty() {
            // A wake-up's CPU: what each time a thread is woken (a datagram, a timer) costs it.
            let by: Vec<String> = r
                .threads
                .iter()
                .map(|(name, pct, hz)| {
                    let per = if *hz > 0.0 { pct * 1e4 / hz } else { f64::NAN };
                    format!("{name} {pct:.2} ({hz:.0} wake-ups/s, {per:.0} µs each)")
                })
                .collect();
            println!("{:<36}   CPU % by thread: {}", "", by.join(", "));
        }
    };
    for (rate, mocap) in [
        (50, 100),
        (50, 120),
        (50, 240),
        (100, 100),
        (100, 120),
        (100, 240),
        (250, 100),
        (250, 120),
        (250, 240),
    ] {
        let key = format!("{rate}x{mocap}");
        if filter.as_deref().is_some_and(|f| !key.starts_with(f)) {
            continue;
        }
        show(daemon_run(rate, mocap, n));
    }
    if filter.as_deref().is_none_or(|f| f == "bridge") {
        match common::python_with(
            &["FIELDPILOT_GCS_PYTHON"],
            "pymavlink",
            "the pymavlink bridge baseline",
            "FIELDPILOT_BENCH_BRIDGE",
        ) {
            Some(py) => {
                for mocap in [100, 120, 240] {
                    show(bridge_run(&py, mocap, n));
                }
            }
            None => println!("(no pymavlink: the bridge baseline was not run)"),
        }
    }
    if filter.as_deref().is_none_or(|f| f == "relay") {
        for mocap in [100, 120, 240] {
            show(relay_run(mocap, n));
        }
    }
}
