//! The daemon flies a vehicle it did not write: `tests/peers/pymavlink_vehicle.py`, a pymavlink
//! autopilot that behaves as PX4's and ArduCopter's source code do (PROTOCOLS.md D) and is its
//! own mocap rig (fieldpilot-json). Whole flights for both flavours — take off, hover, fly to a
//! point, land — checked from the vehicle's side: the height it climbed to, the position fed to
//! its EKF against its true pose, the frames it was sent, disarmed on the floor at the end.
//!
//! And two of them at once on one ground-station port (a PX4 and an ArduCopter); TIMESYNC with
//! MAVSDK as the vehicle's side (`tests/peers/mavsdk_vehicle.py`); and the daemon beside another
//! ground station (`tests/peers/other_station.py`), both behind MAVProxy as a router.
//!
//! Needs Python with pymavlink (and `mavsdk` for the TIMESYNC test: CI's venv,
//! `FIELDPILOT_GCS_PYTHON`); mandatory when `FIELDPILOT_GCS_TESTS=1`, a loud SKIPPED line
//! otherwise.

mod common;

use common::Daemon;
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The daemon's configuration for vehicles on the ground-station port `link_port` and a
/// fieldpilot-json rig on `mocap_port`: each vehicle `(name, flavour, system id, its
/// `[vehicles.link]` lines beyond the address and system)`, a vehicle body of its name.
fn config(link_port: u16, mocap_port: u16, vehicles: &[(&str, &str, u8, &str)]) -> String {
    let mut cfg = format!(
        "rate_hz = 50.0\n[api]\nlisten = \"127.0.0.1:0\"\n[mocap.source]\nkind = \"json\"\n\
         bind = \"127.0.0.1:{mocap_port}\"\n"
    );
    for (name, _, _, _) in vehicles {
        cfg += &format!("[[mocap.world.bodies]]\nname = \"{name}\"\nrole = \"vehicle\"\n");
    }
    for (name, flavour, system, link) in vehicles {
        cfg += &format!(
            "[[vehicles]]\nname = \"{name}\"\nflavour = \"{flavour}\"\n[vehicles.link]\n\
             address = \"udpin:127.0.0.1:{link_port}\"\ntarget_system = {system}\n{link}"
        );
    }
    cfg
}

/// The pymavlink vehicle process (`tests/peers/pymavlink_vehicle.py`), started with its ports
/// and `args`, once it has said it is ready; `None` (after a loud SKIPPED line) without
/// pymavlink.
struct Peer {
    stdin: Option<std::process::ChildStdin>,
    lines: mpsc::Receiver<Value>,
    process: common::Killed,
    link_port: u16,
    mocap_port: u16,
}

impl Peer {
    /// The pymavlink vehicle with `args`.
    fn start(what: &str, args: &[&str]) -> Option<Peer> {
        let (link_port, mocap_port) = (free_udp_port(), free_udp_port());
        let (gcs, mocap) = (
            format!("127.0.0.1:{link_port}"),
            format!("127.0.0.1:{mocap_port}"),
        );
        let mut all = args.to_vec();
        all.extend(["--gcs", &gcs, "--mocap-to", &mocap]);
        Peer::spawn(
            "pymavlink_vehicle.py",
            "pymavlink",
            what,
            &all,
            (link_port, mocap_port),
        )
    }

    /// The pymavlink vehicle with `args`, its link through a relay to the daemon's port, made
    /// by `relay` from that port's address (the relay's address is where the vehicle sends).
    fn start_via(
        what: &str,
        args: &[&str],
        relay: impl FnOnce(std::net::SocketAddr) -> common::impair::Relay,
    ) -> Option<(Peer, common::impair::Relay)> {
        let (link_port, mocap_port) = (free_udp_port(), free_udp_port());
        let r = relay(std::net::SocketAddr::from(([127, 0, 0, 1], link_port)));
        let (gcs, mocap) = (r.near.to_string(), format!("127.0.0.1:{mocap_port}"));
        let mut all = args.to_vec();
        all.extend(["--gcs", &gcs, "--mocap-to", &mocap]);
        let peer = Peer::spawn(
            "pymavlink_vehicle.py",
            "pymavlink",
            what,
            &all,
            (link_port, mocap_port),
        )?;
        Some((peer, r))
    }

    /// `tests/peers/{script}` (which needs `imports`) with `args`, the daemon's link and mocap
    /// on `ports`.
    fn spawn(
        script: &str,
        imports: &str,
        what: &str,
        args: &[&str],
        (link_port, mocap_port): (u16, u16),
    ) -> Option<Peer> {
        let py = common::python_with(
            &["FIELDPILOT_GCS_PYTHON"],
            imports,
            what,
            "FIELDPILOT_GCS_TESTS",
        )?;
        let script = format!("{}/tests/peers/{script}", env!("CARGO_MANIFEST_DIR"));
        let mut child = Command::new(py)
            .arg(script)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("start the peer vehicle");
        let stdin = child.stdin.take();
        let out = BufReader::new(child.stdout.take().unwrap());
        let (tx, lines) = mpsc::channel::<Value>();
        std::thread::spawn(move || {
            for line in out.lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str::<Value>(&line) {
                    let _ = tx.send(v);
                }
            }
        });
        let ready = lines
            .recv_timeout(Duration::from_secs(20))
            .expect("the vehicle started");
        assert_eq!(ready["ready"], true, "{ready}");
        Some(Peer {
            stdin,
            lines,
            process: common::Killed(child),
            link_port,
            mocap_port,
        })
    }

    /// Closes its standard input (it prints its summary and exits) and returns the summary
    /// line's `key` (`summary`, or `summaries` for several vehicles).
    fn summary(mut self, key: &str) -> Value {
        drop(self.stdin.take());
        let s = loop {
            let m = self
                .lines
                .recv_timeout(Duration::from_secs(10))
                .expect("the vehicle's summary");
            if let Some(s) = m.get(key) {
                break s.clone();
            }
        };
        drop(self.process);
        s
    }
}

/// Flies one whole flight against the pymavlink vehicle and returns its summary.
fn fly(flavour: &str) -> Option<Value> {
    // Facing 57° east of north: body-frame and NED velocities differ. With a companion
    // computer and a camera on board: their heartbeats share the vehicle's system id and link.
    let peer = Peer::start(
        "tests/vehicle_peer.rs (the daemon flies a pymavlink vehicle)",
        &[
            "--flavour",
            flavour,
            "--body",
            "drone1",
            "--yaw",
            "1.0",
            "--companion",
        ],
    )?;
    let (link_port, mocap_port) = (peer.link_port, peer.mocap_port);
    let origin = "origin = [47.397742, 8.545594, 488.0]\ntelemetry_hz = 10.0\n";
    let cfg = config(link_port, mocap_port, &[("drone1", flavour, 1, origin)]);
    let d = Daemon::with_config(&format!("peer-{flavour}.toml"), &cfg);
    let mut ev = d.events();
    common::take_off(&d, &mut ev, "drone1", 1.0);
    // Hovering on setpoints: the vehicle's heartbeat shows the mode within its 1 Hz period.
    let offboard = if flavour == "px4" {
        "OFFBOARD"
    } else {
        "GUIDED"
    };
    let s = ev.until(
        "the vehicle reports the offboard mode",
        5.0,
        |_| {},
        |s| s.vehicle("drone1")["vehicle_mode"] == offboard,
    );
    let v = s.vehicle("drone1");
    assert_eq!(v["armed"], true, "{v}");
    assert_eq!(v["mode"], "hovering", "{v}");
    // Fly 0.6 m north at the same height, then land.
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/track",
        Some(r#"{"target": {"point": [0.6, 0.0, -1.0]}}"#),
    );
    assert_eq!(code, 200, "{e}");
    ev.until(
        "near the point",
        30.0,
        |_| {},
        |s| {
            s.pos("drone1")
                .is_some_and(|p| common::dist(p, [0.6, 0.0, -1.0]) < 0.15)
        },
    );
    let (code, e) = d.http("POST", "/vehicles/drone1/land", Some("{}"));
    assert_eq!(code, 200, "{e}");
    let s = ev.mode("drone1", "landed", 40.0);
    let v = s.vehicle("drone1");
    assert_eq!(v["armed"], false, "the vehicle's own word: {v}");
    // The companion's and the camera's heartbeats (disarmed, mode 0, their own sequence
    // numbers) were seen and not taken for the autopilot's: no failsafe above, no losses.
    let link = &v["link"];
    assert!(link["other_components"].as_u64() >= Some(4), "{link}");
    assert_eq!(link["loss_pct"], 0.0, "{link}");
    let summary = peer.summary("summary");
    println!("{flavour} vehicle: {summary}");
    let f = |k: &str| summary[k].as_f64().unwrap_or(f64::NAN);
    let max_alt = f("max_alt_m");
    assert!(
        (0.9..1.3).contains(&max_alt),
        "climbed to the requested 1 m, not its default: {max_alt}"
    );
    assert!(summary["vision_used"].as_u64() > Some(100), "{summary}");
    assert!(
        f("vision_max_err_m") < 0.1,
        "the pose fed to the EKF is the vehicle's true pose: {summary}"
    );
    assert!(
        f("vision_max_yaw_err_deg") < 3.0,
        "the heading fed to the EKF is the vehicle's: {summary}"
    );
    assert_eq!(summary["setpoints_rejected"], 0, "{summary}");
    assert!(summary["setpoints"].as_u64() > Some(20), "{summary}");
    assert_eq!(summary["armed"], false, "{summary}");
    assert_eq!(summary["disarmed_on_ground"], true, "{summary}");
    // telemetry_hz = 10: LOCAL_POSITION_NED (32) and ATTITUDE (30) asked for every 100 ms, as
    // pymavlink decodes the command.
    assert_eq!(
        summary["message_intervals_us"],
        serde_json::json!({"32": 100000.0, "30": 100000.0}),
        "{summary}"
    );
    assert!(f("final_alt_m") < 0.05, "{summary}");
    Some(summary)
}

#[test]
fn the_daemon_flies_a_pymavlink_px4() {
    let Some(s) = fly("px4") else { return };
    // MIS_TAKEOFF_ALT set to the requested height, NAV_TAKEOFF p7 NaN (PX4 reads a finite p7
    // as AMSL).
    assert_eq!(s["mis_takeoff_alt"], 1.0, "{s}");
    let p7 = &s["takeoff_p7"];
    assert!(
        p7.as_array()
            .is_some_and(|a| !a.is_empty() && a.iter().all(Value::is_null)),
        "NaN p7: {s}"
    );
    let modes: Vec<&str> = s["modes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    for m in ["AUTO.TAKEOFF", "OFFBOARD", "AUTO.LAND"] {
        assert!(modes.contains(&m), "{m} in {modes:?}");
    }
}

#[test]
fn the_daemon_flies_a_pymavlink_ardupilot() {
    let Some(s) = fly("ardupilot") else { return };
    assert_eq!(s["origin_set"], true, "{s}");
    assert_eq!(
        s["odometry_frames"]
            .as_array()
            .and_then(|a| a.last())
            .cloned(),
        Some(serde_json::json!([20, 12])),
        "ODOMETRY in LOCAL_FRD / BODY_FRD: {s}"
    );
    assert_eq!(s["vision_dropped"], 0, "{s}");
    // While it moves, the body-frame velocity it was sent, rotated by the sent attitude, points
    // where it really goes (sent in NED instead, it would be 57° off).
    let angle = s["vision_vel_max_angle_deg"].as_f64().unwrap_or(f64::NAN);
    assert!(s["vision_vel_compared"].as_u64() > Some(10), "{s}");
    assert!(angle < 25.0, "body-frame velocity: {s}");
    let modes: Vec<&str> = s["modes"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_str)
        .collect();
    for m in ["GUIDED", "LAND"] {
        assert!(modes.contains(&m), "{m} in {modes:?}");
    }
}

/// TIMESYNC against an implementation the project did not write: MAVSDK (its C++ core) as the
/// vehicle's side (`tests/peers/mavsdk_vehicle.py`). MAVSDK's own `Timesync` asks the daemon for
/// its clock, takes an answer only if its round trip (`ts1` echoed, ns) is under 10 ms, shifts
/// its clock to the daemon's, and only then answers the daemon's questions. So the daemon learns
/// an offset at all only if MAVSDK took its answers, and one near zero only if both sides read
/// the fields and units alike (MAVSDK's clock then follows the daemon's).
#[test]
fn timesync_with_mavsdk_as_the_vehicle() {
    let (link_port, mocap_port) = (free_udp_port(), free_udp_port());
    let cfg = config(link_port, mocap_port, &[("drone1", "px4", 1, "")]);
    let d = Daemon::with_config("peer-mavsdk-timesync.toml", &cfg);
    let gcs = format!("127.0.0.1:{link_port}");
    let Some(peer) = Peer::spawn(
        "mavsdk_vehicle.py",
        "mavsdk",
        "tests/vehicle_peer.rs (TIMESYNC with MAVSDK as the vehicle)",
        &["--gcs", &gcs],
        (link_port, mocap_port),
    ) else {
        return;
    };
    let mut ev = d.events();
    let s = ev.until(
        "the daemon knows MAVSDK's clock",
        20.0,
        |_| {},
        |s| !s.vehicle("drone1")["link"]["clock_offset_s"].is_null(),
    );
    let link = s.vehicle("drone1")["link"].clone();
    println!("link with MAVSDK: {link}");
    let f = |k: &str| link[k].as_f64().unwrap_or(f64::NAN);
    // MAVSDK's shift and the daemon's estimate each take a round trip under 10 ms as two equal
    // halves: each can be off by half of it at most (63–96 µs here; a wrong unit is ~1 s off).
    assert!(
        f("clock_offset_s").abs() < 0.005,
        "MAVSDK's clock follows the daemon's: {link}"
    );
    assert!(f("timesync_rtt_ms") < 10.0, "{link}");
    assert!(
        link["timesync_answers"].as_u64() >= Some(1),
        "MAVSDK's questions answered: {link}"
    );
    let summary = peer.summary("summary");
    println!("MAVSDK vehicle: {summary}");
    assert!(
        summary["requests"].as_u64() >= Some(1),
        "MAVSDK decoded the daemon's questions: {summary}"
    );
    assert_eq!(summary["bad"], 0, "{summary}");
    assert_eq!(summary["connected"], true, "{summary}");
}

/// Two vehicles the daemon did not write, on one ground-station port (drones behind one router,
/// or all reporting to one port): a pymavlink PX4 (system 1) and a pymavlink ArduCopter
/// (system 2, 6 m east: beyond the controller's P*, so neither avoids the other), each its own
/// socket. Each is flown on its own setpoints, fed its own pose, reports its own mode; nothing
/// meant for one reaches the other, and neither vehicle's frames count as foreign to the
/// other's link. (The start-up window, a vehicle's frames before its link reads, is hard to hit
/// with two links: `link::udp`'s unit test `a_vehicle_whose_link_is_starting_is_not_foreign_to_the_others`
/// opens it on purpose.)
#[test]
fn a_px4_and_an_ardupilot_fly_on_one_ground_station_port() {
    let Some(peer) = Peer::start(
        "tests/vehicle_peer.rs (two pymavlink vehicles on one port)",
        &[
            "--flavour",
            "px4",
            "--sysid",
            "1",
            "--body",
            "drone1",
            "--also",
            "ardupilot:2:drone2:0:6",
        ],
    ) else {
        return;
    };
    let (link_port, mocap_port) = (peer.link_port, peer.mocap_port);
    let rates = "telemetry_hz = 10.0\n";
    let ardupilot = "origin = [47.397742, 8.545594, 488.0]\ntelemetry_hz = 10.0\n";
    let cfg = config(
        link_port,
        mocap_port,
        &[
            ("drone1", "px4", 1, rates),
            ("drone2", "ardupilot", 2, ardupilot),
        ],
    );
    let d = Daemon::with_config("peer-shared-port.toml", &cfg);
    let mut ev = d.events();
    common::take_off(&d, &mut ev, "drone1", 1.0);
    common::take_off(&d, &mut ev, "drone2", 1.0);
    let s = ev.until(
        "each vehicle reports its own offboard mode",
        10.0,
        |_| {},
        |s| {
            s.vehicle("drone1")["vehicle_mode"] == "OFFBOARD"
                && s.vehicle("drone2")["vehicle_mode"] == "GUIDED"
        },
    );
    let (v1, v2) = (s.vehicle("drone1"), s.vehicle("drone2"));
    for v in [&v1, &v2] {
        assert_eq!(v["armed"], true, "{v}");
        assert_eq!(v["mode"], "hovering", "{v}");
    }
    let (l1, l2) = (&v1["link"], &v2["link"]);
    assert_eq!(
        l1["local_address"], l2["local_address"],
        "one port: {l1} {l2}"
    );
    assert!(
        l1["peer_address"].is_string() && l1["peer_address"] != l2["peer_address"],
        "each pinned to its own vehicle: {l1} {l2}"
    );
    // Both move 0.6 m north at their own places, then land.
    for (name, east) in [("drone1", 0.0), ("drone2", 6.0)] {
        let (code, e) = d.http(
            "POST",
            &format!("/vehicles/{name}/track"),
            Some(&format!(
                r#"{{"target": {{"point": [0.6, {east:?}, -1.0]}}}}"#
            )),
        );
        assert_eq!(code, 200, "{name}: {e}");
    }
    ev.until(
        "both near their points",
        30.0,
        |_| {},
        |s| {
            s.pos("drone1")
                .is_some_and(|p| common::dist(p, [0.6, 0.0, -1.0]) < 0.15)
                && s.pos("drone2")
                    .is_some_and(|p| common::dist(p, [0.6, 6.0, -1.0]) < 0.15)
        },
    );
    for name in ["drone1", "drone2"] {
        let (code, e) = d.http("POST", &format!("/vehicles/{name}/land"), Some("{}"));
        assert_eq!(code, 200, "{name}: {e}");
    }
    ev.mode("drone1", "landed", 40.0);
    let s = ev.mode("drone2", "landed", 40.0);
    for name in ["drone1", "drone2"] {
        let v = s.vehicle(name);
        assert_eq!(v["armed"], false, "{name}, the vehicle's own word: {v}");
        let l = &v["link"];
        assert_eq!(l["foreign_messages"], 0, "{name}: {l}");
        assert_eq!(l["spoofed_messages"], 0, "{name}: {l}");
        assert_eq!(l["garbage_bytes"], 0, "{name}: {l}");
    }
    let all = peer.summary("summaries");
    println!("vehicles: {all}");
    for (name, flavour) in [("drone1", "px4"), ("drone2", "ardupilot")] {
        let s = &all[name];
        assert_eq!(s["flavour"], flavour, "{name}: {s}");
        let f = |k: &str| s[k].as_f64().unwrap_or(f64::NAN);
        assert!((0.9..1.3).contains(&f("max_alt_m")), "{name}: {s}");
        assert!(s["setpoints"].as_u64() > Some(20), "{name}: {s}");
        assert_eq!(s["setpoints_rejected"], 0, "{name}: {s}");
        assert_eq!(
            s["addressed_to_others"], 0,
            "{name} got nothing of the other's: {s}"
        );
        assert!(s["vision_used"].as_u64() > Some(100), "{name}: {s}");
        assert!(
            f("vision_max_err_m") < 0.1,
            "{name} was fed its own pose (the other is 6 m away): {s}"
        );
        assert_eq!(s["disarmed_on_ground"], true, "{name}: {s}");
        assert!(f("final_alt_m") < 0.05, "{name}: {s}");
    }
    assert_eq!(all["drone2"]["origin_set"], true, "{all}");
}

/// MAVProxy (ArduPilot's ground station) started as a router between the vehicle (its master,
/// `udpin` on `master_port`) and the ground stations (`outs`, `udpout`), without its own
/// modules; killed (and its working directory removed) when dropped. `None` after a loud SKIPPED
/// line without MAVProxy.
fn mavproxy_router(master_port: u16, outs: &[u16]) -> Option<Router> {
    let py = common::python_with(
        &["FIELDPILOT_GCS_PYTHON"],
        "MAVProxy",
        "tests/vehicle_peer.rs (a second ground station behind MAVProxy)",
        "FIELDPILOT_GCS_TESTS",
    )?;
    let exe = py.with_file_name("mavproxy.py");
    let dir = std::env::temp_dir().join(format!("fieldpilot-mavproxy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut c = Command::new(&py);
    c.arg(exe)
        .arg(format!("--master=udpin:127.0.0.1:{master_port}"))
        .args(outs.iter().map(|p| format!("--out=udpout:127.0.0.1:{p}")))
        .args([
            "--source-system=253",
            "--nowait",
            "--daemon",
            "--default-modules=",
        ])
        .current_dir(&dir)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    Some(Router(
        common::Killed(c.spawn().expect("start MAVProxy")),
        dir,
    ))
}

/// A running MAVProxy and its working directory (its telemetry log).
struct Router(common::Killed, std::path::PathBuf);

impl Drop for Router {
    fn drop(&mut self) {
        let _ = self.0 .0.kill();
        let _ = self.0 .0.wait();
        let _ = std::fs::remove_dir_all(&self.1);
    }
}

/// The daemon beside another ground station, both behind MAVProxy as a router (the lab guide's
/// QGroundControl-and-fieldpilot setup): the other station (`tests/peers/other_station.py`,
/// pymavlink, system 254) asks the pymavlink PX4 every 5 ms for a mode that does not exist, and
/// the vehicle refuses each, addressed to it — and MAVProxy hands those refusals to the daemon
/// as well. The daemon takes off, hovers in OFFBOARD and lands on its own commands, and sets
/// every refusal aside as another station's (`link.for_other_stations`: 0 when the link takes
/// them as its own). The vehicle's acks to the daemon and to the other station are each
/// addressed to their asker. (A refusal taken as the daemon's own would end that command as
/// refused — the operator's request failing and its remaining commands not sent, though the
/// vehicle acted on it — but it must land in the millisecond between the daemon's command and
/// its ack, which this flight does not reliably hit; `tests/link.rs`'s
/// `answers_addressed_to_another_ground_station_are_set_aside` shows that case exactly.)
#[test]
fn the_daemon_flies_beside_another_ground_station_behind_mavproxy() {
    let Some(vehicle) = Peer::start(
        "tests/vehicle_peer.rs (a second ground station behind MAVProxy)",
        &["--flavour", "px4", "--body", "drone1"],
    ) else {
        return;
    };
    // The vehicle talks to MAVProxy's master port; MAVProxy to the daemon and the other station.
    let (daemon_port, other_port) = (free_udp_port(), free_udp_port());
    let other = format!("127.0.0.1:{other_port}");
    let Some(other) = Peer::spawn(
        "other_station.py",
        "pymavlink",
        "tests/vehicle_peer.rs (a second ground station behind MAVProxy)",
        &["--listen", &other, "--period-ms", "5"],
        (other_port, 0),
    ) else {
        return;
    };
    let Some(_router) = mavproxy_router(vehicle.link_port, &[daemon_port, other_port]) else {
        return;
    };
    let cfg = config(daemon_port, vehicle.mocap_port, &[("drone1", "px4", 1, "")]);
    let d = Daemon::with_config("peer-beside-another-station.toml", &cfg);
    let mut ev = d.events();
    common::take_off(&d, &mut ev, "drone1", 1.0);
    ev.until(
        "the vehicle reports OFFBOARD",
        5.0,
        |_| {},
        |s| s.vehicle("drone1")["vehicle_mode"] == "OFFBOARD",
    );
    let (code, e) = d.http("POST", "/vehicles/drone1/land", Some("{}"));
    assert_eq!(code, 200, "{e}");
    let s = ev.mode("drone1", "landed", 40.0);
    let link = s.vehicle("drone1")["link"].clone();
    println!("the daemon's link behind MAVProxy: {link}");
    let station = other.summary("summary");
    println!("the other station: {station}");
    let summary = vehicle.summary("summary");
    println!("the vehicle: {summary}");
    assert_eq!(summary["disarmed_on_ground"], true, "{summary}");
    // The refusals really went through the router both ways, addressed to the other station.
    let refused = station["refused"].as_u64().unwrap_or(0);
    assert!(refused >= 200, "{station}");
    assert_eq!(station["acks_to_us"], station["refused"], "{station}");
    assert!(
        summary["acks_to"]["254"].as_u64() >= Some(refused),
        "{summary}"
    );
    assert!(summary["acks_to"]["255"].as_u64() >= Some(3), "{summary}");
    // ... and reached the daemon, which set them aside.
    assert!(
        link["for_other_stations"].as_u64() >= Some(refused / 2),
        "{link}"
    );
}

/// The pymavlink PX4 through the tests' impairment relay (`tests/common/impair.rs`): 30 % loss,
/// 100 ± 60 ms, 10 % duplicated, both ways. A whole flight with no failsafe and no link loss
/// seen on any sample, the vehicle in OFFBOARD whenever the API says it flies it, and the
/// vehicle's own account (the height it reached, setpoints it took, disarmed on the floor).
#[test]
fn the_pymavlink_px4_flies_through_a_lossy_wifi() {
    use common::impair::{Impairment, Relay};
    let imp = Impairment::lossy(0.30, 100.0, 60.0, 0.10);
    let Some((peer, relay)) = Peer::start_via(
        "tests/vehicle_peer.rs (the pymavlink vehicle through a lossy relay)",
        &["--flavour", "px4", "--body", "drone1"],
        |daemon| Relay::start(daemon, imp, imp, 7),
    ) else {
        return;
    };
    let (link_port, mocap_port) = (peer.link_port, peer.mocap_port);
    let cfg = config(link_port, mocap_port, &[("drone1", "px4", 1, "")]);
    let d = Daemon::with_config("peer-lossy.toml", &cfg);
    let mut ev = d.events();
    let clean = |s: &common::Sample| {
        let v = s.vehicle("drone1");
        assert!(v["failsafe"].is_null(), "a failsafe on a lossy link: {v}");
        if matches!(s.mode("drone1").as_str(), "hovering" | "tracking") {
            assert_eq!(v["link"]["connected"], true, "{v}");
            assert_eq!(v["vehicle_mode"], "OFFBOARD", "{v}");
        }
    };
    common::take_off(&d, &mut ev, "drone1", 1.0);
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/track",
        Some(r#"{"target": {"point": [0.6, 0.0, -1.0]}}"#),
    );
    assert_eq!(code, 200, "{e}");
    ev.until("near the point", 30.0, clean, |s| {
        s.pos("drone1")
            .is_some_and(|p| common::dist(p, [0.6, 0.0, -1.0]) < 0.15)
    });
    let (code, e) = d.http("POST", "/vehicles/drone1/land", Some("{}"));
    assert_eq!(code, 200, "{e}");
    let s = ev.until("landed", 40.0, clean, |s| s.mode("drone1") == "landed");
    let link = s.vehicle("drone1")["link"].clone();
    let (to_vehicle, from_vehicle) = relay.counts();
    let summary = peer.summary("summary");
    println!(
        "pymavlink PX4 through 30 % loss, 100 ± 60 ms, 10 % duplicates: link {link}; relay to the vehicle {} of {} lost, \
         from it {} of {} lost; the vehicle: {summary}",
        to_vehicle.lost, to_vehicle.received, from_vehicle.lost, from_vehicle.received
    );
    assert_eq!(summary["armed"], false, "{summary}");
    assert_eq!(summary["disarmed_on_ground"], true, "{summary}");
    let max_alt = summary["max_alt_m"].as_f64().unwrap_or(f64::NAN);
    assert!((0.9..1.3).contains(&max_alt), "{max_alt}");
    assert!(link["duplicate_messages"].as_u64() > Some(0), "{link}");
}

/// The pymavlink PX4 behind a 57 600 baud telemetry radio (5 760 B/s each way, a second's
/// buffer, tests/common/impair.rs), with `radio_baud = 57600`: the daemon paces what it sends
/// to the radio — commands and heartbeats first, every vision pose, then the setpoints that
/// fit — so nothing it sends is dropped by the radio's buffer, and a vehicle the project did
/// not write flies the whole flight on it.
#[test]
fn the_pymavlink_px4_flies_behind_a_57600_baud_radio() {
    use common::impair::{Impairment, Relay};
    let radio = Impairment {
        bytes_per_s: 5760.0,
        ..Impairment::default()
    };
    let Some((peer, relay)) = Peer::start_via(
        "tests/vehicle_peer.rs (the pymavlink vehicle behind a 57 600 baud radio)",
        &["--flavour", "px4", "--body", "drone1"],
        |daemon| Relay::start(daemon, radio, radio, 8),
    ) else {
        return;
    };
    let (link_port, mocap_port) = (peer.link_port, peer.mocap_port);
    // A step on every one of the peer's 100 Hz frames: more setpoints than the radio carries.
    let cfg = config(
        link_port,
        mocap_port,
        &[("drone1", "px4", 1, "radio_baud = 57600\n")],
    )
    .replace("rate_hz = 50.0", "rate_hz = 100.0");
    let d = Daemon::with_config("peer-radio.toml", &cfg);
    let mut ev = d.events();
    let clean = |s: &common::Sample| {
        let v = s.vehicle("drone1");
        assert!(v["failsafe"].is_null(), "a failsafe on the radio: {v}");
        if matches!(s.mode("drone1").as_str(), "hovering" | "tracking") {
            assert_eq!(v["vehicle_mode"], "OFFBOARD", "{v}");
        }
    };
    common::take_off(&d, &mut ev, "drone1", 1.0);
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/track",
        Some(r#"{"target": {"point": [0.6, 0.0, -1.0]}}"#),
    );
    assert_eq!(code, 200, "{e}");
    ev.until("near the point", 30.0, clean, |s| {
        s.pos("drone1")
            .is_some_and(|p| common::dist(p, [0.6, 0.0, -1.0]) < 0.15)
    });
    let (code, e) = d.http("POST", "/vehicles/drone1/land", Some("{}"));
    assert_eq!(code, 200, "{e}");
    let s = ev.until("landed", 40.0, clean, |s| s.mode("drone1") == "landed");
    let radio_state = s.vehicle("drone1")["link"]["radio"].clone();
    let (to_vehicle, from_vehicle) = relay.counts();
    let summary = peer.summary("summary");
    println!(
        "pymavlink PX4 behind a 57 600 baud radio: the link's account {radio_state}; to the vehicle {} datagrams, {} dropped by the radio, \
         the longest wait {:.3} s; from it {} dropped; the vehicle: {summary}",
        to_vehicle.received, to_vehicle.capped, to_vehicle.max_queue_s, from_vehicle.capped
    );
    assert_eq!(to_vehicle.capped, 0, "the paced link overflowed the radio");
    assert!(
        to_vehicle.max_queue_s < 0.3,
        "datagrams waited {} s in the radio",
        to_vehicle.max_queue_s
    );
    assert!(
        radio_state["held_setpoints"].as_u64().unwrap_or(0) > 0,
        "the radio's budget never bound: {radio_state}"
    );
    assert_eq!(radio_state["held_poses"], 0, "{radio_state}");
    assert_eq!(summary["armed"], false, "{summary}");
    assert_eq!(summary["disarmed_on_ground"], true, "{summary}");
    let max_alt = summary["max_alt_m"].as_f64().unwrap_or(f64::NAN);
    assert!((0.9..1.3).contains(&max_alt), "{max_alt}");
}
