//! Many seeds of one scenario (`fieldpilot sim --seeds A..B`): the success rate (no collision,
//! no leg timeout), the worst clearance and the median completion time, for any controller. The
//! runs are independent and deterministic, so they are spread over the machine's cores.

use super::run::{run, SimResult};
use super::scenario::{Scenario, ScenarioKind};
use crate::control::ControllerKind;
use crate::sim::config::SimConfig;
use serde::Serialize;

/// The summary of a batch.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BatchResult {
    pub scenario: &'static str,
    pub controller: &'static str,
    pub plant: &'static str,
    /// First and last seed (inclusive).
    pub seeds: [u64; 2],
    pub runs: usize,
    /// Runs without collision (clearance ≤ 0) and without a leg timeout.
    pub clean: usize,
    pub success_rate: f64,
    /// The smallest clearance over all runs, m (`None` without obstacles).
    pub worst_clearance_m: Option<f64>,
    /// Median simulated time to finish the course, s.
    pub median_completion_s: f64,
    /// Seeds whose run was not clean.
    pub failed_seeds: Vec<u64>,
}

fn clean(r: &SimResult) -> bool {
    !r.collided() && r.timeouts == 0
}

/// Runs `kind` with `controller` for every seed in `first..=last`.
pub fn batch(
    cfg: &SimConfig,
    kind: ScenarioKind,
    controller: ControllerKind,
    first: u64,
    last: u64,
) -> BatchResult {
    let seeds: Vec<u64> = (first..=last).collect();
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .max(1);
    let chunk = seeds.len().div_ceil(threads).max(1);
    let mut results: Vec<(u64, bool, Option<f64>, f64)> = std::thread::scope(|s| {
        let handles: Vec<_> = seeds
            .chunks(chunk)
            .map(|part| {
                s.spawn(move || {
                    part.iter()
                        .map(|&seed| {
                            let mut c = cfg.clone();
                            c.scenario.seed = seed;
                            let sc = Scenario::build(kind, &c.scenario);
                            let r = run(&c, &sc, controller);
                            (seed, clean(&r), r.min_clearance_m, r.duration_s)
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_default())
            .collect()
    });
    results.sort_by_key(|r| r.0);
    let runs = results.len();
    let clean_runs = results.iter().filter(|r| r.1).count();
    let mut times: Vec<f64> = results.iter().map(|r| r.3).collect();
    times.sort_by(f64::total_cmp);
    let median = match times.len() {
        0 => 0.0,
        n if n % 2 == 1 => times[n / 2],
        n => 0.5 * (times[n / 2 - 1] + times[n / 2]),
    };
    BatchResult {
        scenario: kind.name(),
        controller: controller.name(),
        plant: cfg.plant.kind.name(),
        seeds: [first, last],
        runs,
        clean: clean_runs,
        success_rate: if runs > 0 {
            clean_runs as f64 / runs as f64
        } else {
            0.0
        },
        worst_clearance_m: results.iter().filter_map(|r| r.2).min_by(f64::total_cmp),
        median_completion_s: median,
        failed_seeds: results.iter().filter(|r| !r.1).map(|r| r.0).collect(),
    }
}

/// A one-line-per-controller table of batch results.
pub fn batch_table(results: &[BatchResult]) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    if let Some(f) = results.first() {
        let _ = writeln!(
            out,
            "scenario {}, plant {}, seeds {}..{}",
            f.scenario, f.plant, f.seeds[0], f.seeds[1]
        );
    }
    let _ = writeln!(
        out,
        "{:<10} {:>6} {:>8} {:>10} {:>16} {:>14}",
        "controller", "runs", "clean", "success", "worst clear. m", "median time s"
    );
    for r in results {
        let _ = writeln!(
            out,
            "{:<10} {:>6} {:>8} {:>9.1}% {:>16} {:>14.2}",
            r.controller,
            r.runs,
            r.clean,
            100.0 * r.success_rate,
            r.worst_clearance_m
                .map_or_else(|| "—".to_string(), |c| format!("{c:.3}")),
            r.median_completion_s
        );
    }
    out
}
