//! Mocap ingest over real loopback sockets: the NatNet client against the mock rig (handshake,
//! names, NED mapping, every version, rig restart, dropout), and the fieldpilot-json source.
//! Every wait is bounded and awaits an event (a new snapshot), never a fixed sleep.

use fieldpilot::geometry::{AxisMap, Quat, UpAxis, Vec3};
use fieldpilot::mocap::ingest::{run_json, run_natnet, SourceConfig};
use fieldpilot::mocap::natnet::Version;
use fieldpilot::mocap::world::{BodyConfig, Reject, Role, World, WorldConfig, WorldSnapshot};
use fieldpilot::mock::rig::{run_json_emitter, Rig, RigBody, RigConfig};
use std::time::Duration;
use tokio::net::UdpSocket;
use tokio::sync::watch;
use tokio::time::{timeout, Instant};
use tokio_util::sync::CancellationToken;

fn world() -> World {
    World::new(WorldConfig {
        bodies: vec![
            BodyConfig {
                name: Some("drone1".into()),
                id: None,
                role: Role::Vehicle,
                radius_m: 0.0,
                tracker: None,
            },
            BodyConfig {
                name: Some("pole".into()),
                id: None,
                role: Role::Obstacle,
                radius_m: 0.1,
                tracker: None,
            },
        ],
        ..WorldConfig::default()
    })
}

fn bodies(x: f64) -> Vec<RigBody> {
    vec![
        RigBody {
            id: 1,
            name: "drone1".into(),
            pos: Vec3::new(x, 2.0, -1.0),
            att: Quat::from_euler_angles(0.0, 0.0, 0.5),
            tracked: true,
        },
        RigBody {
            id: 2,
            name: "pole".into(),
            pos: Vec3::new(-1.0, 0.5, -1.5),
            att: Quat::identity(),
            tracked: true,
        },
    ]
}

/// Waits (bounded) until a snapshot satisfies `pred`.
async fn until(
    rx: &mut watch::Receiver<WorldSnapshot>,
    what: &str,
    pred: impl Fn(&WorldSnapshot) -> bool,
) -> WorldSnapshot {
    let r = timeout(Duration::from_secs(10), async {
        loop {
            if pred(&rx.borrow_and_update()) {
                return rx.borrow().clone();
            }
            if rx.changed().await.is_err() {
                panic!("publisher gone while waiting for {what}");
            }
        }
    })
    .await;
    r.unwrap_or_else(|_| panic!("timed out waiting for {what}"))
}

struct Client {
    rx: watch::Receiver<WorldSnapshot>,
    cancel: CancellationToken,
    base: Instant,
}

fn start_client(server: std::net::SocketAddr, version: Option<&str>) -> Client {
    let cfg = SourceConfig {
        server,
        bind: "127.0.0.1:0".parse().unwrap(),
        version: version.map(str::to_string),
        server_timeout_s: 0.5,
        ..SourceConfig::default()
    };
    let (tx, rx) = watch::channel(WorldSnapshot::default());
    let cancel = CancellationToken::new();
    let base = Instant::now();
    tokio::spawn(run_natnet(cfg, world(), tx, base, cancel.clone()));
    Client { rx, cancel, base }
}

#[tokio::test]
async fn natnet_handshake_names_and_ned_mapping_for_every_version() {
    for v in [Version::V3_0, Version::V3_1, Version::V4_0, Version::V4_1] {
        let rig = Rig::spawn(
            RigConfig {
                version: v,
                ..RigConfig::default()
            },
            bodies(1.0),
        )
        .await
        .unwrap();
        let mut c = start_client(rig.addr, None);
        let s = until(&mut c.rx, "named bodies", |s| {
            s.body("drone1").is_some() && s.body("pole").is_some() && s.stats.frames > 30
        })
        .await;
        let d = s.body("drone1").unwrap();
        assert_eq!(d.role, Some(Role::Vehicle), "{v}");
        assert!(
            (d.pos - Vec3::new(1.0, 2.0, -1.0)).norm() < 1e-5,
            "{v}: {:?}",
            d.pos
        );
        assert!((d.yaw - 0.5).abs() < 1e-5, "{v}: yaw {}", d.yaw);
        assert!(d.vel.norm() < 0.01);
        let p = s.body("pole").unwrap();
        assert_eq!((p.role, p.radius_m), (Some(Role::Obstacle), 0.1));
        assert!(s.stats.rate_hz > 60.0, "{v}: {} Hz", s.stats.rate_hz);
        assert_eq!(s.stats.decode_errors, 0, "{v}");
        c.cancel.cancel();
        rig.stop().await;
    }
}

#[tokio::test]
async fn a_client_may_ask_for_an_older_bitstream() {
    let rig = Rig::spawn(RigConfig::default(), bodies(0.0)).await.unwrap();
    let mut c = start_client(rig.addr, Some("3.0"));
    let s = until(&mut c.rx, "frames", |s| s.body("drone1").is_some()).await;
    assert_eq!(s.stats.decode_errors, 0);
    c.cancel.cancel();
    rig.stop().await;
}

#[tokio::test]
async fn the_client_recovers_when_the_rig_restarts() {
    let rig = Rig::spawn(RigConfig::default(), bodies(1.0)).await.unwrap();
    let addr = rig.addr;
    let mut c = start_client(addr, None);
    until(&mut c.rx, "first rig", |s| s.body("drone1").is_some()).await;
    rig.stop().await;
    // A new Motive on the same port, with the drone elsewhere and its frame counter restarted.
    let rig = Rig::spawn(
        RigConfig {
            bind: addr,
            ..RigConfig::default()
        },
        bodies(3.0),
    )
    .await
    .unwrap();
    let s = until(&mut c.rx, "second rig", |s| {
        s.body("drone1")
            .is_some_and(|d| (d.pos.x - 3.0).abs() < 1e-5)
    })
    .await;
    // The reconnect was recognised as a restarted source, so its restarted frame counter was not
    // taken for out-of-order frames.
    assert_eq!(s.stats.restarts, 1);
    assert_eq!(s.stats.rejected.get(&Reject::OutOfOrderFrame), None);
    c.cancel.cancel();
    rig.stop().await;
}

#[tokio::test]
async fn a_dropout_makes_the_body_stale_within_a_frame_of_the_timeout() {
    let rate = 120.0;
    let rig = Rig::spawn(
        RigConfig {
            rate_hz: rate,
            ..RigConfig::default()
        },
        bodies(1.0),
    )
    .await
    .unwrap();
    let mut c = start_client(rig.addr, None);
    until(&mut c.rx, "bodies", |s| {
        s.body("drone1").is_some() && s.stats.frames > 10
    })
    .await;
    let timeout_s = world().config().timeout_s;
    // The drone's markers are occluded: Motive keeps streaming it, untracked.
    let mut occluded = bodies(1.0);
    occluded[0].tracked = false;
    let dropped_at = c.base.elapsed().as_secs_f64();
    rig.set_bodies(occluded);
    // The snapshot keeps coming (the pole is still tracked); wait until the drone is stale.
    let base = c.base;
    let s = until(&mut c.rx, "stale drone", move |s| {
        let now = base.elapsed().as_secs_f64();
        s.body("drone1")
            .is_some_and(|d| !d.is_fresh(now, timeout_s))
    })
    .await;
    let d = s.body("drone1").unwrap();
    // Its last accepted sample arrived no later than one frame period after the dropout began,
    // so it turns stale within one frame period of the configured timeout.
    let period = 1.0 / rate;
    assert!(
        d.received_s <= dropped_at + period + 0.02,
        "{} vs {dropped_at}",
        d.received_s
    );
    assert!(
        s.stats.rejected.values().sum::<u64>() > 0,
        "untracked samples counted"
    );
    assert!(s
        .body("pole")
        .unwrap()
        .is_fresh(c.base.elapsed().as_secs_f64(), timeout_s));
    c.cancel.cancel();
    rig.stop().await;
}

#[tokio::test]
async fn json_source_over_loopback_and_garbage_is_counted() {
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let addr = sock.local_addr().unwrap();
    let (tx, mut rx) = watch::channel(WorldSnapshot::default());
    let cancel = CancellationToken::new();
    let map = AxisMap {
        up: UpAxis::Z,
        yaw_offset: 0.0,
    };
    tokio::spawn(run_json(
        sock,
        map,
        fieldpilot::mocap::ingest::JsonSenders::new(Vec::new(), 2.0),
        world(),
        tx,
        Instant::now(),
        cancel.clone(),
    ));
    // Garbage first: counted, and the receiver keeps going.
    let raw = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    for junk in [&b"\xff\xfe garbage"[..], b"{\"t\": 1}", b"[]"] {
        raw.send_to(junk, addr).await.unwrap();
    }
    until(&mut rx, "decode errors", |s| s.stats.decode_errors == 3).await;
    let (btx, brx) = watch::channel(bodies(0.5));
    tokio::spawn(run_json_emitter(addr, 100.0, brx, cancel.clone()));
    let s = until(&mut rx, "json bodies", |s| {
        s.body("drone1").is_some() && s.stats.frames > 5
    })
    .await;
    // The emitter says its numbers are NED, overriding the receiver's z-up default.
    let d = s.body("drone1").unwrap();
    assert!(
        (d.pos - Vec3::new(0.5, 2.0, -1.0)).norm() < 1e-9,
        "{:?}",
        d.pos
    );
    assert!((d.yaw - 0.5).abs() < 1e-9);
    // Motion shows up as velocity: the drone moves north at 1 m/s.
    let t0 = Instant::now();
    let mover = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        loop {
            tick.tick().await;
            btx.send_replace(bodies(0.5 + t0.elapsed().as_secs_f64()));
        }
    });
    until(&mut rx, "velocity", |s| {
        s.body("drone1")
            .is_some_and(|d| (d.vel.x - 1.0).abs() < 0.1 && d.vel.y.abs() < 0.1)
    })
    .await;
    mover.abort();
    cancel.cancel();
}

/// A frame that waited in the socket while the reader's thread was busy (a long step, a
/// preemption) is timed at its arrival, not when it was read: its age, the mocap-loss clocks
/// and `fieldpilot_mocap_to_setpoint_seconds` count the wait.
#[tokio::test]
async fn a_frame_that_waited_to_be_read_is_timed_at_its_arrival() {
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let addr = sock.local_addr().unwrap();
    let (tx, mut rx) = watch::channel(WorldSnapshot::default());
    let cancel = CancellationToken::new();
    let base = Instant::now();
    let waits = std::sync::Arc::new(fieldpilot::timing::Samples::default());
    tokio::spawn(run_json(
        sock,
        AxisMap {
            up: UpAxis::Z,
            yaw_offset: 0.0,
        },
        fieldpilot::mocap::ingest::JsonSenders::new(Vec::new(), 2.0),
        world().with_read_waits(waits.clone()),
        tx,
        base,
        cancel.clone(),
    ));
    let emitter = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut late_by = Vec::new();
    // Linux switches its receive stamping on a moment after the first socket asks for it (a
    // deferred switch: until then a datagram is stamped when read), so a few frames.
    for frame in 1..=50 {
        let datagram = format!(
            r#"{{"t": {frame}.0, "frame": {frame}, "axes": "ned", "bodies": [{{"name": "drone1", "pos": [{frame}.0, 0.0, -1.0]}}]}}"#
        );
        emitter.send_to(datagram.as_bytes(), addr).unwrap();
        let sent_s = base.elapsed().as_secs_f64();
        match read_40ms_late(&mut rx, sent_s, f64::from(frame), &waits).await {
            Ok(()) => return cancel.cancel(),
            Err(late) => late_by.push(late),
        }
    }
    panic!("every frame was timed when read, not on arrival: {late_by:?}");
}

/// Blocks this thread — the reading task's — for 40 ms after the frame putting drone1
/// `north_m` north was sent (at `sent_s`), then waits for the frame: `Ok` when it was timed at
/// its arrival (within 10 ms of its send), its wait then counted
/// (`fieldpilot_mocap_read_wait_seconds`); else how late it was timed.
async fn read_40ms_late(
    rx: &mut watch::Receiver<WorldSnapshot>,
    sent_s: f64,
    north_m: f64,
    waits: &fieldpilot::timing::Samples,
) -> Result<(), f64> {
    std::thread::sleep(Duration::from_millis(40));
    let s = until(rx, "the frame", |s| {
        s.body("drone1")
            .is_some_and(|d| (d.pos.x - north_m).abs() < 1e-9)
    })
    .await;
    let late = s.body("drone1").unwrap().received_s - sent_s;
    if late >= 0.01 {
        return Err(late);
    }
    let w = waits.summary();
    assert!(w.max_ever >= 0.039, "the wait is counted: {w:?}");
    Ok(())
}

/// A hand-written VRPN server's side of a session (on the test's own thread): the client
/// accepted, cookies exchanged, tracker `drone1` (sender 0, type 0 Pos_Quat) announced.
fn vrpn_session(listener: &std::net::TcpListener) -> std::net::TcpStream {
    use fieldpilot::mocap::vrpn;
    use std::io::{Read, Write};
    let (mut s, _) = listener.accept().unwrap();
    s.set_nodelay(true).unwrap();
    let mut cookie = [0u8; vrpn::COOKIE_LEN];
    s.write_all(vrpn::COOKIE).unwrap();
    s.read_exact(&mut cookie).unwrap();
    let mut out = Vec::new();
    vrpn::encode_description(vrpn::TYPE_DESCRIPTION, 0, vrpn::POS_QUAT, 0, 0, &mut out);
    vrpn::encode_description(vrpn::SENDER_DESCRIPTION, 0, "drone1", 0, 0, &mut out);
    s.write_all(&out).unwrap();
    s
}

/// The same over VRPN's TCP: a report that waited in the socket while the reader's thread was
/// busy is timed at its arrival (the kernel's stamp of the segment), not at the read.
#[tokio::test(flavor = "current_thread")]
async fn a_vrpn_report_that_waited_to_be_read_is_timed_at_its_arrival() {
    use fieldpilot::mocap::vrpn::{self, Header, PosQuat};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let server = listener.local_addr().unwrap();
    // The server: its own thread (not this runtime's), one report per frame asked for.
    let (ask, asked) = std::sync::mpsc::channel::<i32>();
    std::thread::spawn(move || {
        use std::io::Write;
        let (mut s, mut out) = (vrpn_session(&listener), Vec::new());
        while let Ok(frame) = asked.recv() {
            out.clear();
            let r = PosQuat {
                sensor: 0,
                pos: [f64::from(frame) * 0.01, 0.0, 1.0],
                quat: [0.0, 0.0, 0.0, 1.0],
            };
            let h = Header {
                sec: frame,
                usec: 0,
                sender: 0,
                kind: 0,
            };
            vrpn::encode_message(h, frame as u32, &vrpn::encode_pos_quat(&r), &mut out);
            if s.write_all(&out).is_err() {
                return;
            }
        }
    });
    let cfg = fieldpilot::mocap::MocapConfig::from_toml_str(&format!(
        "[source]\nkind = \"vrpn\"\nserver = \"{server}\"\nup_axis = \"z\"\n"
    ))
    .unwrap();
    let (tx, mut rx) = watch::channel(WorldSnapshot::default());
    let cancel = CancellationToken::new();
    let base = Instant::now();
    let waits = std::sync::Arc::new(fieldpilot::timing::Samples::default());
    tokio::spawn(fieldpilot::mocap::vrpn_source::run_vrpn(
        cfg.source,
        Vec::new(),
        world().with_read_waits(waits.clone()),
        tx,
        base,
        cancel.clone(),
    ));
    let mut late_by = Vec::new();
    // As over UDP, Linux stamps on arrival a moment after the first socket asks: a few frames.
    for frame in 1..=50 {
        ask.send(frame).unwrap();
        let sent_s = base.elapsed().as_secs_f64();
        match read_40ms_late(&mut rx, sent_s, f64::from(frame) * 0.01, &waits).await {
            Ok(()) => return cancel.cancel(),
            Err(late) => late_by.push(late),
        }
    }
    panic!("every report was timed when read, not on arrival: {late_by:?}");
}

/// A VRPN server that stamps its reports with its own clock (a different epoch): a report sent
/// 15 ms after it was captured is timed at its capture on the daemon's clock — its arrival less
/// the delay it had beyond the fastest reports — once the server's clock is known
/// (`mocap::capture`), where the arrival alone would put it 15 ms late.
#[tokio::test(flavor = "current_thread")]
async fn a_vrpn_report_sent_late_is_timed_by_its_own_timestamp() {
    use fieldpilot::mocap::vrpn::{self, Header, PosQuat};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let server = listener.local_addr().unwrap();
    // The server's thread: 150 reports at 100 Hz stamped when taken, then a last one (1 cm
    // further north) held 15 ms between its stamp and its write.
    std::thread::spawn(move || {
        use std::io::Write;
        let (mut s, mut out) = (vrpn_session(&listener), Vec::new());
        // The server's clock: Unix time, as `vrpn_gettimeofday`.
        let epoch = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap();
        let t0 = std::time::Instant::now();
        for i in 0..=150u32 {
            let taken = epoch + t0.elapsed();
            if i == 150 {
                std::thread::sleep(Duration::from_millis(15));
            }
            let r = PosQuat {
                sensor: 0,
                pos: [if i == 150 { 1.01 } else { 1.0 }, 0.0, 1.0],
                quat: [0.0, 0.0, 0.0, 1.0],
            };
            let h = Header {
                sec: taken.as_secs() as i32,
                usec: taken.subsec_micros() as i32,
                sender: 0,
                kind: 0,
            };
            out.clear();
            vrpn::encode_message(h, i, &vrpn::encode_pos_quat(&r), &mut out);
            if s.write_all(&out).is_err() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_secs(10));
    });
    let cfg = fieldpilot::mocap::MocapConfig::from_toml_str(&format!(
        "[source]\nkind = \"vrpn\"\nserver = \"{server}\"\nup_axis = \"z\"\n"
    ))
    .unwrap();
    let (tx, mut rx) = watch::channel(WorldSnapshot::default());
    let cancel = CancellationToken::new();
    tokio::spawn(fieldpilot::mocap::vrpn_source::run_vrpn(
        cfg.source,
        Vec::new(),
        world(),
        tx,
        Instant::now(),
        cancel.clone(),
    ));
    // Before it: the reports written as they were stamped are timed at their arrival (to
    // within a preemption of the server's thread between its stamp and its write).
    let s = until(&mut rx, "the server's clock known", |s| {
        s.stats.frames > 120
    })
    .await;
    let d = s.body("drone1").unwrap();
    assert!((d.received_s - d.captured_s).abs() < 0.010, "{d:?}");
    let s = until(&mut rx, "the late report", |s| {
        s.body("drone1")
            .is_some_and(|d| (d.pos.x - 1.01).abs() < 1e-9)
    })
    .await;
    let d = s.body("drone1").unwrap();
    let late = d.received_s - d.captured_s;
    assert!(
        (0.012..=fieldpilot::mocap::capture::MAX_CORRECTION_S).contains(&late),
        "the report held 15 ms is timed {late} s before its arrival"
    );
    cancel.cancel();
}

#[test]
fn the_shipped_mocap_config_loads_and_bad_keys_are_named() {
    use fieldpilot::mocap::MocapConfig;
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/mocap.toml");
    let cfg = MocapConfig::from_toml_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    assert_eq!(cfg.world.bodies.len(), 3);
    assert_eq!(cfg.world.bodies[2].role, Role::Obstacle);
    assert_eq!(cfg.source.axis_map().up, UpAxis::Y);
    // QTM's axes are z up unless the config says otherwise; VRPN follows Motive (y up).
    for (src, up) in [
        ("[source]\nkind = \"qtm\"\n", UpAxis::Z),
        ("[source]\nkind = \"qtm\"\nup_axis = \"y\"\n", UpAxis::Y),
        ("[source]\nkind = \"vrpn\"\n", UpAxis::Y),
        (
            "[source]\nkind = \"vrpn\"\nup_axis = \"z\"\nsensor = 1\n",
            UpAxis::Z,
        ),
    ] {
        let c = MocapConfig::from_toml_str(src).unwrap();
        assert_eq!(c.source.axis_map().up, up, "{src}");
    }
    for (src, key) in [
        ("[source]\nup_axis = \"x\"\n", "source.up_axis"),
        ("[world]\ntimeout_s = -1.0\n", "world.timeout_s"),
        ("[source]\nversion = \"2.9\"\n", "source.version"),
        ("[[world.bodies]]\nrole = \"target\"\n", "world.bodies[0]"),
        ("[world]\ntimeuot_s = 1.0\n", "world.timeuot_s"),
    ] {
        let e = MocapConfig::from_toml_str(src).unwrap_err();
        assert_eq!(e.key(), Some(key), "{src}: {e}");
    }
}

#[tokio::test]
async fn fieldpilot_mock_serves_natnet_to_a_client() {
    use std::io::{BufRead, BufReader};
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_fieldpilot"))
        .args([
            "mock",
            "--natnet",
            "127.0.0.1:0",
            "--natnet-data-port",
            "0",
            "--natnet-version",
            "3.1",
            "--duration",
            "20",
        ])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("start fieldpilot mock");
    let stdout = child.stdout.take().expect("stdout");
    let line = tokio::task::spawn_blocking(move || {
        let mut line = String::new();
        BufReader::new(stdout).read_line(&mut line).map(|_| line)
    })
    .await
    .unwrap()
    .unwrap();
    // "mock rig: NatNet 3.1 on 127.0.0.1:PORT at …"
    let addr: std::net::SocketAddr = line
        .split_whitespace()
        .nth(5)
        .and_then(|a| a.parse().ok())
        .unwrap_or_else(|| panic!("no address in {line:?}"));
    let mut c = start_client(addr, None);
    let s = until(&mut c.rx, "the mock's drone moving", |s| {
        s.body("drone1").is_some_and(|d| d.vel.norm() > 0.1) && s.body("obstacle1").is_some()
    })
    .await;
    assert_eq!(s.body("drone1").unwrap().role, Some(Role::Vehicle));
    assert_eq!(s.stats.decode_errors, 0);
    c.cancel.cancel();
    let _ = child.kill();
    let _ = child.wait();
}

/// A server that behaves as Motive does in unicast: replies from its command socket, frames only
/// from its data socket (the port SERVERINFO advertises). A third socket on the same host sends
/// valid frames with another pose: they are dropped and counted, and never reach the world.
#[tokio::test]
async fn natnet_frames_from_the_advertised_data_port_are_read_and_a_third_sender_is_not() {
    use fieldpilot::mocap::natnet::{self, msg, Frame, ModelName, RigidBody, ServerInfo};
    let cmd = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let data = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let rogue = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let data_port = data.local_addr().unwrap().port();
    let mut c = start_client(cmd.local_addr().unwrap(), None);
    let v = Version::V4_1;
    let mut buf = vec![0u8; 2048];
    let (_, client) = timeout(Duration::from_secs(5), cmd.recv_from(&mut buf))
        .await
        .expect("NAT_CONNECT")
        .unwrap();
    let info = ServerInfo {
        app_name: "Motive".into(),
        app_version: [3, 1, 0, 0],
        natnet_version: [4, 1, 0, 0],
        clock_hz: 10_000_000,
        data_port,
        multicast: false,
        multicast_group: [239, 255, 42, 99],
    };
    cmd.send_to(&natnet::encode_server_info(&info), client)
        .await
        .unwrap();
    let models = vec![ModelName {
        id: 1,
        name: "drone1".into(),
    }];
    let replies = tokio::spawn(async move {
        let mut buf = vec![0u8; 2048];
        while let Ok((n, from)) = cmd.recv_from(&mut buf).await {
            if natnet::split_header(&buf[..n]).is_ok_and(|(id, _)| id == msg::REQUEST_MODELDEF) {
                let _ = cmd
                    .send_to(&natnet::encode_modeldef(&models, v), from)
                    .await;
            }
        }
    });
    let frame = |n: i32, x: f32| Frame {
        frame_number: n,
        bodies: vec![RigidBody {
            id: 1,
            pos: [x, 1.0, 0.0],
            quat: [0.0, 0.0, 0.0, 1.0],
            error: 0.0,
            tracked: true,
        }],
        timestamp_s: f64::from(n) / 100.0,
        ..Frame::default()
    };
    let streams = tokio::spawn(async move {
        let mut out = Vec::new();
        for n in 1..2000 {
            natnet::encode_frame(&frame(n, 0.5), v, &mut out);
            let _ = data.send_to(&out, client).await;
            natnet::encode_frame(&frame(n, 9.0), v, &mut out);
            rogue.send_to(&out, client).await.expect("rogue send");
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    });
    let s = until(&mut c.rx, "frames from the data port", |s| {
        if let Some(d) = s.body("drone1") {
            // The server's body is 1.1 m from the origin; the rogue's 9 m must never appear.
            assert!(
                d.pos.norm() < 2.0,
                "a third sender's pose got in: {:?}",
                d.pos
            );
        }
        s.stats.frames > 50 && s.stats.foreign_datagrams > 50
    })
    .await;
    let d = s.body("drone1").expect("drone1 named from MODELDEF");
    assert!((d.pos.norm() - 1.25f64.sqrt()).abs() < 1e-6, "{:?}", d.pos);
    assert_eq!(s.stats.decode_errors, 0);
    c.cancel.cancel();
    streams.abort();
    replies.abort();
}

#[test]
fn the_natnet_server_is_its_ip_on_the_command_or_the_data_port() {
    use fieldpilot::mocap::ingest::is_from_server;
    let server: std::net::SocketAddr = "10.0.0.5:1510".parse().unwrap();
    let at = |s: &str| s.parse::<std::net::SocketAddr>().unwrap();
    assert!(is_from_server(at("10.0.0.5:1510"), server, 1511));
    assert!(is_from_server(at("10.0.0.5:1511"), server, 1511));
    assert!(is_from_server(at("[::ffff:10.0.0.5]:1511"), server, 1511));
    assert!(!is_from_server(at("10.0.0.5:1512"), server, 1511));
    assert!(!is_from_server(at("10.0.0.6:1510"), server, 1511));
    assert!(!is_from_server(at("10.0.0.6:1511"), server, 1511));
}

#[tokio::test]
async fn the_mock_rig_sends_frames_from_the_data_port_it_advertises() {
    use fieldpilot::mocap::natnet::{self, msg};
    let rig = Rig::spawn(RigConfig::default(), bodies(0.0)).await.unwrap();
    assert_ne!(rig.data_port, rig.addr.port());
    let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    sock.send_to(&natnet::encode_connect("test", None), rig.addr)
        .await
        .unwrap();
    let mut buf = vec![0u8; 65536];
    let (mut info_from, mut frame_from) = (None, None);
    timeout(Duration::from_secs(5), async {
        while info_from.is_none() || frame_from.is_none() {
            let (n, from) = sock.recv_from(&mut buf).await.unwrap();
            match natnet::split_header(&buf[..n]).unwrap() {
                (msg::SERVERINFO, p) => {
                    let i = natnet::decode_server_info(p).unwrap();
                    assert_eq!((i.data_port, i.multicast), (rig.data_port, false));
                    info_from = Some(from);
                }
                (msg::FRAMEOFDATA, _) => frame_from = Some(from),
                _ => {}
            }
        }
    })
    .await
    .expect("SERVERINFO and a frame");
    assert_eq!(info_from, Some(rig.addr), "replies from the command port");
    assert_eq!(
        frame_from.map(|a| a.port()),
        Some(rig.data_port),
        "frames from the data port, as Motive"
    );
    rig.stop().await;
}

/// `fieldpilot-json` on a shared network: the first sender of a valid datagram is pinned; a
/// second program sending other poses for the same body is dropped and counted, so a pose cannot
/// alternate between two sources; an allow list takes only its senders; a pinned sender silent
/// for `server_timeout_s` (a restarted bridge) is replaced.
#[tokio::test]
async fn json_senders_are_pinned_or_allowed_and_others_are_counted() {
    use fieldpilot::mocap::ingest::{JsonSenders, Sender};
    let datagram = |x: f64, frame: i64, t: f64| {
        format!(
            r#"{{"t": {t}, "frame": {frame}, "axes": "ned", "bodies": [{{"name": "drone1", "pos": [{x}, 0, -1]}}]}}"#
        )
    };
    for allow in [vec![], vec!["127.0.0.1".to_string()]] {
        let sock = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let addr = sock.local_addr().unwrap();
        let first = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let second = UdpSocket::bind("127.0.0.1:0").await.unwrap();
        let (tx, mut rx) = watch::channel(WorldSnapshot::default());
        let cancel = CancellationToken::new();
        let senders = if allow.is_empty() {
            JsonSenders::new(Vec::new(), 60.0)
        } else {
            // Only the first sender's exact address.
            JsonSenders::new(
                vec![Sender::parse(&first.local_addr().unwrap().to_string()).unwrap()],
                60.0,
            )
        };
        tokio::spawn(run_json(
            sock,
            AxisMap::default(),
            senders,
            world(),
            tx,
            Instant::now(),
            cancel.clone(),
        ));
        for k in 0..40i64 {
            let t = k as f64 * 0.01;
            first
                .send_to(datagram(0.5, 2 * k, t).as_bytes(), addr)
                .await
                .unwrap();
            second
                .send_to(datagram(3.0, 2 * k + 1, t + 0.005).as_bytes(), addr)
                .await
                .unwrap();
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        let s = until(&mut rx, "both senders seen", |s| {
            if let Some(d) = s.body("drone1") {
                assert!(
                    (d.pos.x - 0.5).abs() < 1e-9,
                    "the second sender's pose got in: {:?}",
                    d.pos
                );
            }
            s.stats.frames >= 35 && s.stats.foreign_datagrams >= 35
        })
        .await;
        assert_eq!(s.stats.decode_errors, 0);
        cancel.cancel();
    }
    // A silent pinned sender is replaced after the timeout.
    let mut j = JsonSenders::new(Vec::new(), 2.0);
    let (a, b): (std::net::SocketAddr, std::net::SocketAddr) = (
        "127.0.0.1:1000".parse().unwrap(),
        "127.0.0.1:2000".parse().unwrap(),
    );
    assert!(j.admits(a, 0.0));
    assert_eq!(j.taken(a, 0.0), Some(a));
    assert!(!j.admits(b, 1.0));
    assert!(j.admits(a, 1.5));
    j.taken(a, 1.5);
    assert!(!j.admits(b, 3.0));
    assert!(j.admits(b, 3.6));
    assert_eq!(j.taken(b, 3.6), Some(b));
    assert!(!j.admits(a, 3.7));
    assert!(Sender::parse("10.0.0.1")
        .unwrap()
        .matches("10.0.0.1:5".parse().unwrap()));
    assert!(!Sender::parse("10.0.0.1:6")
        .unwrap()
        .matches("10.0.0.1:5".parse().unwrap()));
    assert!(Sender::parse("lab-pc").is_err());
}
