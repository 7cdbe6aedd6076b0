//! One controller step with 1, 10, 100 and 1000 obstacles (targets: ≤ 200 ns with one obstacle,
//! ≤ 10 µs with 1000). Run: `cargo bench --bench control`.

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use fieldpilot::control::{
    Controller, ControllerKind, Gains, Goal, Limits, Obstacle, VehicleState,
};
use fieldpilot::geometry::Vec3;
use std::hint::black_box;

fn obstacles(n: usize) -> Vec<Obstacle> {
    // Spread over a 6 m × 4 m lab, some moving, so every term is exercised.
    (0..n)
        .map(|i| {
            let a = i as f64 * 2.399_963; // golden angle
            let r = 0.3 + 2.0 * ((i as f64 + 0.5) / n as f64).sqrt();
            Obstacle {
                pos: Vec3::new(r * a.cos(), r * a.sin(), -1.0),
                vel: if i % 3 == 0 {
                    Vec3::new(0.2, -0.1, 0.0)
                } else {
                    Vec3::zeros()
                },
                radius: 0.1,
            }
        })
        .collect()
}

fn bench_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("controller_step");
    for n in [1usize, 10, 100, 1000] {
        let obst = obstacles(n);
        let state = VehicleState {
            pos: Vec3::new(-2.0, 0.1, -1.0),
            vel: Vec3::new(1.0, 0.0, 0.0),
            yaw: 0.0,
        };
        let goal = Goal::point(Vec3::new(2.5, -1.0, -1.0), 0.0);
        let mut ctrl = Controller::new(ControllerKind::Epfc, Gains::default(), Limits::default());
        group.bench_with_input(BenchmarkId::from_parameter(n), &obst, |b, obst| {
            b.iter(|| ctrl.step(black_box(&state), black_box(&goal), black_box(obst), 0.065))
        });
    }
    group.finish();
    // epfc-safe, safety filter included (target ≤ 20 µs with 100 obstacles).
    let mut group = c.benchmark_group("epfc_safe_step");
    for n in [1usize, 10, 100] {
        let obst = obstacles(n);
        let state = VehicleState {
            pos: Vec3::new(-3.0, 0.1, -1.0),
            vel: Vec3::new(1.0, 0.0, 0.0),
            yaw: 0.0,
        };
        let goal = Goal::point(Vec3::new(2.5, -1.0, -1.0), 0.0);
        let mut ctrl = Controller::new(
            ControllerKind::EpfcSafe,
            Gains::default(),
            Limits::default(),
        );
        group.bench_with_input(BenchmarkId::from_parameter(n), &obst, |b, obst| {
            b.iter(|| ctrl.step(black_box(&state), black_box(&goal), black_box(obst), 0.065))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_step);
criterion_main!(benches);
