//! Datagram arrival → world snapshot published, over loopback (target: p99 ≤ 50 µs). A fake
//! NatNet server answers the client's NAT_CONNECT, then sends one frame at a time and waits for
//! the snapshot it produces; the time from `send_to` returning to the watch firing is recorded.
//! Run: `cargo bench --bench mocap_latency` (prints p50 / p90 / p99 / max).

use fieldpilot::mocap::ingest::{run_natnet, SourceConfig};
use fieldpilot::mocap::natnet::{self, msg, Frame, RigidBody, ServerInfo, Version};
use fieldpilot::mocap::world::{World, WorldConfig, WorldSnapshot};
use std::time::{Duration, Instant};
use tokio::net::UdpSocket;
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

fn main() {
    // `cargo bench` passes --bench; `cargo test --benches` passes nothing useful: run short.
    let quick = !std::env::args().any(|a| a == "--bench");
    let n = if quick { 200 } else { 20_000 };
    // One worker: the client task and this sender share it, as a loaded daemon's tasks would
    // (a second worker only adds cross-thread wake-ups to the measurement on 2 cores).
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async move {
        let server = UdpSocket::bind("127.0.0.1:0").await.expect("bind");
        let cfg = SourceConfig {
            server: server.local_addr().expect("addr"),
            bind: "127.0.0.1:0".parse().expect("addr"),
            ..SourceConfig::default()
        };
        let (tx, mut rx) = watch::channel(WorldSnapshot::default());
        let cancel = CancellationToken::new();
        tokio::spawn(run_natnet(
            cfg,
            World::new(WorldConfig::default()),
            tx,
            tokio::time::Instant::now(),
            cancel.clone(),
        ));
        let mut buf = [0u8; 2048];
        let (_, client) = server.recv_from(&mut buf).await.expect("connect");
        let info = ServerInfo {
            app_name: "bench".into(),
            app_version: [1, 0, 0, 0],
            natnet_version: [4, 1, 0, 0],
            clock_hz: 10_000_000,
            data_port: 1511,
            multicast: false,
            multicast_group: [0; 4],
        };
        server
            .send_to(&natnet::encode_server_info(&info), client)
            .await
            .expect("send");
        let mut frame = Frame {
            bodies: (0..10)
                .map(|i| RigidBody {
                    id: i,
                    quat: [0.0, 0.0, 0.0, 1.0],
                    tracked: true,
                    ..RigidBody::default()
                })
                .collect(),
            ..Frame::default()
        };
        let mut out = Vec::new();
        let mut samples = Vec::with_capacity(n);
        for k in 0..n + 100 {
            frame.frame_number = k as i32 + 1;
            frame.timestamp_s = k as f64 / 120.0;
            natnet::encode_frame(&frame, Version::V4_1, &mut out);
            rx.borrow_and_update();
            server.send_to(&out, client).await.expect("send");
            let t0 = Instant::now();
            tokio::time::timeout(Duration::from_secs(2), rx.changed())
                .await
                .expect("snapshot within 2 s")
                .expect("publisher alive");
            if k >= 100 {
                samples.push(t0.elapsed());
            }
            // Drain whatever the client sent (MODELDEF requests, keep-alives).
            while let Ok(Ok(_)) =
                tokio::time::timeout(Duration::from_micros(1), server.recv_from(&mut buf)).await
            {}
            let _ = msg::MODELDEF;
        }
        cancel.cancel();
        samples.sort();
        let pct = |p: f64| samples[((samples.len() as f64 * p) as usize).min(samples.len() - 1)];
        println!(
            "natnet arrival -> snapshot ({} frames, 10 bodies): p50 {:?}  p90 {:?}  p99 {:?}  max {:?}",
            samples.len(),
            pct(0.5),
            pct(0.9),
            pct(0.99),
            samples[samples.len() - 1]
        );
    });
}
