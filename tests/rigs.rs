//! Qualisys QTM and VRPN, end to end: the daemon reads each rig (the mock's servers, and a real
//! `vrpn_server`) and flies the mock vehicle on it; programs this project did not write read the
//! mock's servers — qtm-rt (Qualisys' Python SDK) and VRPN's own `vrpn_print_devices`.
//!
//! Peers: qtm-rt in the Python named by `FIELDPILOT_PEER_PYTHON` (mandatory with
//! `FIELDPILOT_MOCAP_PEER_TESTS=1`); VRPN's `vrpn_server` and `vrpn_print_devices` in
//! `FIELDPILOT_VRPN_BIN` (built by `.ci/run` from ../shared/peers/vrpn; mandatory with
//! `FIELDPILOT_VRPN_TESTS=1`). Without them these tests say SKIPPED loudly.

mod common;

use common::{Daemon, Killed};
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// `fieldpilot mock ARGS`, returning the process and the addresses it printed for `labels`
/// ("QTM RT on", "VRPN on", "NatNet 4.1 on").
fn mock(args: &[&str], labels: &[&str]) -> (Killed, Vec<String>) {
    let mut child = Command::new(common::BIN)
        .arg("mock")
        .args(args)
        .stdout(Stdio::piped())
        .spawn()
        .expect("start the mock");
    let out = BufReader::new(child.stdout.take().unwrap());
    let process = Killed(child);
    let mut found: Vec<Option<String>> = vec![None; labels.len()];
    let mut lines = out.lines();
    for line in lines.by_ref() {
        let line = line.unwrap();
        for (i, l) in labels.iter().enumerate() {
            if let Some(rest) = line.split(&format!("{l} ")).nth(1) {
                found[i] = rest.split_whitespace().next().map(str::to_string);
            }
        }
        if found.iter().all(Option::is_some) {
            break;
        }
    }
    std::thread::spawn(move || lines.for_each(drop));
    (
        process,
        found
            .into_iter()
            .map(|f| f.expect("address printed"))
            .collect(),
    )
}

fn free_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A daemon reading `kind` from `server`, flying `drone1` on `udpin:127.0.0.1:link_port`.
fn daemon(
    name: &str,
    kind: &str,
    server: &str,
    extra_source: &str,
    bodies: &[(&str, &str)],
    link_port: u16,
) -> Daemon {
    let mut cfg = format!(
        "rate_hz = 50.0\n[api]\nlisten = \"127.0.0.1:0\"\n[mocap.source]\nkind = \"{kind}\"\nserver = \"{server}\"\nbind = \"127.0.0.1:0\"\n{extra_source}\n"
    );
    for (n, role) in bodies {
        cfg.push_str(&format!(
            "[[mocap.world.bodies]]\nname = \"{n}\"\nrole = \"{role}\"\nradius_m = 0.1\n"
        ));
    }
    let vehicle_body = bodies
        .iter()
        .find(|(_, r)| *r == "vehicle")
        .map_or("drone1", |(n, _)| n);
    cfg.push_str(&format!(
        "[[vehicles]]\nname = \"drone1\"\nbody = \"{vehicle_body}\"\nflavour = \"px4\"\n[vehicles.link]\naddress = \"udpin:127.0.0.1:{link_port}\"\n"
    ));
    Daemon::with_config(name, &cfg)
}

fn world(d: &Daemon) -> Value {
    let (code, v) = d.http("GET", "/world", None);
    assert_eq!(code, 200, "{v}");
    v
}

/// The value of the `/metrics` line that starts with `series` (a name and its labels, then a
/// space), 0 when there is none.
fn metric(text: &str, series: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(series))
        .and_then(|v| v.trim().parse::<f64>().ok())
        .unwrap_or(0.0)
}

fn body<'a>(w: &'a Value, name: &str) -> Option<&'a Value> {
    w["bodies"].as_array()?.iter().find(|b| b["name"] == name)
}

/// Waits until the world shows `name` tracked.
fn tracked(d: &Daemon, name: &str, secs: u64) -> Value {
    let t0 = Instant::now();
    loop {
        let w = world(d);
        if body(&w, name).is_some_and(|b| b["tracked"] == true) {
            return w;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "{name} never tracked: {w}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn vec3(v: &Value) -> [f64; 3] {
    common::vec3(v).expect("a 3-vector")
}

/// The daemon flies the mock vehicle through a whole flight on a rig it reads natively.
fn fly_on(rig_flag: &str, label: &str, kind: &str) {
    let link = free_port();
    let (_mock, addrs) = mock(
        &[
            rig_flag,
            "127.0.0.1:0",
            "--rate",
            "100",
            "--mavlink",
            &format!("udpout:127.0.0.1:{link}"),
            "--flavour",
            "px4",
        ],
        &[label],
    );
    let mut d = daemon(
        &format!("fly-{kind}.toml"),
        kind,
        &addrs[0],
        "",
        &[("drone1", "vehicle"), ("obstacle1", "obstacle")],
        link,
    );
    let w = tracked(&d, "drone1", 20);
    // The mock's static obstacle sits at NED (1, 1, −1) whatever the rig's axes.
    let o = vec3(&body(&w, "obstacle1").expect("the obstacle")["position_ned"]);
    assert!(
        common::dist(o, [1.0, 1.0, -1.0]) < 1e-3,
        "{kind}: obstacle at {o:?}"
    );
    let mut ev = d.events();
    let s = common::take_off(&d, &mut ev, "drone1", 1.0);
    let z = s.pos("drone1").expect("drone1's pose")[2];
    assert!(-z > 0.8, "{kind}: hovering at {z}");
    let (code, e) = d.http("POST", "/vehicles/drone1/land", Some("{}"));
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "landed", 30.0);
    let w = world(&d);
    assert_eq!(w["mocap"]["decode_errors"], 0, "{w}");
    let rate = w["mocap"]["rate_hz"].as_f64().unwrap_or(0.0);
    assert!(
        (70.0..130.0).contains(&rate),
        "{kind}: {rate} Hz from a 100 Hz rig"
    );
    // The mock QTM stamps each frame with its capture (µs since its start) and the mock VRPN
    // each report with Unix time: both clocks are believed, and the vision poses the vehicle
    // flew on were stamped from them (`fieldpilot_mocap_arrival_jitter_seconds` counts them).
    let (_, text) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    let timed = metric(&text, "fieldpilot_mocap_arrival_jitter_seconds_count ");
    assert!(
        timed >= 200.0,
        "{kind}: {timed} frames timed by the rig's clock"
    );
    // The session's recording replays: the rig's bytes through the same client, every step's
    // command bit for bit the flown one.
    let r = replay(&mut d, kind, 1);
    let v = &r["vehicles"][0];
    assert!(v["flown"].as_u64().unwrap() > 20, "{kind}: {r}");
}

/// Stops the daemon, and `fieldpilot replay`s its one recording (which holds `connections`
/// connections to the rig): no difference, every flown step identical. Returns the report.
fn replay(d: &mut Daemon, kind: &str, connections: usize) -> Value {
    d.stop();
    let recs = d.recordings();
    assert_eq!(recs.len(), 1, "{recs:?}");
    let rec = fieldpilot::record::read::read_file(&recs[0]).unwrap();
    let topic = format!(
        "/mocap/{}/session",
        if kind == "qtm" { "qtm-rt" } else { kind }
    );
    let connected = rec
        .messages
        .iter()
        .filter(|m| m.topic == topic)
        .filter(|m| serde_json::from_slice::<Value>(&m.data).unwrap()["event"] == "connected")
        .count();
    assert_eq!(
        connected, connections,
        "{kind}: connections recorded on {topic}"
    );
    let out = Command::new(common::BIN)
        .args(["replay", "--json"])
        .arg(&recs[0])
        .output()
        .unwrap();
    let r: Value = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    assert!(
        out.status.success(),
        "{kind}: replay: {r}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    println!("{kind} replay: {r}");
    assert_eq!(r["first_difference"], Value::Null, "{kind}: {r}");
    let v = &r["vehicles"][0];
    assert_eq!(v["identical"], v["flown"], "{kind}: {r}");
    r
}

#[test]
fn the_daemon_flies_the_mock_on_qualisys_qtm() {
    fly_on("--qtm", "QTM RT on", "qtm");
}

#[test]
fn the_daemon_flies_the_mock_on_vrpn() {
    fly_on("--vrpn", "VRPN on", "vrpn");
}

/// qtm-rt, or `None` after a SKIPPED line.
fn qtm_python() -> Option<PathBuf> {
    common::python_with(
        &["FIELDPILOT_PEER_PYTHON"],
        "qtm_rt",
        "tests/rigs.rs (qtm-rt reads the mock QTM server)",
        "FIELDPILOT_MOCAP_PEER_TESTS",
    )
}

/// Qualisys' own SDK reads the mock QTM: the 6D body names in index order, and frames whose
/// poses are the ones fieldpilot's own client reads from the same server.
#[test]
fn qtm_rt_reads_the_mock_qtm_server() {
    let Some(py) = qtm_python() else { return };
    let (_mock, addrs) = mock(&["--qtm", "127.0.0.1:0", "--rate", "100"], &["QTM RT on"]);
    let (host, port) = addrs[0].rsplit_once(':').unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/peers/qtm_client.py");
    let out = Command::new(py)
        .args([script, host, port, "5"])
        .output()
        .expect("run qtm-rt");
    assert!(
        out.status.success(),
        "qtm-rt: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: Value = serde_json::from_slice(&out.stdout).expect("qtm-rt's JSON");
    let names: Vec<&str> = got["names"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    assert_eq!(names, ["drone1", "target", "obstacle1"], "{got}");
    let frames = got["frames"].as_array().unwrap();
    assert!(frames.len() >= 5, "{got}");
    let numbers: Vec<u64> = frames.iter().filter_map(|f| f["frame"].as_u64()).collect();
    assert!(numbers.windows(2).all(|w| w[1] > w[0]), "{numbers:?}");
    // fieldpilot's client on the same server: the obstacle's pose agrees (QTM z up, mm).
    let d = daemon(
        "qtm-peer.toml",
        "qtm",
        &addrs[0],
        "",
        &[("drone1", "vehicle"), ("obstacle1", "obstacle")],
        free_port(),
    );
    let w = tracked(&d, "obstacle1", 10);
    let last = frames.last().unwrap();
    let i = names.iter().position(|n| *n == "obstacle1").unwrap();
    let b = &last["bodies"][i];
    let mm = [
        b[0].as_f64().unwrap(),
        b[1].as_f64().unwrap(),
        b[2].as_f64().unwrap(),
    ];
    let ned = [mm[0] / 1000.0, -mm[1] / 1000.0, -mm[2] / 1000.0];
    let mine = vec3(&body(&w, "obstacle1").unwrap()["position_ned"]);
    assert!(
        common::dist(ned, mine) < 1e-4,
        "qtm-rt {ned:?} vs fieldpilot {mine:?}"
    );
    let rot: Vec<f64> = b[3]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    assert_eq!(rot.len(), 9);
    let q = body(&w, "obstacle1").unwrap()["quat_wxyz"].clone();
    // An unrotated body: identity matrix from qtm-rt, identity quaternion from fieldpilot.
    assert!(
        (rot[0] - 1.0).abs() < 1e-6 && (rot[4] - 1.0).abs() < 1e-6 && (rot[8] - 1.0).abs() < 1e-6,
        "{rot:?}"
    );
    assert!((q[0].as_f64().unwrap().abs() - 1.0).abs() < 1e-6, "{q}");
}

/// VRPN's programs, or `None` after a SKIPPED line.
fn vrpn_bin() -> Option<PathBuf> {
    let dir = std::env::var_os("FIELDPILOT_VRPN_BIN").map(PathBuf::from);
    let ok = dir
        .as_ref()
        .is_some_and(|d| d.join("vrpn_server").is_file() && d.join("vrpn_print_devices").is_file());
    if ok {
        return dir;
    }
    let why = "FIELDPILOT_VRPN_BIN does not name a folder with vrpn_server and vrpn_print_devices (build them with ../shared/peers/vrpn/build-peer.sh OUT and set FIELDPILOT_VRPN_BIN=OUT/bin)";
    if std::env::var("FIELDPILOT_VRPN_TESTS").as_deref() == Ok("1") {
        panic!("FIELDPILOT_VRPN_TESTS=1 but {why}");
    }
    eprintln!("\n*** SKIPPED tests/rigs.rs VRPN peer tests: {why}. Set FIELDPILOT_VRPN_TESTS=1 to make them mandatory (CI does). ***\n");
    None
}

/// VRPN's own client reads the mock's tracker: `vrpn_print_devices obstacle1@127.0.0.1:PORT`
/// (it asks for the connection by UDP, the mock connects back over TCP) prints the obstacle at
/// the mock's y-up position of NED (1, 1, −1): (1, 1, 1).
#[test]
fn vrpn_print_devices_reads_the_mock_vrpn_server() {
    let Some(bin) = vrpn_bin() else { return };
    let (_mock, addrs) = mock(&["--vrpn", "127.0.0.1:0", "--rate", "100"], &["VRPN on"]);
    let mut child = Command::new(bin.join("vrpn_print_devices"))
        .arg(format!("obstacle1@{}", addrs[0]))
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start vrpn_print_devices");
    let out = BufReader::new(child.stdout.take().unwrap());
    let _client = Killed(child);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for l in out.lines().map_while(Result::ok) {
            if tx.send(l).is_err() {
                return;
            }
        }
    });
    let t0 = Instant::now();
    let pos = loop {
        let line = rx
            .recv_timeout(Duration::from_secs(10))
            .expect("vrpn_print_devices printed a report");
        // "     pos ( 1.00,  1.00,  1.00); quat ( 0.00, …)"
        if let Some(rest) = line.trim().strip_prefix("pos (") {
            let nums: Vec<f64> = rest
                .split(')')
                .next()
                .unwrap()
                .split(',')
                .filter_map(|v| v.trim().parse().ok())
                .collect();
            break nums;
        }
        assert!(t0.elapsed() < Duration::from_secs(10));
    };
    assert_eq!(pos.len(), 3, "{pos:?}");
    assert!(
        common::dist([pos[0], pos[1], pos[2]], [1.0, 1.0, 1.0]) < 0.011,
        "{pos:?}"
    );
}

/// The daemon reads a real `vrpn_server` running `vrpn_Tracker_Spin` (100 Hz reports, turning
/// about the rig's z axis at 0.1 revolutions per second): with `up_axis = "z"` the body's yaw
/// turns at −2π·0.1 rad/s (z up is −down: counter-clockwise seen from above is a falling NED
/// heading), reported at about the server's rate, each read of the stream timed by the kernel's
/// stamp of its segment.
#[test]
fn the_daemon_reads_a_real_vrpn_server_and_sees_it_spin() {
    let Some(bin) = vrpn_bin() else { return };
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let cfg = common::temp_file(
        "vrpn-spin.cfg",
        "vrpn_Tracker_Spin Tracker0 1 100.0 0.0 0.0 1.0 0.1\n",
    );
    let _server = Killed(
        Command::new(bin.join("vrpn_server"))
            .arg("-f")
            .arg(&cfg)
            .args(["-millisleep", "1", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start vrpn_server"),
    );
    let mut d = daemon(
        "vrpn-spin.toml",
        "vrpn",
        &format!("127.0.0.1:{port}"),
        "up_axis = \"z\"",
        &[("Tracker0", "vehicle")],
        free_port(),
    );
    tracked(&d, "Tracker0", 20);
    // Sample the heading for 3 s, unwrap it, fit a line.
    let t0 = Instant::now();
    let mut samples: Vec<(f64, f64)> = Vec::new();
    let mut last: Option<f64> = None;
    let mut offset = 0.0;
    while t0.elapsed() < Duration::from_secs(3) {
        let w = world(&d);
        let b = body(&w, "Tracker0").unwrap();
        let yaw = b["yaw_rad"].as_f64().unwrap();
        let q: Vec<f64> = b["quat_wxyz"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        // The quaternion and the yaw agree (a pure rotation about down).
        let from_q = 2.0 * q[3].atan2(q[0]);
        let diff = (from_q - yaw + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI)
            - std::f64::consts::PI;
        assert!(diff.abs() < 1e-6, "yaw {yaw} vs quaternion {q:?}");
        if let Some(l) = last {
            let step = yaw - l;
            if step > std::f64::consts::PI {
                offset -= 2.0 * std::f64::consts::PI;
            } else if step < -std::f64::consts::PI {
                offset += 2.0 * std::f64::consts::PI;
            }
        }
        last = Some(yaw);
        samples.push((t0.elapsed().as_secs_f64(), yaw + offset));
        std::thread::sleep(Duration::from_millis(100));
    }
    let n = samples.len() as f64;
    let (mt, my) = samples
        .iter()
        .fold((0.0, 0.0), |(a, b), (t, y)| (a + t / n, b + y / n));
    let slope = samples
        .iter()
        .map(|(t, y)| (t - mt) * (y - my))
        .sum::<f64>()
        / samples.iter().map(|(t, _)| (t - mt).powi(2)).sum::<f64>();
    let want = -2.0 * std::f64::consts::PI * 0.1;
    println!("vrpn_Tracker_Spin: yaw rate {slope:.4} rad/s (want {want:.4})");
    assert!(
        (slope - want).abs() < 0.05 * want.abs(),
        "yaw rate {slope} rad/s"
    );
    let rate = world(&d)["mocap"]["rate_hz"].as_f64().unwrap_or(0.0);
    println!("vrpn_Tracker_Spin: {rate:.1} reports/s (server told 100)");
    assert!(
        (70.0..=110.0).contains(&rate),
        "{rate} reports/s from a 100 Hz tracker"
    );
    // The server's reports are timed by the kernel's stamp of their TCP segments: each read's
    // wait in the socket is a sample of `fieldpilot_mocap_read_wait_seconds` (none without one).
    let (_, text) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    let stamped = metric(&text, "fieldpilot_mocap_read_wait_seconds_count ");
    assert!(
        stamped >= 100.0,
        "{stamped} stamped reads in 3 s of reports"
    );
    // The server's own timestamps (`vrpn_gettimeofday` at each report) keep time: its clock is
    // believed, and each report's capture time comes from it (`mocap::capture`), each a sample
    // of `fieldpilot_mocap_arrival_jitter_seconds`.
    let timed = metric(&text, "fieldpilot_mocap_arrival_jitter_seconds_count ");
    let jitter_p99 = metric(
        &text,
        "fieldpilot_mocap_arrival_jitter_seconds{quantile=\"0.99\"} ",
    );
    println!(
        "vrpn_Tracker_Spin: {timed} reports timed by the server's clock, jitter p99 {jitter_p99} s"
    );
    assert!(
        timed >= 100.0,
        "{timed} reports timed by the server's clock in 3 s"
    );
    assert!((0.0..=0.05).contains(&jitter_p99), "{jitter_p99}");
    // VRPN's own server's stream, replayed: every step's pose of the spinning tracker is the one
    // the session recorded.
    let r = replay(&mut d, "vrpn", 1);
    assert!(r["vehicles"][0]["steps"].as_u64().unwrap() > 100, "{r}");
    assert!(r["frames"].as_u64().unwrap() > 100, "{r}");
}

/// Pointed at the wrong thing, each client says what to fix, in `/world`'s `mocap.problem`
/// (and the log): nothing listening, a VRPN server on the QTM source, QTM on the VRPN source.
#[test]
fn wrong_ports_say_what_to_fix() {
    let closed = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().to_string()
    };
    let (_mock, addrs) = mock(
        &[
            "--qtm",
            "127.0.0.1:0",
            "--vrpn",
            "127.0.0.1:0",
            "--rate",
            "50",
        ],
        &["QTM RT on", "VRPN on"],
    );
    let cases = [
        ("qtm", closed.as_str(), "22223"),
        (
            "qtm",
            addrs[1].as_str(),
            "does not speak the QTM RT protocol",
        ),
        ("vrpn", closed.as_str(), "3883"),
        ("vrpn", addrs[0].as_str(), "not a VRPN server"),
    ];
    for (i, (kind, server, says)) in cases.into_iter().enumerate() {
        let d = daemon(
            &format!("wrong-{i}.toml"),
            kind,
            server,
            "",
            &[("drone1", "vehicle")],
            free_port(),
        );
        let t0 = Instant::now();
        loop {
            let w = world(&d);
            let p = w["mocap"]["problem"].as_str().unwrap_or("").to_string();
            if p.contains(says) {
                println!("{kind} → {server}: {p}");
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "{kind} → {server}: {p:?} does not say {says:?}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// A rig that restarts (QTM closed and opened again, a VRPN server relaunched) on the same port:
/// the client notices (the body goes stale, `mocap.problem` says why), reconnects by itself and
/// the bodies come back.
#[test]
fn the_clients_reconnect_when_the_rig_restarts() {
    for (flag, label, kind) in [("--qtm", "QTM RT on", "qtm"), ("--vrpn", "VRPN on", "vrpn")] {
        let port = {
            let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            l.local_addr().unwrap().port()
        };
        let addr = format!("127.0.0.1:{port}");
        let start = || mock(&[flag, &addr, "--rate", "100"], &[label]).0;
        let first = start();
        let mut d = daemon(
            &format!("restart-{kind}.toml"),
            kind,
            &addr,
            "server_timeout_s = 0.5",
            &[("drone1", "vehicle")],
            free_port(),
        );
        let w = tracked(&d, "drone1", 10);
        let frames = w["mocap"]["frames"].as_u64().unwrap();
        drop(first);
        // Gone: the body goes stale and the source says why.
        let t0 = Instant::now();
        loop {
            let w = world(&d);
            if body(&w, "drone1").is_some_and(|b| b["tracked"] == false)
                && w["mocap"]["problem"].is_string()
            {
                println!("{kind} gone: {}", w["mocap"]["problem"]);
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "{kind}: never noticed: {w}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        let _second = start();
        let t0 = Instant::now();
        loop {
            let w = world(&d);
            let back = body(&w, "drone1").is_some_and(|b| b["tracked"] == true)
                && w["mocap"]["frames"].as_u64() > Some(frames + 50)
                && w["mocap"]["problem"].is_null();
            if back {
                break;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(15),
                "{kind}: never came back: {w}"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        // Both connections replay: the frames after the reconnection are decoded too (every
        // recorded step read its frames from the replayed world). The live loop saw 50 more
        // before the stop; the replay ends at the last recorded step, a few frames short of it.
        let r = replay(&mut d, kind, 2);
        assert!(
            r["frames"].as_u64().unwrap() > frames + 25,
            "{kind}: {r} (the first connection's frames: {frames})"
        );
    }
}

/// QTM's measurement restarts with other bodies (a new project, a file played in real time): QTM
/// sends an event, fieldpilot asks for the 6D parameters again and names the new bodies by their
/// new index order. A hand-written QTM server (the crate's pure encoders) streams one body "a",
/// then announces "RT from file started" and streams "b", "a".
#[test]
fn a_restarted_qtm_measurement_renames_the_bodies() {
    use fieldpilot::mocap::qtm::{self, packet, Body6d, Frame6d};
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let server = listener.local_addr().unwrap().to_string();
    std::thread::spawn(move || {
        let (mut tcp, peer) = listener.accept().unwrap();
        tcp.set_read_timeout(Some(Duration::from_millis(5)))
            .unwrap();
        let udp = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut out = Vec::new();
        qtm::encode_text(packet::COMMAND, "QTM RT Interface connected", &mut out);
        tcp.write_all(&out).unwrap();
        let (mut names, mut to, mut buf) = (vec!["a".to_string()], None, Vec::new());
        let body = |x: f32| Body6d {
            pos_mm: [x, 0.0, 1000.0],
            rot: qtm::quat_to_columns([0.0, 0.0, 0.0, 1.0]),
            residual: None,
        };
        let t0 = Instant::now();
        let mut announced = false;
        for frame in 1u32.. {
            let mut chunk = [0u8; 1024];
            match tcp.read(&mut chunk) {
                Ok(0) => return,
                Ok(n) => buf.extend_from_slice(&chunk[..n]),
                Err(_) => {}
            }
            while let Ok(Some((_, p, used))) = qtm::split_packet(&buf) {
                let cmd = qtm::text(p).to_ascii_lowercase();
                buf.drain(..used);
                let mut out = Vec::new();
                if cmd.starts_with("version") {
                    qtm::encode_text(packet::COMMAND, "Version set to 1.25", &mut out);
                } else if cmd.starts_with("getparameters") {
                    let mut x = qtm::encode_6d_parameters(&names).into_bytes();
                    x.push(0);
                    qtm::encode_packet(packet::XML, &x, &mut out);
                } else if let Some((Some((_, port)), _)) = qtm::parse_stream_command(&cmd) {
                    to = Some(std::net::SocketAddr::new(peer.ip(), port));
                }
                tcp.write_all(&out).unwrap();
            }
            if !announced && t0.elapsed() > Duration::from_secs(2) {
                // The new measurement: "b" comes first now.
                announced = true;
                names = vec!["b".to_string(), "a".to_string()];
                let mut out = Vec::new();
                qtm::encode_packet(packet::EVENT, &[qtm::event::RT_FROM_FILE_STARTED], &mut out);
                tcp.write_all(&out).unwrap();
            }
            if let Some(to) = to {
                let bodies = if announced {
                    vec![body(2000.0), body(1000.0)]
                } else {
                    vec![body(1000.0)]
                };
                let mut out = Vec::new();
                qtm::encode_6d(
                    &Frame6d {
                        timestamp_us: i64::from(frame) * 10_000,
                        frame,
                        bodies,
                        ..Frame6d::default()
                    },
                    false,
                    &mut out,
                );
                let _ = udp.send_to(&out, to);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    });
    let mut d = daemon(
        "qtm-restart.toml",
        "qtm",
        &server,
        "",
        &[("a", "vehicle"), ("b", "obstacle")],
        free_port(),
    );
    let w = tracked(&d, "a", 10);
    assert!(
        common::dist(
            vec3(&body(&w, "a").unwrap()["position_ned"]),
            [1.0, 0.0, -1.0]
        ) < 1e-3,
        "{w}"
    );
    // After the event: "b" at 2 m, "a" still at 1 m (not swapped by the new index order).
    let w = tracked(&d, "b", 10);
    let a = vec3(&body(&w, "a").unwrap()["position_ned"]);
    let b = vec3(&body(&w, "b").unwrap()["position_ned"]);
    assert!(common::dist(b, [2.0, 0.0, -1.0]) < 1e-3, "b at {b:?}");
    assert!(common::dist(a, [1.0, 0.0, -1.0]) < 1e-3, "a at {a:?}");
    // The replay renames them where the session did: every step's pose of "a" is the
    // recorded one (none flew: the vehicle has no link), before and after the event.
    let r = replay(&mut d, "qtm", 1);
    assert!(r["vehicles"][0]["steps"].as_u64().unwrap() > 50, "{r}");
    let rec = fieldpilot::record::read::read_file(&d.recordings()[0]).unwrap();
    let events: Vec<Value> = rec
        .messages
        .iter()
        .filter(|m| m.topic == "/mocap/qtm-rt/session")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect();
    assert_eq!(events[0]["names"], serde_json::json!(["a"]), "{events:?}");
    assert_eq!(events[1]["event"], "awaiting_names", "{events:?}");
    assert_eq!(
        events.last().unwrap()["names"],
        serde_json::json!(["b", "a"]),
        "{events:?}"
    );
}
