//! What the drone is attracted to, and where it points.
//!
//! - **Standoff** ("fly to 1 m from the target", DESIGN.md): the attraction becomes
//!   `λ1 (‖p_td‖ − r_s) · (p_t − p_d)/‖p_t − p_d‖`; with `r_s = 0` this is the paper's
//!   `λ1 (p_t − p_d)` (the paper prints the sign the wrong way round). Where ‖p_td‖ → 0 the
//!   direction is undefined; the drone then backs away along −x (south), a fixed, documented choice.
//! - **Face the target**: ψ_ref = atan2(Δy, Δx) in NED, yaw rate k_ψ·wrap(ψ_ref − ψ), zero inside a
//!   horizontal deadband around the target (where the bearing is meaningless).
//! - **Waypoints**: a list visited in order; one is reached once the drone has stayed within
//!   `reach_radius` of it for `dwell` seconds; a leg that takes longer than `timeout` is abandoned
//!   and counted.

use crate::geometry::{heading_to, wrap_pi, Vec3, Vec3Ext};
use serde::{Deserialize, Serialize};

/// Length below which a relative position has no usable direction, m.
pub const DIRECTION_EPS: f64 = 1e-6;

/// How the yaw setpoint is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum YawMode {
    /// Hold this NED heading (rad).
    Hold(f64),
    /// Point the nose at the target's position.
    FaceTarget,
}

/// The controller's goal for one tick: a target point with its velocity, and how to approach it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Goal {
    /// Target position, NED, m.
    pub pos: Vec3,
    /// Target velocity, NED, m/s (zero for a static point).
    pub vel: Vec3,
    /// Standoff distance r_s, m (0 = fly onto the target).
    pub standoff_m: f64,
    pub yaw: YawMode,
}

impl Goal {
    /// A static point, no standoff, holding heading `yaw`.
    pub fn point(pos: Vec3, yaw: f64) -> Goal {
        Goal {
            pos,
            vel: Vec3::zeros(),
            standoff_m: 0.0,
            yaw: YawMode::Hold(yaw),
        }
    }

    /// Attraction velocity `λ1 (‖p_td‖ − r_s) û`, û the unit vector from drone to target.
    pub fn attraction(&self, p_d: Vec3, lambda1: f64) -> Vec3 {
        let d = self.pos - p_d;
        if self.standoff_m <= 0.0 {
            return lambda1 * d;
        }
        let dist = d.norm();
        let dir = d.try_unit(DIRECTION_EPS).unwrap_or(Vec3::x());
        lambda1 * (dist - self.standoff_m) * dir
    }

    /// The point the drone should settle at: the target itself, or the standoff point on the line
    /// from the target towards `p_d`.
    pub fn settle_point(&self, p_d: Vec3) -> Vec3 {
        if self.standoff_m <= 0.0 {
            return self.pos;
        }
        let away = (p_d - self.pos)
            .try_unit(DIRECTION_EPS)
            .unwrap_or(-Vec3::x());
        self.pos + self.standoff_m * away
    }

    /// Yaw-rate command (rad/s, before the yaw-rate cap) for a drone at `p_d` with heading `yaw`.
    pub fn yaw_rate(&self, p_d: Vec3, yaw: f64, gains: &YawGains) -> f64 {
        let reference = match self.yaw {
            YawMode::Hold(psi) => psi,
            YawMode::FaceTarget => {
                if (self.pos - p_d).norm_xy() < gains.deadband_m {
                    return 0.0;
                }
                heading_to(p_d, self.pos)
            }
        };
        gains.k_psi * wrap_pi(reference - yaw)
    }
}

/// Yaw loop parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct YawGains {
    /// Proportional gain k_ψ, 1/s.
    pub k_psi: f64,
    /// Horizontal distance to the target under which face-target yaw holds still, m.
    pub deadband_m: f64,
}

impl Default for YawGains {
    fn default() -> Self {
        YawGains {
            k_psi: 1.5,
            deadband_m: 0.3,
        }
    }
}

/// Waypoint sequencing parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WaypointRules {
    /// A waypoint counts as reached inside this distance, m.
    pub reach_radius_m: f64,
    /// … once the drone stayed inside for this long, s.
    pub dwell_s: f64,
    /// A leg is abandoned (and counted as a timeout) after this long, s.
    pub timeout_s: f64,
}

impl Default for WaypointRules {
    fn default() -> Self {
        WaypointRules {
            reach_radius_m: 0.1,
            dwell_s: 2.0,
            timeout_s: 15.0,
        }
    }
}

/// What happened on a tick of the [`WaypointTracker`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LegEvent {
    None,
    /// The current waypoint was reached; the tracker moved on.
    Reached,
    /// The leg timed out; the tracker moved on anyway.
    TimedOut,
    /// The last waypoint was reached (or timed out) and the list does not loop.
    Finished,
}

/// Visits a list of waypoints in order, `loops` times (0 = forever). Time is an argument.
#[derive(Clone, Debug)]
pub struct WaypointTracker {
    waypoints: Vec<Vec3>,
    rules: WaypointRules,
    loops: u32,
    index: usize,
    lap: u32,
    leg_start_s: f64,
    inside_since_s: Option<f64>,
    finished: bool,
    timeouts: u32,
}

impl WaypointTracker {
    /// `waypoints` must not be empty; `loops = 0` repeats forever.
    pub fn new(waypoints: Vec<Vec3>, rules: WaypointRules, loops: u32, t0: f64) -> Self {
        WaypointTracker {
            finished: waypoints.is_empty(),
            waypoints,
            rules,
            loops,
            index: 0,
            lap: 0,
            leg_start_s: t0,
            inside_since_s: None,
            timeouts: 0,
        }
    }

    /// The waypoint currently flown to (the last one once finished).
    pub fn current(&self) -> Option<Vec3> {
        self.waypoints.get(self.index).copied()
    }

    pub fn index(&self) -> usize {
        self.index
    }

    /// The number of legs flown so far (every waypoint visit is one leg).
    pub fn leg(&self) -> usize {
        self.lap as usize * self.waypoints.len() + self.index
    }

    pub fn is_finished(&self) -> bool {
        self.finished
    }

    pub fn timeouts(&self) -> u32 {
        self.timeouts
    }

    pub fn leg_start_s(&self) -> f64 {
        self.leg_start_s
    }

    /// Advances with the drone at `p_d` at time `t` (s).
    pub fn update(&mut self, t: f64, p_d: Vec3) -> LegEvent {
        let Some(wp) = self.current() else {
            return LegEvent::Finished;
        };
        if self.finished {
            return LegEvent::Finished;
        }
        let inside = (p_d - wp).norm() <= self.rules.reach_radius_m;
        match (inside, self.inside_since_s) {
            (true, None) => self.inside_since_s = Some(t),
            (false, Some(_)) => self.inside_since_s = None,
            _ => {}
        }
        let reached = self
            .inside_since_s
            .is_some_and(|t_in| t - t_in >= self.rules.dwell_s - 1e-9);
        let timed_out = !reached && t - self.leg_start_s >= self.rules.timeout_s - 1e-9;
        if !reached && !timed_out {
            return LegEvent::None;
        }
        if timed_out {
            self.timeouts += 1;
        }
        self.inside_since_s = None;
        self.leg_start_s = t;
        if self.index + 1 < self.waypoints.len() {
            self.index += 1;
        } else if self.loops == 0 || self.lap + 1 < self.loops {
            self.index = 0;
            self.lap += 1;
        } else {
            self.finished = true;
            return LegEvent::Finished;
        }
        if timed_out {
            LegEvent::TimedOut
        } else {
            LegEvent::Reached
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attraction_points_from_drone_to_target() {
        // Erratum: the paper prints −λ1(p_t − p_d); the drone must move towards the target.
        let g = Goal::point(Vec3::new(2.0, 0.0, -1.0), 0.0);
        let a = g.attraction(Vec3::new(0.0, 0.0, -1.0), 3.0);
        assert_eq!(a, Vec3::new(6.0, 0.0, 0.0));
    }

    #[test]
    fn standoff_attraction_vanishes_at_the_ring() {
        let g = Goal {
            standoff_m: 1.0,
            ..Goal::point(Vec3::new(4.0, 0.0, 0.0), 0.0)
        };
        // 4 m away: λ1 (4 − 1) = 9 m/s towards it.
        assert_eq!(g.attraction(Vec3::zeros(), 3.0), Vec3::new(9.0, 0.0, 0.0));
        // On the ring: nothing.
        assert!(g.attraction(Vec3::new(3.0, 0.0, 0.0), 3.0).norm() < 1e-12);
        // Too close (0.5 m): pushed back by λ1·0.5.
        let a = g.attraction(Vec3::new(3.5, 0.0, 0.0), 3.0);
        assert!((a.x + 1.5).abs() < 1e-12);
        // Coincident: finite, backs away south.
        let a = g.attraction(Vec3::new(4.0, 0.0, 0.0), 3.0);
        assert_eq!(a, Vec3::new(-3.0, 0.0, 0.0));
        assert_eq!(g.settle_point(Vec3::zeros()), Vec3::new(3.0, 0.0, 0.0));
    }

    #[test]
    fn face_target_yaw() {
        let gains = YawGains::default();
        let g = Goal {
            yaw: YawMode::FaceTarget,
            ..Goal::point(Vec3::new(0.0, 3.0, 0.0), 0.0)
        };
        // Target due east (ψ_ref = π/2), heading north: turn clockwise (positive) at k_ψ·π/2.
        let r = g.yaw_rate(Vec3::zeros(), 0.0, &gains);
        assert!((r - 1.5 * std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // Wrap: heading 170°, target at −170° → turn +20°, not −340°.
        let g2 = Goal {
            yaw: YawMode::Hold((-170f64).to_radians()),
            ..g
        };
        let r = g2.yaw_rate(Vec3::zeros(), 170f64.to_radians(), &gains);
        assert!((r - 1.5 * 20f64.to_radians()).abs() < 1e-9);
        // Deadband directly over the target.
        assert_eq!(g.yaw_rate(Vec3::new(0.0, 2.9, -1.0), 0.0, &gains), 0.0);
    }

    #[test]
    fn waypoints_need_dwell_and_time_out() {
        let rules = WaypointRules::default();
        let a = Vec3::new(1.0, 0.0, 0.0);
        let b = Vec3::new(2.0, 0.0, 0.0);
        let mut w = WaypointTracker::new(vec![a, b], rules, 1, 0.0);
        assert_eq!(w.update(0.0, a), LegEvent::None);
        assert_eq!(w.update(1.0, a), LegEvent::None);
        // Leaving the ball resets the dwell clock.
        assert_eq!(w.update(1.5, Vec3::zeros()), LegEvent::None);
        assert_eq!(w.update(2.0, a), LegEvent::None);
        assert_eq!(w.update(4.0, a), LegEvent::Reached);
        assert_eq!(w.current(), Some(b));
        // Never reaching b: times out after 15 s, and the non-looping list finishes.
        assert_eq!(w.update(18.9, a), LegEvent::None);
        assert_eq!(w.update(19.0, a), LegEvent::Finished);
        assert_eq!(w.timeouts(), 1);
        assert!(w.is_finished());
    }

    #[test]
    fn waypoints_loop() {
        let rules = WaypointRules {
            dwell_s: 0.0,
            ..WaypointRules::default()
        };
        let pts = vec![Vec3::x(), Vec3::y()];
        let mut w = WaypointTracker::new(pts, rules, 2, 0.0);
        assert_eq!(w.update(0.0, Vec3::x()), LegEvent::Reached);
        assert_eq!(w.update(0.1, Vec3::y()), LegEvent::Reached);
        assert_eq!(w.leg(), 2);
        assert_eq!(w.update(0.2, Vec3::x()), LegEvent::Reached);
        assert_eq!(w.update(0.3, Vec3::y()), LegEvent::Finished);
    }
}
