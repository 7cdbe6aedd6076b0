//! MAVLink link and mock-vehicle throughput (own harness; prints its numbers):
//! - encode + send of one velocity setpoint over UDP loopback (ns per setpoint), through the
//!   crate's connection and through the link's own UDP transport (what the daemon uses: a
//!   synchronous send from the tick thread);
//! - receive + decode of telemetry (LOCAL_POSITION_NED frames) through the `mavlink` crate and
//!   through the link's transport (messages/s), and on a `udpin` port shared by 250 links (the
//!   socket's reader sorting each frame to its system's link);
//! - the mock vehicle's autopilot + quadrotor physics (1 ms steps) and telemetry encoding for 50
//!   vehicles on one core: simulated seconds per wall second (≥ 1 = real time).
//!
//! Run: `cargo bench --bench link`.

use fieldpilot::geometry::Vec3;
use fieldpilot::link::codec::{self, SetpointFrame, Target};
use fieldpilot::link::flavour::{self, Flavour, FlightMode};
use fieldpilot::mock::vehicle::{Autopilot, VehicleConfig};
use mavlink::dialects::common::{MavCmd, MavMessage, LOCAL_POSITION_NED_DATA};
use mavlink::{AsyncMavConnection, MavHeader, MavlinkVersion};
use std::time::{Duration, Instant};

/// Sends `first` once, then `frame` to `to` as fast as it goes from a thread of its own, until
/// `stop`.
fn flood(
    first: Option<&[u8]>,
    frame: &[u8],
    to: std::net::SocketAddr,
) -> (
    std::sync::Arc<std::sync::atomic::AtomicBool>,
    std::thread::JoinHandle<()>,
) {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (first, frame) = (first.map(<[u8]>::to_vec), frame.to_vec());
    let flag = stop.clone();
    let sender = std::thread::spawn(move || {
        let s = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
        if let Some(f) = first {
            let _ = s.send_to(&f, to);
        }
        while !flag.load(std::sync::atomic::Ordering::Relaxed) {
            for _ in 0..64 {
                let _ = s.send_to(&frame, to);
            }
            std::thread::yield_now();
        }
    });
    (stop, sender)
}

/// One MAVLink 2 frame of `system`.
fn encode(system: u32, m: &MavMessage) -> Vec<u8> {
    let mut out = Vec::new();
    let header = MavHeader {
        system_id: system,
        component_id: 1,
        sequence: 0,
    };
    mavlink::write_versioned_msg(&mut out, MavlinkVersion::V2, header, m).expect("encode");
    out
}

/// A PX4 quadrotor's heartbeat (what pins a `udpin` link to its vehicle).
fn vehicle_heartbeat() -> MavMessage {
    use mavlink::dialects::common::{MavAutopilot, MavType, HEARTBEAT_DATA};
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        ..HEARTBEAT_DATA::default()
    })
}

fn main() {
    let quick = !std::env::args().any(|a| a == "--bench");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        // 1. encode + send.
        let sink = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
        let conn = mavlink::connect_async::<MavMessage>(&format!(
            "udpout:{}",
            sink.local_addr().expect("addr")
        ))
        .await
        .expect("connect");
        let target = Target {
            system_id: 1,
            component_id: 1,
            flavour: Flavour::Px4,
        };
        let me = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        };
        let n = if quick { 1_000 } else { 200_000 };
        let setpoint = |k: u32| {
            codec::velocity_setpoint(
                &target,
                k,
                Vec3::new(0.5, -0.2, 0.0),
                0.1,
                SetpointFrame::LocalNed,
            )
            .expect("finite")
        };
        let report = |what: &str, t0: Instant| {
            let per = t0.elapsed().as_nanos() as f64 / f64::from(n);
            println!(
                "encode + send one setpoint ({what}): {per:.0} ns ({:.0} setpoints/s)",
                1e9 / per
            );
        };
        let t0 = Instant::now();
        for k in 0..n {
            conn.send(&me, &setpoint(k)).await.expect("send");
        }
        report("UDP loopback", t0);

        // 1b. the same through the link's own transport (a plain sendto from this thread).
        let udp = fieldpilot::link::udp::Udp::open(
            &format!("udpout:{}", sink.local_addr().expect("addr")),
            None,
        )
        .expect("udp address")
        .expect("open");
        let t0 = Instant::now();
        for k in 0..n {
            udp.send(me, &setpoint(k)).expect("send");
        }
        report("the link's UDP transport, from the calling thread", t0);

        // 2. receive + decode.
        let rx_sock = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
        rx_sock.set_nonblocking(true).expect("nonblocking");
        let rx_addr = rx_sock.local_addr().expect("addr");
        let udp =
            mavlink::UdpConfig::from_socket(rx_sock, mavlink::UdpMode::Udpin).expect("config");
        let rx = mavlink::AsyncConnectable::connect_async::<MavMessage>(&udp)
            .await
            .expect("connect");
        let mut frame = Vec::new();
        mavlink::write_versioned_msg(
            &mut frame,
            MavlinkVersion::V2,
            MavHeader {
                system_id: 1,
                component_id: 1,
                sequence: 0,
            },
            &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: 1,
                x: 1.0,
                y: 2.0,
                z: -1.0,
                vx: 0.1,
                vy: 0.0,
                vz: 0.0,
            }),
        )
        .expect("encode");
        let secs = if quick { 0.2 } else { 2.0 };
        let (stop, sender) = flood(None, &frame, rx_addr);
        let t0 = Instant::now();
        let mut got = 0u64;
        while t0.elapsed() < Duration::from_secs_f64(secs) {
            if let Ok(Ok(_)) = tokio::time::timeout(Duration::from_millis(100), rx.recv()).await {
                got += 1;
            }
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let _ = sender.join();
        println!(
            "receive + decode telemetry (LOCAL_POSITION_NED, UDP loopback): {:.0} messages/s",
            got as f64 / t0.elapsed().as_secs_f64()
        );

        // 2b. the same through the link's transport: datagram → counted parse.
        let link_rx = fieldpilot::link::udp::Udp::open("udpin:127.0.0.1:0", None)
            .expect("udp address")
            .expect("open");
        let rx_addr = link_rx.local_addr().expect("addr");
        let sock = link_rx.async_socket().expect("socket");
        // The link takes a vehicle's frames once its heartbeat pinned it.
        let heartbeat = encode(1, &vehicle_heartbeat());
        let (stop, sender) = flood(Some(&heartbeat), &frame, rx_addr);
        let mut buf = vec![0u8; 65_536];
        let t0 = Instant::now();
        let (mut got, mut garbage) = (0u64, 0usize);
        while t0.elapsed() < Duration::from_secs_f64(secs) {
            if let Ok(Ok((n, from))) =
                tokio::time::timeout(Duration::from_millis(100), sock.recv_from(&mut buf)).await
            {
                let r = link_rx.parse(&buf[..n], from);
                got += r.messages.len() as u64;
                garbage += r.garbage_bytes;
            }
        }
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let _ = sender.join();
        assert_eq!(garbage, 0);
        println!(
            "receive + decode telemetry (the link's UDP transport, bytes counted): {:.0} messages/s",
            got as f64 / t0.elapsed().as_secs_f64()
        );

        // 2c. a shared `udpin` port (a router in front of a swarm): 2 and 250 links on one socket,
        // system ids 1–N, the socket's own reader sorting every frame to its system's link;
        // the flood is vehicle N's (a heartbeat to pin it, then telemetry).
        for links in [2u8, 250] {
            // A free port (the links join a hub by its address; port 0 would open one each).
            let port_addr = std::net::UdpSocket::bind("127.0.0.1:0")
                .and_then(|s| s.local_addr())
                .expect("a free port");
            let mut members = Vec::new();
            for system in 1..=links {
                let u = fieldpilot::link::udp::Udp::open(&format!("udpin:{port_addr}"), None)
                    .expect("udp address")
                    .expect("open");
                members.push(std::sync::Arc::new(
                    u.with_identity(Some(system), Duration::from_secs(3)),
                ));
            }
            let mut inboxes: Vec<_> = members
                .iter()
                .map(|m| m.subscribe().expect("subscribe"))
                .collect();
            let heartbeat = encode(u32::from(links), &vehicle_heartbeat());
            let telemetry = encode(
                u32::from(links),
                &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA::default()),
            );
            let (stop, sender) = flood(Some(&heartbeat), &telemetry, port_addr);
            let last = inboxes.last_mut().expect("a link");
            let t0 = Instant::now();
            let mut got = 0u64;
            while t0.elapsed() < Duration::from_secs_f64(secs) {
                if let Ok(Some(r)) = tokio::time::timeout(Duration::from_millis(100), last.recv()).await
                {
                    got += r.messages.len() as u64;
                }
            }
            stop.store(true, std::sync::atomic::Ordering::Relaxed);
            let _ = sender.join();
            println!(
                "receive + sort telemetry on a port shared by {links} links (the socket's reader): {:.0} messages/s",
                got as f64 / t0.elapsed().as_secs_f64()
            );
            drop((inboxes, members));
        }
    });

    // 3. 50 mock vehicles on one core (this thread).
    let vehicles = 50;
    let sim_s = if quick { 0.5 } else { 10.0 };
    let mut aps: Vec<Autopilot> = (0..vehicles)
        .map(|i| {
            let mut ap = Autopilot::new(VehicleConfig {
                system_id: i as u8 + 1,
                ..VehicleConfig::new(Flavour::Px4)
            });
            let arm = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
            ap.on_command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, arm, 0.0);
            ap.on_command(
                MavCmd::MAV_CMD_NAV_TAKEOFF,
                [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.5],
                0.0,
            );
            ap
        })
        .collect();
    let mut out = Vec::with_capacity(512);
    let t0 = Instant::now();
    let steps = (sim_s / 0.001) as usize;
    for k in 0..steps {
        let t = k as f64 * 0.001;
        for (i, ap) in aps.iter_mut().enumerate() {
            if k % 50 == 0 {
                ap.on_setpoint(t, Vec3::new(0.3, 0.1 * i as f64 / 50.0, 0.0), 0.0);
            }
            if k == 3000 {
                let [p1, p2, p3] = flavour::set_mode_params(Flavour::Px4, FlightMode::Offboard);
                ap.on_command(
                    MavCmd::MAV_CMD_DO_SET_MODE,
                    [p1, p2, p3, 0.0, 0.0, 0.0, 0.0],
                    t,
                );
            }
            ap.step(t, 0.001);
            // Telemetry at the mock's rates: position 30 Hz, attitude 50 Hz, heartbeat 1 Hz.
            let ms = k as u32;
            for (every, msg) in [
                (33, ap.local_position(ms)),
                (20, ap.attitude(ms)),
                (1000, ap.heartbeat()),
            ] {
                if k % every == 0 {
                    out.clear();
                    let _ = mavlink::write_versioned_msg(
                        &mut out,
                        MavlinkVersion::V2,
                        MavHeader {
                            system_id: 1,
                            component_id: 1,
                            sequence: 0,
                        },
                        &msg,
                    );
                }
            }
            ap.outbox.clear();
        }
    }
    let wall = t0.elapsed().as_secs_f64();
    println!(
        "{vehicles} mock vehicles, 1 ms physics + telemetry encoding, one core: {sim_s} s simulated in {wall:.2} s ({:.1}x real time)",
        sim_s / wall
    );
}
