//! A fleet stepped on two threads (`step_threads = 2`): 64 PX4-flavour mock vehicles of a
//! separate `fieldpilot mock` process (1 m apart, so every vehicle avoids its neighbours across
//! the split too), the real binary at 100 Hz. `/metrics` says the steps ran on two threads; every
//! vehicle takes off and hovers on its own setpoints (a vehicle left out of a step would lose
//! offboard: the mock holds after 1 s without setpoints, as PX4 does), and each got its
//! control steps' setpoints; the helper thread is the same one from step to step and, where
//! the OS grants `realtime_priority`, runs SCHED_FIFO like the loop thread.

mod common;

use common::Daemon;
use serde_json::Value;
use std::time::Duration;

fn vehicles(d: &Daemon) -> Vec<Value> {
    let (code, v) = d.http("GET", "/vehicles", None);
    assert_eq!(code, 200, "{v}");
    v.as_array().cloned().unwrap_or_default()
}

fn metric(d: &Daemon, name: &str) -> Option<f64> {
    let (_, text) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
}

/// Each vehicle's (name, setpoints sent, control steps).
fn counts(vs: &[Value]) -> Vec<(String, u64, u64)> {
    vs.iter()
        .map(|v| {
            let l = &v["link"];
            (
                v["name"].as_str().unwrap_or_default().to_string(),
                l["setpoints_sent"].as_u64().unwrap_or(0),
                l["control_steps"].as_u64().unwrap_or(0),
            )
        })
        .collect()
}

#[test]
fn a_fleet_stepped_on_two_threads_flies_every_vehicle() {
    let n = 64;
    let lab = common::MockLab::start(n, &["--position-source", "external"]);
    let mut cfg = format!(
        "rate_hz = 100.0\nstep_threads = 2\nrealtime_priority = 7\n[api]\nlisten = \"127.0.0.1:0\"\n[mocap.source]\nkind = \"natnet\"\nserver = \"{}\"\nbind = \"127.0.0.1:0\"\nup_axis = \"y\"\n",
        lab.natnet
    );
    for i in 1..=n {
        cfg.push_str(&format!(
            "[[mocap.world.bodies]]\nname = \"drone{i}\"\nrole = \"vehicle\"\n"
        ));
    }
    for (i, a) in lab.links.iter().enumerate() {
        cfg.push_str(&format!(
            "[[vehicles]]\nname = \"drone{}\"\n[vehicles.link]\naddress = \"udpout:{a}\"\ntarget_system = {}\n",
            i + 1,
            i + 1
        ));
    }
    let d = Daemon::with_config("fleet.toml", &cfg);
    common::wait_until(
        "every vehicle linked, landed, its pose forwarded",
        60,
        Duration::from_millis(200),
        || {
            let vs = vehicles(&d);
            vs.len() == n
                && vs.iter().all(|v| {
                    v["mode"] == "landed"
                        && v["mocap"]["forwarded_s"].as_f64().is_some_and(|t| t > 1.2)
                })
        },
    );
    assert_eq!(
        metric(&d, "fieldpilot_tick_step_threads"),
        Some(2.0),
        "the steps run on two threads"
    );
    std::thread::scope(|s| {
        for part in 0..4 {
            let d = &d;
            s.spawn(move || {
                for i in (1 + part..=n).step_by(4) {
                    let (code, e) = d.http(
                        "POST",
                        &format!("/vehicles/drone{i}/takeoff"),
                        Some(r#"{"altitude_m": 1.0}"#),
                    );
                    assert_eq!(code, 200, "drone{i}: {e}");
                }
            });
        }
    });
    common::wait_until(
        "every vehicle hovering",
        60,
        Duration::from_millis(200),
        || vehicles(&d).iter().all(|v| v["mode"] == "hovering"),
    );
    let before = counts(&vehicles(&d));
    let pid = d.process.0.id();
    let helpers = common::threads_named(pid, "fieldpilot-step");
    assert_eq!(
        helpers.len(),
        1,
        "one helper beside the loop thread: {helpers:?}"
    );
    // Where the OS grants the loop thread SCHED_FIFO, its helper has it too (it inherits it).
    if metric(&d, "fieldpilot_loop_realtime_priority").is_some_and(|p| p > 0.0) {
        assert_eq!(
            common::thread_sched(pid, "fieldpilot-step"),
            Some((1, 7)),
            "the helper runs SCHED_FIFO at 7, as the kernel says"
        );
    } else {
        println!(
            "realtime_priority refused here (not privileged): the helper's policy not checked"
        );
    }
    // Two seconds of steps for every vehicle.
    let mut after = before.clone();
    common::wait_until(
        "200 more control steps for every vehicle",
        20,
        Duration::from_millis(200),
        || {
            after = counts(&vehicles(&d));
            after.iter().zip(&before).all(|(a, b)| a.2 >= b.2 + 200)
        },
    );
    let end = vehicles(&d);
    for (((name, s1, k1), (_, s0, k0)), v) in after.iter().zip(&before).zip(&end) {
        let (sent, steps) = (s1 - s0, k1 - k0);
        // Each step writes one at once, but the link publishes its count every 50 ms (and later
        // on a loaded machine), so it lags the steps by a few (a vehicle left out of the steps
        // would have none).
        assert!(
            sent as f64 >= 0.9 * steps as f64,
            "{name}: {sent} setpoints for {steps} steps"
        );
        assert_eq!(v["mode"], "hovering", "{name}: {v}");
        assert_eq!(v["vehicle_mode"], "OFFBOARD", "{name}, its own report: {v}");
        let alt = v["position_ned"][2].as_f64().unwrap_or(f64::NAN);
        assert!((-1.2..-0.8).contains(&alt), "{name} at 1 m: {v}");
    }
    assert_eq!(metric(&d, "fieldpilot_tick_step_threads"), Some(2.0));
    // The second thread really stepped vehicles (it claims them a few at a time alongside the
    // loop thread; on a busy machine it may get fewer than half, never none in 200 steps).
    let helped = metric(&d, "fieldpilot_tick_helper_vehicle_steps_total").unwrap_or(0.0);
    assert!(helped > 0.0, "no vehicle stepped off the loop thread");
    // ... and it is the same thread 200 steps later: kept between steps, not started per step.
    assert_eq!(
        common::threads_named(pid, "fieldpilot-step"),
        helpers,
        "the helper thread was replaced"
    );
}
