//! The daemon as a ROS 2 node, against a DDS this project did not write: Eclipse Cyclone DDS
//! (PyPI `cyclonedds`, a tier-1 ROS 2 middleware) with ROS 2's own topic and type names
//! (`tests/peers/ros2_peer.py`). Inside a private network namespace that the test creates
//! (`unshare -rn`, loopback with multicast on: DDS discovery), so nothing leaves the machine.
//!
//! The peer needs `cyclonedds` (`FIELDPILOT_PEER_PYTHON`, else `FIELDPILOT_GCS_PYTHON`, else
//! `python3`); `.ci/run` installs it and sets `FIELDPILOT_ROS2_TESTS=1` and
//! `FIELDPILOT_NETNS_TESTS=1`, which make these tests mandatory. Without them each test says
//! loudly what it skipped.

mod common;

use common::{Daemon, Events, Killed};
use serde_json::Value;
use std::io::{BufRead, BufReader, Write as _};
use std::process::{ChildStdin, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

fn cyclone_python(test: &str) -> Option<std::path::PathBuf> {
    common::python_with(
        &["FIELDPILOT_PEER_PYTHON", "FIELDPILOT_GCS_PYTHON"],
        "cyclonedds",
        &format!("tests/ros2.rs {test}"),
        "FIELDPILOT_ROS2_TESTS",
    )
}

/// The Cyclone peer: one command line in, one JSON line out.
struct Peer {
    _process: Killed,
    stdin: ChildStdin,
    lines: mpsc::Receiver<String>,
}

impl Peer {
    fn start(py: &std::path::Path, args: &[&str]) -> Peer {
        let mut child = Command::new(py)
            .arg(format!(
                "{}/tests/peers/ros2_peer.py",
                env!("CARGO_MANIFEST_DIR")
            ))
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("start the Cyclone DDS peer");
        let stdin = child.stdin.take().unwrap();
        let out = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                if tx.send(l).is_err() {
                    return;
                }
            }
        });
        let mut p = Peer {
            _process: Killed(child),
            stdin,
            lines,
        };
        assert_eq!(p.answer(30)["ready"], true);
        p
    }

    fn answer(&mut self, secs: u64) -> Value {
        let l = self
            .lines
            .recv_timeout(Duration::from_secs(secs))
            .expect("the peer answers in time");
        serde_json::from_str(&l).unwrap_or_else(|e| panic!("{e}: {l}"))
    }

    fn ask(&mut self, cmd: &str, secs: u64) -> Value {
        writeln!(self.stdin, "{cmd}").unwrap();
        self.stdin.flush().unwrap();
        self.answer(secs)
    }

    /// Reads for `secs` until every topic in `topics` has had samples on both readers (DDS
    /// discovery takes a moment), at most five times.
    fn read_until_matched(&mut self, topics: &[&str], secs: f64) -> Value {
        let mut last = Value::Null;
        for _ in 0..5 {
            last = self.ask(&format!("read {secs}"), 60);
            if topics.iter().all(|t| {
                let c = &last["counts"][*t];
                c[0].as_u64() > Some(0) && c[1].as_u64() > Some(0)
            }) {
                return last;
            }
        }
        panic!("not every topic of {topics:?} matched: {last}");
    }
}

fn config(vehicles: bool) -> String {
    let demo = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/default.toml"),
    )
    .unwrap();
    let demo = demo.replace("wand_speed = 0.3 ", "wand_speed = 0.0 ");
    assert!(demo.contains("wand_speed = 0.0 "));
    let demo = if vehicles {
        demo
    } else {
        demo.split("[[vehicles]]").next().unwrap().to_string()
    };
    format!("{demo}\n[ros2]\nenabled = true\ncommands = {vehicles}\n")
}

/// A body of `GET /world`, by name.
fn world_body(d: &Daemon, name: &str) -> Value {
    let (_, world) = d.http("GET", "/world", None);
    world["bodies"]
        .as_array()
        .and_then(|a| a.iter().find(|b| b["name"] == name))
        .unwrap_or_else(|| panic!("no {name} in {world}"))
        .clone()
}

fn metric(d: &Daemon, name: &str) -> f64 {
    let (code, text) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    assert_eq!(code, 200);
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
        .unwrap_or(0.0)
}

/// NED (the API) → ENU (ROS 2).
fn enu(p: [f64; 3]) -> [f64; 3] {
    [p[1], p[0], -p[2]]
}

fn close(a: &Value, b: [f64; 3], tol: f64) -> bool {
    (0..3).all(|i| a[i].as_f64().is_some_and(|v| (v - b[i]).abs() <= tol))
}

fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

/// Every topic read by a reliable and a best-effort Cyclone reader, the poses as the API's
/// world (NED → ENU, to 1e-6), `ros_discovery_info` naming the node; then the mock vehicle
/// flown from ROS 2: take-off and land services, a goal, a refused second take-off (the API's
/// state rules, counted), bad goals refused and counted, and a 1 kHz goal flood that stalls
/// neither the node nor the loop.
#[test]
fn a_cyclone_dds_peer_reads_the_lab_and_flies_the_mock_vehicle_from_ros_2() {
    const TEST: &str = "a_cyclone_dds_peer_reads_the_lab_and_flies_the_mock_vehicle_from_ros_2";
    if !common::inside_a_private_network_namespace("tests/ros2.rs", TEST) {
        return;
    }
    let Some(py) = cyclone_python(TEST) else {
        return;
    };
    let d = Daemon::with_config("ros2.toml", &config(true));
    let mut ev = Events::open(&d.addr);
    let mut peer = Peer::start(&py, &["drone1", "wand", "drone1"]);
    let topics = [
        "bodies/wand/pose",
        "bodies/drone1/pose",
        "drone1/odom",
        "/tf",
        "/diagnostics",
    ];
    let r = peer.read_until_matched(&topics, 2.0);
    let wand = world_body(&d, "wand");
    let p = common::vec3(&wand["position_ned"]).unwrap();
    let pose = &r["last"]["bodies/wand/pose"];
    assert!(close(&pose["position"], enu(p), 1e-6), "{pose} vs {wand}");
    // The wand is level: its ENU yaw is π/2 − its NED heading.
    let yaw = std::f64::consts::FRAC_PI_2 - wand["yaw_rad"].as_f64().unwrap();
    let q = [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()];
    let got: Vec<f64> = (0..4)
        .map(|i| pose["orientation"][i].as_f64().unwrap())
        .collect();
    let same = (0..4).all(|i| (got[i] - q[i]).abs() < 1e-6);
    let opposite = (0..4).all(|i| (got[i] + q[i]).abs() < 1e-6);
    assert!(same || opposite, "{pose}: want ±{q:?}");
    assert_eq!(pose["frame_id"], "world");
    assert!(
        (pose["stamp"].as_f64().unwrap() - unix_now()).abs() < 5.0,
        "{pose}"
    );
    let tf = &r["last"]["/tf"];
    for child in ["wand", "drone1"] {
        assert!(
            tf["children"]
                .as_array()
                .unwrap()
                .iter()
                .any(|c| c == child),
            "{tf}"
        );
    }
    let odom = &r["last"]["drone1/odom"];
    assert_eq!(
        (&odom["frame_id"], &odom["child_frame_id"]),
        (&Value::from("world"), &Value::from("drone1")),
        "{odom}"
    );
    let diag = &r["last"]["/diagnostics"]["status"][0];
    assert_eq!(diag["name"], "fieldpilot: drone1", "{diag}");
    assert_eq!(diag["values"]["mode"], "landed", "{diag}");
    assert_eq!(diag["values"]["connected"], "true", "{diag}");

    node_lists_every_endpoint_the_peer_matched(&mut peer);
    fly_from_ros_2(&d, &mut ev, &mut peer);
}

/// `ros_discovery_info` names the node `/fieldpilot`, and lists as its own every endpoint of the
/// daemon that the peer's readers and writers matched: the topics' writers, the goal's reader,
/// each service's request reader and reply writer (what `ros2 node info` shows).
fn node_lists_every_endpoint_the_peer_matched(peer: &mut Peer) {
    let nodes = peer.ask("discovery", 30);
    let node = nodes["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|n| n["name"] == "fieldpilot" && n["namespace"] == "/")
        .unwrap_or_else(|| panic!("no node /fieldpilot in ros_discovery_info: {nodes}"))
        .clone();
    let matched = peer.ask("matched", 30);
    for (kind, expect) in [("writers", 8), ("readers", 4)] {
        let listed: Vec<&str> = node[kind]
            .as_array()
            .unwrap()
            .iter()
            .map(|g| g.as_str().unwrap())
            .collect();
        let topics = matched[kind].as_object().unwrap();
        assert!(topics.len() >= expect, "{kind}: {matched}");
        for (topic, guids) in topics {
            let guids = guids.as_array().unwrap();
            assert!(
                !guids.is_empty(),
                "the daemon's {topic} not matched: {matched}"
            );
            for g in guids {
                let g = g.as_str().unwrap();
                assert!(
                    listed.contains(&g),
                    "the daemon's {kind} {g} on {topic} is not in the node's list {listed:?}"
                );
            }
        }
    }
}

/// Take-off, a goal, a refused second take-off, bad goals, a flood, land: all from ROS 2.
fn fly_from_ros_2(d: &Daemon, ev: &mut Events, peer: &mut Peer) {
    common::ready_to_take_off(ev, "drone1");
    let r = peer.ask("call takeoff", 60);
    assert_eq!(r["reply"]["success"], true, "{r}");
    ev.mode("drone1", "hovering", 30.0);
    let again = peer.ask("call takeoff", 60);
    assert_eq!(again["reply"]["success"], false, "{again}");
    assert!(
        again["reply"]["message"]
            .as_str()
            .unwrap()
            .starts_with("wrong_state"),
        "{again}"
    );
    assert!(
        metric(
            d,
            "fieldpilot_api_rejected_commands_total{error=\"wrong_state\"}"
        ) >= 1.0
    );

    // A goal in ENU: the vehicle tracks the point.
    let goal = [1.0, 0.5, 1.2];
    peer.ask(
        &format!("goal {} {} {} world", goal[0], goal[1], goal[2]),
        30,
    );
    let s = ev.until(
        "drone1 at the ROS 2 goal",
        30.0,
        |_| {},
        |s| {
            s.pos("drone1")
                .is_some_and(|p| common::dist(enu(p), goal) < 0.15)
        },
    );
    assert_eq!(s.mode("drone1"), "tracking");
    let r = peer.ask("read 1", 60);
    assert!(r["counts"]["drone1/setpoint"][0].as_u64() > Some(10), "{r}");
    assert!(
        close(&r["last"]["drone1/odom"]["position"], goal, 0.2),
        "{r}"
    );

    // Bad goals: another frame, not finite, out of range: refused, counted, never flown.
    for bad in ["1 1 1 map", "1 nan 1 world", "1000 0 1 world"] {
        peer.ask(&format!("goal {bad}"), 30);
    }
    common::wait_until("three goals refused", 10, Duration::from_millis(50), || {
        metric(d, "fieldpilot_ros2_goals_refused_total") >= 3.0
    });
    assert_eq!(metric(d, "fieldpilot_ros2_goals_refused_total"), 3.0);

    // A 1 kHz flood: poses keep coming, goals are coalesced, the last one is flown.
    let steps = |d: &Daemon| {
        let (_, v) = d.http("GET", "/vehicles/drone1", None);
        v["link"]["control_steps"].as_u64().unwrap_or(0)
    };
    let steps_before = steps(d);
    let f = peer.ask("goal 0.0 0.0 1.0 world 1000 1000", 60);
    assert!(f["poses_meanwhile"].as_u64() > Some(60), "{f}");
    assert!(metric(d, "fieldpilot_ros2_goals_superseded_total") > 100.0);
    // The loop stepped on every frame of the 120 Hz rig meanwhile (1 s of flood).
    assert!(steps(d) - steps_before > 100, "{}", steps(d) - steps_before);
    ev.until(
        "drone1 at the flood's last goal",
        30.0,
        |_| {},
        |s| {
            s.pos("drone1")
                .is_some_and(|p| common::dist(enu(p), [0.0, 0.0, 1.0]) < 0.15)
        },
    );

    let r = peer.ask("call land", 60);
    assert_eq!(r["reply"]["success"], true, "{r}");
    ev.mode("drone1", "landed", 30.0);
    assert!(metric(d, "fieldpilot_ros2_service_calls_total") >= 3.0);
}

/// With no `[[vehicles]]` the daemon is a mocap → ROS 2 bridge: the rig's bodies on ROS 2.
#[test]
fn a_mocap_only_daemon_is_a_ros_2_bridge() {
    const TEST: &str = "a_mocap_only_daemon_is_a_ros_2_bridge";
    if !common::inside_a_private_network_namespace("tests/ros2.rs", TEST) {
        return;
    }
    let Some(py) = cyclone_python(TEST) else {
        return;
    };
    let d = Daemon::with_config("ros2-bridge.toml", &config(false));
    let mut peer = Peer::start(&py, &["-", "wand", "obstacle1"]);
    let r = peer.read_until_matched(&["bodies/wand/pose", "bodies/obstacle1/pose", "/tf"], 2.0);
    for (topic, name) in [
        ("bodies/wand/pose", "wand"),
        ("bodies/obstacle1/pose", "obstacle1"),
    ] {
        let b = world_body(&d, name);
        let p = common::vec3(&b["position_ned"]).unwrap();
        assert!(
            close(&r["last"][topic]["position"], enu(p), 1e-6),
            "{topic}: {} vs {b}",
            r["last"][topic]
        );
    }
    // Nothing to fly: no vehicle in the diagnostics.
    let diag = &r["last"]["/diagnostics"]["status"];
    assert!(diag.as_array().is_none_or(|a| a.is_empty()), "{diag}");
    the_node_threads_wait_for_the_loop(d.process.0.id());
}

/// The node's thread and the ones RustDDS started for it run `SCHED_BATCH` (a woken thread
/// does not preempt a step in progress); the loop and the runtime stay under normal
/// scheduling. Read from `/proc/PID/task/*/stat` (field 41, the policy: 0 normal, 3 batch).
fn the_node_threads_wait_for_the_loop(pid: u32) {
    let mut policies = Vec::new();
    for t in std::fs::read_dir(format!("/proc/{pid}/task")).unwrap() {
        let stat = std::fs::read_to_string(t.unwrap().path().join("stat")).unwrap();
        let (name, rest) = stat.split_once(" (").unwrap().1.rsplit_once(") ").unwrap();
        // `rest` starts at field 3; the policy is field 41.
        let policy: u32 = rest.split(' ').nth(38).unwrap().parse().unwrap();
        policies.push((name.to_string(), policy));
    }
    let of = |prefix: &str| -> Vec<u32> {
        policies
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, p)| *p)
            .collect()
    };
    for dds in ["ros2", "RustDDS"] {
        let p = of(dds);
        assert!(
            !p.is_empty() && p.iter().all(|&p| p == 3),
            "{dds}: {policies:?}"
        );
    }
    let main_threads = of("fieldpilot");
    assert!(
        !main_threads.is_empty() && main_threads.iter().all(|&p| p == 0),
        "{policies:?}"
    );
}
