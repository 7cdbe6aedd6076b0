//! NatNet against programs this project did not write, and multicast for real:
//!
//! - python_natnet (PyPI `natnet`) reads the mock rig in unicast (frames from the rig's data port
//!   to the client's command socket, as Motive sends them);
//! - inside a private network namespace that the test creates (`unshare -rn`: a new user and
//!   network namespace, only its own loopback, with multicast on and a route for 224.0.0.0/4), the
//!   mock rig streams multicast as Motive's default does, the daemon reads it and flies the mock
//!   vehicle through take-off, hover and landing, and libmotioncapture (PyPI `motioncapture`,
//!   Crazyswarm2's reader) reads the same group beside it.
//!
//! The Python peers need `natnet`, `motioncapture` and `numpy` (`FIELDPILOT_PEER_PYTHON`, else
//! `FIELDPILOT_GCS_PYTHON`, else `python3`); `.ci/run` installs them into its virtualenv and sets
//! `FIELDPILOT_MOCAP_PEER_TESTS=1` and `FIELDPILOT_NETNS_TESTS=1`, which make these tests
//! mandatory. Without them each test says loudly what it skipped.

mod common;

use common::{http, Daemon, Events, Killed, MockLab, BIN};
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const MULTICAST_GROUP: &str = "239.255.42.99";

fn peer_python(test: &str) -> Option<PathBuf> {
    common::python_with(
        &["FIELDPILOT_PEER_PYTHON", "FIELDPILOT_GCS_PYTHON"],
        "natnet, motioncapture, numpy",
        &format!("tests/natnet_peers.rs {test}"),
        "FIELDPILOT_MOCAP_PEER_TESTS",
    )
}

fn script(name: &str) -> String {
    format!("{}/tests/peers/{name}", env!("CARGO_MANIFEST_DIR"))
}

/// Runs a peer script with a bound on its run time; returns its one JSON line.
fn run_peer(py: &PathBuf, args: &[&str], secs: u64) -> Value {
    let mut child = Killed(
        Command::new(py)
            .args(args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start the peer"),
    );
    let t0 = Instant::now();
    while child.0.try_wait().ok().flatten().is_none() {
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "{args:?} did not finish in {secs} s"
        );
        std::thread::sleep(Duration::from_millis(50)); // polling a child process: no event
    }
    let mut out = String::new();
    let mut err = String::new();
    use std::io::Read as _;
    if let Some(o) = child.0.stdout.as_mut() {
        let _ = o.read_to_string(&mut out);
    }
    if let Some(e) = child.0.stderr.as_mut() {
        let _ = e.read_to_string(&mut err);
    }
    let status = child.0.wait().expect("peer status");
    assert!(status.success(), "{args:?} failed: {status}\n{out}\n{err}");
    serde_json::from_str(out.lines().last().unwrap_or(""))
        .unwrap_or_else(|e| panic!("{args:?} printed no JSON ({e}): {out}\n{err}"))
}

/// `fieldpilot mock` with only a rig (no vehicles): returns it and its command address.
fn rig_only(args: &[&str]) -> (Killed, SocketAddr) {
    let mut child = Command::new(BIN)
        .args(["mock", "--scenario", "static-obstacle", "--duration", "60"])
        .args(args)
        .stdout(Stdio::piped())
        .spawn()
        .expect("start fieldpilot mock");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout"))
        .read_line(&mut line)
        .expect("the mock's first line");
    // "mock rig: NatNet 4.1 on 127.0.0.1:PORT (…) at …"
    let addr = line
        .split_whitespace()
        .nth(5)
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| panic!("no address in {line:?}"));
    (Killed(child), addr)
}

/// NED position of a pose the rig streams Y-up (Motive's default): north = x, east = z,
/// down = -y.
fn y_up_to_ned(p: &Value) -> [f64; 3] {
    let c = |i: usize| p[i].as_f64().expect("a coordinate");
    [c(0), c(2), -c(1)]
}

/// The daemon's (or a reference reader's) bodies as name → NED position.
fn world_bodies(addr: &str) -> Vec<(String, [f64; 3])> {
    let (_, w) = http(addr, "GET", "/world", None);
    w["bodies"]
        .as_array()
        .map(|a| {
            a.iter()
                .filter_map(|b| {
                    Some((
                        b["name"].as_str()?.to_string(),
                        common::vec3(&b["position_ned"])?,
                    ))
                })
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn python_natnet_reads_the_unicast_rig() {
    let Some(py) = peer_python("python_natnet_reads_the_unicast_rig") else {
        return;
    };
    for version in ["3.1", "4.0", "4.1"] {
        let (_rig, addr) = rig_only(&[
            "--natnet",
            "127.0.0.1:0",
            "--natnet-data-port",
            "0",
            "--natnet-version",
            version,
        ]);
        let out = run_peer(&py, &[&script("natnet_client.py"), &addr.to_string()], 30);
        assert!(
            out["version"]
                .as_str()
                .is_some_and(|v| v.starts_with(version)),
            "{version}: {out}"
        );
        assert!(out["frames"].as_u64().is_some_and(|n| n >= 60), "{out}");
        let names: Vec<&str> = out["names"]
            .as_object()
            .map(|m| m.values().filter_map(Value::as_str).collect())
            .unwrap_or_default();
        for n in ["drone1", "target", "obstacle1"] {
            assert!(names.contains(&n), "{version}: {n} in MODELDEF {names:?}");
        }
        // The static obstacle where the scenario puts it (NED, from `fieldpilot mock`'s own
        // reader in tests/mocap.rs: the rig streams the scenario's bodies).
        let bodies = out["bodies"].as_array().expect("bodies");
        let obstacle = bodies
            .iter()
            .find(|b| b["name"] == "obstacle1")
            .unwrap_or_else(|| panic!("{version}: obstacle1 in the last frame: {out}"));
        assert_eq!(obstacle["tracked"], true);
        let q: Vec<f64> = obstacle["quat_xyzw"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        assert!(
            (q.iter().map(|c| c * c).sum::<f64>() - 1.0).abs() < 1e-4,
            "{q:?}"
        );
        let expected = reference_obstacle(addr);
        let seen = y_up_to_ned(&obstacle["pos"]);
        assert!(
            common::dist(seen, expected) < 1e-4,
            "{version}: python_natnet sees obstacle1 at {seen:?}, fieldpilot's reader at {expected:?}"
        );
    }
}

/// Where fieldpilot's own NatNet reader (the library's client) sees `obstacle1` on the rig.
fn reference_obstacle(rig: SocketAddr) -> [f64; 3] {
    use fieldpilot::mocap::ingest::{run_natnet, SourceConfig};
    use fieldpilot::mocap::world::{World, WorldConfig, WorldSnapshot};
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let (tx, mut rx) = tokio::sync::watch::channel(WorldSnapshot::default());
        let cancel = tokio_util::sync::CancellationToken::new();
        let cfg = SourceConfig {
            server: rig,
            bind: "127.0.0.1:0".parse().unwrap(),
            ..SourceConfig::default()
        };
        let world = World::new(WorldConfig::default());
        tokio::spawn(run_natnet(
            cfg,
            world,
            tx,
            tokio::time::Instant::now(),
            cancel.clone(),
        ));
        let p = tokio::time::timeout(Duration::from_secs(10), async {
            loop {
                if let Some(b) = rx.borrow_and_update().body("obstacle1") {
                    return [b.pos.x, b.pos.y, b.pos.z];
                }
                rx.changed().await.expect("reader running");
            }
        })
        .await
        .expect("fieldpilot's reader sees obstacle1");
        cancel.cancel();
        p
    })
}

#[test]
fn natnet_multicast_in_a_private_network_namespace() {
    const TEST: &str = "natnet_multicast_in_a_private_network_namespace";
    if !common::inside_a_private_network_namespace("tests/natnet_peers.rs", TEST) {
        return;
    }
    // libmotioncapture parses frames without the NatNet 4.1 section sizes: the rig streams 4.0,
    // which both it and fieldpilot read.
    let mock = MockLab::start_with(
        &[
            "--natnet",
            "127.0.0.1:0",
            "--natnet-multicast",
            MULTICAST_GROUP,
            "--natnet-data-port",
            "1511",
            "--natnet-version",
            "4.0",
        ],
        1,
        &["--flavour", "px4", "--position-source", "external"],
    );
    let cfg = std::fs::read_to_string(format!(
        "{}/config/docker-mock-lab.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .expect("config/docker-mock-lab.toml")
    .replace("172.28.0.11:1510", &mock.natnet)
    .replace("172.28.0.11:14540", &mock.links[0])
    .replace("0.0.0.0:0", "127.0.0.1:0")
    .replace(
        "[[mocap.world.bodies]]\nname = \"drone1\"",
        &format!(
            "[mocap.source.multicast]\ngroup = \"{MULTICAST_GROUP}\"\ninterface = \"127.0.0.1\"\n\
             data_port = 1511\n\n[[mocap.world.bodies]]\nname = \"drone1\""
        ),
    );
    assert!(cfg.contains("[mocap.source.multicast]"), "{cfg}");
    let path = common::temp_file("netns-multicast.toml", &cfg);
    let daemon = Daemon::start(&["--config", path.to_str().unwrap()], None);
    let mut ev = Events::open(&daemon.addr);
    let s = common::take_off(&daemon, &mut ev, "drone1", 1.0);
    assert!(s.pos("drone1").is_some_and(|p| p[2] < -0.8), "hovering");

    // libmotioncapture on the same group and port, beside the daemon (both bind with
    // SO_REUSEADDR, as NatNet clients on one machine must).
    if let Some(py) = peer_python(TEST) {
        let out = run_peer(
            &py,
            &[
                &script("motioncapture_client.py"),
                &mock.natnet,
                "127.0.0.1",
                "60",
            ],
            30,
        );
        let bodies = out["bodies"].as_object().expect("bodies");
        for n in ["drone1", "target", "obstacle1"] {
            assert!(bodies.contains_key(n), "libmotioncapture sees {n}: {out}");
        }
        let seen = y_up_to_ned(&bodies["obstacle1"]["pos"]);
        let daemon_sees = world_bodies(&daemon.addr)
            .into_iter()
            .find(|(n, _)| n == "obstacle1")
            .map(|(_, p)| p)
            .expect("the daemon sees obstacle1");
        assert!(
            common::dist(seen, daemon_sees) < 1e-4,
            "libmotioncapture sees obstacle1 at {seen:?}, the daemon at {daemon_sees:?}"
        );
    }

    let (_, w) = daemon.http("GET", "/world", None);
    assert!(
        w["mocap"]["frames"].as_u64().is_some_and(|n| n > 100),
        "{w}"
    );
    assert_eq!(w["mocap"]["foreign_datagrams"], 0, "{w}");
    let (code, e) = daemon.http("POST", "/vehicles/drone1/land", None);
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "landed", 40.0);
}
