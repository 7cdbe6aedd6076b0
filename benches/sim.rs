//! Whole simulations: the `paper` course on the `lag` plant (target ≤ 50 ms of wall time, i.e.
//! ≥ 1000× real time) and on the `quadrotor` plant (target ≥ 100× real time). The simulated
//! duration is printed so the real-time factor can be computed. Run: `cargo bench --bench sim`.

use criterion::{criterion_group, criterion_main, Criterion};
use fieldpilot::control::ControllerKind;
use fieldpilot::sim::config::SimConfig;
use fieldpilot::sim::{run, PlantKind, Scenario, ScenarioKind};
use std::hint::black_box;

fn bench_paper(c: &mut Criterion) {
    let mut group = c.benchmark_group("paper_course");
    group.sample_size(20);
    for plant in [PlantKind::Lag, PlantKind::Ardrone, PlantKind::Quadrotor] {
        let mut cfg = SimConfig::default();
        cfg.plant.kind = plant;
        let scenario = Scenario::build(ScenarioKind::Paper, &cfg.scenario);
        let simulated = run(&cfg, &scenario, ControllerKind::Epfc).duration_s;
        eprintln!(
            "paper course on {}: {simulated:.2} s simulated",
            plant.name()
        );
        group.bench_function(plant.name(), |b| {
            b.iter(|| run(black_box(&cfg), black_box(&scenario), ControllerKind::Epfc))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_paper);
criterion_main!(benches);
