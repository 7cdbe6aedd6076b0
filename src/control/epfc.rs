//! The traditional potential field controller (PFC) and the extended one (ePFC) of Woods & La, in
//! the **corrected** form of DESIGN.md. With p_dt = p_d − p_t, p_do = p_d − p_o, v_do = v_d − v_o,
//! ρ = ‖p_do‖ and ρ̇ = p_do·v_do/ρ (computed analytically, not from noisy differences):
//!
//! ```text
//! v_cmd = v_ff + λ1 (p_t − p_d)                                  attraction           [1]
//!       − λ2 (v_d − v_t)                                         velocity damping     [2]
//!       + Σ_i [ρ ≤ P*] g_i η1 p_do/ρ⁴                             position repulsion   [3]
//!       + Σ_i [‖v_o‖ > ε_v][ρ ≤ P*] η2 v_do / max(‖v_do‖, ε)⁴     moving-obstacle rep. [4]
//!       − Σ_i [ρ̇ < 0][ρ ≤ P*] η3 ρ̇ p_do/ρ                         approach-rate rep.   [5]
//! ```
//! then geofence, speed and acceleration saturation (see [`super::limits`]), and yaw.
//!
//! Errata corrected here, term by term:
//! - \[1\] the paper writes `−λ1(p_t − p_d)` in its traditional-PFC equation; that drives the drone
//!   *away* from the target. The gradient it derives, `−λ1(p_d − p_t)`, is the right one.
//! - \[2\] uses the **measured** drone velocity v_d (the paper's v_d on the left-hand side is the
//!   command; on the right it must be the measurement, or the law is implicit).
//! - \[3\] `g_i = 1` is the literal equation ([`RepulsionGate::Literal`]); `g_i = [ρ̇ < 0]` is what the
//!   paper's text and figure describe — ignore obstacles the drone moves away from
//!   ([`RepulsionGate::Approach`], the default). The gate switches a term as large as η1/ρ³ on and
//!   off, so at ρ̇ ≈ 0 it chatters: mocap noise toggles it every tick, and a drone creeping to a
//!   waypoint with obstacles behind it is pushed back each time it moves and never settles. The
//!   gate therefore opens only while the drone closes faster than ε_ρ (`approach_threshold`,
//!   default 0.05 m/s; 0 restores the strict reading). Term \[5\] keeps the strict `ρ̇ < 0`: it is
//!   proportional to ρ̇ and so already continuous there.
//! - \[4\] the paper tests ‖v_o‖ ≠ 0 exactly and divides by ‖v_do‖⁴, which blows up as v_d → v_o;
//!   here the obstacle must move faster than ε_v and ‖v_do‖ is floored at ε.
//! - \[5\] ρ̇ is the analytic range rate above.
//!
//! The PFC is \[1\] and \[3\] with g_i = 1 alone.
//!
//! **Obstacle radius.** An obstacle of radius r is handled by measuring the distance to its
//! surface, ρ_s = max(ρ − r, ρ_min), along the same direction: \[3\] becomes η1 n̂/ρ_s³ with
//! n̂ = p_do/ρ (for r = 0 and ρ ≥ ρ_min that is exactly η1 p_do/ρ⁴), and the P* gate tests ρ_s.
//! Where ρ → 0 the direction n̂ is undefined; it falls back to −v_do/‖v_do‖ (straight back along
//! the approach) or, with no relative motion, +x. Nothing here divides by a quantity that can be 0.
//!
//! **Units.** λ1 1/s, λ2 dimensionless, η1 m⁴/s, η2 (m/s)⁴, η3 dimensionless, P* m.

use super::goal::{Goal, DIRECTION_EPS};
use super::{check_nonneg, ParamError};
use crate::geometry::{Vec3, Vec3Ext};
use serde::{Deserialize, Serialize};

/// Which control law.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerKind {
    /// Traditional potential field controller: attraction and position repulsion.
    Pfc,
    /// The paper's extended potential field controller.
    Epfc,
    /// The ePFC plus feed-forward, continuous repulsion, saddle escape and a safety filter
    /// ([`super::safe`]).
    EpfcSafe,
}

impl ControllerKind {
    pub fn name(self) -> &'static str {
        match self {
            ControllerKind::Pfc => "pfc",
            ControllerKind::Epfc => "epfc",
            ControllerKind::EpfcSafe => "epfc-safe",
        }
    }
}

/// How the position repulsion \[3\] is gated (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RepulsionGate {
    /// g_i = 1: the equations as printed.
    Literal,
    /// g_i = [ρ̇ < 0]: only obstacles the drone is closing on repel (the paper's text, Fig. 6).
    Approach,
}

/// Controller gains (units in the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Gains {
    /// λ1, attraction, 1/s.
    pub lambda1: f64,
    /// λ2, relative-velocity damping, dimensionless.
    pub lambda2: f64,
    /// η1, position repulsion, m⁴/s.
    pub eta1: f64,
    /// η2, moving-obstacle repulsion, (m/s)⁴.
    pub eta2: f64,
    /// η3, approach-rate repulsion, dimensionless.
    pub eta3: f64,
    /// P*, the obstacles' range of influence, m (measured from the obstacle's surface).
    pub p_star: f64,
    /// ε_v: an obstacle counts as moving above this speed, m/s.
    pub moving_threshold: f64,
    /// ε_ρ: with the approach gate, term \[3\] acts only while the drone closes on the obstacle
    /// faster than this, m/s (`0` is the paper's strict `ρ̇ < 0`). See the module docs.
    pub approach_threshold: f64,
    /// ε: floor on ‖v_do‖ in term \[4\], m/s.
    pub vdo_floor: f64,
    /// ρ_min: floor on the distance to an obstacle's surface, m.
    pub min_distance: f64,
    /// g_i of term \[3\] for the ePFC (the PFC is always literal).
    pub gate: RepulsionGate,
    /// Adds the target's velocity as feed-forward (v_ff = v_t); off reproduces the paper.
    pub target_feed_forward: bool,
}

impl Default for Gains {
    /// The reproduction parameters of DESIGN.md (λ1 = 3, λ2 = 3, η1 = 1, η3 = 3, P* = 5 m).
    fn default() -> Self {
        Gains {
            lambda1: 3.0,
            lambda2: 3.0,
            eta1: 1.0,
            eta2: 0.001,
            eta3: 3.0,
            p_star: 5.0,
            moving_threshold: 0.05,
            approach_threshold: 0.05,
            vdo_floor: 0.2,
            min_distance: 0.05,
            gate: RepulsionGate::Approach,
            target_feed_forward: false,
        }
    }
}

impl Gains {
    /// Rejects negative or non-finite gains, P* ≤ 0 and zero floors, naming the key.
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let k = |name: &str| format!("{prefix}.{name}");
        check_nonneg(&k("lambda1"), self.lambda1, true)?;
        check_nonneg(&k("lambda2"), self.lambda2, false)?;
        check_nonneg(&k("eta1"), self.eta1, false)?;
        check_nonneg(&k("eta2"), self.eta2, false)?;
        check_nonneg(&k("eta3"), self.eta3, false)?;
        check_nonneg(&k("p_star"), self.p_star, true)?;
        check_nonneg(&k("moving_threshold"), self.moving_threshold, false)?;
        check_nonneg(&k("approach_threshold"), self.approach_threshold, false)?;
        check_nonneg(&k("vdo_floor"), self.vdo_floor, true)?;
        check_nonneg(&k("min_distance"), self.min_distance, true)?;
        Ok(())
    }
}

/// A (possibly moving) obstacle: a sphere in NED.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Obstacle {
    /// Centre, NED, m.
    pub pos: Vec3,
    /// Velocity, NED, m/s.
    pub vel: Vec3,
    /// Radius, m (0 = a point).
    pub radius: f64,
}

impl Obstacle {
    pub fn point(pos: Vec3) -> Obstacle {
        Obstacle {
            pos,
            vel: Vec3::zeros(),
            radius: 0.0,
        }
    }
}

/// The drone's measured state.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VehicleState {
    /// Position, NED, m.
    pub pos: Vec3,
    /// Velocity, NED, m/s.
    pub vel: Vec3,
    /// Heading, rad.
    pub yaw: f64,
}

/// The unsaturated terms of one evaluation, for tests, logs and plots. Their sum is the raw command.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Terms {
    /// v_ff (zero unless target feed-forward is on).
    pub feed_forward: Vec3,
    /// \[1\] attraction (with standoff).
    pub attraction: Vec3,
    /// \[2\] −λ2 (v_d − v_t).
    pub damping: Vec3,
    /// \[3\] Σ position repulsion.
    pub rep_position: Vec3,
    /// \[4\] Σ moving-obstacle repulsion.
    pub rep_velocity: Vec3,
    /// \[5\] Σ approach-rate repulsion.
    pub rep_rate: Vec3,
    /// Saddle escape (`epfc-safe` only).
    pub escape: Vec3,
}

impl Terms {
    pub fn sum(&self) -> Vec3 {
        self.feed_forward
            + self.attraction
            + self.damping
            + self.rep_position
            + self.rep_velocity
            + self.rep_rate
            + self.escape
    }
}

/// Geometry of the drone relative to one obstacle.
#[derive(Clone, Copy, Debug)]
pub struct Relative {
    /// Unit vector from the obstacle to the drone.
    pub n: Vec3,
    /// Distance to the obstacle's surface, floored at ρ_min, m.
    pub rho_s: f64,
    /// Range rate ρ̇ = n̂ · v_do, m/s (negative when closing).
    pub rho_dot: f64,
    /// v_do = v_d − v_o.
    pub v_do: Vec3,
}

impl Relative {
    #[inline]
    pub fn new(state: &VehicleState, o: &Obstacle, min_distance: f64) -> Relative {
        // Component-wise on purpose: the hottest lines of a step (once per obstacle), where
        // nalgebra's generic operators measured 15 % slower with 10 obstacles.
        let p_do = Vec3::new(
            state.pos.x - o.pos.x,
            state.pos.y - o.pos.y,
            state.pos.z - o.pos.z,
        );
        let v_do = Vec3::new(
            state.vel.x - o.vel.x,
            state.vel.y - o.vel.y,
            state.vel.z - o.vel.z,
        );
        let rho = (p_do.x * p_do.x + p_do.y * p_do.y + p_do.z * p_do.z).sqrt();
        let n = if rho > DIRECTION_EPS && rho.is_finite() {
            let k = 1.0 / rho;
            Vec3::new(k * p_do.x, k * p_do.y, k * p_do.z)
        } else {
            (-v_do).try_unit(DIRECTION_EPS).unwrap_or(Vec3::x())
        };
        Relative {
            n,
            rho_s: (rho - o.radius).max(min_distance),
            rho_dot: n.x * v_do.x + n.y * v_do.y + n.z * v_do.z,
            v_do,
        }
    }
}

/// Evaluates every term of `kind` (no saturation). Pure. `EpfcSafe` is evaluated here as the
/// plain ePFC; its own terms are [`super::safe::terms`], which [`super::Controller::step`] uses.
pub fn terms(
    kind: ControllerKind,
    g: &Gains,
    state: &VehicleState,
    goal: &Goal,
    obstacles: &[Obstacle],
) -> Terms {
    let epfc = kind != ControllerKind::Pfc;
    let mut t = Terms {
        feed_forward: if g.target_feed_forward {
            goal.vel
        } else {
            Vec3::zeros()
        },
        attraction: goal.attraction(state.pos, g.lambda1),
        damping: if epfc {
            -g.lambda2 * (state.vel - goal.vel)
        } else {
            Vec3::zeros()
        },
        ..Terms::default()
    };
    // Summed in locals (the struct's fields are written once, after the loop).
    let (mut rep_position, mut rep_velocity, mut rep_rate) =
        (Vec3::zeros(), Vec3::zeros(), Vec3::zeros());
    for o in obstacles {
        let r = Relative::new(state, o, g.min_distance);
        if r.rho_s > g.p_star {
            continue;
        }
        // Written branch-free where it is cheap: the gates select a weight of 0.
        let gate = !epfc || g.gate == RepulsionGate::Literal || r.rho_dot < -g.approach_threshold;
        let w_pos = g.eta1 / (r.rho_s * r.rho_s * r.rho_s);
        rep_position += (if gate { w_pos } else { 0.0 }) * r.n;
        if !epfc {
            continue;
        }
        if o.vel.norm_squared() > g.moving_threshold * g.moving_threshold {
            let m = r.v_do.norm().max(g.vdo_floor);
            rep_velocity += (g.eta2 / (m * m * m * m)) * r.v_do;
        }
        // [5] acts only while closing (ρ̇ < 0): −η3 min(ρ̇, 0) n̂.
        rep_rate += (-g.eta3 * r.rho_dot.min(0.0)) * r.n;
    }
    t.rep_position = rep_position;
    t.rep_velocity = rep_velocity;
    t.rep_rate = rep_rate;
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::limits::{Fence, Limits};
    use crate::control::Controller;
    use crate::control::YawMode;

    fn at(p: Vec3, v: Vec3) -> VehicleState {
        VehicleState {
            pos: p,
            vel: v,
            yaw: 0.0,
        }
    }

    fn close(a: Vec3, b: Vec3) -> bool {
        (a - b).norm() < 1e-9
    }

    /// What the neighbour grid relies on: leaving out the obstacles beyond
    /// [`Controller::reach_m`] changes no command, bit for bit, for every law.
    #[test]
    fn obstacles_beyond_reach_change_nothing() {
        let mut rng = crate::sim::rng::Rng::new(17);
        let mut safe_no_lag = Controller::new(
            ControllerKind::EpfcSafe,
            Gains::default(),
            Limits::default(),
        );
        safe_no_lag.safe.lag_s = 0.0;
        let laws = [
            Controller::new(ControllerKind::Pfc, Gains::default(), Limits::default()),
            Controller::new(ControllerKind::Epfc, Gains::default(), Limits::default()),
            Controller::new(
                ControllerKind::EpfcSafe,
                Gains::default(),
                Limits::default(),
            ),
            safe_no_lag,
        ];
        let (mut kept, mut dropped) = (0, 0);
        for law in laws {
            for _ in 0..200 {
                let mut r = |lo, hi| rng.range(lo, hi);
                let mut v3 = |m: f64| Vec3::new(r(-m, m), r(-m, m), r(-m, m));
                let state = at(v3(3.0), v3(2.0));
                let goal = Goal::point(v3(4.0), 0.0);
                let obstacles: Vec<Obstacle> = (0..40)
                    .map(|_| Obstacle {
                        pos: v3(9.0),
                        vel: v3(1.5),
                        radius: 0.3,
                    })
                    .collect();
                let vo = obstacles.iter().map(|o| o.vel.norm()).fold(0.0, f64::max);
                let reach = law.reach_m(state.vel.norm(), vo, 0.3);
                let near: Vec<Obstacle> = obstacles
                    .iter()
                    .filter(|o| (o.pos - state.pos).norm() <= reach)
                    .copied()
                    .collect();
                kept += near.len();
                dropped += obstacles.len() - near.len();
                let (mut all, mut few) = (law.clone(), law.clone());
                for _ in 0..3 {
                    let a = all.step(&state, &goal, &obstacles, 0.01);
                    let b = few.step(&state, &goal, &near, 0.01);
                    assert_eq!(a.vel_ned, b.vel_ned, "{:?}", law.kind);
                    assert_eq!(a.yaw_rate, b.yaw_rate);
                }
            }
        }
        // Both sides were exercised.
        assert!(
            kept > 1000 && dropped > 1000,
            "kept {kept}, dropped {dropped}"
        );
    }

    #[test]
    fn attraction_and_damping_hand_computed() {
        let g = Gains::default();
        let goal = Goal {
            vel: Vec3::new(0.5, 0.0, 0.0),
            ..Goal::point(Vec3::new(2.0, 1.0, -1.0), 0.0)
        };
        let s = at(Vec3::new(0.0, 0.0, -1.0), Vec3::new(1.0, 0.0, 0.2));
        let t = terms(ControllerKind::Epfc, &g, &s, &goal, &[]);
        // [1] λ1 (p_t − p_d) = 3·(2, 1, 0)
        assert!(close(t.attraction, Vec3::new(6.0, 3.0, 0.0)));
        // [2] −λ2 (v_d − v_t) = −3·(0.5, 0, 0.2)
        assert!(close(t.damping, Vec3::new(-1.5, 0.0, -0.6)));
        assert_eq!(t.feed_forward, Vec3::zeros());
        // The PFC has no damping.
        let t = terms(ControllerKind::Pfc, &g, &s, &goal, &[]);
        assert_eq!(t.damping, Vec3::zeros());
        // Feed-forward adds v_t.
        let ff = Gains {
            target_feed_forward: true,
            ..g
        };
        let t = terms(ControllerKind::Epfc, &ff, &s, &goal, &[]);
        assert!(close(t.feed_forward, Vec3::new(0.5, 0.0, 0.0)));
    }

    #[test]
    fn position_repulsion_is_eta1_p_over_rho4() {
        let g = Gains::default();
        let goal = Goal::point(Vec3::zeros(), 0.0);
        let obst = [Obstacle::point(Vec3::new(2.0, 0.0, 0.0))];
        // Drone at (0,0,0) moving towards the obstacle at 1 m/s: p_do = (−2,0,0), ρ = 2.
        let s = at(Vec3::zeros(), Vec3::new(1.0, 0.0, 0.0));
        let t = terms(ControllerKind::Epfc, &g, &s, &goal, &obst);
        // η1 p_do/ρ⁴ = (−2,0,0)/16
        assert!(close(t.rep_position, Vec3::new(-0.125, 0.0, 0.0)));
        // ρ̇ = p_do·v_do/ρ = −1; [5] −η3 ρ̇ p_do/ρ = −3·(−1)·(−1,0,0) = (−3,0,0)
        assert!(close(t.rep_rate, Vec3::new(-3.0, 0.0, 0.0)));
        // Static obstacle: no [4].
        assert_eq!(t.rep_velocity, Vec3::zeros());
    }

    #[test]
    fn approach_gate_vs_literal() {
        let obst = [Obstacle::point(Vec3::new(2.0, 0.0, 0.0))];
        let goal = Goal::point(Vec3::new(-5.0, 0.0, 0.0), 0.0);
        // Moving away from the obstacle: ρ̇ > 0.
        let s = at(Vec3::zeros(), Vec3::new(-1.0, 0.0, 0.0));
        let approach = terms(ControllerKind::Epfc, &Gains::default(), &s, &goal, &obst);
        assert_eq!(approach.rep_position, Vec3::zeros());
        assert_eq!(approach.rep_rate, Vec3::zeros());
        let literal = Gains {
            gate: RepulsionGate::Literal,
            ..Gains::default()
        };
        let lit = terms(ControllerKind::Epfc, &literal, &s, &goal, &obst);
        assert!(close(lit.rep_position, Vec3::new(-0.125, 0.0, 0.0)));
        // The PFC is always literal.
        let pfc = terms(ControllerKind::Pfc, &Gains::default(), &s, &goal, &obst);
        assert!(close(pfc.rep_position, Vec3::new(-0.125, 0.0, 0.0)));
    }

    #[test]
    fn p_star_gate_and_radius() {
        let g = Gains::default();
        let goal = Goal::point(Vec3::zeros(), 0.0);
        let s = at(Vec3::zeros(), Vec3::new(1.0, 0.0, 0.0));
        // 6 m away: outside P* = 5 m.
        let far = [Obstacle::point(Vec3::new(6.0, 0.0, 0.0))];
        let t = terms(ControllerKind::Epfc, &g, &s, &goal, &far);
        assert_eq!(t.rep_position + t.rep_rate + t.rep_velocity, Vec3::zeros());
        // Only the damping −λ2 v_d remains.
        assert!(close(t.sum(), Vec3::new(-3.0, 0.0, 0.0)));
        // 6 m to the centre but radius 1.5: 4.5 m to the surface, inside; η1/ρ_s³ along −x.
        let big = [Obstacle {
            radius: 1.5,
            ..Obstacle::point(Vec3::new(6.0, 0.0, 0.0))
        }];
        let t = terms(ControllerKind::Epfc, &g, &s, &goal, &big);
        assert!((t.rep_position.x + 1.0 / 4.5f64.powi(3)).abs() < 1e-12);
    }

    #[test]
    fn moving_obstacle_term_is_thresholded_and_floored() {
        let g = Gains {
            eta2: 0.01,
            ..Gains::default()
        };
        let goal = Goal::point(Vec3::zeros(), 0.0);
        let s = at(Vec3::zeros(), Vec3::zeros());
        // Obstacle at 3 m moving at 0.04 m/s: below ε_v = 0.05, ignored.
        let slow = [Obstacle {
            vel: Vec3::new(0.04, 0.0, 0.0),
            ..Obstacle::point(Vec3::new(3.0, 0.0, 0.0))
        }];
        assert_eq!(
            terms(ControllerKind::Epfc, &g, &s, &goal, &slow).rep_velocity,
            Vec3::zeros()
        );
        // Moving at 1 m/s in +y: v_do = (0,−1,0), ‖v_do‖ = 1 → η2 v_do/1 = (0,−0.01,0).
        let moving = [Obstacle {
            vel: Vec3::new(0.0, 1.0, 0.0),
            ..Obstacle::point(Vec3::new(3.0, 0.0, 0.0))
        }];
        let t = terms(ControllerKind::Epfc, &g, &s, &goal, &moving);
        assert!(close(t.rep_velocity, Vec3::new(0.0, -0.01, 0.0)));
        // v_do tiny (0.1 m/s < floor 0.2): η2 v_do / 0.2⁴ = 0.01·0.1/0.0016 = 0.625 m/s, not 1e3.
        let s = at(Vec3::zeros(), Vec3::new(0.0, 0.9, 0.0));
        let t = terms(ControllerKind::Epfc, &g, &s, &goal, &moving);
        assert!((t.rep_velocity.y + 0.625).abs() < 1e-9);
    }

    #[test]
    fn coincident_positions_are_finite() {
        let g = Gains::default();
        let p = Vec3::new(1.0, 1.0, -1.0);
        let goal = Goal {
            standoff_m: 1.0,
            yaw: YawMode::FaceTarget,
            ..Goal::point(p, 0.0)
        };
        let obst = [Obstacle::point(p)];
        for v in [Vec3::zeros(), Vec3::new(0.5, 0.0, 0.0)] {
            let mut c = Controller::new(ControllerKind::Epfc, g, Limits::default());
            let cmd = c.step(&at(p, v), &goal, &obst, 0.065);
            assert!(cmd.vel_ned.is_finite() && cmd.yaw_rate.is_finite());
            assert!(cmd.vel_ned.norm_xy() <= 3.5 + 1e-12);
            assert!(!cmd.sanitized);
        }
        // Moving into a coincident obstacle: pushed straight back along −v_do.
        let t = terms(ControllerKind::Epfc, &g, &at(p, Vec3::x()), &goal, &obst);
        assert!(t.rep_position.x < 0.0 && t.rep_position.y == 0.0);
    }

    #[test]
    fn controller_applies_limits_and_fence() {
        let limits = Limits {
            max_speed_xy: 1.0,
            max_speed_z: 0.5,
            max_accel: Some(10.0),
            max_yaw_rate: 0.5,
        };
        let fence = Fence {
            min: Vec3::new(-3.0, -3.0, -2.5),
            max: Vec3::new(3.0, 3.0, 0.0),
            gain: 1.0,
        };
        let mut c =
            Controller::new(ControllerKind::Epfc, Gains::default(), limits).with_fence(Some(fence));
        let goal = Goal::point(Vec3::new(10.0, 0.0, -1.0), 3.0);
        let s = at(Vec3::new(0.0, 0.0, -1.0), Vec3::zeros());
        let cmd = c.step(&s, &goal, &[], 0.05);
        // The slew limit allows 0.5 m/s in the first 50 ms.
        assert!((cmd.vel_ned.norm() - 0.5).abs() < 1e-9);
        assert_eq!(cmd.yaw_rate, 0.5);
        for _ in 0..20 {
            c.step(&s, &goal, &[], 0.05);
        }
        let cmd = c.step(&s, &goal, &[], 0.05);
        assert!((cmd.vel_ned.x - 1.0).abs() < 1e-9);
        // 0.2 m from the fence the goal (clamped to the fence) and the barrier hold it to 0.2 m/s.
        let near = at(Vec3::new(2.8, 0.0, -1.0), Vec3::zeros());
        let mut c2 = Controller::new(ControllerKind::Epfc, Gains::default(), Limits::default())
            .with_fence(Some(fence));
        let cmd = c2.step(&near, &goal, &[], 0.05);
        assert!(cmd.vel_ned.x <= 0.2 + 1e-12);
    }
}
