//! Whole flights of the real daemon on its mock lab, driven only through the HTTP API and
//! watched on its SSE stream: the paper's five Table I experiments, the failsafes (faults
//! injected through `POST /mock/faults`) and two vehicles crossing.
//!
//! Each test prints what it measured (`cargo test --test flights -- --nocapture`).

mod common;

use common::{dist, take_off, Daemon, Sample};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// The demo config with the wand and the obstacle changed.
fn lab(wand_speed: f64, wand_path: &str, obstacle: [f64; 4], extra: &str) -> String {
    let base = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/default.toml"),
    )
    .unwrap();
    let mut out = String::new();
    for line in base.lines() {
        let l = if line.starts_with("wand_speed =") {
            format!("wand_speed = {wand_speed}")
        } else if line.starts_with("wand_path =") {
            format!("wand_path = \"{wand_path}\"")
        } else if line.starts_with("obstacle =") {
            let [n, e, d, r] = obstacle;
            format!("obstacle = [[{n}, {e}, {d}], {r}]")
        } else {
            line.to_string()
        };
        out.push_str(&l);
        out.push('\n');
    }
    out.push_str(extra);
    out
}

/// Out of the way of every experiment that does not want it.
const FAR: [f64; 4] = [-3.2, 3.2, -1.0, 0.1];
/// The still wand's position.
const WAND: [f64; 3] = [1.5, -1.0, -1.0];
/// The demo's safety distance (`r_safe`) and vehicle radius.
const R_SAFE: f64 = 0.4;

fn post(d: &Daemon, path: &str, body: &str) {
    let (code, e) = d.http("POST", path, Some(body));
    assert_eq!(code, 200, "POST {path} {body}: {e}");
}

fn track(d: &Daemon, body: &str) {
    post(d, "/vehicles/drone1/track", body);
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// Samples for `secs`, each handed to `f`.
fn watch(ev: &mut common::Events, secs: f64, mut f: impl FnMut(&Sample)) {
    let end = Instant::now() + Duration::from_secs_f64(secs);
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        match ev.next(left) {
            Some(s) => f(&s),
            None => break,
        }
    }
}

/// Table I (1): a static target, a 1 m standoff reached and held, never closer than 0.75 m.
#[test]
fn table1_1_static_target_standoff() {
    let d = Daemon::with_config("t1-1.toml", &lab(0.0, "rectangle", FAR, ""));
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    track(
        &d,
        r#"{"target": {"body": "wand"}, "standoff_m": 1.0, "face_target": true}"#,
    );
    let t0 = Instant::now();
    let mut closest = f64::INFINITY;
    let reached = ev.until(
        "the standoff",
        30.0,
        |s| {
            if let Some(p) = s.pos("drone1") {
                closest = closest.min(dist(p, WAND));
            }
        },
        |s| {
            s.pos("drone1")
                .is_some_and(|p| (dist(p, WAND) - 1.0).abs() < 0.1)
        },
    );
    let reach_s = (reached.t - t0).as_secs_f64();
    let mut errs = Vec::new();
    watch(&mut ev, 5.0, |s| {
        if let Some(p) = s.pos("drone1") {
            closest = closest.min(dist(p, WAND));
            errs.push((dist(p, WAND) - 1.0).abs());
            assert_eq!(s.mode("drone1"), "tracking");
        }
    });
    let worst = percentile(&mut errs, 1.0);
    println!("table1-1: standoff reached in {reach_s:.1} s; held 5 s with |error| <= {worst:.3} m; closest {closest:.3} m");
    assert!(worst < 0.1, "held within 0.1 m: {worst}");
    assert!(closest >= 0.75, "never closer than 0.75 m: {closest}");
}

/// Table I (2): a static target with an obstacle between: reached, never closer than the
/// safety distance to the obstacle.
#[test]
fn table1_2_static_target_obstacle_between() {
    let d = Daemon::with_config("t1-2.toml", &lab(0.0, "rectangle", FAR, ""));
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    // Go to the far side of the lab, then put a virtual obstacle halfway to the wand.
    let start = [-1.5, 1.0, -1.0];
    track(&d, r#"{"target": {"point": [-1.5, 1.0, -1.0]}}"#);
    ev.until(
        "the start point",
        30.0,
        |_| {},
        |s| s.pos("drone1").is_some_and(|p| dist(p, start) < 0.1),
    );
    let mid = [0.0, 0.0, -1.0];
    let radius = 0.15;
    let (code, o) = d.http(
        "POST",
        "/obstacles",
        Some(r#"{"position_ned": [0.0, 0.0, -1.0], "radius_m": 0.15}"#),
    );
    assert_eq!(code, 201, "{o}");
    track(
        &d,
        r#"{"target": {"body": "wand"}, "standoff_m": 1.0, "face_target": true}"#,
    );
    let t0 = Instant::now();
    let mut clearance = f64::INFINITY;
    let reached = ev.until(
        "the standoff past the obstacle",
        40.0,
        |s| {
            if let Some(p) = s.pos("drone1") {
                clearance = clearance.min(dist(p, mid) - radius);
            }
        },
        |s| {
            s.pos("drone1")
                .is_some_and(|p| (dist(p, WAND) - 1.0).abs() < 0.1)
        },
    );
    println!(
        "table1-2: reached in {:.1} s; closest to the obstacle's surface {clearance:.3} m (safety distance {R_SAFE} m)",
        (reached.t - t0).as_secs_f64()
    );
    assert!(clearance >= R_SAFE - 0.02, "clearance {clearance}");
}

/// Table I (3): a target moving on a rectangle, tracked at a 1 m standoff.
#[test]
fn table1_3_target_on_a_rectangle() {
    let d = Daemon::with_config("t1-3.toml", &lab(0.3, "rectangle", FAR, ""));
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    track(
        &d,
        r#"{"target": {"body": "wand"}, "standoff_m": 1.0, "face_target": true}"#,
    );
    // Settle, then a whole lap of the 10 m rectangle at 0.3 m/s would be 33 s: measure 25 s.
    watch(&mut ev, 8.0, |_| {});
    let (mut errs, mut closest) = (Vec::new(), f64::INFINITY);
    watch(&mut ev, 25.0, |s| {
        if let (Some(p), Some(w)) = (s.pos("drone1"), s.body("wand")) {
            errs.push((dist(p, w) - 1.0).abs());
            closest = closest.min(dist(p, w));
        }
    });
    let n = errs.len();
    let rms = (errs.iter().map(|e| e * e).sum::<f64>() / n as f64).sqrt();
    let p95 = percentile(&mut errs, 0.95);
    let worst = percentile(&mut errs, 1.0);
    println!("table1-3: {n} samples over 25 s: standoff error RMS {rms:.3} m, p95 {p95:.3} m, max {worst:.3} m; closest {closest:.3} m");
    assert!(n > 300, "samples at ~20 Hz: {n}");
    assert!(p95 < 0.15 && worst < 0.3, "p95 {p95}, max {worst}");
    assert!(closest > 0.7);
}

/// Table I (4): the lab's four waypoints, the first leg straight through an obstacle: all
/// reached in order, never closer than the safety distance.
#[test]
fn table1_4_waypoints_with_an_obstacle() {
    let obstacle = [-1.5, 1.5, -1.0, 0.15];
    let d = Daemon::with_config("t1-4.toml", &lab(0.0, "rectangle", obstacle, ""));
    let (_, labv) = d.http("GET", "/lab", None);
    let points: Vec<[f64; 3]> = labv["waypoints"]["points"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| common::vec3(p).unwrap())
        .collect();
    assert_eq!(points.len(), 4);
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    let body = format!(
        r#"{{"target": {{"waypoints": {}, "dwell_s": 0.5, "loop": false}}}}"#,
        serde_json::to_string(&points).unwrap()
    );
    track(&d, &body);
    let o = [obstacle[0], obstacle[1], obstacle[2]];
    let mut clearance = f64::INFINITY;
    let t0 = Instant::now();
    let mut times = Vec::new();
    for (i, wp) in points.iter().enumerate() {
        let s = ev.until(
            &format!("waypoint {}", i + 1),
            40.0,
            |s| {
                if let Some(p) = s.pos("drone1") {
                    clearance = clearance.min(dist(p, o) - obstacle[3]);
                }
            },
            |s| s.pos("drone1").is_some_and(|p| dist(p, *wp) < 0.15),
        );
        times.push((s.t - t0).as_secs_f64());
    }
    println!("table1-4: waypoints reached at {times:.1?} s; closest to the obstacle's surface {clearance:.3} m (safety distance {R_SAFE} m)");
    assert!(clearance >= R_SAFE - 0.02, "clearance {clearance}");
    // The recording replays it: the waypoint tracker started again by the replayed track
    // request plans every step's goal (each waypoint, in turn, after its dwell) as flown.
    drop(ev);
    let mut d = d;
    let (out, r) = d.stop_and_replay();
    assert!(
        out.status.success(),
        "{r}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m = &r["vehicles"][0]["machine"];
    println!("table1-4 replay machine: {m}");
    let k = |key: &str| m[key].as_u64().unwrap();
    assert!(
        k("goals") > 500 && k("goals_identical") == k("goals"),
        "{m}"
    );
    assert_eq!(
        r["vehicles"][0]["identical"], r["vehicles"][0]["flown"],
        "{r}"
    );
    // Four waypoints, one goal after another: at least four distinct goals were planned.
    let rec = fieldpilot::record::read::read_file(&d.recordings()[0]).unwrap();
    let mut goals: Vec<String> = rec
        .messages
        .iter()
        .filter(|m| m.topic == "/vehicles/drone1/step")
        .filter_map(|m| {
            let v: serde_json::Value = serde_json::from_slice(&m.data).ok()?;
            (v["mode"] == "tracking").then(|| v["goal_ned"].to_string())
        })
        .collect();
    goals.dedup();
    assert!(goals.len() >= 4, "{goals:?}");
}

/// Table I (5): a target on an irregular path, tracked while facing it.
#[test]
fn table1_5_irregular_target_facing_it() {
    let d = Daemon::with_config("t1-5.toml", &lab(0.3, "irregular", FAR, ""));
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    track(
        &d,
        r#"{"target": {"body": "wand"}, "standoff_m": 1.0, "face_target": true}"#,
    );
    watch(&mut ev, 8.0, |_| {});
    let (mut yaw_errs, mut errs) = (Vec::new(), Vec::new());
    watch(&mut ev, 25.0, |s| {
        let v = s.vehicle("drone1");
        if let (Some(p), Some(w), Some(yaw)) =
            (s.pos("drone1"), s.body("wand"), v["yaw_rad"].as_f64())
        {
            let bearing = (w[1] - p[1]).atan2(w[0] - p[0]);
            let e = (yaw - bearing + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            yaw_errs.push(e.abs().to_degrees());
            errs.push((dist(p, w) - 1.0).abs());
        }
    });
    let n = yaw_errs.len();
    let yaw_p95 = percentile(&mut yaw_errs, 0.95);
    let yaw_max = percentile(&mut yaw_errs, 1.0);
    let p95 = percentile(&mut errs, 0.95);
    println!("table1-5: {n} samples over 25 s: yaw error p95 {yaw_p95:.1} deg, max {yaw_max:.1} deg; standoff error p95 {p95:.3} m");
    assert!(n > 300);
    assert!(
        yaw_p95 < 10.0 && yaw_max < 20.0,
        "yaw p95 {yaw_p95}, max {yaw_max}"
    );
    assert!(p95 < 0.2, "standoff p95 {p95}");
}

/// The demo config whose mock vehicle keeps its own position through a link outage.
fn lab_simulated_position() -> String {
    lab(0.0, "rectangle", FAR, "").replace(
        "position_source = \"external\"",
        "position_source = \"simulated\"",
    )
}

/// Failsafes through the API: target lost → hover; mocap lost → hold, then land; link outage →
/// reported, hover on reconnect; wrong-state commands → 409 and nothing changes.
#[test]
fn failsafes_through_the_api() {
    let cfg = lab_simulated_position();
    assert!(cfg.contains("position_source = \"simulated\""));
    let d = Daemon::with_config("failsafes.toml", &cfg);
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    let fault = |kind: &str, target: &str, secs: f64| {
        post(
            &d,
            "/mock/faults",
            &format!(r#"{{"fault": "{kind}", "target": "{target}", "duration_s": {secs}}}"#),
        )
    };
    // Target lost → hovering, with the reason.
    track(&d, r#"{"target": {"body": "wand"}, "standoff_m": 1.0}"#);
    ev.mode("drone1", "tracking", 5.0);
    fault("mocap_dropout", "wand", 2.0);
    let s = ev.mode("drone1", "hovering", 3.0);
    assert_eq!(s.vehicle("drone1")["failsafe"], "target_lost");
    // While the wand is hidden, tracking it is the vehicle's state (409), not a server error;
    // an empty or unknown body is the client's mistake (422), naming the bodies the mocap knows.
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/track",
        Some(r#"{"target": {"body": "wand"}}"#),
    );
    assert_eq!(
        (code, e["error"].as_str()),
        (409, Some("target_not_tracked")),
        "{e}"
    );
    for name in ["", "wnad"] {
        let (code, e) = d.http(
            "POST",
            "/vehicles/drone1/track",
            Some(&format!(r#"{{"target": {{"body": "{name}"}}}}"#)),
        );
        assert_eq!(
            (code, e["error"].as_str()),
            (422, Some("unknown_target")),
            "{e}"
        );
        let msg = e["message"].as_str().unwrap_or("");
        assert!(
            msg.contains("\"wand\"") && msg.contains("\"drone1\""),
            "{msg}"
        );
    }
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/takeoff",
        Some(r#"{"altitude_m": 1.0}"#),
    );
    assert_eq!(code, 409, "{e}");
    assert_eq!(e["error"], "wrong_state");

    // Link outage (5 s): disconnected within 3 s of silence. When it is back the vehicle has
    // flown its own failsafe (PX4 leaves offboard 1 s after the last setpoint): `failsafe`
    // `link_lost`, its own mode reported, nothing streamed, until the operator's hover.
    let t0 = Instant::now();
    fault("link_outage", "drone1", 5.0);
    let lost = ev.mode("drone1", "disconnected", 6.0);
    let detected = (lost.t - t0).as_secs_f64();
    assert_eq!(lost.vehicle("drone1")["link"]["connected"], false);
    let back = ev.until(
        "the link back, drone1 in failsafe",
        10.0,
        |_| {},
        |s| s.vehicle("drone1")["link"]["connected"] == true && s.mode("drone1") != "disconnected",
    );
    let recovered = (back.t - t0).as_secs_f64();
    assert_eq!(back.mode("drone1"), "failsafe");
    assert_eq!(back.vehicle("drone1")["failsafe"], "link_lost");
    let sent = back.vehicle("drone1")["link"]["setpoints_sent"].clone();
    let waited = ev.until(
        "2 s of waiting",
        3.0,
        |_| {},
        |s| (s.t - back.t).as_secs_f64() >= 2.0,
    );
    assert_eq!(
        waited.mode("drone1"),
        "failsafe",
        "it waits for the operator"
    );
    assert_eq!(
        waited.vehicle("drone1")["link"]["setpoints_sent"],
        sent,
        "nothing streamed meanwhile"
    );
    let own = waited.vehicle("drone1")["vehicle_mode"].clone();
    assert_ne!(
        own, "OFFBOARD",
        "the vehicle's own failsafe mode, as it reports it"
    );
    let p = waited.pos("drone1").unwrap();
    assert!(-p[2] > 0.5, "still in the air: {p:?}");
    post(&d, "/vehicles/drone1/hover", "{}");
    let hovering = ev.mode("drone1", "hovering", 5.0);
    println!(
        "failsafes: link outage detected after {detected:.1} s, back at {recovered:.1} s in failsafe (the vehicle in {own}), hovering {:.1} s after the operator's hover",
        (hovering.t - waited.t).as_secs_f64()
    );
    assert!(detected <= 4.5, "{detected}");

    // The vehicle's mocap lost → failsafe (hold) within a few ticks, landing after 2 s, landed.
    let t1 = Instant::now();
    fault("mocap_dropout", "drone1", 30.0);
    let fs = ev.mode("drone1", "failsafe", 2.0);
    assert_eq!(fs.vehicle("drone1")["failsafe"], "mocap_lost");
    let landing = ev.mode("drone1", "landing", 4.0);
    let (code, _) = d.http(
        "POST",
        "/vehicles/drone1/track",
        Some(r#"{"target": {"body": "wand"}}"#),
    );
    assert_eq!(code, 409, "no tracking while landing");
    let landed = ev.mode("drone1", "landed", 40.0);
    println!(
        "failsafes: mocap lost → failsafe after {:.2} s, landing after {:.2} s, landed after {:.1} s",
        (fs.t - t1).as_secs_f64(),
        (landing.t - t1).as_secs_f64(),
        (landed.t - t1).as_secs_f64()
    );
    assert_eq!(landed.vehicle("drone1")["armed"], false);
    // The events told the operator.
    let names: Vec<&str> = ev.other.iter().map(|(n, _)| n.as_str()).collect();
    for n in ["failsafe", "mode", "rejected"] {
        assert!(names.contains(&n), "an SSE {n} event: {names:?}");
    }
    // Bad fault requests.
    for (body, want) in [
        (
            r#"{"fault": "mocap_dropout", "target": "nobody", "duration_s": 1}"#,
            404,
        ),
        (
            r#"{"fault": "link_outage", "target": "wand", "duration_s": 1}"#,
            404,
        ),
        (
            r#"{"fault": "mocap_dropout", "target": "wand", "duration_s": 1000}"#,
            422,
        ),
        (
            r#"{"fault": "meteor", "target": "wand", "duration_s": 1}"#,
            422,
        ),
    ] {
        let (code, e) = d.http("POST", "/mock/faults", Some(body));
        assert_eq!(code, want, "{body}: {e}");
    }
}

/// A link outage long enough for a vehicle on forwarded mocap to lose its position and land
/// itself (as a real one does over a dead Wi-Fi): on reconnect it is `landed`, not hovering.
#[test]
fn a_vehicle_that_landed_itself_during_an_outage_is_landed_on_reconnect() {
    let d = Daemon::with_config("outage-lands.toml", &lab(0.0, "rectangle", FAR, ""));
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    post(
        &d,
        "/mock/faults",
        r#"{"fault": "link_outage", "target": "drone1", "duration_s": 8}"#,
    );
    ev.mode("drone1", "disconnected", 6.0);
    // On the ground first, disarmed a moment later (PX4 disarms once it has detected the
    // landing): the first `landed` sample may still say armed.
    let s = ev.until(
        "landed and disarmed after the outage",
        15.0,
        |_| {},
        |x| x.mode("drone1") == "landed" && x.vehicle("drone1")["armed"] == false,
    );
    let p = s.pos("drone1").unwrap();
    assert!(-p[2] < 0.1, "on the floor: {p:?}");
    assert_eq!(s.vehicle("drone1")["armed"], false);
    assert_eq!(s.vehicle("drone1")["link"]["connected"], true);
}

/// Two vehicles swapping places head-on (crossing targets): never closer than the safety
/// distance, and both arrive.
#[test]
fn two_vehicles_crossing_keep_their_distance() {
    let d = Daemon::with_config(
        "two.toml",
        &lab(0.0, "rectangle", FAR, "\n[[vehicles]]\nname = \"drone2\"\n"),
    );
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    take_off(&d, &mut ev, "drone2", 1.0);
    // drone1 starts at (0, 0), drone2 at (0, 1): each flies to 1.5 m beyond the other's start.
    let (a, b) = ([0.0, 2.5, -1.0], [0.0, -1.5, -1.0]);
    post(
        &d,
        "/vehicles/drone1/track",
        r#"{"target": {"point": [0.0, 2.5, -1.0]}}"#,
    );
    post(
        &d,
        "/vehicles/drone2/track",
        r#"{"target": {"point": [0.0, -1.5, -1.0]}}"#,
    );
    let mut closest = f64::INFINITY;
    let t0 = Instant::now();
    let s = ev.until(
        "both across",
        60.0,
        |s| {
            if let (Some(p), Some(q)) = (s.pos("drone1"), s.pos("drone2")) {
                closest = closest.min(dist(p, q));
            }
        },
        |s| {
            s.pos("drone1").is_some_and(|p| dist(p, a) < 0.15)
                && s.pos("drone2").is_some_and(|q| dist(q, b) < 0.15)
        },
    );
    // Centre distance: each keeps r_safe from the other's 0.2 m radius.
    let floor = R_SAFE + 0.2;
    println!(
        "two vehicles: swapped in {:.1} s; closest centre distance {closest:.3} m (r_safe + radius = {floor} m)",
        (s.t - t0).as_secs_f64()
    );
    assert!(closest >= floor - 0.03, "closest {closest}");
}

/// The vehicle's own mode is the truth: the pilot's RC switch takes the vehicle out of offboard
/// mid-track → the API says `failsafe` / `vehicle_mode` with the vehicle's mode name, and no
/// setpoint is sent any more, until the operator asks for a hover. A take-off the vehicle refuses
/// is answered with its reason and leaves it disarmed and `landed`.
#[test]
fn the_vehicles_own_mode_is_the_truth_and_a_refused_takeoff_disarms() {
    let d = Daemon::with_config("vehicle-mode.toml", &lab_simulated_position());
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    let fault = |kind: &str, secs: f64| {
        post(
            &d,
            "/mock/faults",
            &format!(r#"{{"fault": "{kind}", "target": "drone1", "duration_s": {secs}}}"#),
        )
    };
    track(&d, r#"{"target": {"body": "wand"}, "standoff_m": 1.0}"#);
    // The vehicle's heartbeat (1 Hz) shows OFFBOARD a moment after the switch.
    ev.until(
        "tracking, the vehicle in OFFBOARD",
        5.0,
        |_| {},
        |s| s.mode("drone1") == "tracking" && s.vehicle("drone1")["vehicle_mode"] == "OFFBOARD",
    );
    let t0 = Instant::now();
    fault("rc_mode_switch", 1.0);
    let fs = ev.mode("drone1", "failsafe", 3.0);
    let seen = (fs.t - t0).as_secs_f64();
    println!("vehicle mode: RC switch reported as failsafe after {seen:.2} s");
    let v = fs.vehicle("drone1").clone();
    assert_eq!(v["failsafe"], "vehicle_mode", "{v}");
    assert_eq!(v["vehicle_mode"], "AUTO.LOITER", "{v}");
    // One heartbeat period (1 s, as PX4's) plus a tick.
    assert!(seen <= 1.5, "{seen}");
    // Nothing is commanded: the setpoint count stands still.
    let sent = |s: &Sample| {
        s.vehicle("drone1")["link"]["setpoints_sent"]
            .as_u64()
            .unwrap()
    };
    let a = sent(&ev.until(
        "a second in failsafe",
        3.0,
        |_| {},
        |s| (s.t - fs.t).as_secs_f64() > 0.3,
    ));
    let b = sent(&ev.until(
        "another second",
        3.0,
        |_| {},
        |s| (s.t - fs.t).as_secs_f64() > 1.3,
    ));
    assert_eq!(a, b, "no setpoints while the pilot has the vehicle");
    let s = ev.mode("drone1", "failsafe", 1.0);
    assert!(
        -s.pos("drone1").unwrap()[2] > 0.5,
        "still in the air, holding"
    );
    // The operator takes it back.
    let (code, e) = d.http("POST", "/vehicles/drone1/hover", None);
    assert_eq!(code, 200, "{e}");
    let s = ev.until(
        "hovering in offboard again",
        5.0,
        |_| {},
        |s| s.mode("drone1") == "hovering" && s.vehicle("drone1")["vehicle_mode"] == "OFFBOARD",
    );
    assert!(s.vehicle("drone1")["failsafe"].is_null());
    let (code, e) = d.http("POST", "/vehicles/drone1/land", None);
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "landed", 30.0);

    // A refused take-off: its reason, disarmed, landed.
    fault("refuse_takeoff", 30.0);
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/takeoff",
        Some(r#"{"altitude_m": 1.0}"#),
    );
    assert_eq!(code, 409, "{e}");
    let msg = e["message"].as_str().unwrap_or("");
    assert!(
        msg.contains("refused the take-off") && msg.contains("pre-flight check failed"),
        "{msg}"
    );
    let s = ev.until(
        "disarmed and landed again",
        10.0,
        |_| {},
        |s| s.mode("drone1") == "landed" && s.vehicle("drone1")["armed"] == false,
    );
    assert!(-s.pos("drone1").unwrap()[2] < 0.2, "never left the ground");
}

/// The daemon's own control loop hangs (the `loop_stall` drill: its thread blocks for 5 s, as
/// on a bug or a stuck call) while the vehicle flies towards a point: the link's watchdog holds
/// the vehicle at zero velocity half a second after the last step, instead of streaming its
/// last velocity on, and commands it to land after 2 s; `/metrics` shows the stall while it
/// lasts; when the loop is back it finds the vehicle landing by itself and lets it land.
fn stalled_loop(flavour: &str, land_mode: &str) {
    let cfg =
        lab_simulated_position().replace("flavour = \"px4\"", &format!("flavour = \"{flavour}\""));
    assert!(cfg.contains(&format!("flavour = \"{flavour}\"")));
    let d = Daemon::with_config(&format!("loop-stall-{flavour}.toml"), &cfg);
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    let start = ev.mode("drone1", "hovering", 1.0).pos("drone1").unwrap();
    // 3 m away: it is still on its way when the loop stalls.
    let far = [start[0] + 3.0, start[1], -1.0];
    track(
        &d,
        &format!(
            r#"{{"target": {{"point": [{}, {}, {}]}}}}"#,
            far[0], far[1], far[2]
        ),
    );
    let speed = |s: &Sample| {
        let v = &s.vehicle("drone1")["velocity_ned"];
        (0..2)
            .map(|i| v[i].as_f64().unwrap_or(0.0).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let moving = ev.until("on its way at 0.6 m/s", 10.0, |_| {}, |s| speed(s) > 0.6);
    let (p0, v0) = (moving.pos("drone1").unwrap(), speed(&moving));
    post(
        &d,
        "/mock/faults",
        r#"{"fault": "loop_stall", "target": "loop", "duration_s": 5}"#,
    );
    let t0 = Instant::now();
    // While it lasts, the API (on its own threads) says so.
    std::thread::sleep(Duration::from_millis(1500));
    let (_, m) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    let age: f64 = m
        .lines()
        .find_map(|l| l.strip_prefix("fieldpilot_loop_step_age_seconds "))
        .and_then(|v| v.trim().parse().ok())
        .expect("fieldpilot_loop_step_age_seconds in /metrics");
    assert!(
        age >= 1.0,
        "the loop's last step {age} s ago, 1.5 s into the stall"
    );
    // The loop is back after 5 s: the vehicle was told to land by its link, and is landing
    // where it was held. Its held position is the one that stays put for 0.3 s in that mode:
    // the loop's first steps after the stall read the frames queued in the socket during it,
    // which show the vehicle still braking (received now, so `mocap.age_s` cannot tell them).
    let still = std::cell::Cell::new(None::<(Instant, [f64; 3])>);
    let back = ev.until(
        &format!("the vehicle in {land_mode}, from its own heartbeat, standing still"),
        15.0,
        |_| {},
        |s| {
            if s.vehicle("drone1")["vehicle_mode"] != land_mode {
                return false;
            }
            let Some(p) = s.pos("drone1") else {
                return false;
            };
            match still.get() {
                Some((t, q)) if ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() < 0.03 => {
                    s.t.duration_since(t) >= Duration::from_millis(300)
                }
                _ => {
                    still.set(Some((s.t, p)));
                    false
                }
            }
        },
    );
    let p1 = back.pos("drone1").unwrap();
    let moved = ((p1[0] - p0[0]).powi(2) + (p1[1] - p0[1]).powi(2)).sqrt();
    println!(
        "loop stall ({flavour}): at {v0:.2} m/s, held within {moved:.2} m, landing seen {:.1} s after the stall began",
        (back.t - t0).as_secs_f64()
    );
    // On its last velocity it would have flown on for 5 s, past its point into the geofence
    // (≥ 2.5 m from here; measured without the watchdog: to 3.5 m, then `geofence`); held, it
    // stops within half a second's flight and its braking (1.3–1.4 m at 0.7 m/s and rising).
    assert!(moved < 2.0, "moved {moved} m at {v0} m/s");
    let landed = ev.until(
        "landed and disarmed",
        40.0,
        |_| {},
        |s| s.vehicle("drone1")["armed"] == false && -s.pos("drone1").unwrap()[2] < 0.2,
    );
    let p2 = landed.pos("drone1").unwrap();
    assert!(
        ((p2[0] - p1[0]).powi(2) + (p2[1] - p1[1]).powi(2)).sqrt() < 0.3,
        "landed where it was held: {p2:?} (held at {p1:?})"
    );
    assert_ne!(landed.mode("drone1"), "tracking");
    // The session's recording: every step's command again, and every setpoint and pose frame
    // (ODOMETRY to ArduPilot, VISION_POSITION_ESTIMATE to PX4) encoded again, byte for byte;
    // the zero setpoints the link held the vehicle with while the loop stalled are its own.
    let mut d = d;
    let (out, r) = d.stop_and_replay();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let f = &r["vehicles"][0]["frames"];
    println!("loop stall ({flavour}) replay frames: {f}");
    let n = |k: &str| f[k].as_u64().unwrap();
    assert_eq!(n("setpoints_identical"), n("setpoints_compared"), "{f}");
    assert!(
        n("setpoints_compared") > 30 && n("setpoints_held") > 10,
        "{f}"
    );
    assert!(
        n("poses") > 100 && n("poses_identical") == n("poses"),
        "{f}"
    );
    // The state machine again, through the stall's hold and landing: every mode and action,
    // and the take-off and track requests' verdicts, as recorded.
    let m = &r["vehicles"][0]["machine"];
    println!("loop stall ({flavour}) replay machine: {m}");
    let k = |key: &str| m[key].as_u64().unwrap();
    assert_eq!(m["replayed"], true, "{m}");
    assert_eq!(k("modes_identical"), k("steps"), "{m}");
    assert_eq!(k("actions_identical"), k("actions"), "{m}");
    assert_eq!(k("requests_identical"), k("requests"), "{m}");
    assert!(k("requests") >= 2 && k("mode_changes") >= 4, "{m}");
    assert!(k("goals") > 30 && k("goals_identical") == k("goals"), "{m}");
    assert_eq!(r["first_difference"], serde_json::Value::Null, "{r}");
}

#[test]
fn a_stalled_control_loop_holds_a_px4_then_lands_it() {
    stalled_loop("px4", "AUTO.LAND");
}

#[test]
fn a_stalled_control_loop_holds_an_ardupilot_then_lands_it() {
    stalled_loop("ardupilot", "LAND");
}

/// A loop slower than the mocap decimates it: the demo's 120 Hz rig stepped at 20 Hz, every
/// sixth frame. A setpoint then reflects the five frames skipped since the previous step as well
/// as the one it steps on, and the daemon's own reaction figure
/// (`fieldpilot_mocap_to_setpoint_seconds`) is timed from the first of them, as a pose change
/// that arrives in a skipped frame waits (five frames, 42 ms): the figure the bench measures from
/// outside, not 0.1 ms.
#[test]
fn a_decimating_loop_times_its_reaction_from_the_first_frame_it_skipped() {
    let cfg = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/default.toml"),
    )
    .unwrap()
    .replacen("rate_hz = 250.0", "rate_hz = 20.0", 1);
    assert!(
        cfg.contains("rate_hz = 20.0"),
        "the demo config's rate line"
    );
    let d = Daemon::with_config("decimating.toml", &cfg);
    let mut ev = d.events();
    take_off(&d, &mut ev, "drone1", 1.0);
    let p50 = || {
        let (code, text) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
        assert_eq!(code, 200);
        let key = "fieldpilot_mocap_to_setpoint_seconds{vehicle=\"drone1\",quantile=\"0.5\"} ";
        let count = "fieldpilot_mocap_to_setpoint_seconds_count{vehicle=\"drone1\"} ";
        let find = |k: &str| {
            text.lines()
                .find_map(|l| l.strip_prefix(k))
                .and_then(|v| v.trim().parse::<f64>().ok())
        };
        (find(key), find(count))
    };
    // Two seconds of hovering: 40 setpoints.
    common::wait_until("40 timed setpoints", 30, Duration::from_millis(100), || {
        p50().1.is_some_and(|n| n >= 40.0)
    });
    let latency = p50().0.expect("drone1's mocap → setpoint p50");
    println!(
        "20 Hz loop on 120 Hz mocap: mocap → setpoint p50 {:.1} ms",
        latency * 1e3
    );
    assert!(
        (0.030..0.2).contains(&latency),
        "p50 {latency} s: five skipped frames are 42 ms"
    );
}

/// A daemon on `config` writing flight logs into a fresh directory `name` takes off, flies the
/// waypoints `offsets` (north, east from the take-off point, 1 m up; each reached within
/// `reach` m, no failsafe on the way), lands; the closed flight log and the seconds from the
/// track request to the last waypoint.
fn fly_logged(name: &str, config: &str, offsets: &[[f64; 2]], reach: f64) -> (PathBuf, f64) {
    let logs = common::fresh_dir(name);
    let path = common::temp_file(&format!("{name}.toml"), config);
    let d = Daemon::start(
        &[
            "--config",
            path.to_str().unwrap(),
            "--log-dir",
            logs.to_str().unwrap(),
        ],
        None,
    );
    let mut ev = d.events();
    let up = take_off(&d, &mut ev, "drone1", 1.0);
    let p = up.pos("drone1").unwrap();
    let points: Vec<[f64; 3]> = offsets
        .iter()
        .map(|o| [p[0] + o[0], p[1] + o[1], -1.0])
        .collect();
    let body = format!(
        r#"{{"target": {{"waypoints": {}, "dwell_s": 1.0, "loop": false}}}}"#,
        serde_json::to_string(&points).unwrap()
    );
    track(&d, &body);
    let t0 = Instant::now();
    for (i, wp) in points.iter().enumerate() {
        ev.until(
            &format!("{name}: waypoint {}", i + 1),
            40.0,
            |s| assert!(s.vehicle("drone1")["failsafe"].is_null(), "{s:?}"),
            |s| s.pos("drone1").is_some_and(|q| dist(q, *wp) < reach),
        );
    }
    let took = t0.elapsed().as_secs_f64();
    post(&d, "/vehicles/drone1/land", "{}");
    ev.mode("drone1", "landed", 30.0);
    let log = (0..50)
        .find_map(|_| {
            std::thread::sleep(Duration::from_millis(100));
            std::fs::read_dir(&logs)
                .ok()?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .find(|p| {
                    p.extension().is_some_and(|x| x == "csv")
                        && std::fs::read_to_string(p).is_ok_and(|t| t.contains(",landing,"))
                })
        })
        .expect("the flight log, closed");
    (log, took)
}

/// `fieldpilot ARGS…`, which must succeed: its standard output.
fn run_ok(args: &[&str]) -> String {
    let out = std::process::Command::new(common::BIN)
        .args(args)
        .output()
        .unwrap();
    assert!(out.status.success(), "{args:?}: {out:?}");
    String::from_utf8_lossy(&out.stdout).to_string()
}

/// `fieldpilot identify LOG --json`.
fn identify_json(log: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&run_ok(&["identify", log.to_str().unwrap(), "--json"])).unwrap()
}

/// The three waypoints the identification flights fly: 1.5 m north, 1 m east, back.
const LEGS: [[f64; 2]; 3] = [[1.5, 0.0], [1.5, 1.0], [0.0, 0.0]];

/// The waypoint flight's own log identifies the mock's velocity loop: `fieldpilot identify LOG`
/// fits the horizontal response (the mock PX4 flies its quadrotor plant, whose cascaded loops
/// are close to a lag with dead time), says why the vertical one (a level flight: no vertical
/// setpoints to speak of) is not identified, and draws the measured against the modelled.
#[test]
fn identify_and_tune_from_the_mock_vehicles_flight_log() {
    let (log, _) = fly_logged("identify-logs", &lab(0.0, "rectangle", FAR, ""), &LEGS, 0.1);
    let v = identify_json(&log);
    println!("identify: {v}");
    let h = &v["groups"][0];
    assert_eq!(h["group"], "horizontal");
    let m = &h["model"];
    let (tau, dead, gain, fit) = (
        m["tau_s"].as_f64().unwrap(),
        m["dead_time_s"].as_f64().unwrap(),
        m["gain"].as_f64().unwrap(),
        m["fit_pct"].as_f64().unwrap(),
    );
    assert!(fit >= 80.0, "{h}");
    assert!((0.05..1.5).contains(&tau), "{h}");
    assert!((0.0..0.3).contains(&dead), "{h}");
    assert!((0.8..1.2).contains(&gain), "{h}");
    let svg = std::fs::read_to_string(h["plot"].as_str().unwrap()).unwrap();
    assert!(svg.contains("<svg") && svg.contains("model"), "the plot");
    let vz = &v["groups"][1];
    assert_eq!(vz["group"], "vertical");
    assert!(vz["model"].is_null(), "{vz}");
    assert!(
        vz["refused"].as_str().unwrap().contains("barely change"),
        "{vz}"
    );
    // The text form says the same.
    let text = run_ok(&["identify", log.to_str().unwrap()]);
    assert!(text.contains("horizontal") && text.contains("τ "), "{text}");
    assert!(text.contains("vertical   not identified"), "{text}");
    // `fieldpilot tune LOG`: the gains for that model, as the vehicle's tables whole (the
    // flown values kept, the tuned ones marked); with them the configuration still checks.
    let snippet = run_ok(&["tune", log.to_str().unwrap()]);
    println!("tune:\n{snippet}");
    for k in ["lambda1", "eta3", "damping_ratio", "lag_s", "plant_gain"] {
        assert!(
            snippet
                .lines()
                .any(|l| l.starts_with(k) && l.ends_with("# tuned")),
            "{k}: {snippet}"
        );
    }
    assert!(
        snippet
            .lines()
            .any(|l| l.starts_with("eta1 = ") && !l.ends_with("# tuned")),
        "the flown eta1 kept: {snippet}"
    );
    let tuned = common::temp_file(
        "tuned.toml",
        &format!("{}{snippet}", lab(0.0, "rectangle", FAR, "")),
    );
    run_ok(&["config", "check", tuned.to_str().unwrap()]);
}

/// The mock flying one of the simulator's plants (`mock --plant-config`: a lag of 0.3 s with
/// 40 ms of dead time and a gain of 0.8) through the daemon and the real link: its flight log
/// identifies the lag and the gain within 10 % (the dead time adds the link's and the mocap's
/// latency to the plant's own), `tune` derives gains for it, and the daemon flies the same
/// waypoints with them, sooner than with the vehicle defaults (λ1 1.2 for a quadrotor's loops).
#[test]
fn a_lag_plant_on_the_mock_is_identified_tuned_and_flown_again() {
    let plant = common::temp_file(
        "mock-plant.toml",
        "[plant]\nkind = \"lag\"\n[plant.lag]\ntau_s = 0.3\ndelay_s = 0.04\ngain = 0.8\n",
    );
    let mock = common::MockLab::start(
        1,
        &[
            "--position-source",
            "external",
            "--plant-config",
            plant.to_str().unwrap(),
        ],
    );
    let base = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/docker-mock-lab.toml"),
    )
    .unwrap()
    .replace("172.28.0.11:1510", &mock.natnet)
    .replace("172.28.0.11:14540", &mock.links[0])
    .replace("0.0.0.0:0", "127.0.0.1:0");
    let (log, took) = fly_logged("lag-plant-default", &base, &LEGS, 0.15);
    let v = identify_json(&log);
    let m = &v["groups"][0]["model"];
    println!("the lag plant identified through the link: {m}");
    let (tau, dead, gain) = (
        m["tau_s"].as_f64().unwrap(),
        m["dead_time_s"].as_f64().unwrap(),
        m["gain"].as_f64().unwrap(),
    );
    assert!((tau - 0.3).abs() <= 0.03, "τ {m}");
    assert!((gain - 0.8).abs() <= 0.08, "K {m}");
    assert!((0.04..0.3).contains(&dead), "θ {m}");
    let snippet = run_ok(&["tune", log.to_str().unwrap()]);
    let (_, tuned_took) = fly_logged("lag-plant-tuned", &format!("{base}{snippet}"), &LEGS, 0.15);
    println!(
        "three waypoints: {took:.2} s with the default gains, {tuned_took:.2} s tuned\n{snippet}"
    );
    assert!(
        tuned_took < took,
        "the tuned gains flew the waypoints in {tuned_took} s, the default ones in {took} s"
    );
}

/// The in-process mock lab flies the plant of `[mock.plant]` (as `sim`'s `[plant]`): a lag of
/// 0.3 s and gain 0.8 is what `identify` finds in the demo's flight log; a bad parameter is
/// refused, naming its key.
#[test]
fn the_mock_lab_flies_the_plant_of_its_configuration() {
    let plant =
        "[mock.plant]\nkind = \"lag\"\n[mock.plant.lag]\ntau_s = 0.3\ndelay_s = 0.04\ngain = 0.8\n";
    let bad = common::temp_file(
        "bad-plant.toml",
        &lab(
            0.0,
            "rectangle",
            FAR,
            &plant.replace("tau_s = 0.3", "tau_s = -1.0"),
        ),
    );
    let check = std::process::Command::new(common::BIN)
        .args(["config", "check", bad.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!check.status.success());
    let err = String::from_utf8_lossy(&check.stderr);
    assert!(err.contains("mock.plant.lag.tau_s"), "{err}");
    let (log, _) = fly_logged(
        "mock-plant-logs",
        &lab(0.0, "rectangle", FAR, plant),
        &[[1.5, 0.0], [0.0, 0.0]],
        0.15,
    );
    let v = identify_json(&log);
    let m = &v["groups"][0]["model"];
    println!("the mock lab's lag plant identified: {m}");
    assert!((m["tau_s"].as_f64().unwrap() - 0.3).abs() <= 0.03, "{m}");
    assert!((m["gain"].as_f64().unwrap() - 0.8).abs() <= 0.08, "{m}");
}

/// `POST /vehicles/drone1/identify` from hovering: the manoeuvre stays inside its box (every
/// sample of the event stream), refuses a second start while it flies and a start when not
/// hovering, and fits the mock's lag plant (τ 0.3 s, gain 0.8) from what it flew; the vehicle
/// ends hovering at its hover point, and nothing was applied.
#[test]
fn the_identify_manoeuvre_flies_inside_its_box_and_fits_the_plant() {
    let plant =
        "[mock.plant]\nkind = \"lag\"\n[mock.plant.lag]\ntau_s = 0.3\ndelay_s = 0.04\ngain = 0.8\n";
    let d = Daemon::with_config("identify-flight.toml", &lab(0.0, "rectangle", FAR, plant));
    let mut ev = d.events();
    let (code, e) = d.http("POST", "/vehicles/drone1/identify", Some(""));
    assert_eq!(
        (code, e["error"].as_str()),
        (409, Some("wrong_state")),
        "{e}"
    );
    common::take_off(&d, &mut ev, "drone1", 1.0);
    let (code, e) = d.http("POST", "/vehicles/drone1/identify", Some(r#"{"box_m": 5}"#));
    assert_eq!((code, e["error"].as_str()), (422, Some("invalid")), "{e}");
    let (code, started) = d.http(
        "POST",
        "/vehicles/drone1/identify",
        Some(r#"{"box_m": 0.4}"#),
    );
    assert_eq!(code, 202, "{started}");
    assert_eq!(started["state"], "running");
    let hover = common::vec3(&started["hover_ned"]).unwrap();
    let (code, e) = d.http("POST", "/vehicles/drone1/identify", Some("{}"));
    assert_eq!(
        (code, e["error"].as_str()),
        (409, Some("identify_running")),
        "{e}"
    );
    let mut farthest: f64 = 0.0;
    let start = Instant::now();
    loop {
        watch(&mut ev, 1.0, |s| {
            if let Some(p) = s.pos("drone1") {
                for i in 0..3 {
                    farthest = farthest.max((p[i] - hover[i]).abs());
                }
            }
        });
        let (_, st) = d.http("GET", "/vehicles/drone1/identify", None);
        if st["state"] != "running" {
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "still running: {st}"
        );
    }
    let (_, r) = d.http("GET", "/vehicles/drone1/identify", None);
    println!("identify in flight: {r}");
    assert_eq!(r["state"], "done", "{r}");
    assert!(farthest <= 0.4 + 0.25, "left the box: {farthest} m");
    assert!(farthest >= 0.3, "barely moved: {farthest} m");
    let m = &r["horizontal"]["identified"]["model"];
    assert!((m["tau_s"].as_f64().unwrap() - 0.3).abs() <= 0.045, "{m}");
    assert!((m["gain"].as_f64().unwrap() - 0.8).abs() <= 0.08, "{m}");
    assert!(
        r["horizontal"]["gains"]["lambda1"].as_f64().unwrap() > 0.0,
        "{r}"
    );
    let mz = &r["vertical"]["identified"]["model"];
    assert!((mz["tau_s"].as_f64().unwrap() - 0.3).abs() <= 0.045, "{mz}");
    let s = ev.until(
        "drone1 hovering at its hover point",
        20.0,
        |_| {},
        |s| {
            s.mode("drone1") == "hovering"
                && s.pos("drone1")
                    .is_some_and(|p| common::dist(p, hover) < 0.1)
        },
    );
    assert_eq!(s.mode("drone1"), "hovering");
    identified_gains_are_applied_on_request_only(&d, &mut ev, &r, hover);
}

/// The identification changed nothing; `POST …/gains {"source": "identify"}` applies what it
/// derived (the previous gains in the answer), `GET` says so, the vehicle flies a leg on them;
/// a change is refused mid-manoeuvre and out of range.
fn identified_gains_are_applied_on_request_only(
    d: &Daemon,
    ev: &mut common::Events,
    r: &serde_json::Value,
    hover: [f64; 3],
) {
    let (code, before) = d.http("GET", "/vehicles/drone1/gains", None);
    assert_eq!(code, 200, "{before}");
    assert_eq!(before["source"], "configuration", "{before}");
    let (code, e) = d.http("POST", "/vehicles/drone1/gains", Some("{}"));
    assert_eq!((code, e["error"].as_str()), (422, Some("invalid")), "{e}");
    let (code, a) = d.http(
        "POST",
        "/vehicles/drone1/gains",
        Some(r#"{"source": "identify"}"#),
    );
    assert_eq!(code, 200, "{a}");
    let derived = &r["horizontal"]["gains"];
    for k in ["lambda1", "damping_ratio", "lag_s", "plant_gain", "eta3"] {
        assert_eq!(a["gains"][k], derived[k], "{k}: {a} vs {derived}");
    }
    assert_eq!(a["previous"], before, "{a}");
    let (_, now) = d.http("GET", "/vehicles/drone1/gains", None);
    assert_eq!(
        (now["source"].as_str(), &now["gains"]),
        (Some("identify"), &a["gains"])
    );
    let to = [hover[0] + 0.5, hover[1], hover[2]];
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/track",
        Some(&format!(r#"{{"target": {{"point": {to:?}}}}}"#)),
    );
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "tracking", 5.0);
    let given = |lambda1: f64| {
        let body = format!(
            r#"{{"lambda1": {lambda1}, "damping_ratio": 1.0, "lag_s": 0.3, "plant_gain": 1.0}}"#
        );
        let (code, e) = d.http("POST", "/vehicles/drone1/gains", Some(&body));
        (code, e["error"].as_str().map(str::to_string), e)
    };
    let (code, error, e) = given(2.0);
    assert_eq!((code, error.as_deref()), (409, Some("wrong_state")), "{e}");
    ev.until(
        "drone1 at the point, on the identified gains",
        20.0,
        |_| {},
        |s| s.pos("drone1").is_some_and(|p| common::dist(p, to) < 0.05),
    );
    let (code, e) = d.http("POST", "/vehicles/drone1/hover", None);
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "hovering", 5.0);
    let (code, error, e) = given(50.0);
    assert_eq!((code, error.as_deref()), (422, Some("invalid")), "{e}");
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/gains",
        Some(r#"{"lambda1": 2.0, "damping_ratio": 1.0, "lag_s": 0.3, "plant_gain": 1.0, "eta3": 11}"#),
    );
    assert_eq!((code, e["error"].as_str()), (422, Some("invalid")), "{e}");
    let (_, still) = d.http("GET", "/vehicles/drone1/gains", None);
    assert_eq!(
        still["gains"], a["gains"],
        "a refused change changed nothing"
    );
    // Without eta3 the one in force stays, and the answer says which it is.
    let (code, _, e) = given(2.0);
    assert_eq!(code, 200, "{e}");
    assert_eq!(e["gains"]["eta3"], a["gains"]["eta3"], "{e}");
    assert_eq!(e["gains"]["lambda1"], 2.0, "{e}");
}
