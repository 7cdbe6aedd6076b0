//! What `fieldpilot sim` prints and writes: the JSON object, the paper-style comparison table,
//! the CSV trace and the SVG plots.

use super::run::{SimResult, Tracking};
use super::scenario::{Course, Scenario};
use crate::control::metrics::AxisMetrics;
use crate::geometry::{Vec3, Vec3Ext};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

const AXES: [&str; 3] = ["x", "y", "z"];

#[derive(Serialize)]
struct StepJson {
    index: usize,
    t_start_s: f64,
    from: [f64; 3],
    to: [f64; 3],
    /// Only the evaluated axes (|Δ| ≥ 5 cm).
    axes: BTreeMap<&'static str, AxisMetrics>,
}

/// The `--json` object of one run. The first eight fields are the contract; the rest extend it.
#[derive(Serialize)]
pub struct RunJson {
    scenario: &'static str,
    controller: &'static str,
    plant: &'static str,
    steps: Vec<StepJson>,
    min_clearance_m: Option<f64>,
    loop_time_s: f64,
    timeouts: u32,
    timed_out_legs: Vec<usize>,
    duration_s: f64,
    collided: bool,
    sanitized_commands: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    tracking: Option<Tracking>,
}

impl RunJson {
    pub fn new(r: &SimResult) -> RunJson {
        RunJson {
            scenario: r.scenario.name(),
            controller: r.controller.name(),
            plant: r.plant.name(),
            steps: r
                .steps
                .iter()
                .map(|s| StepJson {
                    index: s.index,
                    t_start_s: s.t_start_s,
                    from: s.from.to_array(),
                    to: s.to.to_array(),
                    axes: AXES
                        .iter()
                        .zip(s.axes)
                        .filter_map(|(n, a)| a.map(|a| (*n, a)))
                        .collect(),
                })
                .collect(),
            min_clearance_m: r.min_clearance_m,
            loop_time_s: r.loop_time_s,
            timeouts: r.timeouts,
            timed_out_legs: r.timed_out_legs.clone(),
            duration_s: r.duration_s,
            collided: r.collided(),
            sanitized_commands: r.sanitized,
            tracking: r.tracking,
        }
    }
}

fn fmt_opt(v: Option<f64>, prec: usize) -> String {
    v.map_or_else(|| "—".to_string(), |v| format!("{v:.prec$}"))
}

fn fmt_point(p: Vec3) -> String {
    format!("({:.1},{:.1})", p.x, p.y)
}

/// The paper-style table: per step and evaluated axis the overshoot and settling time of every
/// run side by side, then clearance, loop time and timeouts.
pub fn compare_table(runs: &[&SimResult]) -> String {
    let mut out = String::new();
    let Some(first) = runs.first() else {
        return out;
    };
    let _ = writeln!(
        out,
        "scenario {}, plant {} — overshoot % / 2% settling s per step and axis",
        first.scenario.name(),
        first.plant.name()
    );
    let mut header = format!("{:<4} {:<24} {:<4}", "step", "from → to", "axis");
    for r in runs {
        let _ = write!(header, " {:>18}", r.controller.name());
    }
    let _ = writeln!(out, "{header}");
    for (i, s) in first.steps.iter().enumerate() {
        for (a, name) in AXES.iter().enumerate() {
            if s.axes[a].is_none() {
                continue;
            }
            let mut row = format!(
                "{:<4} {:<24} {:<4}",
                i,
                format!("{} → {}", fmt_point(s.from), fmt_point(s.to)),
                name
            );
            for r in runs {
                let cell = r.steps.get(i).and_then(|s| s.axes[a]).map_or_else(
                    || "—".to_string(),
                    |m| format!("{:.1}% / {}", m.overshoot_pct, fmt_opt(m.settling_s, 2)),
                );
                let _ = write!(row, " {cell:>18}");
            }
            let _ = writeln!(out, "{row}");
        }
    }
    let mut summary = |label: &str, f: &dyn Fn(&SimResult) -> String| {
        let mut row = format!("{label:<34}");
        for r in runs {
            let _ = write!(row, " {:>18}", f(r));
        }
        let _ = writeln!(out, "{row}");
    };
    summary("min clearance m", &|r| fmt_opt(r.min_clearance_m, 3));
    summary("loop time s", &|r| format!("{:.2}", r.loop_time_s));
    summary("leg timeouts", &|r| r.timeouts.to_string());
    if runs.iter().any(|r| r.tracking.is_some()) {
        summary("tracking error rms / max m", &|r| {
            r.tracking.map_or_else(
                || "—".into(),
                |t| format!("{:.3} / {:.3}", t.rms_m, t.max_m),
            )
        });
        summary("yaw error rms rad", &|r| {
            fmt_opt(r.tracking.and_then(|t| t.yaw_rms_rad), 3)
        });
    }
    out
}

/// Writes `trace.csv`, `top.svg` and `error.svg` into `dir` (created if missing). `p_star` is
/// the obstacles' range of influence drawn around each obstacle, m.
pub fn write_outputs(
    dir: &Path,
    scenario: &Scenario,
    r: &SimResult,
    p_star: f64,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir)?;
    let mut f = std::io::BufWriter::new(std::fs::File::create(dir.join("trace.csv"))?);
    writeln!(
        f,
        "time_s,pos_n,pos_e,pos_d,vel_n,vel_e,vel_d,yaw_rad,cmd_vel_n,cmd_vel_e,cmd_vel_d,\
         cmd_yaw_rate,goal_n,goal_e,goal_d,ref_n,ref_e,ref_d,mode"
    )?;
    for s in &r.log {
        let mode = s
            .leg
            .map_or_else(|| "track".to_string(), |l| format!("leg{l}"));
        writeln!(
            f,
            "{:.4},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{}",
            s.t_s, s.pos.x, s.pos.y, s.pos.z, s.vel.x, s.vel.y, s.vel.z, s.yaw,
            s.cmd.vel_ned.x, s.cmd.vel_ned.y, s.cmd.vel_ned.z, s.cmd.yaw_rate,
            s.goal.x, s.goal.y, s.goal.z, s.reference.x, s.reference.y, s.reference.z, mode
        )?;
    }
    f.flush()?;
    plot_top(&dir.join("top.svg"), scenario, r, p_star)?;
    plot_error(&dir.join("error.svg"), r)?;
    Ok(())
}

/// Top view, north up (x to the top), east to the right.
/// East and north ranges (e0, e1, n0, n1) holding every point with a margin, at equal scales
/// on both axes of the 800 × 700 chart (circles stay round: the narrower range is widened).
fn top_view_bounds(pts: &[Vec3]) -> (f64, f64, f64, f64) {
    let (mut e0, mut e1, mut n0, mut n1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in pts {
        e0 = e0.min(p.y);
        e1 = e1.max(p.y);
        n0 = n0.min(p.x);
        n1 = n1.max(p.x);
    }
    if !(e0.is_finite() && n0.is_finite()) {
        (e0, e1, n0, n1) = (-1.0, 1.0, -1.0, 1.0);
    }
    let pad = 0.5;
    let (w_px, h_px) = (800.0 - 80.0, 700.0 - 90.0);
    let (mut we, mut hn) = (e1 - e0 + 2.0 * pad, n1 - n0 + 2.0 * pad);
    let (ce, cn) = (0.5 * (e0 + e1), 0.5 * (n0 + n1));
    if we / w_px < hn / h_px {
        we = hn * w_px / h_px;
    } else {
        hn = we * h_px / w_px;
    }
    (ce - 0.5 * we, ce + 0.5 * we, cn - 0.5 * hn, cn + 0.5 * hn)
}

fn plot_top(path: &Path, scenario: &Scenario, r: &SimResult, p_star: f64) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (800, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    // Bounds: everything drawn, plus a margin.
    let mut pts: Vec<Vec3> = r.log.iter().map(|s| s.pos).collect();
    pts.extend(scenario.legs().iter().map(|l| l.target));
    pts.extend(scenario.obstacles.iter().map(|o| o.pos));
    let target_path: Vec<Vec3> = match &scenario.course {
        Course::Track {
            path, duration_s, ..
        } => path.samples(*duration_s, 600),
        Course::Legs { .. } => Vec::new(),
    };
    pts.extend(target_path.iter().copied());
    let (e0, e1, n0, n1) = top_view_bounds(&pts);
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "{} — {} on {} (top view, north up)",
                r.scenario.name(),
                r.controller.name(),
                r.plant.name()
            ),
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(e0..e1, n0..n1)?;
    chart
        .configure_mesh()
        .x_desc("east (m)")
        .y_desc("north (m)")
        .draw()?;
    for o in &scenario.obstacles {
        let c = (o.pos.y, o.pos.x);
        chart.draw_series(std::iter::once(Circle::new(c, 4, RED.filled())))?;
        if o.radius > 0.0 {
            chart.draw_series(LineSeries::new(ring(c, o.radius), RED.stroke_width(2)))?;
        }
        if p_star.is_finite() {
            chart.draw_series(LineSeries::new(
                ring(c, o.radius + p_star),
                RED.mix(0.3).stroke_width(1),
            ))?;
        }
    }
    if !target_path.is_empty() {
        chart
            .draw_series(LineSeries::new(
                target_path.iter().map(|p| (p.y, p.x)),
                GREEN.stroke_width(2),
            ))?
            .label("target path")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], GREEN));
    }
    chart
        .draw_series(LineSeries::new(
            r.log.iter().map(|s| (s.pos.y, s.pos.x)),
            BLUE.stroke_width(2),
        ))?
        .label("drone")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    chart
        .draw_series(
            scenario
                .legs()
                .iter()
                .map(|l| TriangleMarker::new((l.target.y, l.target.x), 8, BLACK.filled())),
        )?
        .label("waypoints / target")
        .legend(|(x, y)| TriangleMarker::new((x + 10, y), 6, BLACK.filled()));
    crate::plot::legend_and_present(&mut chart, &root)
}

fn ring(c: (f64, f64), r: f64) -> Vec<(f64, f64)> {
    (0..=72)
        .map(|i| {
            let a = std::f64::consts::TAU * i as f64 / 72.0;
            (c.0 + r * a.cos(), c.1 + r * a.sin())
        })
        .collect()
}

/// Position error against the reference, per axis, over time.
fn plot_error(path: &Path, r: &SimResult) -> anyhow::Result<()> {
    let errs: Vec<(f64, Vec3)> = r.log.iter().map(|s| (s.t_s, s.pos - s.reference)).collect();
    crate::plot::error_series(
        path,
        &format!(
            "{} — {}: position error against the reference",
            r.scenario.name(),
            r.controller.name()
        ),
        &errs,
    )
}
