//! `fieldpilot replay FILE --plant NAME`: the loop closed in the simulator from the recorded
//! start. Each flown segment (the steps with a goal: hovering, tracking, flying to a point)
//! starts the plant at rest at the vehicle's recorded pose; from then on the vehicle's body in
//! the replayed world is the plant's state, every other body (targets, obstacles, other
//! vehicles that are not flying) moves as recorded, and each step's command is held until the
//! next step, as the vehicle holds a setpoint. Between flown segments (taking off, landing: the
//! autopilot's own manoeuvres) the vehicle is the recorded one again.
//!
//! The goal of each step is the recorded one (a tracked target's recorded position), so a goal
//! that depends on the vehicle's own position (a standoff) is the flown vehicle's.

use crate::control::Command;
use crate::geometry::Vec3;
use crate::mocap::world::WorldSnapshot;
use crate::sim::plant::{Plant, PlantParams};
use crate::supervisor::tick::replay::Replayer;
use serde::Serialize;

/// One vehicle's flight, flown and simulated: the same measures for both.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Flown {
    /// RMS distance to the step's goal over the flown steps, m.
    pub goal_error_rms_m: f64,
    /// Distance to the goal at each segment's last step, the largest, m.
    pub final_goal_error_m: f64,
    /// Nearest obstacle surface over the flown steps, m (`None` without obstacles).
    pub min_clearance_m: Option<f64>,
    /// Fastest speed, m/s.
    pub max_speed_m_s: f64,
}

/// One vehicle's closed-loop what-if.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PlantReplay {
    pub name: String,
    pub plant: &'static str,
    /// Flown segments simulated.
    pub segments: usize,
    /// Steps simulated.
    pub steps: u64,
    pub recorded: Flown,
    pub simulated: Flown,
    /// Distance between the simulated and the recorded position at each step, m.
    pub position_diff_rms_m: f64,
    pub position_diff_max_m: f64,
    /// The top view of both paths (with `--out`).
    pub plot: Option<std::path::PathBuf>,
}

/// One simulated step: time, recorded and simulated position, goal, the speeds, the nearest
/// obstacle to each.
#[derive(Clone, Copy, Debug)]
struct Sample {
    t_s: f64,
    recorded: Vec3,
    simulated: Vec3,
    goal: Vec3,
    speeds: (f64, f64),
    clearance: (Option<f64>, Option<f64>),
    /// The last step of its segment.
    last: bool,
}

/// A vehicle's plant in flight.
struct Flying {
    plant: Plant,
    /// The plant's time, s (the steps' clock).
    t_s: f64,
    /// The setpoint held since the last step.
    cmd: Command,
}

/// Every vehicle's plant, and what each flew.
pub struct Sims {
    params: PlantParams,
    flying: Vec<Option<Flying>>,
    samples: Vec<Vec<Sample>>,
    segments: Vec<usize>,
}

fn body_index(snapshot: &WorldSnapshot, key: &str) -> Option<usize> {
    snapshot.bodies.iter().position(|b| b.key == key)
}

impl Sims {
    pub fn new(params: PlantParams, vehicles: usize) -> Sims {
        Sims {
            params,
            flying: (0..vehicles).map(|_| None).collect(),
            samples: vec![Vec::new(); vehicles],
            segments: vec![0; vehicles],
        }
    }

    /// Before vehicle `i`'s step at `t_s` (flown when `flown`): its plant started, advanced to
    /// `t_s` or stopped, and every flying vehicle's body in `snapshot` made its plant's state.
    pub fn before_step(
        &mut self,
        i: usize,
        t_s: f64,
        flown: bool,
        snapshot: &mut WorldSnapshot,
        replayer: &Replayer,
    ) {
        let h = self.params.substep();
        match (&mut self.flying[i], flown) {
            (slot @ None, true) => {
                let start = replayer
                    .body_key(i)
                    .and_then(|k| body_index(snapshot, k))
                    .map(|b| &snapshot.bodies[b]);
                if let Some(b) = start {
                    *slot = Some(Flying {
                        plant: Plant::new(&self.params, b.pos, b.yaw),
                        t_s,
                        cmd: Command::default(),
                    });
                    self.segments[i] += 1;
                }
            }
            (Some(f), true) => {
                while f.t_s + 0.5 * h <= t_s {
                    f.plant.step(&f.cmd, Vec3::zeros(), h);
                    f.t_s += h;
                }
            }
            (slot @ Some(_), false) => {
                *slot = None;
                if let Some(s) = self.samples[i].last_mut() {
                    s.last = true;
                }
            }
            (None, false) => {}
        }
        for (j, f) in self.flying.iter().enumerate() {
            let (Some(f), Some(k)) = (f, replayer.body_key(j)) else {
                continue;
            };
            if let Some(b) = body_index(snapshot, k) {
                let st = f.plant.state();
                let b = &mut snapshot.bodies[b];
                b.pos = st.pos;
                b.vel = st.vel;
                b.att = st.att;
                b.yaw = crate::geometry::QuatExt::yaw(&st.att);
            }
        }
    }

    /// After vehicle `i`'s step: its command held, and the step kept (the recorded position and
    /// velocity are the step's own).
    pub fn after_step(
        &mut self,
        i: usize,
        t_s: f64,
        cmd: Option<Command>,
        goal: Option<Vec3>,
        recorded: Option<(Vec3, Vec3)>,
        replayer: &Replayer,
    ) {
        let Some(f) = &mut self.flying[i] else {
            return;
        };
        if let Some(c) = cmd {
            f.cmd = c;
        }
        let (Some(goal), Some((rp, rv))) = (goal, recorded) else {
            return;
        };
        let st = f.plant.state();
        self.samples[i].push(Sample {
            t_s,
            recorded: rp,
            simulated: st.pos,
            goal,
            speeds: (rv.norm(), st.vel.norm()),
            clearance: (
                replayer.nearest_obstacle_m(rp),
                replayer.nearest_obstacle_m(st.pos),
            ),
            last: false,
        });
    }

    /// Each vehicle's report (`names` in the configuration's order), with a plot in `out`.
    pub fn finish(
        mut self,
        names: &[String],
        out: Option<&std::path::Path>,
    ) -> anyhow::Result<Vec<PlantReplay>> {
        let mut reports = Vec::new();
        for (i, name) in names.iter().enumerate() {
            let samples = std::mem::take(&mut self.samples[i]);
            let mut r = PlantReplay {
                name: name.clone(),
                plant: self.params.kind.name(),
                segments: self.segments[i],
                steps: samples.len() as u64,
                recorded: flown(&samples, |s| (s.recorded, s.speeds.0, s.clearance.0)),
                simulated: flown(&samples, |s| (s.simulated, s.speeds.1, s.clearance.1)),
                ..PlantReplay::default()
            };
            let d: Vec<f64> = samples
                .iter()
                .map(|s| (s.simulated - s.recorded).norm())
                .collect();
            r.position_diff_max_m = d.iter().copied().fold(0.0, f64::max);
            r.position_diff_rms_m = rms(&d);
            if let (Some(dir), false) = (out, samples.is_empty()) {
                std::fs::create_dir_all(dir)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
                let path = dir.join(format!("{name}.plant-{}.svg", r.plant));
                let xy = |f: fn(&Sample) -> Vec3| -> Vec<(f64, f64)> {
                    samples.iter().map(|s| (f(s).y, f(s).x)).collect()
                };
                crate::plot::paths(
                    &path,
                    &format!("{name}: flown (recorded) and on the {} plant", r.plant),
                    &[
                        ("recorded", xy(|s| s.recorded)),
                        (r.plant, xy(|s| s.simulated)),
                        ("goal", xy(|s| s.goal)),
                    ],
                )?;
                r.plot = Some(path);
                let mut csv = String::from(
                    "time_s,recorded_n,recorded_e,recorded_d,simulated_n,simulated_e,simulated_d,goal_n,goal_e,goal_d\n",
                );
                for s in &samples {
                    let (a, b, g) = (s.recorded, s.simulated, s.goal);
                    csv.push_str(&format!(
                        "{:.4},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5}\n",
                        s.t_s, a.x, a.y, a.z, b.x, b.y, b.z, g.x, g.y, g.z
                    ));
                }
                let trace = dir.join(format!("{name}.plant-{}.csv", r.plant));
                std::fs::write(&trace, csv)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", trace.display()))?;
            }
            reports.push(r);
        }
        Ok(reports)
    }
}

fn rms(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
    }
}

/// The measures of one path through `samples`: `of` gives its position, speed and clearance.
fn flown(samples: &[Sample], of: impl Fn(&Sample) -> (Vec3, f64, Option<f64>)) -> Flown {
    let errors: Vec<f64> = samples.iter().map(|s| (of(s).0 - s.goal).norm()).collect();
    let ends = samples
        .iter()
        .enumerate()
        .filter(|(k, s)| s.last || *k + 1 == samples.len())
        .map(|(k, _)| errors[k]);
    Flown {
        goal_error_rms_m: rms(&errors),
        final_goal_error_m: ends.fold(0.0, f64::max),
        min_clearance_m: samples
            .iter()
            .filter_map(|s| of(s).2)
            .min_by(f64::total_cmp),
        max_speed_m_s: samples.iter().map(|s| of(s).1).fold(0.0, f64::max),
    }
}
