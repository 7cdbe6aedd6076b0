//! Decoding a NatNet frame with 10 rigid bodies (target ≥ 1,000,000 frames/s on one core, no
//! allocation per frame in steady state). Run: `cargo bench --bench mocap`.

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

criterion_group!(benches, bench_decode);
criterion_main!(benches);
