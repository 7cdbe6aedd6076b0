//! Property tests of the pure controller: for any finite inputs — including coincident drone,
//! target and obstacle positions and zero relative velocities — the command is finite and within
//! the limits, for every control law, both gate readings and any valid gains; and the safety
//! filter of `epfc-safe` meets its barrier whenever that is possible within the speed limits.

use fieldpilot::control::goal::YawGains;
use fieldpilot::control::{
    Controller, ControllerKind, Fence, Gains, Goal, Limits, Obstacle, RepulsionGate, VehicleState,
    YawMode,
};
use fieldpilot::geometry::{Vec3, Vec3Ext};
use proptest::prelude::*;

fn coord() -> impl Strategy<Value = f64> {
    prop_oneof![
        3 => -20.0..20.0f64,
        1 => Just(0.0),
        1 => -1e6..1e6f64,
    ]
}

fn vec3() -> impl Strategy<Value = Vec3> {
    (coord(), coord(), coord()).prop_map(|(x, y, z)| Vec3::new(x, y, z))
}

/// A position that is often exactly `base` (coincident) and otherwise anywhere.
fn near(base: Vec3) -> impl Strategy<Value = Vec3> {
    prop_oneof![
        1 => Just(base),
        1 => (-1e-7..1e-7f64).prop_map(move |d| base + Vec3::new(d, -d, d)),
        2 => vec3(),
    ]
}

fn velocity() -> impl Strategy<Value = Vec3> {
    prop_oneof![1 => Just(Vec3::zeros()), 3 => vec3()]
}

fn gains() -> impl Strategy<Value = Gains> {
    (
        (
            0.01..10.0f64,
            0.0..10.0f64,
            0.0..10.0f64,
            0.0..1.0f64,
            0.0..10.0f64,
        ),
        (
            0.01..10.0f64,
            0.0..1.0f64,
            0.0..1.0f64,
            0.001..1.0f64,
            0.001..1.0f64,
        ),
        (any::<bool>(), any::<bool>()),
    )
        .prop_map(
            |((l1, l2, e1, e2, e3), (ps, mt, at, vf, md), (lit, ff))| Gains {
                lambda1: l1,
                lambda2: l2,
                eta1: e1,
                eta2: e2,
                eta3: e3,
                p_star: ps,
                moving_threshold: mt,
                approach_threshold: at,
                vdo_floor: vf,
                min_distance: md,
                gate: if lit {
                    RepulsionGate::Literal
                } else {
                    RepulsionGate::Approach
                },
                target_feed_forward: ff,
            },
        )
}

fn limits() -> impl Strategy<Value = Limits> {
    (
        0.1..10.0f64,
        0.1..5.0f64,
        prop::option::of(0.5..20.0f64),
        0.1..3.0f64,
    )
        .prop_map(|(xy, z, a, r)| Limits {
            max_speed_xy: xy,
            max_speed_z: z,
            max_accel: a,
            max_yaw_rate: r,
        })
}

#[derive(Debug)]
struct Case {
    kind: ControllerKind,
    gains: Gains,
    limits: Limits,
    fence: Option<Fence>,
    state: VehicleState,
    goal: Goal,
    obstacles: Vec<Obstacle>,
    dt: f64,
}

fn case() -> impl Strategy<Value = Case> {
    (vec3(), velocity(), -4.0..4.0f64).prop_flat_map(|(p, v, yaw)| {
        (
            (0..3usize, gains(), limits(), any::<bool>()),
            (near(p), velocity(), 0.0..3.0f64, any::<bool>()),
            prop::collection::vec(
                (near(p), prop_oneof![Just(v), velocity()], 0.0..1.0f64),
                0..6,
            ),
            0.001..0.2f64,
        )
            .prop_map(
                move |((law, gains, limits, fenced), (t, vt, rs, face), obst, dt)| Case {
                    kind: [
                        ControllerKind::Pfc,
                        ControllerKind::Epfc,
                        ControllerKind::EpfcSafe,
                    ][law],
                    gains,
                    limits,
                    fence: fenced.then_some(Fence {
                        min: Vec3::new(-3.0, -3.0, -3.0),
                        max: Vec3::new(3.0, 3.0, 0.0),
                        gain: 1.0,
                    }),
                    state: VehicleState {
                        pos: p,
                        vel: v,
                        yaw,
                    },
                    goal: Goal {
                        pos: t,
                        vel: vt,
                        standoff_m: rs,
                        yaw: if face {
                            YawMode::FaceTarget
                        } else {
                            YawMode::Hold(yaw + 1.0)
                        },
                    },
                    obstacles: obst
                        .into_iter()
                        .map(|(pos, vel, radius)| Obstacle { pos, vel, radius })
                        .collect(),
                    dt,
                },
            )
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(4000))]

    #[test]
    fn command_is_finite_and_within_limits(c in case()) {
        let mut ctrl = Controller::new(c.kind, c.gains, c.limits)
            .with_fence(c.fence)
            .with_yaw(YawGains::default());
        let mut prev = Vec3::zeros();
        // A few consecutive ticks, so the slew limit is exercised from a non-zero command too.
        for _ in 0..3 {
            let cmd = ctrl.step(&c.state, &c.goal, &c.obstacles, c.dt);
            let v = cmd.vel_ned;
            prop_assert!(v.is_finite() && cmd.yaw_rate.is_finite());
            prop_assert!(!cmd.sanitized, "finite inputs never need sanitising");
            prop_assert!(v.norm_xy() <= c.limits.max_speed_xy * (1.0 + 1e-12));
            prop_assert!(v.z.abs() <= c.limits.max_speed_z * (1.0 + 1e-12));
            prop_assert!(cmd.yaw_rate.abs() <= c.limits.max_yaw_rate);
            // The safety filter comes after the slew limit (it must be able to brake harder).
            if let (Some(a), false) = (c.limits.max_accel, c.kind == ControllerKind::EpfcSafe) {
                prop_assert!((v - prev).norm() <= a * c.dt * (1.0 + 1e-9) + 1e-12);
            }
            prev = v;
        }
    }

    #[test]
    fn non_finite_measurements_give_a_sanitised_hover(c in case(), which in 0..3usize) {
        let mut state = c.state;
        match which {
            0 => state.pos.x = f64::NAN,
            1 => state.vel.y = f64::INFINITY,
            _ => state.yaw = f64::NAN,
        }
        let mut ctrl = Controller::new(c.kind, c.gains, c.limits).with_fence(c.fence);
        let cmd = ctrl.step(&state, &c.goal, &c.obstacles, c.dt);
        prop_assert!(cmd.vel_ned.is_finite() && cmd.yaw_rate.is_finite());
        prop_assert!(cmd.vel_ned.norm_xy() <= c.limits.max_speed_xy * (1.0 + 1e-12));
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    /// One obstacle: the filtered command satisfies the barrier half-space n·u ≥ b whenever a
    /// command within the speed limits can (it then is the nearest such command).
    #[test]
    fn safety_filter_meets_a_feasible_barrier(
        p in vec3(), v in velocity(), o in vec3(), r in 0.0..1.0f64, u in vec3(), dt in 0.0..0.2f64,
    ) {
        use fieldpilot::control::safe::{filter, SafeParams};
        let s = SafeParams::default();
        let l = Limits::default();
        let state = VehicleState { pos: p, vel: v, yaw: 0.0 };
        let obst = [Obstacle { pos: o, vel: Vec3::zeros(), radius: r }];
        let out = filter(&s, &l, &state, &obst, u, dt);
        prop_assert!(out.is_finite());
        prop_assert!(out.norm_xy() <= l.max_speed_xy * (1.0 + 1e-9));
        prop_assert!(out.z.abs() <= l.max_speed_z * (1.0 + 1e-9));
        let d = p - o;
        if d.norm() > 1e-3 && d.norm() < 1e3 && v.norm() < 1e3 {
            let n = d / d.norm();
            let h = d.norm() - r - s.r_safe;
            let tau = s.lag_s + dt;
            let b = n.dot(&v) - tau * (2.0 * s.alpha * n.dot(&v) + s.alpha * s.alpha * h);
            // The largest n·u any admissible command reaches.
            let best = l.cap_speed(10.0 * l.max_speed_xy.max(l.max_speed_z) * n).dot(&n);
            if b < best - 1e-6 {
                prop_assert!(n.dot(&out) >= b - 1e-6, "n·u = {} < b = {}", n.dot(&out), b);
            }
        }
    }
}
