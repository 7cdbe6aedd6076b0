//! The `fieldpilot sim` command line, run as a user would: the JSON contract, the table, the
//! output files, and rejection of bad configuration.

use serde_json::Value;
use std::path::PathBuf;
use std::process::{Command, Output};

fn fieldpilot(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_fieldpilot"))
        .args(args)
        .output()
        .expect("run fieldpilot")
}

fn json(args: &[&str]) -> Value {
    let out = fieldpilot(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is one JSON object")
}

fn scratch(name: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn check_run_object(v: &Value, scenario: &str, controller: &str, plant: &str) {
    assert_eq!(v["scenario"], scenario);
    assert_eq!(v["controller"], controller);
    assert_eq!(v["plant"], plant);
    assert!(v["loop_time_s"].as_f64().unwrap() > 0.0);
    assert!(v["timeouts"].as_u64().is_some());
    assert!(v.get("min_clearance_m").is_some());
    for step in v["steps"].as_array().unwrap() {
        assert!(step["index"].as_u64().is_some());
        assert!(step["t_start_s"].as_f64().is_some());
        assert_eq!(step["from"].as_array().unwrap().len(), 3);
        assert_eq!(step["to"].as_array().unwrap().len(), 3);
        let axes = step["axes"].as_object().unwrap();
        for (name, a) in axes {
            assert!(["x", "y", "z"].contains(&name.as_str()));
            assert!(a["overshoot_pct"].as_f64().unwrap() >= 0.0);
            let s = &a["settling_s"];
            assert!(s.is_null() || s.as_f64().unwrap() >= 0.0);
        }
    }
}

#[test]
fn json_has_the_documented_shape() {
    let v = json(&[
        "sim",
        "--scenario",
        "paper",
        "--controller",
        "pfc",
        "--json",
    ]);
    check_run_object(&v, "paper", "pfc", "lag");
    let steps = v["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 8);
    // WP4 → WP1 moves along x only: y and z are absent, not null.
    let free = &steps[4];
    assert_eq!(free["from"], serde_json::json!([-2.5, -1.0, -1.0]));
    let axes = free["axes"].as_object().unwrap();
    assert_eq!(axes.keys().collect::<Vec<_>>(), vec!["x"]);
    assert!(axes["x"]["overshoot_pct"].as_f64().unwrap() >= 15.0);
    assert!(v["min_clearance_m"].as_f64().unwrap() > 0.0);
}

#[test]
fn compare_json_has_every_controller() {
    let v = json(&["sim", "--scenario", "waypoints", "--compare", "--json"]);
    let obj = v.as_object().unwrap();
    assert_eq!(obj.len(), 3);
    check_run_object(&v["pfc"], "waypoints", "pfc", "lag");
    check_run_object(&v["epfc"], "waypoints", "epfc", "lag");
    check_run_object(&v["epfc-safe"], "waypoints", "epfc-safe", "lag");
}

#[test]
fn tracking_scenarios_report_tracking_and_other_plants_run() {
    let v = json(&[
        "sim",
        "--scenario",
        "dynamic",
        "--plant",
        "quadrotor",
        "--json",
    ]);
    check_run_object(&v, "dynamic", "epfc", "quadrotor");
    assert!(v["tracking"]["rms_m"].as_f64().unwrap() > 0.0);
    assert!(v["min_clearance_m"].is_null(), "no obstacles, no clearance");
    let v = json(&[
        "sim",
        "--scenario",
        "random",
        "--obstacles",
        "12",
        "--seed",
        "4",
        "--json",
    ]);
    check_run_object(&v, "random", "epfc", "lag");
}

#[test]
fn compare_prints_the_paper_table() {
    let out = fieldpilot(&["sim", "--scenario", "paper", "--compare"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for needle in [
        "pfc",
        "epfc",
        "min clearance",
        "loop time",
        "leg timeouts",
        "(-2.5,-1.0) → (2.5,-1.0)",
    ] {
        assert!(text.contains(needle), "missing {needle:?} in\n{text}");
    }
}

#[test]
fn out_writes_the_trace_and_plots() {
    let dir = scratch("out");
    let out = fieldpilot(&["sim", "--scenario", "paper", "--out", dir.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csv = std::fs::read_to_string(dir.join("trace.csv")).unwrap();
    let mut lines = csv.lines();
    let header: Vec<_> = lines.next().unwrap().split(',').collect();
    for col in ["time_s", "pos_n", "vel_e", "cmd_vel_n", "goal_n", "mode"] {
        assert!(header.contains(&col), "{col}");
    }
    let rows: Vec<_> = lines.collect();
    assert!(rows.len() > 400, "one row per controller tick");
    assert!(rows.iter().all(|r| r.split(',').count() == header.len()));
    assert!(rows[0].ends_with("leg0"));
    for svg in ["top.svg", "error.svg"] {
        let s = std::fs::read_to_string(dir.join(svg)).unwrap();
        assert!(s.contains("<svg") && s.contains("polyline"), "{svg}");
    }
    // --compare writes one directory per controller.
    let dir = scratch("out-compare");
    let out = fieldpilot(&[
        "sim",
        "--scenario",
        "square",
        "--compare",
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert!(out.status.success());
    assert!(dir.join("pfc/trace.csv").exists() && dir.join("epfc/top.svg").exists());
}

#[test]
fn bad_config_is_rejected_naming_the_key() {
    let dir = scratch("configs");
    let cases = [
        ("[controller]\nlambda1 = -3.0\n", "controller.lambda1"),
        ("[controller]\np_star = 0\n", "controller.p_star"),
        ("[controller]\neta3 = nan\n", "controller.eta3"),
        ("[controller]\nlamda1 = 3.0\n", "controller.lamda1"),
        ("[plant]\nkind = \"blimp\"\n", "plant.kind"),
    ];
    for (i, (src, key)) in cases.iter().enumerate() {
        let path = dir.join(format!("bad{i}.toml"));
        std::fs::write(&path, src).unwrap();
        let out = fieldpilot(&["sim", "--config", path.to_str().unwrap(), "--json"]);
        assert!(!out.status.success(), "{src} accepted");
        assert!(out.stdout.is_empty(), "no partial output");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(key), "{key} not named in: {err}");
    }
    let out = fieldpilot(&["sim", "--config", "/nonexistent/fieldpilot.toml"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/fieldpilot.toml"));
    // A good file is used: a slower controller period changes the result.
    let good = dir.join("good.toml");
    std::fs::write(
        &good,
        "[sim]\nperiod_s = 0.02\n[controller]\ngate = \"literal\"\n",
    )
    .unwrap();
    let v = json(&["sim", "--config", good.to_str().unwrap(), "--json"]);
    let default = json(&["sim", "--json"]);
    assert_ne!(v["steps"], default["steps"]);
}

#[test]
fn shipped_configs_load() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config");
    let mut n = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let src = std::fs::read_to_string(&path).unwrap();
            if path.file_name().is_some_and(|f| f == "mocap.toml") {
                fieldpilot::mocap::MocapConfig::from_toml_str(&src)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            } else if path.file_name().and_then(|f| f.to_str()).is_some_and(|f| {
                f == "default.toml" || f.starts_with("lab-") || f.starts_with("docker-")
            }) {
                fieldpilot::daemon::DaemonConfig::from_toml_str(&src)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            } else {
                fieldpilot::sim::config::SimConfig::load(&path)
                    .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            }
            n += 1;
        }
    }
    assert!(n >= 2);
    // config/sim.toml documents the defaults: it must be exactly them.
    let documented = fieldpilot::sim::config::SimConfig::load(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("config/sim.toml"),
    )
    .unwrap();
    assert_eq!(documented, fieldpilot::sim::config::SimConfig::default());
}

#[test]
fn seeds_batch_reports_success_rate() {
    let v = json(&[
        "sim",
        "--scenario",
        "random",
        "--seeds",
        "1..6",
        "--controller",
        "epfc-safe",
        "--json",
    ]);
    assert_eq!(v["controller"], "epfc-safe");
    assert_eq!(v["runs"], 6);
    assert_eq!(v["seeds"], serde_json::json!([1, 6]));
    let rate = v["success_rate"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&rate));
    assert_eq!(
        v["clean"].as_u64().unwrap() as usize + v["failed_seeds"].as_array().unwrap().len(),
        6
    );
    assert!(v["worst_clearance_m"].as_f64().is_some());
    assert!(v["median_completion_s"].as_f64().unwrap() > 0.0);
    let v = json(&[
        "sim",
        "--scenario",
        "random",
        "--seeds",
        "3..4",
        "--compare",
        "--json",
    ]);
    assert_eq!(v.as_object().unwrap().len(), 3);
    let out = fieldpilot(&["sim", "--seeds", "1..6", "--compare"]);
    let text = String::from_utf8(out.stdout).unwrap();
    assert!(
        text.contains("success") && text.contains("epfc-safe"),
        "{text}"
    );
    for bad in ["5..1", "x..3", "7"] {
        let out = fieldpilot(&["sim", "--seeds", bad]);
        assert!(!out.status.success(), "{bad} accepted");
    }
}

/// The paper course's control goal (#39): every free leg settled within 4 s and the obstacle
/// leg (the third of each lap) within 6 s, no overshoot, at least 0.5 m from the obstacle, no
/// timeout. Returns (the slowest free leg, the obstacle leg), s.
fn meets_the_goal(v: &Value) -> (f64, f64) {
    let legs = v["steps"].as_array().unwrap();
    let (mut free, mut obstacle) = (0.0f64, 0.0f64);
    for (i, s) in legs.iter().enumerate() {
        let axes: Vec<&Value> = s["axes"]
            .as_object()
            .unwrap()
            .values()
            .filter(|a| !a.is_null())
            .collect();
        let settle = axes
            .iter()
            .map(|a| a["settling_s"].as_f64().unwrap_or(f64::INFINITY))
            .fold(0.0, f64::max);
        let over = axes
            .iter()
            .map(|a| a["overshoot_pct"].as_f64().unwrap())
            .fold(0.0, f64::max);
        assert_eq!(over, 0.0, "leg {i} overshoots: {s}");
        if i % 4 == 2 {
            obstacle = obstacle.max(settle);
        } else {
            free = free.max(settle);
        }
    }
    assert!(free <= 4.0 && obstacle <= 6.0, "legs {free} / {obstacle} s");
    assert!(
        v["min_clearance_m"].as_f64().unwrap() >= 0.5,
        "{}",
        v["min_clearance_m"]
    );
    assert_eq!(v["timeouts"], 0);
    (free, obstacle)
}

/// `sim --tune`: a lag plant with dead time and gain identified from the simulated
/// identification flight (within 10 %), and the gains derived from it fly the paper course to
/// the goal — where the default gains do not (the fast, delayed, low-gain plant: free legs past
/// 4 s and timeouts with them).
#[test]
fn sim_tune_identifies_the_plant_and_its_gains_reach_the_goal() {
    let dir = scratch("tune");
    let cfg = dir.join("plant.toml");
    std::fs::write(
        &cfg,
        "[plant]\nkind = \"lag\"\n[plant.lag]\ntau_s = 0.1\ndelay_s = 0.08\ngain = 0.7\n",
    )
    .unwrap();
    let c = cfg.to_str().unwrap();
    let base = ["sim", "--config", c, "--controller", "epfc-safe", "--json"];
    let plain = json(&base);
    assert!(plain["tuning"].is_null());
    assert!(
        plain["timeouts"].as_u64().unwrap() > 0,
        "the default gains reach the goal on this plant: {plain}"
    );
    let mut args = base.to_vec();
    args.push("--tune");
    let v = json(&args);
    let m = &v["tuning"]["horizontal"]["model"];
    let within = |got: &Value, want: f64| (got.as_f64().unwrap() - want).abs() <= 0.1 * want + 1e-3;
    assert!(within(&m["tau_s"], 0.1), "{m}");
    assert!(within(&m["dead_time_s"], 0.08), "{m}");
    assert!(within(&m["gain"], 0.7), "{m}");
    let g = &v["tuning"]["gains"];
    assert!(g["phase_margin_deg"].as_f64().unwrap() >= 60.0, "{g}");
    assert!(g["gain_margin"].as_f64().unwrap() >= 2.0, "{g}");
    let (free, obstacle) = meets_the_goal(&v);
    println!("tuned {g}: free legs ≤ {free} s, obstacle leg {obstacle} s");
}

/// `sim --tune` on the 6-DOF quadrotor with lab-like mocap (2 mm noise, 20 ms latency): its
/// 0.2 s dead time leaves the velocity damping little gain margin, so the tuner gives the
/// approach-rate repulsion η3 almost none of it. With the paper's η3 = 3 the vehicle rings near
/// obstacles and no seed of the random field finishes; tuned, 99 % of 200 do, without a
/// collision, and the paper course has no timeout.
#[test]
fn sim_tune_leaves_the_quadrotor_no_ringing_near_obstacles() {
    let dir = scratch("tune-quadrotor");
    let cfg = dir.join("plant.toml");
    std::fs::write(
        &cfg,
        "[plant]\nkind = \"quadrotor\"\n[plant.sensor]\nnoise_pos_m = 0.002\nlatency_s = 0.02\n",
    )
    .unwrap();
    let c = cfg.to_str().unwrap();
    let seeds = ["--scenario", "random", "--seeds", "1..200"];
    let base = ["sim", "--config", c, "--controller", "epfc-safe", "--json"];
    let plain = json(&[&base[..], &seeds].concat());
    let tuned = json(&[&base[..], &seeds, &["--tune"]].concat());
    println!("default gains: {plain}\ntuned: {tuned}");
    assert!(plain["clean"].as_u64().unwrap() < 20, "{plain}");
    assert!(tuned["clean"].as_u64().unwrap() >= 198, "{tuned}");
    // The safety filter's clearance (r_safe 0.5 m), within the 2 mm noise's reach.
    assert!(
        tuned["worst_clearance_m"].as_f64().unwrap() > 0.49,
        "{tuned}"
    );
    let v = json(&[&base[..], &["--tune"]].concat());
    let g = &v["tuning"]["gains"];
    assert!(g["eta3"].as_f64().unwrap() < 0.5, "{g}");
    assert_eq!(v["timeouts"], 0, "{v}");
}

/// A plant the identification cannot describe as a lag with dead time (the ARDrone kit's
/// higher-order loops) gets no gains: `sim --tune` refuses, naming the fit.
#[test]
fn sim_tune_refuses_a_plant_it_cannot_identify() {
    let out = fieldpilot(&[
        "sim",
        "--plant",
        "ardrone",
        "--controller",
        "epfc-safe",
        "--tune",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("fits") && err.contains("at least 70 %"),
        "{err}"
    );
}
