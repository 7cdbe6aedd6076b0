//! Decoding a frame with 10 rigid bodies — NatNet, a QTM 6D packet (with the rotation matrix →
//! quaternion of every body, as the client does), and ten VRPN tracker reports (one server
//! cycle) — target ≥ 1,000,000 frames/s on one core, no allocation per frame in steady state.
//! Run: `cargo bench --bench mocap`.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use fieldpilot::mocap::natnet::{self, Frame, RigidBody, Version};
use std::hint::black_box;

fn bench_decode(c: &mut Criterion) {
    let mut group = c.benchmark_group("natnet_decode_10_bodies");
    group.throughput(Throughput::Elements(1));
    let frame = Frame {
        frame_number: 1234,
        bodies: (0..10)
            .map(|i| RigidBody {
                id: i,
                pos: [0.1 * i as f32, 1.0, -0.5],
                quat: [0.0, 0.0, 0.0, 1.0],
                error: 0.0003,
                tracked: true,
            })
            .collect(),
        timestamp_s: 12.0,
        ..Frame::default()
    };
    for v in [Version::V3_0, Version::V4_1] {
        let mut buf = Vec::new();
        natnet::encode_frame(&frame, v, &mut buf);
        let mut out = Frame::default();
        group.bench_with_input(BenchmarkId::from_parameter(v), &buf, |b, buf| {
            b.iter(|| {
                let (_, payload) = natnet::split_header(black_box(buf)).unwrap();
                natnet::decode_frame(payload, v, &mut out).unwrap();
                black_box(out.bodies.len())
            })
        });
    }
    group.finish();
}

fn bench_qtm_vrpn(c: &mut Criterion) {
    use fieldpilot::mocap::qtm::{self, Body6d, Frame6d};
    use fieldpilot::mocap::vrpn::{self, Header, PosQuat};
    let mut group = c.benchmark_group("rig_decode_10_bodies");
    group.throughput(Throughput::Elements(1));
    let frame = Frame6d {
        timestamp_us: 12_000_000,
        frame: 1234,
        bodies: (0..10)
            .map(|i| Body6d {
                pos_mm: [100.0 * i as f32, 1000.0, -500.0],
                rot: qtm::quat_to_columns([0.0, 0.0, 0.38, 0.925]),
                residual: None,
            })
            .collect(),
        ..Frame6d::default()
    };
    let mut wire = Vec::new();
    qtm::encode_6d(&frame, false, &mut wire);
    let mut out = Frame6d::default();
    group.bench_function("qtm_6d", |b| {
        b.iter(|| {
            let (_, payload, _) = qtm::split_packet(black_box(&wire)).unwrap().unwrap();
            qtm::decode_6d(payload, &mut out).unwrap();
            black_box(out.bodies.iter().map(|b| b.quat_xyzw()[3]).sum::<f64>())
        })
    });
    let mut stream = Vec::new();
    for i in 0..10 {
        let r = PosQuat {
            sensor: 0,
            pos: [0.1 * f64::from(i), 1.0, -0.5],
            quat: [0.0, 0.0, 0.38, 0.925],
        };
        vrpn::encode_message(
            Header {
                sec: 1,
                usec: 2,
                sender: i,
                kind: 0,
            },
            0,
            &vrpn::encode_pos_quat(&r),
            &mut stream,
        );
    }
    group.bench_function("vrpn_10_reports", |b| {
        b.iter(|| {
            let buf = black_box(&stream);
            let (mut at, mut sum) = (0, 0.0);
            while let Ok(Some((_, payload, used))) = vrpn::split_message(&buf[at..]) {
                at += used;
                sum += vrpn::decode_pos_quat(payload).unwrap().pos[0];
            }
            black_box(sum)
        })
    });
    group.finish();
}

criterion_group!(benches, bench_decode, bench_qtm_vrpn);
criterion_main!(benches);
