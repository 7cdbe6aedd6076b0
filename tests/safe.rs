//! `epfc-safe` against the targets of its issue, on fixed seeds.

use fieldpilot::control::ControllerKind;
use fieldpilot::geometry::Vec3;
use fieldpilot::sim::batch::batch;
use fieldpilot::sim::config::SimConfig;
use fieldpilot::sim::{run, Scenario, ScenarioKind, SimResult};

fn sim(cfg: &SimConfig, kind: ScenarioKind, ctrl: ControllerKind) -> SimResult {
    run(cfg, &Scenario::build(kind, &cfg.scenario), ctrl)
}

fn step_x(r: &SimResult, from: (f64, f64), to: (f64, f64)) -> (f64, f64) {
    let f = Vec3::new(from.0, from.1, -1.0);
    let t = Vec3::new(to.0, to.1, -1.0);
    let s = r
        .steps
        .iter()
        .find(|s| (s.from - f).norm() < 1e-9 && (s.to - t).norm() < 1e-9)
        .expect("step flown");
    let m = s.axes[0].expect("x evaluated");
    (m.overshoot_pct, m.settling_s.expect("settled"))
}

#[test]
fn paper_course_no_overshoot_no_stall_and_half_a_metre_clear() {
    let cfg = SimConfig::default();
    let r = sim(&cfg, ScenarioKind::Paper, ControllerKind::EpfcSafe);
    let (os, st) = step_x(&r, (-2.5, -1.0), (2.5, -1.0));
    assert!(os < 0.05, "free-leg overshoot {os} %");
    assert!(st <= 4.0, "free-leg settling {st} s");
    // The obstacle at (1, 1) sits exactly on leg WP2 → WP3: no stall at the saddle.
    let (os, st) = step_x(&r, (2.5, 1.0), (-2.5, 1.0));
    assert!(os < 0.05, "obstacle-leg overshoot {os} %");
    assert!(st <= 6.0, "obstacle-leg settling {st} s");
    let clearance = r.min_clearance_m.unwrap();
    assert!(clearance >= 0.5, "clearance {clearance} m");
    assert_eq!(r.timeouts, 0);
    // The paper's ePFC on the same leg is slower: the saddle costs it seconds.
    let e = sim(&cfg, ScenarioKind::Paper, ControllerKind::Epfc);
    assert!(step_x(&e, (2.5, 1.0), (-2.5, 1.0)).1 > st + 1.0);
}

#[test]
fn rectangle_tracking_error_after_the_first_corner() {
    let cfg = SimConfig::default();
    let r = sim(&cfg, ScenarioKind::Square, ControllerKind::EpfcSafe);
    let t = r.tracking.unwrap();
    assert!(t.from_s >= 4.0, "measured after the first corner");
    assert!(t.rms_m <= 0.1, "rms {} m", t.rms_m);
}

#[test]
fn each_addition_can_be_switched_off() {
    let base = SimConfig::default();
    let on = sim(&base, ScenarioKind::Paper, ControllerKind::EpfcSafe);
    // Without the safety filter the clearance guarantee is gone.
    let mut c = base.clone();
    c.safe.safety_filter = false;
    let off = sim(&c, ScenarioKind::Paper, ControllerKind::EpfcSafe);
    assert!(off.min_clearance_m.unwrap() < 0.5);
    // Without the escape the saddle leg is slower.
    let mut c = base.clone();
    c.safe.saddle_escape = false;
    let no_escape = sim(&c, ScenarioKind::Paper, ControllerKind::EpfcSafe);
    let leg = |r: &SimResult| step_x(r, (2.5, 1.0), (-2.5, 1.0)).1;
    assert!(leg(&no_escape) > leg(&on) + 1.0);
    // Without feed-forward the rectangle is followed with a lag.
    let mut c = base.clone();
    c.safe.feed_forward = false;
    let lagging = sim(&c, ScenarioKind::Square, ControllerKind::EpfcSafe);
    let tracked = sim(&base, ScenarioKind::Square, ControllerKind::EpfcSafe);
    assert!(lagging.tracking.unwrap().rms_m > 1.5 * tracked.tracking.unwrap().rms_m);
}

#[test]
fn random_fields_on_the_quadrotor_with_noise_and_latency() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/safe-quadrotor.toml");
    let cfg = SimConfig::load(&path).unwrap();
    assert_eq!(cfg.scenario.obstacles, 8);
    assert_eq!(cfg.plant.sensor.noise_pos_m, 0.002);
    assert_eq!(cfg.plant.sensor.latency_s, 0.02);
    let b = batch(&cfg, ScenarioKind::Random, ControllerKind::EpfcSafe, 1, 200);
    assert_eq!(b.runs, 200);
    assert!(b.success_rate >= 0.99, "{b:?}");
    let worst = b.worst_clearance_m.unwrap();
    assert!(
        worst >= cfg.safe.r_safe - 0.02,
        "safety radius violated: {worst} m"
    );
}

/// The random fields on the default `lag` plant: a stall in a gap narrower than 2·r_safe goes
/// round the side of the shorter detour, following the obstacles' boundary, and stops going round
/// as soon as the line to the waypoint is clear (196 of 200 seeds; 189 when the detour circled
/// the blocking obstacle until nothing was ahead within P*).
#[test]
fn random_fields_on_the_lag_plant_get_out_of_narrow_gaps() {
    let cfg = SimConfig::default();
    let b = batch(&cfg, ScenarioKind::Random, ControllerKind::EpfcSafe, 1, 200);
    assert!(b.clean >= 196, "{b:?}");
    assert!(
        b.worst_clearance_m.unwrap() >= cfg.safe.r_safe - 0.02,
        "{b:?}"
    );
}
