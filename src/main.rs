//! The `fieldpilot` command line: a thin shell over the library.

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use fieldpilot::config::SimConfig;
use fieldpilot::control::ControllerKind;
use fieldpilot::sim::batch::{batch, batch_table};
use fieldpilot::sim::report::{compare_table, write_outputs, RunJson};
use fieldpilot::sim::{self, PlantKind, Scenario, ScenarioKind};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "fieldpilot",
    version,
    about = "Fly drones in a motion-capture lab with the ePFC"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate a scenario (no hardware, no network) and report the paper's metrics.
    Sim(SimArgs),
}

#[derive(Clone, Copy, ValueEnum)]
enum ScenarioArg {
    Paper,
    Static,
    StaticObstacle,
    Square,
    Waypoints,
    Dynamic,
    Random,
}

#[derive(Clone, Copy, ValueEnum)]
enum ControllerArg {
    Pfc,
    Epfc,
    EpfcSafe,
}

#[derive(Clone, Copy, ValueEnum)]
enum PlantArg {
    Lag,
    Ardrone,
    Quadrotor,
}

#[derive(clap::Args)]
struct SimArgs {
    /// The course to fly.
    #[arg(long, value_enum, default_value = "paper")]
    scenario: ScenarioArg,
    /// The control law (ignored with --compare).
    #[arg(long, value_enum, default_value = "epfc")]
    controller: ControllerArg,
    /// The vehicle model (overrides plant.kind of --config).
    #[arg(long, value_enum)]
    plant: Option<PlantArg>,
    /// TOML file with gains, plant parameters, controller period and scenario parameters.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Run the PFC, the ePFC and epfc-safe on the same scenario and print the paper-style table.
    #[arg(long)]
    compare: bool,
    /// Print one JSON object to stdout instead of the table.
    #[arg(long)]
    json: bool,
    /// Write the trace (CSV) and plots (SVG) into this directory.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Number of obstacles of the random scenario.
    #[arg(long, value_name = "K")]
    obstacles: Option<usize>,
    /// Seed of the random scenario, noise and gusts.
    #[arg(long, value_name = "N", conflicts_with = "seeds")]
    seed: Option<u64>,
    /// Batch mode: run every seed A..B (inclusive) and print the success rate (no collision, no
    /// timeout), worst clearance and median completion time.
    #[arg(long, value_name = "A..B", value_parser = parse_seeds, conflicts_with = "out")]
    seeds: Option<(u64, u64)>,
}

fn parse_seeds(s: &str) -> Result<(u64, u64), String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("expected A..B, got {s:?}"))?;
    let a: u64 = a.trim().parse().map_err(|e| format!("{a:?}: {e}"))?;
    let b: u64 = b.trim().parse().map_err(|e| format!("{b:?}: {e}"))?;
    if b < a {
        return Err(format!("{a}..{b}: the last seed is before the first"));
    }
    if b - a >= 100_000 {
        return Err("at most 100000 seeds".into());
    }
    Ok((a, b))
}

fn scenario_kind(a: ScenarioArg) -> ScenarioKind {
    match a {
        ScenarioArg::Paper => ScenarioKind::Paper,
        ScenarioArg::Static => ScenarioKind::Static,
        ScenarioArg::StaticObstacle => ScenarioKind::StaticObstacle,
        ScenarioArg::Square => ScenarioKind::Square,
        ScenarioArg::Waypoints => ScenarioKind::Waypoints,
        ScenarioArg::Dynamic => ScenarioKind::Dynamic,
        ScenarioArg::Random => ScenarioKind::Random,
    }
}

fn run_sim(args: SimArgs) -> anyhow::Result<()> {
    let mut cfg = match &args.config {
        Some(path) => SimConfig::load(path)?,
        None => SimConfig::default(),
    };
    if let Some(p) = args.plant {
        cfg.plant.kind = match p {
            PlantArg::Lag => PlantKind::Lag,
            PlantArg::Ardrone => PlantKind::Ardrone,
            PlantArg::Quadrotor => PlantKind::Quadrotor,
        };
    }
    if let Some(k) = args.obstacles {
        cfg.scenario.obstacles = k;
    }
    if let Some(s) = args.seed {
        cfg.scenario.seed = s;
    }
    cfg.validate()?;
    let scenario = Scenario::build(scenario_kind(args.scenario), &cfg.scenario);
    let kinds: Vec<ControllerKind> = if args.compare {
        vec![
            ControllerKind::Pfc,
            ControllerKind::Epfc,
            ControllerKind::EpfcSafe,
        ]
    } else {
        vec![match args.controller {
            ControllerArg::Pfc => ControllerKind::Pfc,
            ControllerArg::Epfc => ControllerKind::Epfc,
            ControllerArg::EpfcSafe => ControllerKind::EpfcSafe,
        }]
    };
    if let Some((a, b)) = args.seeds {
        let results: Vec<_> = kinds
            .iter()
            .map(|k| batch(&cfg, scenario.kind, *k, a, b))
            .collect();
        if args.json {
            let text = if args.compare {
                let map: serde_json::Map<String, serde_json::Value> = results
                    .iter()
                    .map(|r| Ok((r.controller.to_string(), serde_json::to_value(r)?)))
                    .collect::<Result<_, serde_json::Error>>()?;
                serde_json::to_string(&map)?
            } else {
                serde_json::to_string(&results[0])?
            };
            println!("{text}");
        } else {
            print!("{}", batch_table(&results));
        }
        return Ok(());
    }
    let results: Vec<_> = kinds
        .iter()
        .map(|k| sim::run(&cfg, &scenario, *k))
        .collect();
    if let Some(dir) = &args.out {
        for r in &results {
            let d = if args.compare {
                dir.join(r.controller.name())
            } else {
                dir.clone()
            };
            write_outputs(&d, &scenario, r, cfg.controller.p_star)
                .with_context(|| format!("writing {}", d.display()))?;
        }
    }
    if args.json {
        let text = if args.compare {
            let map: serde_json::Map<String, serde_json::Value> = results
                .iter()
                .map(|r| {
                    Ok((
                        r.controller.name().to_string(),
                        serde_json::to_value(RunJson::new(r))?,
                    ))
                })
                .collect::<Result<_, serde_json::Error>>()?;
            serde_json::to_string(&map)?
        } else {
            serde_json::to_string(&RunJson::new(&results[0]))?
        };
        println!("{text}");
    } else {
        let refs: Vec<_> = results.iter().collect();
        print!("{}", compare_table(&refs));
    }
    Ok(())
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Sim(args) => run_sim(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("fieldpilot: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
