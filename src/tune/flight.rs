//! The in-flight identification manoeuvre's plan (`POST /vehicles/{name}/identify`): from the
//! hover point, a step out and back along each axis inside a box, every point inside the
//! geofence and clear of every obstacle, the vertical steps never lower than the floor margin.
//! Pure: the API's runner flies the legs (`crate::api`).

use crate::geometry::Vec3;

/// The box's half-width the caller may ask for, m (default 0.5).
pub const BOX_DEFAULT_M: f64 = 0.5;
pub const BOX_MIN_M: f64 = 0.2;
pub const BOX_MAX_M: f64 = 1.0;

/// The vertical steps are this share of the box (a vehicle's vertical loop is stiffer, and the
/// floor is near).
const VERTICAL_SHARE: f64 = 0.6;

/// No leg's point is lower than this above the floor (NED z = 0), m.
const FLOOR_MARGIN_M: f64 = 0.4;

/// A point must keep this much more than the obstacle's and the vehicle's radii from an
/// obstacle's centre, m.
const OBSTACLE_MARGIN_M: f64 = 0.5;

/// One leg: a point to fly to and hold.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Leg {
    /// NED, m.
    pub point: Vec3,
    /// 0 north, 1 east, 2 down: the axis this leg steps along.
    pub axis: usize,
}

/// What the plan must keep clear of.
#[derive(Clone, Debug, Default)]
pub struct Keepout {
    /// The geofence's corners (NED), if the lab has one.
    pub fence: Option<(Vec3, Vec3)>,
    /// Obstacles: centre (NED) and radius, m.
    pub obstacles: Vec<(Vec3, f64)>,
    /// The vehicle's own radius, m.
    pub radius_m: f64,
}

impl Keepout {
    fn allows(&self, p: Vec3) -> bool {
        if let Some((lo, hi)) = self.fence {
            if (0..3).any(|i| p[i] < lo[i] || p[i] > hi[i]) {
                return false;
            }
        }
        p.z <= -FLOOR_MARGIN_M
            && self
                .obstacles
                .iter()
                .all(|(c, r)| (p - c).norm() > r + self.radius_m + OBSTACLE_MARGIN_M)
    }
}

/// The legs from `hover`: along north, east and down in turn, `+a` then `−a` then back to the
/// hover point (`a` the box, 0.6 of it vertically). A step whose point the keep-out refuses is
/// left out, with the return after it; `Err` when no step is left (nowhere to move safely), or
/// when the box is out of range.
pub fn plan(hover: Vec3, box_m: f64, keep: &Keepout) -> Result<Vec<Leg>, String> {
    if !(box_m.is_finite() && (BOX_MIN_M..=BOX_MAX_M).contains(&box_m)) {
        return Err(format!("box_m must be {BOX_MIN_M} to {BOX_MAX_M} m"));
    }
    let mut legs = Vec::new();
    for axis in 0..3 {
        let a = if axis == 2 {
            box_m * VERTICAL_SHARE
        } else {
            box_m
        };
        for sign in [1.0, -1.0] {
            let mut d = Vec3::zeros();
            d[axis] = sign * a;
            let p = hover + d;
            if keep.allows(p) {
                legs.push(Leg { point: p, axis });
                legs.push(Leg { point: hover, axis });
            }
        }
    }
    if legs.is_empty() {
        return Err("no step of the manoeuvre is inside the geofence, above the floor margin and clear of the obstacles".into());
    }
    Ok(legs)
}

/// Whether `p` is still inside the box around `hover` (with `slack` m more).
pub fn inside_box(hover: Vec3, box_m: f64, slack: f64, p: Vec3) -> bool {
    (p - hover).iter().all(|d| d.abs() <= box_m + slack)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_steps_each_axis_out_and_back_inside_the_box() {
        let h = Vec3::new(0.0, 0.0, -1.5);
        let legs = plan(h, 0.5, &Keepout::default()).unwrap();
        assert_eq!(legs.len(), 12);
        for l in &legs {
            assert!(inside_box(h, 0.5, 0.0, l.point));
        }
        assert_eq!(legs[0].point, Vec3::new(0.5, 0.0, -1.5));
        assert_eq!(legs[1].point, h);
        assert!((legs[8].point.z - (-1.5 + 0.3)).abs() < 1e-12);
    }

    #[test]
    fn the_fence_the_floor_and_obstacles_remove_steps() {
        let h = Vec3::new(0.0, 0.0, -0.6);
        let keep = Keepout {
            fence: Some((Vec3::new(-0.3, -3.0, -3.0), Vec3::new(3.0, 3.0, 0.5))),
            obstacles: vec![(Vec3::new(0.0, 1.2, -0.6), 0.15)],
            radius_m: 0.2,
        };
        let legs = plan(h, 0.5, &keep).unwrap();
        let points: Vec<Vec3> = legs.iter().map(|l| l.point).collect();
        // North +0.5 stays; north −0.5 is past the fence; east +0.5 is 0.7 m from the
        // obstacle (needs > 0.85); the downward step would go below the floor margin.
        assert!(points.contains(&Vec3::new(0.5, 0.0, -0.6)));
        assert!(!points.contains(&Vec3::new(-0.5, 0.0, -0.6)));
        assert!(!points.contains(&Vec3::new(0.0, 0.5, -0.6)));
        assert!(points.contains(&Vec3::new(0.0, -0.5, -0.6)));
        assert!(!points.iter().any(|p| p.z > -0.4));
        assert!(points.iter().any(|p| (p.z - (-0.9)).abs() < 1e-12));
    }

    #[test]
    fn nowhere_to_go_and_bad_boxes_are_refused() {
        let h = Vec3::new(0.0, 0.0, -1.0);
        let keep = Keepout {
            fence: Some((h, h)),
            ..Keepout::default()
        };
        assert!(plan(h, 0.5, &keep).is_err());
        assert!(plan(h, 0.05, &Keepout::default()).is_err());
        assert!(plan(h, f64::NAN, &Keepout::default()).is_err());
    }
}
