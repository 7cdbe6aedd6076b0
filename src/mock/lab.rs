//! The mock lab's bodies for a standalone `fieldpilot mock`: a simulated drone flying a scenario
//! (replayed in real time, looping), the scenario's target and obstacles, as rig bodies in NED.
//! Mock vehicles flown over MAVLink take the drone's place once they exist.

use super::rig::RigBody;
use crate::control::ControllerKind;
use crate::geometry::{Quat, Vec3};
use crate::sim::config::SimConfig;
use crate::sim::run::{run, Sample};
use crate::sim::scenario::{Course, Scenario};

/// A recorded flight replayed as mocap bodies.
pub struct ReplayLab {
    scenario: Scenario,
    log: Vec<Sample>,
    duration_s: f64,
}

/// Streaming ids: the drone is 1, the target 2, obstacles 10, 11, …
pub const DRONE_ID: i32 = 1;
pub const TARGET_ID: i32 = 2;
pub const FIRST_OBSTACLE_ID: i32 = 10;

impl ReplayLab {
    /// Flies `scenario` once with `epfc-safe` under `cfg` and keeps the log.
    pub fn new(cfg: &SimConfig, scenario: Scenario) -> ReplayLab {
        let r = run(cfg, &scenario, ControllerKind::EpfcSafe);
        ReplayLab {
            duration_s: r.duration_s.max(cfg.sim.period_s),
            log: r.log,
            scenario,
        }
    }

    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// The bodies at time `t` (s, looping over the recorded flight).
    pub fn bodies_at(&self, t: f64) -> Vec<RigBody> {
        let tl = t.rem_euclid(self.duration_s);
        let i = self.log.partition_point(|s| s.t_s <= tl).saturating_sub(1);
        let mut out = Vec::with_capacity(2 + self.scenario.obstacles.len());
        if let Some(a) = self.log.get(i) {
            let (pos, yaw) = match self.log.get(i + 1) {
                Some(b) if b.t_s > a.t_s => {
                    let w = ((tl - a.t_s) / (b.t_s - a.t_s)).clamp(0.0, 1.0);
                    (a.pos + w * (b.pos - a.pos), a.yaw)
                }
                _ => (a.pos, a.yaw),
            };
            out.push(RigBody {
                id: DRONE_ID,
                name: "drone1".into(),
                pos,
                att: Quat::from_euler_angles(0.0, 0.0, yaw),
                tracked: true,
            });
            let target = match &self.scenario.course {
                Course::Track { path, .. } => path.at(tl).0,
                Course::Legs { .. } => a.goal,
            };
            out.push(RigBody {
                id: TARGET_ID,
                name: "target".into(),
                pos: target,
                att: Quat::identity(),
                tracked: true,
            });
        }
        for (k, o) in self.scenario.obstacles.iter().enumerate() {
            out.push(RigBody {
                id: FIRST_OBSTACLE_ID + k as i32,
                name: format!("obstacle{}", k + 1),
                pos: o.pos + tl * o.vel,
                att: Quat::identity(),
                tracked: true,
            });
        }
        out
    }

    /// The obstacles' radii, by body name (for a client's world config).
    pub fn obstacle_radii(&self) -> Vec<(String, f64)> {
        self.scenario
            .obstacles
            .iter()
            .enumerate()
            .map(|(k, o)| (format!("obstacle{}", k + 1), o.radius))
            .collect()
    }

    pub fn start(&self) -> Vec3 {
        self.scenario.start
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scenario::{ScenarioKind, ScenarioParams};

    #[test]
    fn replay_follows_the_flight_and_loops() {
        let cfg = SimConfig::default();
        let lab = ReplayLab::new(
            &cfg,
            Scenario::build(ScenarioKind::Paper, &ScenarioParams::default()),
        );
        let b0 = lab.bodies_at(0.0);
        assert_eq!(b0.len(), 3, "drone, target, one obstacle");
        assert_eq!(b0[0].pos, lab.start());
        assert_eq!(b0[2].name, "obstacle1");
        let later = lab.bodies_at(3.0);
        assert!((later[0].pos - lab.start()).norm() > 1.0, "the drone moved");
        let looped = lab.bodies_at(3.0 + lab.duration_s());
        assert!((looped[0].pos - later[0].pos).norm() < 1e-9);
    }
}
