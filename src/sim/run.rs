//! The simulation runner: the pure controller at a fixed period, a plant integrated in substeps
//! between ticks (zero-order hold on the command), a sensor adding latency and noise, and the
//! metrics of [`crate::control::metrics`] computed on the true trajectory.

use super::plant::{Plant, PlantKind, SensorParams, TrueState, Wind};
use super::rng::Rng;
use super::scenario::{Course, Scenario, ScenarioKind};
use crate::control::estimate::VelocityFilter;
use crate::control::goal::{LegEvent, WaypointTracker};
use crate::control::metrics::{rms_max, step_metrics, ClearanceMeter, StepMetrics, Switch};
use crate::control::{Command, Controller, ControllerKind, Goal, VehicleState, YawMode};
use crate::geometry::{heading_to, wrap_pi, Vec3, Vec3Ext};
use crate::sim::config::SimConfig;
use serde::Serialize;
use std::collections::VecDeque;

/// One controller tick of the run, for the CSV trace and the plots.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sample {
    pub t_s: f64,
    /// True position and velocity, NED.
    pub pos: Vec3,
    pub vel: Vec3,
    pub yaw: f64,
    /// The command sent at this tick.
    pub cmd: Command,
    /// The goal (target) position at this tick.
    pub goal: Vec3,
    /// The point the drone should settle at (goal minus standoff) — the metrics' reference.
    pub reference: Vec3,
    /// Leg number (waypoint courses) or `None` while tracking.
    pub leg: Option<usize>,
}

/// Tracking-error summary of a moving-target scenario.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Tracking {
    /// RMS and maximum of |‖p_d − p_t‖ − r_s|, m.
    pub rms_m: f64,
    pub max_m: f64,
    /// RMS heading error against the bearing to the target (face-target scenarios), rad.
    pub yaw_rms_rad: Option<f64>,
    /// The errors are measured from this time on, s.
    pub from_s: f64,
}

/// Everything a run produced.
#[derive(Clone, Debug)]
pub struct SimResult {
    pub scenario: ScenarioKind,
    pub controller: ControllerKind,
    pub plant: PlantKind,
    pub steps: Vec<StepMetrics>,
    /// Minimum clearance over the run (`None` without obstacles), m.
    pub min_clearance_m: Option<f64>,
    /// Mean time of one lap after the first (waypoint courses with ≥ 2 laps), else the time of
    /// the run, s.
    pub loop_time_s: f64,
    pub timeouts: u32,
    /// Leg numbers (0-based, counting across laps) that timed out.
    pub timed_out_legs: Vec<usize>,
    /// Simulated time, s.
    pub duration_s: f64,
    pub tracking: Option<Tracking>,
    /// Commands that had to be replaced by hover because of a non-finite value.
    pub sanitized: u32,
    pub log: Vec<Sample>,
}

impl SimResult {
    /// True when the vehicle touched an obstacle (clearance ≤ 0).
    pub fn collided(&self) -> bool {
        self.min_clearance_m.is_some_and(|c| c <= 0.0)
    }
}

/// Mocap-like measurement of the true state: delayed, optionally noisy; velocity from the
/// estimator when noisy (as the daemon does), the true delayed velocity otherwise.
struct Sensor {
    params: SensorParams,
    rng: Rng,
    history: VecDeque<(f64, TrueState)>,
    filter: VelocityFilter,
    next_sample_s: f64,
    last: VehicleState,
}

impl Sensor {
    fn new(params: SensorParams, seed: u64, t0: f64, truth: TrueState) -> Sensor {
        let mut s = Sensor {
            params,
            rng: Rng::new(seed ^ 0x006D_6F63_6170),
            history: VecDeque::new(),
            filter: VelocityFilter::default(),
            next_sample_s: t0,
            last: VehicleState {
                pos: truth.pos,
                vel: Vec3::zeros(),
                yaw: truth.yaw(),
            },
        };
        s.record(t0, truth);
        s
    }

    fn noisy(&self) -> bool {
        self.params.noise_pos_m > 0.0 || self.params.noise_yaw_rad > 0.0
    }

    fn delayed(&self, t: f64) -> TrueState {
        let when = t - self.params.latency_s + 1e-9;
        self.history
            .iter()
            .rev()
            .find(|(ts, _)| *ts <= when)
            .or_else(|| self.history.front())
            .map(|(_, s)| *s)
            .unwrap_or_default()
    }

    fn record(&mut self, t: f64, truth: TrueState) {
        self.history.push_back((t, truth));
        let keep_after = t - self.params.latency_s - 0.05;
        while self.history.len() > 2 && self.history[1].0 < keep_after {
            self.history.pop_front();
        }
        if self.noisy() && t + 1e-9 >= self.next_sample_s {
            let d = self.delayed(t);
            let sd = self.params.noise_pos_m;
            let n = Vec3::new(
                self.rng.gaussian(),
                self.rng.gaussian(),
                self.rng.gaussian(),
            );
            let z = d.pos + sd * n;
            self.filter.update(t, z);
            self.last.pos = z;
            self.last.yaw = wrap_pi(d.yaw() + self.params.noise_yaw_rad * self.rng.gaussian());
            self.last.vel = self.filter.estimate().map_or(Vec3::zeros(), |(_, _, v)| v);
            self.next_sample_s += 1.0 / self.params.rate_hz;
        }
    }

    fn measure(&self, t: f64) -> VehicleState {
        if self.noisy() {
            return self.last;
        }
        let d = self.delayed(t);
        VehicleState {
            pos: d.pos,
            vel: d.vel,
            yaw: d.yaw(),
        }
    }
}

/// The position the waypoint rules and the metrics judge on a leg. Without standoff it is the
/// position itself. With a standoff every point of the sphere of radius r_s around the target is
/// an equally good place to be (the drone may have been deflected round an obstacle), so the
/// error is measured to the nearest point of that sphere and expressed relative to the leg's
/// nominal settle point: `settle + (p − nearest)`.
fn on_leg(leg: &super::scenario::Leg, p: Vec3) -> Vec3 {
    if leg.standoff_m <= 0.0 {
        return p;
    }
    let goal = Goal {
        pos: leg.target,
        vel: Vec3::zeros(),
        standoff_m: leg.standoff_m,
        yaw: YawMode::Hold(0.0),
    };
    leg.settle + (p - goal.settle_point(p))
}

/// What a run records as it goes, for its metrics and its log.
#[derive(Default)]
struct Record {
    /// (time, position as the metrics see it) at every plant substep.
    trace: Vec<(f64, Vec3)>,
    switches: Vec<Switch>,
    log: Vec<Sample>,
    laps_done: Vec<f64>,
    timed_out_legs: Vec<usize>,
    sanitized: u32,
    dist_err: Vec<f64>,
    yaw_err: Vec<f64>,
}

/// One step's goal: the goal itself, the reference the error is measured to, the leg (waypoint
/// courses) and whether the course is done.
struct StepGoal {
    goal: Goal,
    reference: Vec3,
    leg: Option<usize>,
    done: bool,
}

/// A waypoint course at `t`: the tracker moves on (a reached or timed-out leg recorded as a
/// switch, a finished lap as a lap), and the goal is the current leg's target.
fn legs_goal(
    scenario: &Scenario,
    legs: &[super::scenario::Leg],
    tr: &mut WaypointTracker,
    t: f64,
    measured: Vec3,
    rec: &mut Record,
) -> StepGoal {
    let (leg_before, idx_before, timeouts_before) = (tr.leg(), tr.index(), tr.timeouts());
    let ev = tr.update(t, on_leg(&legs[idx_before], measured));
    if tr.timeouts() > timeouts_before {
        rec.timed_out_legs.push(leg_before);
    }
    match ev {
        LegEvent::Reached | LegEvent::TimedOut => {
            rec.switches.push(Switch {
                t_s: t,
                from: legs[idx_before].settle,
                to: legs[tr.index()].settle,
            });
            if tr.index() == 0 {
                rec.laps_done.push(t);
            }
        }
        LegEvent::Finished => rec.laps_done.push(t),
        LegEvent::None => {}
    }
    let leg = legs[tr.index()];
    StepGoal {
        goal: Goal {
            pos: leg.target,
            vel: Vec3::zeros(),
            standoff_m: leg.standoff_m,
            yaw: YawMode::Hold(scenario.start_yaw),
        },
        reference: leg.settle,
        leg: Some(tr.leg()),
        done: tr.is_finished(),
    }
}

/// A tracking course at `t`: the moving target (with its velocity), faced if asked.
fn track_goal(scenario: &Scenario, t: f64, measured: Vec3) -> Option<StepGoal> {
    let Course::Track {
        path,
        standoff_m,
        face_target,
        duration_s,
        ..
    } = &scenario.course
    else {
        return None;
    };
    let (pt, vt) = path.at(t);
    let goal = Goal {
        pos: pt,
        vel: vt,
        standoff_m: *standoff_m,
        yaw: if *face_target {
            YawMode::FaceTarget
        } else {
            YawMode::Hold(scenario.start_yaw)
        },
    };
    Some(StepGoal {
        reference: goal.settle_point(measured),
        goal,
        leg: None,
        done: t >= *duration_s - 1e-9,
    })
}

/// The simulated flight: the plant and what runs beside it for one controller period, in `n_sub` substeps of `h`:
/// wind, the sensor's history, the clearance, and the metrics' trace and tracking error.
struct Flight<'a> {
    scenario: &'a Scenario,
    legs: &'a [super::scenario::Leg],
    plant: Plant,
    wind: Wind,
    sensor: Sensor,
    clearance: ClearanceMeter,
}

impl Flight<'_> {
    fn advance(
        &mut self,
        cmd: &Command,
        t: f64,
        n_sub: usize,
        h: f64,
        tracker: Option<&WaypointTracker>,
        rec: &mut Record,
    ) {
        let obstacles = &self.scenario.obstacles;
        for i in 1..=n_sub {
            let ts = t + i as f64 * h;
            let w = self.wind.step(h);
            self.plant.step(cmd, w, h);
            let s = self.plant.state();
            let p_metric = match tracker {
                Some(tr) => on_leg(&self.legs[tr.index()], s.pos),
                None => s.pos,
            };
            rec.trace.push((ts, p_metric));
            self.clearance
                .update(s.pos, obstacles.iter().map(|o| (o.pos, o.radius)));
            self.sensor.record(ts, s);
            if let Course::Track {
                path,
                standoff_m,
                metrics_from_s,
                ..
            } = &self.scenario.course
            {
                if ts >= *metrics_from_s {
                    let pt = path.at(ts).0;
                    rec.dist_err.push(((s.pos - pt).norm() - standoff_m).abs());
                }
            }
        }
    }
}

/// Runs `scenario` with controller `kind` under `cfg`. Deterministic for a given config.
pub fn run(cfg: &SimConfig, scenario: &Scenario, kind: ControllerKind) -> SimResult {
    let period = cfg.sim.period_s;
    let n_sub = (period / cfg.plant.substep()).round().max(1.0) as usize;
    let h = period / n_sub as f64;
    let seed = cfg.scenario.seed;
    let plant = Plant::new(&cfg.plant, scenario.start, scenario.start_yaw);
    let legs = scenario.legs();
    let mut world = Flight {
        scenario,
        legs,
        wind: Wind::new(cfg.plant.wind, seed),
        sensor: Sensor::new(cfg.plant.sensor, seed, 0.0, plant.state()),
        plant,
        clearance: ClearanceMeter::new(scenario.vehicle_radius_m),
    };
    let mut ctrl = Controller::new(kind, cfg.controller, cfg.limits)
        .with_fence(cfg.fence)
        .with_yaw(cfg.yaw)
        .with_safe(cfg.safe);
    let obstacles = &scenario.obstacles;
    world
        .clearance
        .update(scenario.start, obstacles.iter().map(|o| (o.pos, o.radius)));
    let (mut tracker, max_time) = match &scenario.course {
        Course::Legs { legs, loops } => {
            let settle = legs.iter().map(|l| l.settle).collect();
            let t_max = (legs.len() as f64 * *loops as f64) * (scenario.rules.timeout_s + period);
            (
                Some(WaypointTracker::new(settle, scenario.rules, *loops, 0.0)),
                t_max + 1.0,
            )
        }
        Course::Track { duration_s, .. } => (None, *duration_s),
    };
    let mut rec = Record {
        trace: vec![(0.0, scenario.start)],
        ..Record::default()
    };
    if let Some(leg) = legs.first() {
        rec.switches.push(Switch {
            t_s: 0.0,
            from: scenario.start,
            to: leg.settle,
        });
    }
    let mut t;
    let mut k: u64 = 0;
    loop {
        t = k as f64 * period;
        let meas = world.sensor.measure(t);
        let step = match tracker.as_mut() {
            Some(tr) => legs_goal(scenario, legs, tr, t, meas.pos, &mut rec),
            None => match track_goal(scenario, t, meas.pos) {
                Some(g) => g,
                None => break,
            },
        };
        if step.done || t >= max_time {
            break;
        }
        let goal = step.goal;
        let cmd = ctrl.step(&meas, &goal, obstacles, period);
        if cmd.sanitized {
            rec.sanitized += 1;
        }
        let truth = world.plant.state();
        rec.log.push(Sample {
            t_s: t,
            pos: truth.pos,
            vel: truth.vel,
            yaw: truth.yaw(),
            cmd,
            goal: goal.pos,
            reference: step.reference,
            leg: step.leg,
        });
        if let (YawMode::FaceTarget, true) = (
            goal.yaw,
            (goal.pos - truth.pos).norm_xy() > cfg.yaw.deadband_m,
        ) {
            rec.yaw_err
                .push(wrap_pi(heading_to(truth.pos, goal.pos) - truth.yaw()));
        }
        world.advance(&cmd, t, n_sub, h, tracker.as_ref(), &mut rec);
        k += 1;
    }
    let timeouts = tracker.as_ref().map_or(0, |t| t.timeouts());
    result(cfg, scenario, kind, rec, world.clearance.min(), timeouts, t)
}

/// The run's metrics from what it recorded.
fn result(
    cfg: &SimConfig,
    scenario: &Scenario,
    kind: ControllerKind,
    rec: Record,
    min_clearance_m: Option<f64>,
    timeouts: u32,
    t: f64,
) -> SimResult {
    let loop_time_s = match rec.laps_done.as_slice() {
        [] => t,
        [only] => *only,
        many => (many[many.len() - 1] - many[0]) / (many.len() - 1) as f64,
    };
    let tracking = rms_max(rec.dist_err.iter().copied()).map(|(rms, max)| Tracking {
        rms_m: rms,
        max_m: max,
        yaw_rms_rad: rms_max(rec.yaw_err.iter().copied()).map(|(r, _)| r),
        from_s: match &scenario.course {
            Course::Track { metrics_from_s, .. } => *metrics_from_s,
            Course::Legs { .. } => 0.0,
        },
    });
    SimResult {
        scenario: scenario.kind,
        controller: kind,
        plant: cfg.plant.kind,
        steps: step_metrics(&rec.trace, &rec.switches),
        min_clearance_m,
        loop_time_s,
        timeouts,
        timed_out_legs: rec.timed_out_legs,
        duration_s: t,
        tracking,
        sanitized: rec.sanitized,
        log: rec.log,
    }
}

/// The identification flight's step, s.
pub const IDENTIFICATION_PERIOD_S: f64 = 0.01;

/// A simulated identification flight (`fieldpilot sim --tune`): from a hover at 1 m, velocity
/// steps on each axis in turn (north, east: ±0.6 m/s; down: ±0.3 m/s; each held 1.5 s, eight of
/// them), sent every [`IDENTIFICATION_PERIOD_S`] and held between steps as the daemon holds a
/// setpoint;
/// the velocity measured as the controller would see it (the sensor's latency, noise and
/// estimator). Per NED axis: (time, setpoint, measured velocity) at every step of its part.
pub fn identification_flight(cfg: &SimConfig) -> [Vec<(f64, f64, f64)>; 3] {
    // At a lab rig's 100 Hz (the daemon steps on every frame), whatever the simulated
    // controller's own period: the flight log a real identification reads has a row a frame.
    let period = IDENTIFICATION_PERIOD_S.max(cfg.plant.substep());
    let n_sub = (period / cfg.plant.substep()).round().max(1.0) as usize;
    let h = period / n_sub as f64;
    let seed = cfg.scenario.seed;
    let start = Vec3::new(0.0, 0.0, -1.0);
    let mut plant = Plant::new(&cfg.plant, start, 0.0);
    let mut wind = Wind::new(cfg.plant.wind, seed);
    let mut sensor = Sensor::new(cfg.plant.sensor, seed, 0.0, plant.state());
    const HOLD_S: f64 = 1.5;
    const STEPS: usize = 8;
    let part = HOLD_S * STEPS as f64;
    let mut out: [Vec<(f64, f64, f64)>; 3] = Default::default();
    let mut k: u64 = 0;
    loop {
        let t = k as f64 * period;
        if t >= 3.0 * part {
            break;
        }
        let axis = (t / part) as usize;
        let i = ((t - axis as f64 * part) / HOLD_S) as usize;
        let amplitude = if axis == 2 { 0.3 } else { 0.6 };
        // +, −, −, +, +, −, −, +: no drift away from the start, both directions twice.
        let sign = if matches!(i % 4, 0 | 3) { 1.0 } else { -1.0 };
        let mut vel = Vec3::zeros();
        vel[axis] = sign * amplitude;
        let cmd = Command {
            vel_ned: vel,
            yaw_rate: 0.0,
            sanitized: false,
        };
        let meas = sensor.measure(t);
        out[axis].push((t, vel[axis], meas.vel[axis]));
        for j in 1..=n_sub {
            let w = wind.step(h);
            plant.step(&cmd, w, h);
            sensor.record(t + j as f64 * h, plant.state());
        }
        k += 1;
    }
    out
}
