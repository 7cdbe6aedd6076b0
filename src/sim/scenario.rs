//! The simulated courses: DESIGN.md's paper course and the paper's five experiments (Table I),
//! plus seeded random obstacle fields. A scenario is data — start, obstacles, and either a list of
//! legs (a goal with a point to settle at) or a moving target — so the runner treats them alike.

use super::rng::Rng;
use crate::control::goal::WaypointRules;
use crate::control::{check_nonneg, Obstacle, ParamError};
use crate::geometry::{Vec3, Vec3Ext};
use serde::{Deserialize, Serialize};

/// The scenarios `fieldpilot sim --scenario` accepts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScenarioKind {
    /// DESIGN.md's course: 4 waypoints, a point obstacle at (1, 1), two loops.
    Paper,
    /// Table I, 1: a static target approached to a standoff distance.
    Static,
    /// Table I, 2: a static target with an obstacle between it and the drone.
    StaticObstacle,
    /// Table I, 3: a target moving on a rectangle.
    Square,
    /// Table I, 4: the experimental waypoints with an obstacle.
    Waypoints,
    /// Table I, 5: a target on an irregular path, faced from a standoff distance.
    Dynamic,
    /// The paper's course through K seeded random obstacles.
    Random,
}

impl ScenarioKind {
    pub const ALL: [ScenarioKind; 7] = [
        ScenarioKind::Paper,
        ScenarioKind::Static,
        ScenarioKind::StaticObstacle,
        ScenarioKind::Square,
        ScenarioKind::Waypoints,
        ScenarioKind::Dynamic,
        ScenarioKind::Random,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ScenarioKind::Paper => "paper",
            ScenarioKind::Static => "static",
            ScenarioKind::StaticObstacle => "static-obstacle",
            ScenarioKind::Square => "square",
            ScenarioKind::Waypoints => "waypoints",
            ScenarioKind::Dynamic => "dynamic",
            ScenarioKind::Random => "random",
        }
    }
}

/// Scenario parameters (`[scenario]`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScenarioParams {
    /// Flight altitude above the mocap origin, m (z = −altitude in NED).
    pub altitude_m: f64,
    /// When a waypoint counts as reached, and the leg timeout.
    pub waypoint: WaypointRules,
    /// Laps of waypoint courses (paper, waypoints); laps of the rectangle (square).
    pub loops: u32,
    /// Standoff distance for static, static-obstacle and dynamic, m.
    pub standoff_m: f64,
    /// Target speed on the rectangle (square), m/s.
    pub target_speed: f64,
    /// Duration of the dynamic scenario, s.
    pub duration_s: f64,
    /// Number of obstacles of the random scenario (`--obstacles`).
    pub obstacles: usize,
    /// Seed of the random scenario and of noise and gusts (`--seed`).
    pub seed: u64,
    /// Vehicle radius for the clearance metric, m.
    pub vehicle_radius_m: f64,
    /// Random scenario: allow obstacles whose surface comes within [`LINE_CLEARANCE_M`] of a
    /// leg's straight line (the saddle point the plain ePFC cannot resolve).
    pub on_path_obstacles: bool,
}

impl Default for ScenarioParams {
    fn default() -> Self {
        ScenarioParams {
            altitude_m: 1.0,
            waypoint: WaypointRules::default(),
            loops: 2,
            standoff_m: 1.0,
            target_speed: 0.5,
            duration_s: 60.0,
            obstacles: 5,
            seed: 1,
            vehicle_radius_m: 0.0,
            on_path_obstacles: false,
        }
    }
}

impl ScenarioParams {
    pub fn validate(&self) -> Result<(), ParamError> {
        check_nonneg("scenario.altitude_m", self.altitude_m, false)?;
        check_nonneg(
            "scenario.waypoint.reach_radius_m",
            self.waypoint.reach_radius_m,
            true,
        )?;
        check_nonneg("scenario.waypoint.dwell_s", self.waypoint.dwell_s, false)?;
        check_nonneg("scenario.waypoint.timeout_s", self.waypoint.timeout_s, true)?;
        if self.loops == 0 || self.loops > 100 {
            return Err(ParamError::new("scenario.loops", "must be 1 to 100"));
        }
        check_nonneg("scenario.standoff_m", self.standoff_m, false)?;
        check_nonneg("scenario.target_speed", self.target_speed, true)?;
        check_nonneg("scenario.duration_s", self.duration_s, true)?;
        if self.duration_s > 3600.0 {
            return Err(ParamError::new("scenario.duration_s", "must be ≤ 3600 s"));
        }
        if self.obstacles > 10_000 {
            return Err(ParamError::new("scenario.obstacles", "must be ≤ 10000"));
        }
        check_nonneg("scenario.vehicle_radius_m", self.vehicle_radius_m, false)
    }
}

/// One leg of a waypoint-like course: the goal the controller is given and the point the drone
/// must settle at (they differ by the standoff).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Leg {
    pub target: Vec3,
    pub standoff_m: f64,
    pub settle: Vec3,
}

/// A moving target's trajectory.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TargetPath {
    /// Anticlockwise (seen from above, NED) around a rectangle centred at the origin.
    Rectangle {
        half_x: f64,
        half_y: f64,
        speed: f64,
        z: f64,
    },
    /// A sum of incommensurate sinusoids: irregular, smooth, bounded.
    Irregular { z: f64 },
}

impl TargetPath {
    /// Position and velocity at time `t` (s).
    pub fn at(&self, t: f64) -> (Vec3, Vec3) {
        match *self {
            TargetPath::Rectangle {
                half_x,
                half_y,
                speed,
                z,
            } => {
                let (a, b) = (2.0 * half_x, 2.0 * half_y);
                let perimeter = 2.0 * (a + b);
                let s = (speed * t).rem_euclid(perimeter);
                // Start at (+x, −y), go north-to-south edges: (hx,−hy)→(hx,hy)→(−hx,hy)→(−hx,−hy).
                let (p, v) = if s < b {
                    ((half_x, -half_y + s), (0.0, speed))
                } else if s < a + b {
                    ((half_x - (s - b), half_y), (-speed, 0.0))
                } else if s < a + 2.0 * b {
                    ((-half_x, half_y - (s - a - b)), (0.0, -speed))
                } else {
                    ((-half_x + (s - a - 2.0 * b), -half_y), (speed, 0.0))
                };
                (Vec3::new(p.0, p.1, z), Vec3::new(v.0, v.1, 0.0))
            }
            TargetPath::Irregular { z } => {
                let w = [0.21, 0.53, 0.17, 0.61];
                let x = 1.5 * (w[0] * t).sin() + 0.5 * (w[1] * t + 1.0).sin();
                let y = 1.2 * (w[2] * t + 0.5).sin() + 0.4 * (w[3] * t).sin();
                let vx = 1.5 * w[0] * (w[0] * t).cos() + 0.5 * w[1] * (w[1] * t + 1.0).cos();
                let vy = 1.2 * w[2] * (w[2] * t + 0.5).cos() + 0.4 * w[3] * (w[3] * t).cos();
                (Vec3::new(x, y, z), Vec3::new(vx, vy, 0.0))
            }
        }
    }

    /// Samples of the path over `[0, duration]` for plots.
    pub fn samples(&self, duration: f64, n: usize) -> Vec<Vec3> {
        (0..=n)
            .map(|i| self.at(duration * i as f64 / n as f64).0)
            .collect()
    }
}

/// What the drone is asked to do.
#[derive(Clone, Debug, PartialEq)]
pub enum Course {
    /// Fly the legs in order, `loops` times, each reached per the waypoint rules.
    Legs { legs: Vec<Leg>, loops: u32 },
    /// Follow a moving target for `duration_s`.
    Track {
        path: TargetPath,
        standoff_m: f64,
        face_target: bool,
        duration_s: f64,
        /// Tracking error is measured from this time on, s (after the start-up transient).
        metrics_from_s: f64,
    },
}

/// A fully specified scenario.
#[derive(Clone, Debug, PartialEq)]
pub struct Scenario {
    pub kind: ScenarioKind,
    /// Start position (at rest), NED, m.
    pub start: Vec3,
    pub start_yaw: f64,
    pub obstacles: Vec<Obstacle>,
    pub course: Course,
    pub rules: WaypointRules,
    pub vehicle_radius_m: f64,
}

fn waypoint_legs(points: &[(f64, f64)], z: f64) -> Vec<Leg> {
    points
        .iter()
        .map(|&(x, y)| {
            let p = Vec3::new(x, y, z);
            Leg {
                target: p,
                standoff_m: 0.0,
                settle: p,
            }
        })
        .collect()
}

/// A static target `target` approached from `start` to `standoff` metres.
fn standoff_leg(start: Vec3, target: Vec3, standoff: f64) -> Leg {
    let away = (start - target).try_unit(1e-9).unwrap_or(-Vec3::x());
    Leg {
        target,
        standoff_m: standoff,
        settle: target + standoff * away,
    }
}

/// The paper course's waypoints (DESIGN.md).
pub const PAPER_WAYPOINTS: [(f64, f64); 4] = [(2.5, -1.0), (2.5, 1.0), (-2.5, 1.0), (-2.5, -1.0)];
/// The experimental waypoints of Table I.
pub const LAB_WAYPOINTS: [(f64, f64); 4] = [(1.5, -0.5), (1.5, 0.5), (-1.5, 0.5), (-1.5, -0.5)];

impl Scenario {
    pub fn build(kind: ScenarioKind, p: &ScenarioParams) -> Scenario {
        let z = -p.altitude_m;
        let origin = Vec3::new(0.0, 0.0, z);
        let mut s = Scenario {
            kind,
            start: origin,
            start_yaw: 0.0,
            obstacles: Vec::new(),
            course: Course::Legs {
                legs: waypoint_legs(&PAPER_WAYPOINTS, z),
                loops: p.loops,
            },
            rules: p.waypoint,
            vehicle_radius_m: p.vehicle_radius_m,
        };
        match kind {
            ScenarioKind::Paper => {
                s.obstacles = vec![Obstacle::point(Vec3::new(1.0, 1.0, z))];
            }
            ScenarioKind::Static => {
                let target = Vec3::new(4.2, 0.0, z);
                s.course = Course::Legs {
                    legs: vec![standoff_leg(origin, target, p.standoff_m)],
                    loops: 1,
                };
            }
            ScenarioKind::StaticObstacle => {
                // The obstacle sits 10 cm off the straight line: a real obstacle is never exactly
                // on it, and exactly on it is the saddle point the plain ePFC cannot resolve.
                let target = Vec3::new(5.2, 0.0, z);
                s.obstacles = vec![Obstacle::point(Vec3::new(2.1, 0.1, z))];
                s.course = Course::Legs {
                    legs: vec![standoff_leg(origin, target, p.standoff_m)],
                    loops: 1,
                };
            }
            ScenarioKind::Square => {
                let path = TargetPath::Rectangle {
                    half_x: 1.5,
                    half_y: 1.0,
                    speed: p.target_speed,
                    z,
                };
                s.start = path.at(0.0).0;
                s.course = Course::Track {
                    path,
                    standoff_m: 0.0,
                    face_target: false,
                    duration_s: p.loops as f64 * 10.0 / p.target_speed,
                    // The drone starts at rest under a target already moving: judge the tracking
                    // from the first corner (2 m along the first edge) on.
                    metrics_from_s: 2.0 / p.target_speed,
                };
            }
            ScenarioKind::Waypoints => {
                s.obstacles = vec![Obstacle::point(Vec3::new(0.0, 0.6, z))];
                s.course = Course::Legs {
                    legs: waypoint_legs(&LAB_WAYPOINTS, z),
                    loops: p.loops,
                };
            }
            ScenarioKind::Dynamic => {
                let path = TargetPath::Irregular { z };
                let t0 = path.at(0.0).0;
                s.start = t0 - p.standoff_m * Vec3::x();
                s.course = Course::Track {
                    path,
                    standoff_m: p.standoff_m,
                    face_target: true,
                    duration_s: p.duration_s,
                    metrics_from_s: 0.0,
                };
            }
            ScenarioKind::Random => {
                s.obstacles = random_obstacles(p.obstacles, p.seed, z, origin, p.on_path_obstacles);
                s.course = Course::Legs {
                    legs: waypoint_legs(&PAPER_WAYPOINTS, z),
                    loops: 1,
                };
            }
        }
        s
    }

    /// The scenario's legs (empty for tracking).
    pub fn legs(&self) -> &[Leg] {
        match &self.course {
            Course::Legs { legs, .. } => legs,
            Course::Track { .. } => &[],
        }
    }
}

/// `k` spheres of radius 0.1–0.3 m in the 6 m × 4 m box around the paper course, each at least
/// 0.8 m (plus its radius) from the start, [`WAYPOINT_CLEARANCE_M`] from every waypoint and 0.1 m
/// from the others; unless `on_path` is set, the surface also stays [`LINE_CLEARANCE_M`] off
/// every leg's straight line. Deterministic in `seed`.
/// Distance from an obstacle's surface to a waypoint in the random scenario, m. A waypoint with an
/// obstacle behind it is only reachable if the position repulsion there, η1/ρ³, is below what
/// the attraction gives inside the reach radius, λ1·0.1 m: with the default gains ρ > 1.49 m.
pub const WAYPOINT_CLEARANCE_M: f64 = 1.5;

/// Smallest distance from an obstacle's surface to a leg's straight line in the random scenario
/// (unless `on_path_obstacles`), m. Closer, the obstacle sits in the saddle of DESIGN.md, where
/// attraction and repulsion nearly cancel and the plain ePFC stalls for longer than a leg's
/// timeout. The obstacles still block the straight path of any vehicle wider than this.
pub const LINE_CLEARANCE_M: f64 = 0.1;

/// Horizontal distance from `p` to the segment `a`–`b`.
fn segment_distance_xy(p: Vec3, a: Vec3, b: Vec3) -> f64 {
    let ab = (b - a).with_z(0.0);
    let ap = (p - a).with_z(0.0);
    let len2 = ab.norm_squared();
    let s = if len2 > 0.0 {
        (ap.dot(&ab) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    (ap - s * ab).norm()
}

pub fn random_obstacles(k: usize, seed: u64, z: f64, start: Vec3, on_path: bool) -> Vec<Obstacle> {
    let mut rng = Rng::new(seed);
    let keep_clear: Vec<Vec3> = PAPER_WAYPOINTS
        .iter()
        .map(|&(x, y)| Vec3::new(x, y, z))
        .chain(std::iter::once(start))
        .collect();
    let mut out: Vec<Obstacle> = Vec::with_capacity(k);
    let mut attempts = 0;
    while out.len() < k && attempts < 100_000 {
        attempts += 1;
        let radius = rng.range(0.1, 0.3);
        let pos = Vec3::new(rng.range(-3.0, 3.0), rng.range(-2.0, 2.0), z);
        let clear_of_course = keep_clear.iter().enumerate().all(|(i, c)| {
            let min = if i < PAPER_WAYPOINTS.len() {
                WAYPOINT_CLEARANCE_M
            } else {
                0.8
            };
            (*c - pos).norm() >= min + radius
        });
        let mut corners = vec![start];
        corners.extend(keep_clear[..PAPER_WAYPOINTS.len()].iter().copied());
        let clear_of_lines = on_path
            || corners
                .windows(2)
                .all(|w| segment_distance_xy(pos, w[0], w[1]) >= radius + LINE_CLEARANCE_M);
        let clear_of_others = out
            .iter()
            .all(|o| (o.pos - pos).norm() >= o.radius + radius + 0.1);
        if clear_of_course && clear_of_lines && clear_of_others {
            out.push(Obstacle {
                pos,
                vel: Vec3::zeros(),
                radius,
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rectangle_is_continuous_and_at_speed() {
        let path = TargetPath::Rectangle {
            half_x: 1.5,
            half_y: 1.0,
            speed: 0.5,
            z: -1.0,
        };
        let mut prev = path.at(0.0).0;
        assert_eq!(prev, Vec3::new(1.5, -1.0, -1.0));
        for i in 1..=400 {
            let (p, v) = path.at(i as f64 * 0.05);
            assert!((p - prev).norm() <= 0.025 + 1e-9);
            assert!((v.norm() - 0.5).abs() < 1e-12);
            prev = p;
        }
        // One lap is 10 m: back at the start after 20 s.
        assert!((path.at(20.0).0 - path.at(0.0).0).norm() < 1e-9);
    }

    #[test]
    fn irregular_velocity_is_the_derivative() {
        let path = TargetPath::Irregular { z: -1.0 };
        for t in [0.0, 3.3, 17.0, 42.5] {
            let h = 1e-5;
            let num = (path.at(t + h).0 - path.at(t - h).0) / (2.0 * h);
            assert!((num - path.at(t).1).norm() < 1e-6);
        }
    }

    #[test]
    fn random_obstacles_are_deterministic_and_keep_waypoints_clear() {
        let start = Vec3::new(0.0, 0.0, -1.0);
        let a = random_obstacles(20, 9, -1.0, start, false);
        let b = random_obstacles(20, 9, -1.0, start, false);
        assert_eq!(a, b);
        assert_eq!(a.len(), 20);
        assert_ne!(a, random_obstacles(20, 10, -1.0, start, false));
        // Off the legs' lines unless allowed.
        let legs: Vec<Vec3> = std::iter::once(start)
            .chain(PAPER_WAYPOINTS.iter().map(|&(x, y)| Vec3::new(x, y, -1.0)))
            .collect();
        for o in &a {
            for w in legs.windows(2) {
                assert!(segment_distance_xy(o.pos, w[0], w[1]) >= o.radius + LINE_CLEARANCE_M);
            }
        }
        let on_path = random_obstacles(200, 9, -1.0, start, true);
        let near_line = on_path.iter().any(|o| {
            legs.windows(2)
                .any(|w| segment_distance_xy(o.pos, w[0], w[1]) < o.radius)
        });
        assert!(near_line, "on_path_obstacles places obstacles on the legs");
        for o in &a {
            assert!((0.1..0.3).contains(&o.radius));
            for &(x, y) in &PAPER_WAYPOINTS {
                let d = (o.pos - Vec3::new(x, y, -1.0)).norm();
                assert!(d >= WAYPOINT_CLEARANCE_M + o.radius);
            }
        }
    }

    #[test]
    fn standoff_settle_point() {
        let s = Scenario::build(ScenarioKind::Static, &ScenarioParams::default());
        let leg = s.legs()[0];
        assert_eq!(leg.settle, Vec3::new(3.2, 0.0, -1.0));
        assert_eq!(leg.standoff_m, 1.0);
    }
}
