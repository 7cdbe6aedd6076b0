//! The MAVLink link against the mock vehicle over real UDP on 127.0.0.1 (ports chosen by the
//! OS), for both flavours: detect → arm → take off → offboard/guided velocity → the vehicle moves
//! → hold → land → disarmed; denied and timed-out commands; setpoint loss; link outage; foreign
//! systems and garbage. Every wait is bounded and awaits a state change.

use fieldpilot::geometry::Vec3;
use fieldpilot::link::codec::{CommandOutcome, Landed, VehicleCommand};
use fieldpilot::link::flavour::{Flavour, FlightMode};
use fieldpilot::link::session::{self, LinkConfig, LinkHandle, LinkState};
use fieldpilot::mock::vehicle::{MockVehicle, PositionSource, VehicleConfig};
use mavlink::dialects::common::{
    MavAutopilot, MavMessage, MavModeFlag, MavState, MavType, HEARTBEAT_DATA,
};
use mavlink::{MavHeader, MavlinkVersion};
use std::net::{SocketAddr, UdpSocket};
use std::time::Duration;
use tokio::sync::watch;
use tokio::time::timeout;
use tokio_util::sync::CancellationToken;

async fn vehicle(cfg: VehicleConfig) -> (MockVehicle, SocketAddr) {
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = sock.local_addr().unwrap();
    (MockVehicle::spawn(cfg, sock).await.unwrap(), addr)
}

async fn link_to(addr: SocketAddr, cancel: &CancellationToken) -> LinkHandle {
    let cfg = LinkConfig {
        address: format!("udpout:{addr}"),
        ..LinkConfig::default()
    };
    session::spawn(cfg, cancel.clone()).await.unwrap()
}

async fn until<T: Clone>(
    rx: &mut watch::Receiver<T>,
    what: &str,
    secs: u64,
    pred: impl Fn(&T) -> bool,
) -> T {
    timeout(Duration::from_secs(secs), async {
        loop {
            if pred(&rx.borrow_and_update()) {
                return rx.borrow().clone();
            }
            rx.changed()
                .await
                .unwrap_or_else(|_| panic!("publisher gone waiting for {what}"));
        }
    })
    .await
    .unwrap_or_else(|_| {
        panic!(
            "timed out waiting for {what}: {:?}",
            std::any::type_name::<T>()
        )
    })
}

fn mode(s: &LinkState) -> Option<FlightMode> {
    s.telemetry.mode
}

async fn fly(flavour: Flavour) {
    let (v, addr) = vehicle(VehicleConfig::new(flavour)).await;
    let cancel = CancellationToken::new();
    let link = link_to(addr, &cancel).await;
    fly_on(flavour, v, link, cancel).await;
}

/// Detect → arm → take off → offboard/guided velocity → moves as commanded → hold → land.
async fn fly_on(flavour: Flavour, v: MockVehicle, link: LinkHandle, cancel: CancellationToken) {
    let mut st = link.state.clone();
    let s = until(&mut st, "vehicle detected", 10, |s| s.connected).await;
    assert_eq!(s.telemetry.flavour, Some(flavour));
    assert_eq!(s.telemetry.system_id, 1);
    assert!(!s.telemetry.armed);

    if flavour == Flavour::Ardupilot {
        // ArduCopter takes off in GUIDED.
        assert_eq!(
            link.command(VehicleCommand::SetMode {
                mode: FlightMode::Offboard
            })
            .await,
            CommandOutcome::Accepted
        );
    }
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::Accepted
    );
    until(&mut st, "armed", 5, |s| s.telemetry.armed).await;
    assert_eq!(
        link.command(VehicleCommand::Takeoff { altitude_m: 1.5 })
            .await,
        CommandOutcome::Accepted
    );
    let s = until(&mut st, "at altitude", 20, |s| {
        s.telemetry.pos_ned.is_some_and(|p| p.z < -1.4)
    })
    .await;
    assert_ne!(s.telemetry.landed, Landed::OnGround);
    if flavour == Flavour::Px4 {
        let s = until(&mut st, "AUTO.LOITER after takeoff", 10, |s| {
            mode(s) == Some(FlightMode::Hold)
        })
        .await;
        // At the height asked for, not MIS_TAKEOFF_ALT's default (2.5 m): the link set
        // MIS_TAKEOFF_ALT and sent NaN, as the strict mock (home at 488 m AMSL, a finite p7
        // read as AMSL) requires.
        let z = s.telemetry.pos_ned.unwrap().z;
        assert!((z + 1.5).abs() < 0.25, "PX4 took off to {} m", -z);
    }

    // Stream setpoints first (PX4 refuses OFFBOARD without them), then switch.
    link.set_setpoint(Vec3::new(0.8, 0.0, 0.0), 0.0);
    until(&mut st, "setpoints streaming", 5, |s| s.setpoints_sent > 10).await;
    assert_eq!(
        link.command(VehicleCommand::SetMode {
            mode: FlightMode::Offboard
        })
        .await,
        CommandOutcome::Accepted
    );
    let s = until(&mut st, "moving north as commanded", 15, |s| {
        mode(s) == Some(FlightMode::Offboard)
            && s.telemetry
                .vel_ned
                .is_some_and(|v| v.x > 0.6 && v.y.abs() < 0.1)
    })
    .await;
    let x0 = s.telemetry.pos_ned.unwrap().x;
    until(&mut st, "a metre further north", 10, |s| {
        s.telemetry.pos_ned.is_some_and(|p| p.x > x0 + 1.0)
    })
    .await;

    // Hold: the autopilot stops the vehicle.
    assert_eq!(
        link.command(VehicleCommand::SetMode {
            mode: FlightMode::Hold
        })
        .await,
        CommandOutcome::Accepted
    );
    link.stop_setpoints();
    until(&mut st, "holding still", 15, |s| {
        mode(s) == Some(FlightMode::Hold) && s.telemetry.vel_ned.is_some_and(|v| v.norm() < 0.1)
    })
    .await;

    // Land: touchdown disarms.
    assert_eq!(
        link.command(VehicleCommand::Land).await,
        CommandOutcome::Accepted
    );
    let s = until(&mut st, "landed and disarmed", 20, |s| {
        !s.telemetry.armed && s.telemetry.landed == Landed::OnGround
    })
    .await;
    assert!(s.telemetry.pos_ned.unwrap().z > -0.05);
    assert_eq!(s.foreign_messages, 0);
    assert_eq!(s.decode_errors, 0);
    cancel.cancel();
    v.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn px4_full_flight() {
    fly(Flavour::Px4).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ardupilot_full_flight() {
    fly(Flavour::Ardupilot).await;
}

/// An ArduPilot mock serving `tcpin:` on `port` (accepting one connection), started now.
fn tcp_vehicle(
    port: u16,
) -> tokio::task::JoinHandle<std::io::Result<(MockVehicle, Option<SocketAddr>)>> {
    let address = format!("tcpin:127.0.0.1:{port}");
    tokio::spawn(async move {
        MockVehicle::spawn_address(VehicleConfig::new(Flavour::Ardupilot), &address).await
    })
}

/// A free TCP port chosen by the OS (the crate's `tcpin:` binds it again), a mock vehicle
/// serving it, and a link connected to it with `tcpout:` (as to ArduPilot SITL's port 5760).
async fn tcp_pair(cancel: &CancellationToken) -> (u16, MockVehicle, LinkHandle) {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let server = tcp_vehicle(port);
    let cfg = LinkConfig {
        address: format!("tcpout:127.0.0.1:{port}"),
        ..LinkConfig::default()
    };
    // The server may not be listening yet: retry the connect for a bounded time.
    let link = timeout(Duration::from_secs(10), async {
        loop {
            match session::spawn(cfg.clone(), cancel.clone()).await {
                Ok(l) => return l,
                Err(_) => tokio::time::sleep(Duration::from_millis(20)).await,
            }
        }
    })
    .await
    .expect("connected over TCP");
    let (v, bound) = server.await.unwrap().unwrap();
    assert_eq!(bound, None, "a tcpin vehicle reports no UDP address");
    (port, v, link)
}

/// A TCP vehicle that goes away (its server closes: a SITL relaunched) is reported lost, and the
/// link reconnects by itself when the server is back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tcp_link_reconnects_after_the_vehicle_server_restarts() {
    let cancel = CancellationToken::new();
    let (port, v, link) = tcp_pair(&cancel).await;
    let mut st = link.state.clone();
    until(&mut st, "connected", 10, |s| s.connected).await;
    // The vehicle's server goes away: its connection closes.
    v.stop().await;
    let lost = until(&mut st, "reported lost", 10, |s| !s.connected).await;
    assert_eq!(lost.outages, 1);
    // It comes back on the same port; the link reopens the connection itself.
    let v = timeout(Duration::from_secs(20), tcp_vehicle(port))
        .await
        .expect("the link reconnected")
        .unwrap()
        .unwrap()
        .0;
    let s = until(&mut st, "connected again", 20, |s| s.connected).await;
    assert_eq!(s.outages, 1);
    assert_eq!(
        link.command(VehicleCommand::SetMode {
            mode: FlightMode::Offboard
        })
        .await,
        CommandOutcome::Accepted,
        "commands work on the new connection"
    );
    cancel.cancel();
    v.stop().await;
}

/// The whole flight over TCP.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ardupilot_full_flight_over_tcp() {
    let cancel = CancellationToken::new();
    let (_, v, link) = tcp_pair(&cancel).await;
    fly_on(Flavour::Ardupilot, v, link, cancel).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn arming_without_a_position_estimate_is_denied_with_the_reason() {
    let cfg = VehicleConfig {
        position_source: PositionSource::External,
        ..VehicleConfig::new(Flavour::Px4)
    };
    let (v, addr) = vehicle(cfg).await;
    let cancel = CancellationToken::new();
    let link = link_to(addr, &cancel).await;
    let mut st = link.state.clone();
    until(&mut st, "connected", 10, |s| s.connected).await;
    match link.command(VehicleCommand::Arm).await {
        CommandOutcome::Denied { code, reason } => {
            assert_eq!(code, "MAV_RESULT_DENIED");
            assert!(reason.unwrap_or_default().contains("no position"));
        }
        other => panic!("expected a denial, got {other:?}"),
    }
    // Forwarding the mocap pose gives it one; now it arms.
    for k in 0..5u64 {
        link.forward_pose(
            k * 20_000,
            Vec3::zeros(),
            fieldpilot::geometry::Quat::identity(),
            Vec3::zeros(),
        )
        .await;
    }
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::Accepted
    );
    // PX4 refuses OFFBOARD without a setpoint stream.
    assert!(matches!(
        link.command(VehicleCommand::SetMode {
            mode: FlightMode::Offboard
        })
        .await,
        CommandOutcome::Denied { .. }
    ));
    cancel.cancel();
    v.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn px4_setpoint_loss_falls_back_to_hold() {
    let (v, addr) = vehicle(VehicleConfig::new(Flavour::Px4)).await;
    let cancel = CancellationToken::new();
    let link = link_to(addr, &cancel).await;
    let mut st = link.state.clone();
    until(&mut st, "connected", 10, |s| s.connected).await;
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::Accepted
    );
    assert_eq!(
        link.command(VehicleCommand::Takeoff { altitude_m: 1.0 })
            .await,
        CommandOutcome::Accepted
    );
    until(&mut st, "hold after takeoff", 20, |s| {
        mode(s) == Some(FlightMode::Hold)
    })
    .await;
    link.set_setpoint(Vec3::new(0.0, 0.5, 0.0), 0.0);
    until(&mut st, "stream", 5, |s| s.setpoints_sent > 10).await;
    assert_eq!(
        link.command(VehicleCommand::SetMode {
            mode: FlightMode::Offboard
        })
        .await,
        CommandOutcome::Accepted
    );
    until(&mut st, "offboard", 5, |s| {
        mode(s) == Some(FlightMode::Offboard)
    })
    .await;
    link.stop_setpoints();
    let s = until(&mut st, "hold after setpoint loss", 5, |s| {
        mode(s) == Some(FlightMode::Hold)
    })
    .await;
    assert!(s
        .telemetry
        .last_statustext
        .unwrap_or_default()
        .contains("Offboard"));
    cancel.cancel();
    v.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn link_outage_is_detected_and_recovered() {
    let (v, addr) = vehicle(VehicleConfig::new(Flavour::Ardupilot)).await;
    let cancel = CancellationToken::new();
    let link = link_to(addr, &cancel).await;
    let mut st = link.state.clone();
    until(&mut st, "connected", 10, |s| s.connected).await;
    v.stop().await;
    let lost_at = tokio::time::Instant::now();
    let s = until(&mut st, "link lost", 10, |s| !s.connected).await;
    assert!(
        lost_at.elapsed() <= Duration::from_secs(4),
        "lost after {:?}",
        lost_at.elapsed()
    );
    assert_eq!(s.outages, 1);
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::NoLink
    );
    // The vehicle comes back on the same port.
    let sock = UdpSocket::bind(addr).unwrap();
    let v = MockVehicle::spawn(VehicleConfig::new(Flavour::Ardupilot), sock)
        .await
        .unwrap();
    until(&mut st, "link back", 10, |s| s.connected).await;
    cancel.cancel();
    v.stop().await;
}

fn frame(sys: u32, msg: &MavMessage) -> Vec<u8> {
    frame_of(sys, 1, 0, msg)
}

/// A MAVLink 2 frame of `msg` from `sys`'s component `component`, numbered `sequence`.
fn frame_of(sys: u32, component: u8, sequence: u8, msg: &MavMessage) -> Vec<u8> {
    let mut out = Vec::new();
    mavlink::write_versioned_msg(
        &mut out,
        MavlinkVersion::V2,
        MavHeader {
            system_id: sys,
            component_id: component,
            sequence,
        },
        msg,
    )
    .unwrap();
    out
}

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn foreign_systems_garbage_and_silent_vehicles() {
    // A hand-made "vehicle" that heartbeats but never answers commands.
    let raw = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let addr = raw.local_addr().unwrap();
    let cancel = CancellationToken::new();
    let link = link_to(addr, &cancel).await;
    // Learn the link's address from its first GCS heartbeat.
    let mut buf = [0u8; 512];
    let (_, gcs) = timeout(Duration::from_secs(5), raw.recv_from(&mut buf))
        .await
        .unwrap()
        .unwrap();
    let hb1 = frame(1, &heartbeat());
    raw.send_to(&hb1, gcs).await.unwrap();
    let mut st = link.state.clone();
    until(&mut st, "connected", 5, |s| s.connected).await;
    // Another system and garbage.
    raw.send_to(&frame(99, &heartbeat()), gcs).await.unwrap();
    let noise = b"\xfd\x09\x00\x00\x00garbage that is not mavlink";
    raw.send_to(noise, gcs).await.unwrap();
    let mut corrupt = hb1.clone();
    let n = corrupt.len();
    corrupt[n - 1] ^= 0xff; // bad CRC
    raw.send_to(&corrupt, gcs).await.unwrap();
    let keepalive = {
        let raw_hb = hb1.clone();
        let cancel = cancel.clone();
        let sock = std::sync::Arc::new(raw);
        let s2 = sock.clone();
        tokio::spawn(async move {
            let mut t = tokio::time::interval(Duration::from_millis(500));
            loop {
                tokio::select! { _ = cancel.cancelled() => return, _ = t.tick() => {} }
                let _ = s2.send_to(&raw_hb, gcs).await;
            }
        });
        sock
    };
    until(&mut st, "foreign system counted", 5, |s| {
        s.foreign_messages >= 1
    })
    .await;
    // Garbage and a corrupted frame are counted byte for byte (the link's own UDP reader) and
    // ignored: the vehicle's later messages still arrive.
    let expected = (noise.len() + corrupt.len()) as u64;
    let s = until(&mut st, "garbage counted", 5, |s| {
        s.garbage_bytes >= expected
    })
    .await;
    assert_eq!(
        s.garbage_bytes, expected,
        "every byte that was not MAVLink, no more"
    );
    assert_eq!(s.decode_errors, 0);
    let received = s.telemetry.received;
    let s = until(&mut st, "messages after the garbage", 5, |s| {
        s.telemetry.received > received + 1
    })
    .await;
    assert!(s.connected);
    assert_eq!(s.target.unwrap().system_id, 1, "still talking to system 1");
    // The silent vehicle never ACKs: a typed time-out after the retries.
    let started = tokio::time::Instant::now();
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::TimedOut { attempts: 10 }
    );
    assert!(started.elapsed() >= Duration::from_millis(1500));
    drop(keepalive);
    cancel.cancel();
}

#[allow(deprecated)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_mock_answers_what_ground_stations_ask_on_connect() {
    use mavlink::dialects::common::*;
    use mavlink::AsyncMavConnection;
    let (v, addr) = vehicle(VehicleConfig::new(Flavour::Px4)).await;
    let conn = mavlink::connect_async::<MavMessage>(&format!("udpout:{addr}"))
        .await
        .unwrap();
    let me = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };
    conn.send(&me, &fieldpilot::link::codec::gcs_heartbeat())
        .await
        .unwrap();
    async fn expect(
        conn: &mavlink::AsyncConnection<MavMessage>,
        what: &str,
        pred: impl Fn(&MavMessage) -> bool,
    ) -> MavMessage {
        timeout(Duration::from_secs(5), async {
            loop {
                if let Ok((_, m)) = conn.recv().await {
                    if pred(&m) {
                        return m;
                    }
                }
            }
        })
        .await
        .unwrap_or_else(|_| panic!("no {what}"))
    }
    // Parameters: the whole list, then a set that is echoed.
    conn.send(
        &me,
        &MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
        }),
    )
    .await
    .unwrap();
    let mut names = std::collections::BTreeSet::new();
    let mut count = usize::MAX;
    while names.len() < count {
        if let MavMessage::PARAM_VALUE(p) = expect(&conn, "PARAM_VALUE", |m| {
            matches!(m, MavMessage::PARAM_VALUE(_))
        })
        .await
        {
            count = p.param_count as usize;
            names.insert(
                p.param_id
                    .to_str()
                    .unwrap()
                    .trim_end_matches('\0')
                    .to_string(),
            );
        }
    }
    for n in ["MIS_TAKEOFF_ALT", "COM_OF_LOSS_T"] {
        assert!(names.contains(n), "{names:?}");
    }
    conn.send(
        &me,
        &MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: 2.5,
            target_system: 1,
            target_component: 1,
            param_id: "COM_OF_LOSS_T".into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        }),
    )
    .await
    .unwrap();
    expect(&conn, "PARAM_VALUE echo", |m| {
        matches!(m, MavMessage::PARAM_VALUE(p) if p.param_id.to_str().unwrap().starts_with("COM_OF_LOSS_T") && p.param_value == 2.5)
    })
    .await;
    // AUTOPILOT_VERSION on request, with its ACK.
    let req = COMMAND_LONG_DATA {
        param1: 148.0,
        param2: 0.0,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
        command: MavCmd::MAV_CMD_REQUEST_MESSAGE,
        target_system: 1,
        target_component: 1,
        confirmation: 0,
    };
    conn.send(&me, &MavMessage::COMMAND_LONG(req))
        .await
        .unwrap();
    expect(&conn, "AUTOPILOT_VERSION", |m| {
        matches!(m, MavMessage::AUTOPILOT_VERSION(_))
    })
    .await;
    // An empty mission, and a ping answered.
    conn.send(
        &me,
        &MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        }),
    )
    .await
    .unwrap();
    expect(
        &conn,
        "MISSION_COUNT 0",
        |m| matches!(m, MavMessage::MISSION_COUNT(c) if c.count == 0),
    )
    .await;
    conn.send(
        &me,
        &MavMessage::PING(PING_DATA {
            time_usec: 42,
            seq: 7,
            target_system: 0,
            target_component: 0,
        }),
    )
    .await
    .unwrap();
    expect(
        &conn,
        "PING reply",
        |m| matches!(m, MavMessage::PING(p) if p.seq == 7 && p.target_system == 255),
    )
    .await;
    v.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fieldpilot_mock_serves_several_vehicles() {
    use std::io::{BufRead, BufReader};
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_fieldpilot"))
        .args([
            "mock",
            "--mavlink",
            "udpin:127.0.0.1:0",
            "--flavour",
            "ardupilot",
            "--vehicles",
            "2",
            "--system-id",
            "7",
            "--duration",
            "30",
        ])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("start fieldpilot mock");
    let stdout = child.stdout.take().unwrap();
    let lines = tokio::task::spawn_blocking(move || {
        let mut r = BufReader::new(stdout);
        (0..2)
            .map(|_| {
                let mut l = String::new();
                r.read_line(&mut l).map(|_| l)
            })
            .collect::<Result<Vec<_>, _>>()
    })
    .await
    .unwrap()
    .unwrap();
    let cancel = CancellationToken::new();
    for (i, line) in lines.iter().enumerate() {
        // "mock vehicle 7 (ardupilot): MAVLink udpin 127.0.0.1:PORT"
        let addr: SocketAddr = line
            .split_whitespace()
            .last()
            .unwrap()
            .parse()
            .unwrap_or_else(|_| panic!("{line:?}"));
        let link = link_to(addr, &cancel).await;
        let mut st = link.state.clone();
        let s = until(&mut st, "vehicle detected", 10, |s| s.connected).await;
        assert_eq!(s.telemetry.system_id, 7 + i as u8);
        assert_eq!(s.telemetry.flavour, Some(Flavour::Ardupilot));
        assert_eq!(
            link.command(VehicleCommand::Arm).await,
            CommandOutcome::Accepted
        );
    }
    cancel.cancel();
    let _ = child.kill();
    let _ = child.wait();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ardupilot_with_mocap_needs_the_origin_the_link_sends() {
    let cfg = VehicleConfig {
        position_source: PositionSource::External,
        ..VehicleConfig::new(Flavour::Ardupilot)
    };
    let (v, addr) = vehicle(cfg).await;
    let cancel = CancellationToken::new();
    let link = link_to(addr, &cancel).await;
    let mut st = link.state.clone();
    until(&mut st, "connected", 10, |s| s.connected).await;
    // Facing east, drifting north: ArduPilot reads ODOMETRY's velocity in the body frame and
    // rotates it back by q; the strict mock does the same, and drops other frame ids.
    let att = fieldpilot::geometry::Quat::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
    let vel = Vec3::new(0.3, 0.0, 0.0);
    for k in 0..5u64 {
        link.forward_pose(k * 20_000, Vec3::new(1.0, 2.0, -0.1), att, vel)
            .await;
    }
    let mut vs = v.state.clone();
    let s = until(&mut vs, "the mock's EKF has the pose", 5, |s| {
        s.external_pos.is_some()
    })
    .await;
    assert_eq!(
        s.external_rejected, 0,
        "ODOMETRY frames as ArduPilot takes them"
    );
    let p = s.external_pos.unwrap();
    assert!((p - Vec3::new(1.0, 2.0, -0.1)).norm() < 1e-5, "{p:?}");
    let got = s.external_vel_ned.expect("a velocity");
    assert!(
        (got - vel).norm() < 1e-5,
        "the vehicle reads {got:?} for {vel:?}"
    );
    // The link sent SET_GPS_GLOBAL_ORIGIN at detection and the mock answered, as ArduPilot does.
    until(&mut st, "the origin confirmed", 5, |s| s.origin_confirmed).await;
    // So the mocap pose is usable: it arms.
    assert_eq!(
        link.command(VehicleCommand::SetMode {
            mode: FlightMode::Offboard
        })
        .await,
        CommandOutcome::Accepted
    );
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::Accepted
    );
    cancel.cancel();
    v.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn commands_get_through_a_lossy_slow_duplicating_link() {
    use fieldpilot::mock::vehicle::Faults;
    let (v, addr) = vehicle(VehicleConfig::new(Flavour::Px4)).await;
    v.set_faults(Faults {
        loss: 0.2,
        latency_s: 0.05,
        duplicate: 0.1,
    });
    let cancel = CancellationToken::new();
    // 20 % loss each way: an attempt gets through (command and ACK) with p = 0.64, so 4
    // attempts all fail with p = 1.7 % — CI saw it. Ten attempts: p = 4e-5 per command.
    let link = session::spawn(
        LinkConfig {
            address: format!("udpout:{addr}"),
            command_attempts: 10,
            ..LinkConfig::default()
        },
        cancel.clone(),
    )
    .await
    .unwrap();
    let mut st = link.state.clone();
    until(&mut st, "connected through the faults", 15, |s| s.connected).await;
    // Some commands need retries; none fails.
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::Accepted
    );
    assert_eq!(
        link.command(VehicleCommand::Takeoff { altitude_m: 1.0 })
            .await,
        CommandOutcome::Accepted
    );
    until(&mut st, "climbing", 20, |s| {
        s.telemetry.pos_ned.is_some_and(|p| p.z < -0.8)
    })
    .await;
    // Three heartbeats in a row lost (p = 0.8 % each second at 20 %) is a real link loss for a
    // moment: wait for the link rather than sample it at one instant.
    let s = until(&mut st, "linked and armed", 10, |s| {
        s.connected && s.telemetry.armed
    })
    .await;
    // The mock numbers its messages before the faults drop them, as a radio loses packets: the
    // link's count from sequence numbers sees the 20 % (duplicates are not counted as loss).
    let t = &s.telemetry;
    let pct = 100.0 * t.lost as f64 / (t.received + t.lost) as f64;
    println!(
        "injected 20 % loss: the link counts {pct:.1} % ({} lost, {} received)",
        t.lost, t.received
    );
    // ±4 standard deviations of a binomial over ~180 messages.
    assert!(
        (8.0..32.0).contains(&pct),
        "{pct:.1} % lost by sequence numbers"
    );
    cancel.cancel();
    v.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_outage_and_a_reboot_are_seen_by_the_link() {
    let (v, addr) = vehicle(VehicleConfig::new(Flavour::Ardupilot)).await;
    let cancel = CancellationToken::new();
    let link = link_to(addr, &cancel).await;
    let mut st = link.state.clone();
    until(&mut st, "connected", 10, |s| s.connected).await;
    v.outage(Duration::from_secs(4));
    until(&mut st, "lost during the outage", 10, |s| !s.connected).await;
    let s = until(&mut st, "back after the outage", 10, |s| s.connected).await;
    assert_eq!(s.outages, 1);
    // Armed, then the autopilot reboots: it comes back disarmed in its default mode.
    assert_eq!(
        link.command(VehicleCommand::SetMode {
            mode: FlightMode::Offboard
        })
        .await,
        CommandOutcome::Accepted
    );
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::Accepted
    );
    // Its clock known and settled (past the estimate's first ten, faster samples).
    let s = until(&mut st, "armed, its clock settled", 20, |s| {
        s.telemetry.armed && s.clock.samples >= 12
    })
    .await;
    let before = s.clock.offset_ns.unwrap_or(f64::NAN);
    v.reboot();
    let s = until(&mut st, "rebooted: disarmed, default mode", 10, |s| {
        !s.telemetry.armed && s.telemetry.mode == Some(FlightMode::Other)
    })
    .await;
    assert!(s.connected);
    // Its clock restarted from 0 (1234.5 s ahead of ours before): a jump the estimate follows
    // after more than five answers in a row, one a second.
    let s = until(&mut st, "the new clock learnt", 12, |s| {
        s.clock
            .offset_ns
            .is_some_and(|o| (o - before).abs() > 1000e9)
    })
    .await;
    assert!(s.connected, "a reboot shorter than the link timeout: {s:?}");
    cancel.cancel();
    v.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn signed_links_work_and_unsigned_commands_are_rejected() {
    let key = [7u8; 32];
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    let key_file = dir.join("link-test.key");
    std::fs::write(
        &key_file,
        key.iter().map(|b| format!("{b:02x}")).collect::<String>(),
    )
    .unwrap();
    let cfg = VehicleConfig {
        signing_key: Some(key),
        ..VehicleConfig::new(Flavour::Px4)
    };
    let (v, addr) = vehicle(cfg).await;
    let cancel = CancellationToken::new();
    let signed = session::spawn(
        LinkConfig {
            address: format!("udpout:{addr}"),
            signing_key_file: Some(key_file.clone()),
            ..LinkConfig::default()
        },
        cancel.clone(),
    )
    .await
    .unwrap();
    let mut st = signed.state.clone();
    until(&mut st, "signed link connected", 10, |s| s.connected).await;
    assert_eq!(
        signed.command(VehicleCommand::Arm).await,
        CommandOutcome::Accepted
    );
    let mut vs = v.state.clone();
    until(&mut vs, "vehicle armed", 5, |s| s.armed).await;
    // Without the key, the vehicle ignores the commands.
    let unsigned = link_to(addr, &cancel).await;
    let outcome = unsigned
        .command(VehicleCommand::Disarm { force: false })
        .await;
    assert!(
        matches!(
            outcome,
            CommandOutcome::TimedOut { .. } | CommandOutcome::NoLink
        ),
        "{outcome:?}"
    );
    assert!(v.state.borrow().armed, "the unsigned disarm had no effect");
    // A malformed key file is a clear error.
    std::fs::write(dir.join("bad.key"), "not a key").unwrap();
    let err = session::spawn(
        LinkConfig {
            address: format!("udpout:{addr}"),
            signing_key_file: Some(dir.join("bad.key")),
            ..LinkConfig::default()
        },
        cancel.clone(),
    )
    .await
    .err()
    .expect("a bad key is refused");
    assert!(err.to_string().contains("32 bytes or 64 hex digits"));
    cancel.cancel();
    v.stop().await;
}

/// A `udpin` link (the vehicle sends to us, as PX4's `MAV_x_CONFIG` towards a ground station):
/// the link pins the mock vehicle's address at its first heartbeat. A program on the same
/// network flooding heartbeats at 1 kHz — a foreign system and the vehicle's own system id —
/// from another port receives nothing, cannot divert commands, and is counted; spoofed
/// heartbeats during a real outage do not hide it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_udpin_link_is_pinned_to_its_vehicle_and_spoofing_neither_diverts_nor_hides_it() {
    let cancel = CancellationToken::new();
    let link = session::spawn(
        LinkConfig {
            address: "udpin:127.0.0.1:0".into(),
            ..LinkConfig::default()
        },
        cancel.clone(),
    )
    .await
    .unwrap();
    let mut st = link.state.clone();
    let local = until(&mut st, "the link's socket", 5, |s| s.local_addr.is_some())
        .await
        .local_addr
        .unwrap();
    let (v, _) =
        MockVehicle::spawn_address(VehicleConfig::new(Flavour::Px4), &format!("udpout:{local}"))
            .await
            .unwrap();
    let s = until(&mut st, "vehicle pinned and connected", 10, |s| {
        s.connected && s.peer_addr.is_some()
    })
    .await;
    let vehicle_addr = s.peer_addr.unwrap();

    let attacker = std::sync::Arc::new(tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let flood = {
        let attacker = attacker.clone();
        tokio::spawn(async move {
            let (foreign, spoofed) = (frame(99, &heartbeat()), frame(1, &heartbeat()));
            let mut tick = tokio::time::interval(Duration::from_millis(1));
            for i in 0..3000u32 {
                tick.tick().await;
                let f = if i % 2 == 0 { &foreign } else { &spoofed };
                let _ = attacker.send_to(f, local).await;
            }
        })
    };
    // Commands still reach the vehicle (and only it) during the flood.
    assert_eq!(
        link.command(VehicleCommand::Arm).await,
        CommandOutcome::Accepted
    );
    let mut vs = v.state.clone();
    until(&mut vs, "the mock vehicle itself armed", 5, |s| s.armed).await;
    assert_eq!(
        link.command(VehicleCommand::Disarm { force: false }).await,
        CommandOutcome::Accepted
    );
    flood.await.unwrap();
    let s = until(&mut st, "the flood counted", 5, |s| {
        s.spoofed_messages >= 1000 && s.foreign_messages >= 1000
    })
    .await;
    assert!(s.connected && !s.telemetry.armed, "{s:?}");
    assert_eq!(s.peer_addr, Some(vehicle_addr), "never diverted");
    let mut buf = [0u8; 2048];
    assert!(
        attacker.try_recv_from(&mut buf).is_err(),
        "the attacker received nothing"
    );

    // A real outage while someone keeps sending the vehicle's heartbeats from elsewhere.
    let spoof = {
        let attacker = attacker.clone();
        tokio::spawn(async move {
            let spoofed = frame(1, &heartbeat());
            let mut tick = tokio::time::interval(Duration::from_millis(10));
            loop {
                tick.tick().await;
                let _ = attacker.send_to(&spoofed, local).await;
            }
        })
    };
    v.outage(Duration::from_secs(8));
    let lost_at = tokio::time::Instant::now();
    // Awaited on the outage count, not on `connected`: once the link is lost the spoofer's
    // next heartbeat (10 ms later) may re-pin it as the vehicle that moved, so `connected` can
    // be false for less time than this task takes to look at it on a loaded machine (CI).
    let s = until(&mut st, "link lost despite spoofed heartbeats", 6, |s| {
        s.outages >= 1
    })
    .await;
    assert!(
        lost_at.elapsed() <= Duration::from_millis(4500),
        "{:?}",
        lost_at.elapsed()
    );
    assert_eq!(s.outages, 1);
    spoof.abort();
    cancel.cancel();
    v.stop().await;
}

/// A hand-made ArduPilot on a raw socket, heartbeating in `version` at 5 Hz to a link that
/// sends to it: returns its socket, the link, the link's address and the heartbeat task.
async fn hand_made_ardupilot(version: MavlinkVersion, cancel: &CancellationToken) -> HandMade {
    hand_made(version, MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, cancel).await
}

/// A hand-made vehicle: its raw socket, the link to it, the link's address, its heartbeat task.
type HandMade = (
    std::sync::Arc<tokio::net::UdpSocket>,
    LinkHandle,
    SocketAddr,
    tokio::task::JoinHandle<()>,
);

/// The same for any autopilot.
async fn hand_made(
    version: MavlinkVersion,
    autopilot: MavAutopilot,
    cancel: &CancellationToken,
) -> HandMade {
    let raw = std::sync::Arc::new(tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let link = link_to(raw.local_addr().unwrap(), cancel).await;
    let mut hb = Vec::new();
    mavlink::write_versioned_msg(
        &mut hb,
        version,
        MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 0,
        },
        &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        }),
    )
    .unwrap();
    // The link's first heartbeat says where it is.
    let mut buf = vec![0u8; 2048];
    let (_, gcs) = timeout(Duration::from_secs(5), raw.recv_from(&mut buf))
        .await
        .expect("the link's first heartbeat")
        .unwrap();
    let beat = {
        let (raw, cancel) = (raw.clone(), cancel.clone());
        tokio::spawn(async move {
            let mut t = tokio::time::interval(Duration::from_millis(200));
            loop {
                tokio::select! { _ = cancel.cancelled() => return, _ = t.tick() => {} }
                let _ = raw.send_to(&hb, gcs).await;
            }
        })
    };
    (raw, link, gcs, beat)
}

/// ArduPilot answers a new EKF origin with GPS_GLOBAL_ORIGIN and says nothing otherwise; an
/// origin lost on the way must be sent again. A hand-made ArduPilot that ignores the first two
/// SET_GPS_GLOBAL_ORIGIN: the link keeps sending it (and asking for GPS_GLOBAL_ORIGIN) once a
/// second until the vehicle reports it, then stops.
#[allow(deprecated)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_ekf_origin_is_sent_again_until_ardupilot_confirms_it() {
    use mavlink::dialects::common::GPS_GLOBAL_ORIGIN_DATA;
    let cancel = CancellationToken::new();
    let (raw, link, gcs, beat) = hand_made_ardupilot(MavlinkVersion::V2, &cancel).await;
    let mut st = link.state.clone();
    let mut buf = vec![0u8; 2048];
    // Decodes what the link sends (a udpout transport aimed at the link takes its frames).
    let parser = fieldpilot::link::udp::Udp::open(&format!("udpout:{gcs}"), None)
        .unwrap()
        .unwrap();
    let (mut origins, mut requests) = (0u32, 0u32);
    let t0 = tokio::time::Instant::now();
    while origins < 3 {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "only {origins} origins sent"
        );
        let Ok(Ok((n, _))) = timeout(Duration::from_secs(2), raw.recv_from(&mut buf)).await else {
            continue;
        };
        for (_, m) in parser.parse(&buf[..n], gcs).messages {
            match m {
                MavMessage::SET_GPS_GLOBAL_ORIGIN(_) => origins += 1,
                MavMessage::COMMAND_LONG(c)
                    if c.command == mavlink::dialects::common::MavCmd::MAV_CMD_REQUEST_MESSAGE
                        && c.param1 == 49.0 =>
                {
                    requests += 1
                }
                _ => {}
            }
        }
    }
    assert!(requests >= 1, "it also asks for GPS_GLOBAL_ORIGIN");
    assert!(!st.borrow().origin_confirmed);
    let reply = frame(
        1,
        &MavMessage::GPS_GLOBAL_ORIGIN(GPS_GLOBAL_ORIGIN_DATA {
            latitude: 0,
            longitude: 0,
            altitude: 0,
            time_usec: 0,
        }),
    );
    raw.send_to(&reply, gcs).await.unwrap();
    until(&mut st, "origin confirmed", 5, |s| s.origin_confirmed).await;
    // No more origins after the confirmation (give it two heartbeat periods).
    let quiet_from = tokio::time::Instant::now();
    let mut late = 0;
    while quiet_from.elapsed() < Duration::from_millis(2500) {
        let Ok(Ok((n, _))) = timeout(Duration::from_millis(500), raw.recv_from(&mut buf)).await
        else {
            continue;
        };
        for (_, m) in parser.parse(&buf[..n], gcs).messages {
            if matches!(m, MavMessage::SET_GPS_GLOBAL_ORIGIN(_)) {
                late += 1;
            }
        }
    }
    assert!(late <= 1, "{late} origins sent after the confirmation");
    beat.abort();
    cancel.cancel();
}

/// Behind a router (mavlink-router, MAVProxy) or beside QGroundControl, the vehicle's answers to
/// another ground station reach the link too: PX4 and ArduPilot address each COMMAND_ACK to the
/// command's sender, PX4 its TIMESYNC answers to the asker. A hand-made ArduPilot answers the
/// link's ARM with another station's refusals first — DENIED to system 254, FAILED to our
/// system's component 191 (MAVROS's) — asks another station (and then everyone) for its
/// clock, and only then accepts the link's own: the arm is accepted, the three are set aside and
/// counted, and only the question to everyone is answered. A station heartbeating with the
/// link's own ids is counted apart.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn answers_addressed_to_another_ground_station_are_set_aside() {
    use mavlink::dialects::common::{MavCmd, MavResult, COMMAND_ACK_DATA, TIMESYNC_DATA};
    let cancel = CancellationToken::new();
    let (raw, link, gcs, beat) = hand_made_ardupilot(MavlinkVersion::V2, &cancel).await;
    let mut st = link.state.clone();
    until(&mut st, "vehicle detected", 5, |s| s.connected).await;
    let parser = fieldpilot::link::udp::Udp::open(&format!("udpout:{gcs}"), None)
        .unwrap()
        .unwrap();
    let arm = {
        let link = link.clone();
        tokio::spawn(async move { link.command(VehicleCommand::Arm).await })
    };
    let mut buf = vec![0u8; 2048];
    let t0 = tokio::time::Instant::now();
    'asked: loop {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "no ARM from the link"
        );
        let Ok(Ok((n, _))) = timeout(Duration::from_secs(1), raw.recv_from(&mut buf)).await else {
            continue;
        };
        for (_, m) in parser.parse(&buf[..n], gcs).messages {
            if matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)
            {
                break 'asked;
            }
        }
    }
    let ack = |result, target_system, target_component| {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            result,
            progress: 0,
            result_param2: 0,
            target_system,
            target_component,
        })
    };
    let question = |ts1, target_system| {
        MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1,
            target_system,
            target_component: 0,
        })
    };
    for m in [
        ack(MavResult::MAV_RESULT_DENIED, 254, 190),
        ack(MavResult::MAV_RESULT_FAILED, 255, 191),
        question(111, 254),
        question(222, 0),
        ack(MavResult::MAV_RESULT_ACCEPTED, 255, 190),
    ] {
        raw.send_to(&frame(1, &m), gcs).await.unwrap();
    }
    let outcome = timeout(Duration::from_secs(5), arm)
        .await
        .expect("the arm ends")
        .unwrap();
    assert_eq!(outcome, CommandOutcome::Accepted);
    let s = until(&mut st, "the answers counted", 5, |s| {
        s.timesync_answers >= 1
    })
    .await;
    assert_eq!(s.for_other_stations, 3, "{s:?}");
    // The link's TIMESYNC answers: the question to everyone only.
    let mut answered = Vec::new();
    while let Ok(Ok((n, _))) = timeout(Duration::from_millis(300), raw.recv_from(&mut buf)).await {
        for (_, m) in parser.parse(&buf[..n], gcs).messages {
            if let MavMessage::TIMESYNC(t) = m {
                if t.tc1 != 0 {
                    answered.push(t.ts1);
                }
            }
        }
    }
    assert_eq!(answered, vec![222]);
    assert_eq!(st.borrow().timesync_answers, 1);
    // That station's heartbeats through the router: one with another system id is only
    // foreign; one with our own ids (QGroundControl's defaults are fieldpilot's, 255/190)
    // makes its answers indistinguishable from ours, and is counted apart.
    let gcs_beat = fieldpilot::link::codec::gcs_heartbeat();
    let foreign = st.borrow().foreign_messages;
    for (system, component) in [(254, 190), (255, 190), (255, 191)] {
        raw.send_to(&frame_of(system, component, 0, &gcs_beat), gcs)
            .await
            .unwrap();
    }
    let s = until(&mut st, "the station's heartbeats seen", 5, |s| {
        s.foreign_messages >= foreign + 3
    })
    .await;
    assert_eq!(s.same_id_stations, 1, "{s:?}");
    beat.abort();
    cancel.cancel();
}

/// A PARAM_VALUE has no addressee: while the link waits for the vehicle's confirmation of its
/// write, another station's parameter download (QGroundControl or MAVProxy connecting) can hand
/// it the old value first. The link sends the write again and takes the vehicle's next answer;
/// only a vehicle that keeps answering with another value (its refusal) refuses the write —
/// once the attempts are spent, with the value it kept.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stale_parameter_value_does_not_refuse_a_write() {
    use mavlink::dialects::common::{MavParamType, PARAM_VALUE_DATA};
    let cancel = CancellationToken::new();
    let (raw, link, gcs, beat) = hand_made_ardupilot(MavlinkVersion::V2, &cancel).await;
    let mut st = link.state.clone();
    until(&mut st, "vehicle detected", 5, |s| s.connected).await;
    let value = |v: f32| {
        frame(
            1,
            &MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
                param_value: v,
                param_count: 1,
                param_index: 0,
                param_id: "GUID_TIMEOUT".into(),
                param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
            }),
        )
    };
    // The vehicle's answers to the writes it receives, in turn (the last one repeats), and how
    // many writes it received.
    let vehicle = |answers: Vec<f32>| {
        let writes = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let (raw, n_writes) = (raw.clone(), writes.clone());
        let parser = fieldpilot::link::udp::Udp::open(&format!("udpout:{gcs}"), None)
            .unwrap()
            .unwrap();
        let task = tokio::spawn(async move {
            let mut buf = vec![0u8; 2048];
            while let Ok((n, _)) = raw.recv_from(&mut buf).await {
                for (_, m) in parser.parse(&buf[..n], gcs).messages {
                    if matches!(m, MavMessage::PARAM_SET(_)) {
                        let k = n_writes.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        let v = answers[k.min(answers.len() - 1)];
                        raw.send_to(&value(v), gcs).await.unwrap();
                    }
                }
            }
        });
        (task, writes)
    };
    let written = |w: &std::sync::Arc<std::sync::atomic::AtomicUsize>| {
        w.load(std::sync::atomic::Ordering::SeqCst)
    };
    // The old value first (another station's download), then the vehicle's own confirmation.
    let (task, writes) = vehicle(vec![3.0, 1.5]);
    let outcome = link.set_param("GUID_TIMEOUT", 1.5).await;
    task.abort();
    assert_eq!(outcome, CommandOutcome::Accepted);
    assert_eq!(written(&writes), 2, "written again after the stale value");
    // A vehicle that keeps its value refuses the write, with it, after the attempts.
    let (task, writes) = vehicle(vec![3.0]);
    let outcome = link.set_param("GUID_TIMEOUT", 9.0).await;
    task.abort();
    assert_eq!(
        outcome,
        CommandOutcome::Denied {
            code: "PARAM_VALUE".into(),
            reason: Some("GUID_TIMEOUT is 3 after setting it to 9".into())
        }
    );
    assert_eq!(written(&writes), 10, "the default ten attempts");
    beat.abort();
    cancel.cancel();
}

/// PX4 takes its take-off height from MIS_TAKEOFF_ALT, which the link writes before NAV_TAKEOFF.
/// A PX4 that never confirms the write: the take-off is not sent, and what the operator is told
/// names the parameter (not "the vehicle did not answer the take-off", which sends a user looking
/// at the wrong command).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_takeoff_whose_height_parameter_is_not_confirmed_names_it() {
    use fieldpilot::supervisor::tick::RequestError;
    let cancel = CancellationToken::new();
    let (raw, link, gcs, beat) =
        hand_made(MavlinkVersion::V2, MavAutopilot::MAV_AUTOPILOT_PX4, &cancel).await;
    let mut st = link.state.clone();
    until(&mut st, "vehicle detected", 5, |s| s.connected).await;
    // The vehicle reads everything and answers nothing; it counts the writes and take-offs.
    let parser = fieldpilot::link::udp::Udp::open(&format!("udpout:{gcs}"), None)
        .unwrap()
        .unwrap();
    let seen = std::sync::Arc::new(std::sync::Mutex::new((0usize, 0usize)));
    let task = {
        let (raw, seen) = (raw.clone(), seen.clone());
        tokio::spawn(async move {
            let mut buf = vec![0u8; 2048];
            while let Ok((n, from)) = raw.recv_from(&mut buf).await {
                for (_, m) in parser.parse(&buf[..n], from).messages {
                    let mut s = seen.lock().unwrap();
                    match m {
                        MavMessage::PARAM_SET(p)
                            if p.param_id.to_str().unwrap() == "MIS_TAKEOFF_ALT" =>
                        {
                            s.0 += 1
                        }
                        MavMessage::COMMAND_LONG(c)
                            if c.command
                                == mavlink::dialects::common::MavCmd::MAV_CMD_NAV_TAKEOFF =>
                        {
                            s.1 += 1
                        }
                        _ => {}
                    }
                }
            }
        })
    };
    let outcome = link
        .command(VehicleCommand::Takeoff { altitude_m: 1.2 })
        .await;
    task.abort();
    let CommandOutcome::ParamNotSet { name, outcome: why } = &outcome else {
        panic!("{outcome:?}");
    };
    assert_eq!(*name, "MIS_TAKEOFF_ALT");
    assert_eq!(**why, CommandOutcome::TimedOut { attempts: 10 });
    assert_eq!(
        *seen.lock().unwrap(),
        (10, 0),
        "ten writes, no take-off sent"
    );
    let told = RequestError::Command {
        command: "the take-off",
        outcome,
    }
    .to_string();
    assert_eq!(
        told,
        "the vehicle did not confirm the parameter MIS_TAKEOFF_ALT (10 attempts), so the take-off was not sent"
    );
    beat.abort();
    cancel.cancel();
}

/// A drone's other components share its system id and its link: a companion computer running
/// MAVROS (component 191, an ONBOARD_CONTROLLER heartbeat: no autopilot, disarmed, mode 0) and a
/// camera (component 100), each with its own sequence numbers, forwarded by the autopilot. Only
/// the autopilot (component 1, whose heartbeat detected the vehicle) says whether it is armed,
/// its mode and its losses; and when the autopilot falls silent while the others keep beating,
/// the link is lost.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_vehicles_other_components_are_not_its_autopilot() {
    let cancel = CancellationToken::new();
    let (raw, link, gcs, beat) = hand_made_ardupilot(MavlinkVersion::V2, &cancel).await;
    beat.abort();
    let mut st = link.state.clone();
    let heartbeat = |mavtype, autopilot, base_mode, custom_mode| {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype,
            autopilot,
            base_mode,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    };
    let armed =
        MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    let autopilot = heartbeat(
        MavType::MAV_TYPE_QUADROTOR,
        MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        armed,
        4,
    );
    let others = [
        (
            191,
            heartbeat(
                MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                MavAutopilot::MAV_AUTOPILOT_INVALID,
                MavModeFlag::empty(),
                0,
            ),
        ),
        (
            100,
            heartbeat(
                MavType::MAV_TYPE_CAMERA,
                MavAutopilot::MAV_AUTOPILOT_INVALID,
                MavModeFlag::empty(),
                0,
            ),
        ),
    ];
    let send = |component: u8, sequence: u8, m: &MavMessage| {
        let (raw, out) = (raw.clone(), frame_of(1, component, sequence, m));
        async move { raw.send_to(&out, gcs).await.unwrap() }
    };
    send(1, 0, &autopilot).await;
    let s = until(&mut st, "armed, in GUIDED", 5, |s| s.telemetry.armed).await;
    let guided = mode(&s);
    // 2 s at 10 Hz, the others' heartbeats after each of the autopilot's: every state
    // published in between is the autopilot's.
    let mut wrong = Vec::new();
    for k in 1..=20u8 {
        send(1, k, &autopilot).await;
        for (i, (component, m)) in others.iter().enumerate() {
            send(
                *component,
                k.wrapping_mul(37).wrapping_add(i as u8 * 100),
                m,
            )
            .await;
        }
        tokio::time::sleep(Duration::from_millis(100)).await; // the heartbeats' own pace
        let s = st.borrow().clone();
        if !s.telemetry.armed || mode(&s) != guided || !s.connected {
            wrong.push((k, s.telemetry.armed, mode(&s)));
        }
    }
    let s = st.borrow().clone();
    assert!(
        wrong.is_empty(),
        "the others' heartbeats taken as the autopilot's: {wrong:?}"
    );
    assert_eq!(
        s.telemetry.lost, 0,
        "their sequence numbers are their own: {s:?}"
    );
    assert_eq!(s.other_components, 40, "{s:?}");
    // The autopilot falls silent (a reboot); the companion and the camera beat on.
    let beating = {
        let (raw, cancel) = (raw.clone(), cancel.clone());
        let frames: Vec<Vec<u8>> = others
            .iter()
            .map(|(component, m)| frame_of(1, *component, 0, m))
            .collect();
        tokio::spawn(async move {
            let mut t = tokio::time::interval(Duration::from_millis(100));
            loop {
                tokio::select! { _ = cancel.cancelled() => return, _ = t.tick() => {} }
                for f in &frames {
                    let _ = raw.send_to(f, gcs).await;
                }
            }
        })
    };
    let s = until(&mut st, "the link lost", 6, |s| !s.connected).await;
    assert_eq!(s.outages, 1, "{s:?}");
    beating.abort();
    cancel.cancel();
}

/// A vehicle whose heartbeats arrive as MAVLink 1 (an old radio or firmware) is answered in
/// MAVLink 1; an ArduPilot on v1 gets its pose as VISION_POSITION_ESTIMATE (ODOMETRY, id 331,
/// does not exist in v1).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_mavlink_1_vehicle_is_answered_in_mavlink_1() {
    let cancel = CancellationToken::new();
    let (raw, link, gcs, beat) = hand_made_ardupilot(MavlinkVersion::V1, &cancel).await;
    let mut st = link.state.clone();
    let mut buf = vec![0u8; 2048];
    until(&mut st, "connected", 5, |s| s.connected).await;
    link.forward_pose(
        1000,
        Vec3::new(1.0, 2.0, -0.5),
        fieldpilot::geometry::Quat::identity(),
        Vec3::zeros(),
    )
    .await;
    let parser = fieldpilot::link::udp::Udp::open(&format!("udpout:{gcs}"), None)
        .unwrap()
        .unwrap();
    let (mut v1_frames, mut pose) = (0, None);
    let t0 = tokio::time::Instant::now();
    while pose.is_none() || v1_frames < 2 {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "{v1_frames} v1 frames, pose {pose:?}"
        );
        let Ok(Ok((n, _))) = timeout(Duration::from_secs(2), raw.recv_from(&mut buf)).await else {
            continue;
        };
        if buf[0] == 0xFE {
            v1_frames += 1;
        } else {
            // Frames sent before the first v1 heartbeat arrived may be v2; none after.
            assert!(
                v1_frames == 0,
                "a v2 frame after v1 ones: {:02x?}",
                &buf[..n.min(12)]
            );
        }
        for (_, m) in parser.parse(&buf[..n], gcs).messages {
            assert!(!matches!(m, MavMessage::ODOMETRY(_)), "ODOMETRY over v1");
            if let MavMessage::VISION_POSITION_ESTIMATE(v) = m {
                pose = Some((v.x, v.y, v.z));
            }
        }
    }
    assert_eq!(pose, Some((1.0, 2.0, -0.5)));
    beat.abort();
    cancel.cancel();
}

/// A step's setpoint and the vision pose due with it reach the vehicle in one datagram, the
/// setpoint first (each frame whole, as PX4 and MAVSDK parse a datagram byte by byte): over
/// MAVLink 2 to ArduPilot that is ODOMETRY, over MAVLink 1 VISION_POSITION_ESTIMATE.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_setpoint_and_its_vision_pose_share_one_datagram() {
    for version in [MavlinkVersion::V2, MavlinkVersion::V1] {
        let cancel = CancellationToken::new();
        let (raw, link, gcs, beat) = hand_made_ardupilot(version, &cancel).await;
        let mut st = link.state.clone();
        until(&mut st, "connected", 5, |s| s.connected).await;
        let parser = fieldpilot::link::udp::Udp::open(&format!("udpout:{gcs}"), None)
            .unwrap()
            .unwrap();
        let pose = session::VisionPose {
            usec: 1000,
            pos: Vec3::new(1.0, 2.0, -0.5),
            att: fieldpilot::geometry::Quat::identity(),
            vel: Vec3::zeros(),
        };
        let mut buf = vec![0u8; 2048];
        let t0 = tokio::time::Instant::now();
        let bundle = loop {
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "{version:?}: no datagram with the pose"
            );
            // Until the session has told the caller's thread the vehicle (just after
            // "connected"), the setpoint goes through the session and the pose is queued.
            link.set_setpoint_with_pose(Vec3::new(0.25, 0.0, 0.0), 0.0, None, Some(pose));
            let Ok(Ok((n, _))) = timeout(Duration::from_millis(500), raw.recv_from(&mut buf)).await
            else {
                continue;
            };
            let msgs: Vec<MavMessage> = parser
                .parse(&buf[..n], gcs)
                .messages
                .into_iter()
                .map(|(_, m)| m)
                .collect();
            if msgs.len() == 2 {
                break msgs;
            }
        };
        match &bundle[0] {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => assert_eq!(sp.vx, 0.25),
            m => panic!("{version:?}: the setpoint first, not {m:?}"),
        }
        match (&bundle[1], version) {
            (MavMessage::ODOMETRY(o), MavlinkVersion::V2) => assert_eq!((o.x, o.y), (1.0, 2.0)),
            (MavMessage::VISION_POSITION_ESTIMATE(v), MavlinkVersion::V1) => {
                assert_eq!((v.x, v.y), (1.0, 2.0))
            }
            (m, _) => panic!("{version:?}: the pose second, not {m:?}"),
        }
        beat.abort();
        cancel.cancel();
    }
}

/// TIMESYNC both ways with a vehicle whose clock is 1234.5 s ahead and runs 80 ppm fast (the
/// mock's defaults): the link answers the vehicle's 10 Hz requests, so the vehicle's offset
/// converges (PX4's `sync_stamp`), and a pose stamped with its capture time on fieldpilot's clock
/// arrives with the age it really has — 20 ms here — on the vehicle's own clock, whatever the
/// offset. The link's own requests learn the offset too (shown to the operator).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn timesync_puts_the_vision_stamps_on_the_vehicles_clock() {
    use fieldpilot::link::timesync;
    for flavour in [Flavour::Px4, Flavour::Ardupilot] {
        let (v, addr) = vehicle(VehicleConfig::new(flavour)).await;
        let cancel = CancellationToken::new();
        let link = link_to(addr, &cancel).await;
        let mut st = link.state.clone();
        until(&mut st, "connected", 10, |s| s.connected).await;
        let mut vs = v.state.clone();
        until(&mut vs, "the vehicle's TIMESYNC converged", 10, |s| {
            s.timesync_converged
        })
        .await;
        let s = until(&mut st, "the link knows the vehicle's clock", 10, |s| {
            s.clock.samples >= 2
        })
        .await;
        // Theirs − ours, learnt by each side from its own requests: the same to a millisecond.
        let offset = s.clock.offset_ns.unwrap() * 1e-9;
        let theirs = v.state.borrow().timesync_offset_s;
        assert!(
            (offset - theirs).abs() < 0.002 && offset.abs() > 1000.0,
            "{flavour:?}: the link says {offset} s, the vehicle {theirs} s"
        );
        assert!(s.clock.rtt_ns.unwrap() < 10_000_000, "{:?}", s.clock);
        assert!(
            s.timesync_answers >= 5,
            "answered {} requests",
            s.timesync_answers
        );
        // Poses captured 20 ms before they are sent.
        let mut ages = Vec::new();
        for _ in 0..20 {
            let captured = std::time::Instant::now() - Duration::from_millis(20);
            let usec = (timesync::instant_ns(captured) / 1000) as u64;
            let before = v.state.borrow().vision_stamps;
            link.forward_pose(
                usec,
                Vec3::new(0.0, 0.0, -0.1),
                Default::default(),
                Vec3::zeros(),
            )
            .await;
            let s = until(&mut vs, "the pose stamped", 5, |s| s.vision_stamps > before).await;
            ages.push(s.vision_stamp_age_s.unwrap());
            tokio::time::sleep(Duration::from_millis(30)).await;
        }
        ages.sort_by(f64::total_cmp);
        let median = ages[ages.len() / 2];
        println!(
            "{flavour:?}: stamp age on the vehicle's clock, median {:.2} ms (min {:.2}, max {:.2})",
            median * 1e3,
            ages[0] * 1e3,
            ages[ages.len() - 1] * 1e3
        );
        assert!(
            (0.018..0.026).contains(&median),
            "{flavour:?}: a 20 ms old pose is {median} s old on the vehicle's clock"
        );
        cancel.cancel();
        v.stop().await;
    }
}

/// `telemetry_hz`: the link asks the vehicle (PX4 and ArduPilot alike) for LOCAL_POSITION_NED and
/// ATTITUDE at that rate, and asks again when the vehicle comes back from a reboot with its
/// default rates; without it the vehicle's rates are left alone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn telemetry_hz_sets_the_vehicles_rates_and_again_after_a_reboot() {
    for flavour in [Flavour::Px4, Flavour::Ardupilot] {
        let (v, addr) = vehicle(VehicleConfig::new(flavour)).await;
        let default = v.state.borrow().position_interval_s;
        assert!((default - 1.0 / 30.0).abs() < 1e-9, "{default}");
        let cancel = CancellationToken::new();
        let cfg = LinkConfig {
            address: format!("udpout:{addr}"),
            telemetry_hz: Some(5.0),
            // Beats the mock's 1.5 s of silence in a reboot (its heartbeat is 1 Hz).
            link_timeout_s: 1.2,
            ..LinkConfig::default()
        };
        let link = session::spawn(cfg, cancel.clone()).await.unwrap();
        let mut vs = v.state.clone();
        let rated = |s: &fieldpilot::mock::vehicle::VehicleState| {
            (s.position_interval_s - 0.2).abs() < 1e-6 && (s.attitude_interval_s - 0.2).abs() < 1e-6
        };
        until(&mut vs, "the vehicle at 5 Hz", 10, rated).await;
        // A reboot forgets the intervals; the link, having lost the vehicle for longer than its
        // timeout, asks again once it is back.
        let mut st = link.state.clone();
        let outages = st.borrow().outages;
        v.faults().reboot();
        until(&mut st, "the link lost", 10, |s| s.outages > outages).await;
        until(&mut vs, "the rebooted vehicle at its defaults", 10, |s| {
            (s.position_interval_s - 1.0 / 30.0).abs() < 1e-9
        })
        .await;
        until(&mut st, "the link back", 10, |s| s.connected).await;
        until(&mut vs, "the rebooted vehicle at 5 Hz again", 10, rated).await;
        cancel.cancel();
        v.stop().await;
    }
    // Not configured: two rounds of the link's once-a-second messages later (our TIMESYNC
    // question is answered in each), the vehicle still has its own rates.
    let (v, addr) = vehicle(VehicleConfig::new(Flavour::Px4)).await;
    let cancel = CancellationToken::new();
    let link = link_to(addr, &cancel).await;
    let mut st = link.state.clone();
    until(&mut st, "two TIMESYNC round trips", 10, |s| {
        s.clock.samples >= 2
    })
    .await;
    let s = v.state.borrow().clone();
    assert!((s.position_interval_s - 1.0 / 30.0).abs() < 1e-9, "{s:?}");
    assert!((s.attitude_interval_s - 1.0 / 50.0).abs() < 1e-9, "{s:?}");
    cancel.cancel();
    v.stop().await;
}

/// On a reordering Wi-Fi the vehicle's ACK of an earlier command can arrive again long after
/// it: a late copy must not answer a newer command of the same kind. A hand-made PX4 that
/// numbers its frames: it refuses an arm (seq 3), beats on, and once a new arm is pending the
/// refusal's copy comes again (seq 3, > 0.5 s later: not a mere duplicate); the link ignores
/// it as sent before the command, and takes the real answer that follows.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_late_copy_of_an_earlier_ack_does_not_answer_a_new_command() {
    use mavlink::dialects::common::{MavCmd, MavResult, COMMAND_ACK_DATA};
    let cancel = CancellationToken::new();
    let raw = std::sync::Arc::new(tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap());
    let link = link_to(raw.local_addr().unwrap(), &cancel).await;
    let mut buf = vec![0u8; 2048];
    let (_, gcs) = timeout(Duration::from_secs(5), raw.recv_from(&mut buf))
        .await
        .expect("the link's first heartbeat")
        .unwrap();
    let hb = heartbeat();
    let ack = |result| {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            result,
            ..Default::default()
        })
    };
    let send = |b: Vec<u8>| {
        let raw = raw.clone();
        async move { raw.send_to(&b, gcs).await.unwrap() }
    };
    for seq in 1..=2 {
        send(frame_of(1, 1, seq, &hb)).await;
    }
    let mut st = link.state.clone();
    until(&mut st, "the vehicle detected", 5, |s| s.connected).await;
    let refusal = frame_of(1, 1, 3, &ack(MavResult::MAV_RESULT_DENIED));
    send(refusal.clone()).await;
    send(frame_of(1, 1, 4, &hb)).await;
    until(&mut st, "seq 4 taken", 5, |s| s.telemetry.received >= 4).await;
    // Past the duplicate window: the copy is a late one, not a duplicate.
    tokio::time::sleep(Duration::from_secs_f64(session::DUPLICATE_WINDOW_S + 0.1)).await;
    let arm = {
        let link = link.clone();
        tokio::spawn(async move { link.command(VehicleCommand::Arm).await })
    };
    // The COMMAND_LONG arrives; then the late copy, then the real answer.
    let parser = fieldpilot::link::udp::Udp::open(&format!("udpout:{gcs}"), None)
        .unwrap()
        .unwrap();
    timeout(Duration::from_secs(5), async {
        loop {
            let (n, _) = raw.recv_from(&mut buf).await.unwrap();
            let asked = parser.parse(&buf[..n], gcs).messages.iter().any(|(_, m)| {
                matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)
            });
            if asked {
                return;
            }
        }
    })
    .await
    .expect("the arm command");
    send(refusal).await;
    until(&mut st, "the late copy seen", 5, |s| s.stale_acks == 1).await;
    send(frame_of(1, 1, 5, &ack(MavResult::MAV_RESULT_ACCEPTED))).await;
    let outcome = timeout(Duration::from_secs(5), arm).await.unwrap().unwrap();
    assert_eq!(
        outcome,
        CommandOutcome::Accepted,
        "the real answer, not the late refusal"
    );
    assert_eq!(link.state.borrow().duplicate_messages, 0);
    cancel.cancel();
}
