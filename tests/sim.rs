//! The paper's results, asserted on the deterministic `lag` plant with the DESIGN.md parameters.

use fieldpilot::control::metrics::StepMetrics;
use fieldpilot::control::{ControllerKind, RepulsionGate};
use fieldpilot::geometry::{Vec3, Vec3Ext};
use fieldpilot::sim::config::SimConfig;
use fieldpilot::sim::{run, PlantKind, Scenario, ScenarioKind, SimResult};

fn sim(cfg: &SimConfig, kind: ScenarioKind, ctrl: ControllerKind) -> SimResult {
    run(cfg, &Scenario::build(kind, &cfg.scenario), ctrl)
}

/// The step of the 5 m free leg WP4 (−2.5, −1) → WP1 (2.5, −1).
fn free_leg(r: &SimResult) -> &StepMetrics {
    let wp4 = Vec3::new(-2.5, -1.0, -1.0);
    let wp1 = Vec3::new(2.5, -1.0, -1.0);
    let legs: Vec<_> = r
        .steps
        .iter()
        .filter(|s| (s.from - wp4).norm() < 1e-9 && (s.to - wp1).norm() < 1e-9)
        .collect();
    assert_eq!(legs.len(), 1, "two loops fly WP4 → WP1 once");
    legs[0]
}

#[test]
fn paper_course_pfc_overshoots_and_epfc_does_not() {
    let cfg = SimConfig::default();
    let pfc = sim(&cfg, ScenarioKind::Paper, ControllerKind::Pfc);
    let epfc = sim(&cfg, ScenarioKind::Paper, ControllerKind::Epfc);
    let p = free_leg(&pfc).axes[0].expect("x evaluated");
    let e = free_leg(&epfc).axes[0].expect("x evaluated");
    assert!(p.overshoot_pct >= 15.0, "PFC overshoot {}", p.overshoot_pct);
    assert!(e.overshoot_pct <= 1.0, "ePFC overshoot {}", e.overshoot_pct);
    let (ps, es) = (
        p.settling_s.expect("PFC settles"),
        e.settling_s.expect("ePFC settles"),
    );
    assert!(es < ps, "ePFC settles in {es} s, PFC in {ps} s");
    // The y axis of the free leg is not evaluated (Δy = 0).
    assert!(free_leg(&epfc).axes[1].is_none());
    for r in [&pfc, &epfc] {
        assert!(
            !r.collided(),
            "{:?} clearance {:?}",
            r.controller,
            r.min_clearance_m
        );
        assert!(r.min_clearance_m.is_some());
        assert_eq!(r.sanitized, 0);
        // Origin → WP1, then WP1 → WP2 → WP3 → WP4 → WP1 → … → WP4: eight steps in two loops.
        assert_eq!(r.steps.len(), 8);
    }
    assert_eq!(epfc.timeouts, 0);
    // The ePFC's loop is faster: no ringing at each waypoint.
    assert!(epfc.loop_time_s < pfc.loop_time_s);
}

#[test]
fn every_scenario_finishes_without_a_leg_timeout_for_the_epfc() {
    let cfg = SimConfig::default();
    for kind in ScenarioKind::ALL {
        let r = sim(&cfg, kind, ControllerKind::Epfc);
        assert_eq!(
            r.timeouts,
            0,
            "{}: legs {:?} timed out",
            kind.name(),
            r.timed_out_legs
        );
        assert!(
            !r.collided(),
            "{}: clearance {:?}",
            kind.name(),
            r.min_clearance_m
        );
        assert_eq!(r.sanitized, 0, "{}", kind.name());
        assert!(!r.log.is_empty());
        // Waypoint scenarios are judged on steps, tracking scenarios on tracking error.
        match kind {
            ScenarioKind::Square | ScenarioKind::Dynamic => {
                let t = r.tracking.expect("tracking metrics");
                assert!(t.rms_m < 0.3, "{}: rms {}", kind.name(), t.rms_m);
            }
            _ => assert!(!r.steps.is_empty(), "{}", kind.name()),
        }
    }
}

#[test]
fn the_literal_gate_reading_also_reproduces_the_shape() {
    let mut cfg = SimConfig::default();
    cfg.controller.gate = RepulsionGate::Literal;
    let e = sim(&cfg, ScenarioKind::Paper, ControllerKind::Epfc);
    let m = free_leg(&e).axes[0].expect("x evaluated");
    assert!(m.overshoot_pct <= 1.0, "{}", m.overshoot_pct);
    assert!(!e.collided());
}

#[test]
fn face_target_yaw_tracks_the_bearing() {
    let cfg = SimConfig::default();
    let r = sim(&cfg, ScenarioKind::Dynamic, ControllerKind::Epfc);
    let yaw = r
        .tracking
        .and_then(|t| t.yaw_rms_rad)
        .expect("yaw error measured");
    assert!(yaw < 0.1, "yaw rms {yaw} rad");
}

#[test]
fn target_feed_forward_removes_the_tracking_lag() {
    let mut cfg = SimConfig::default();
    let plain = sim(&cfg, ScenarioKind::Square, ControllerKind::Epfc);
    cfg.controller.target_feed_forward = true;
    let ff = sim(&cfg, ScenarioKind::Square, ControllerKind::Epfc);
    let (a, b) = (plain.tracking.unwrap().rms_m, ff.tracking.unwrap().rms_m);
    assert!(b < 0.5 * a, "feed-forward rms {b} vs {a}");
}

#[test]
fn noise_latency_and_wind_do_not_break_the_loop() {
    let mut cfg = SimConfig::default();
    cfg.plant.sensor.noise_pos_m = 0.002;
    cfg.plant.sensor.noise_yaw_rad = 0.005;
    cfg.plant.sensor.latency_s = 0.02;
    cfg.plant.wind.mean = [0.5, 0.0, 0.0];
    cfg.plant.wind.gust_std = 0.3;
    for plant in PlantKind::ALL {
        cfg.plant.kind = plant;
        let r = sim(&cfg, ScenarioKind::Paper, ControllerKind::Epfc);
        assert_eq!(r.sanitized, 0, "{}", plant.name());
        assert!(!r.collided(), "{}: {:?}", plant.name(), r.min_clearance_m);
        assert!(
            r.log
                .iter()
                .all(|s| s.cmd.vel_ned.is_finite() && s.cmd.vel_ned.norm_xy() <= 3.5 + 1e-9),
            "{}",
            plant.name()
        );
    }
}

#[test]
fn runs_are_deterministic() {
    let mut cfg = SimConfig::default();
    cfg.plant.sensor.noise_pos_m = 0.003;
    cfg.plant.wind.gust_std = 0.2;
    let a = sim(&cfg, ScenarioKind::Random, ControllerKind::Epfc);
    let b = sim(&cfg, ScenarioKind::Random, ControllerKind::Epfc);
    assert_eq!(a.log, b.log);
    cfg.scenario.seed = 2;
    let c = sim(&cfg, ScenarioKind::Random, ControllerKind::Epfc);
    assert_ne!(a.log, c.log);
}

#[test]
fn the_shipped_quadrotor_gains_fly_the_paper_course() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/sim-quadrotor.toml");
    let cfg = SimConfig::load(&path).unwrap();
    assert_eq!(cfg.plant.kind, PlantKind::Quadrotor);
    let r = sim(&cfg, ScenarioKind::Paper, ControllerKind::Epfc);
    assert_eq!(r.timeouts, 0, "{:?}", r.timed_out_legs);
    assert!(!r.collided());
    let m = free_leg(&r).axes[0].unwrap();
    assert!(m.overshoot_pct <= 1.0 && m.settling_s.is_some(), "{m:?}");
    // With the paper's gains the same vehicle chatters and misses waypoints.
    let mut paper_gains = cfg.clone();
    paper_gains.controller = fieldpilot::control::Gains::default();
    assert!(sim(&paper_gains, ScenarioKind::Paper, ControllerKind::Epfc).timeouts > 0);
}
