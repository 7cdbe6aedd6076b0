//! Standard ground stations fly the mock vehicle: MAVSDK (the C++ library, through its `mavsdk`
//! Python binding) against both flavours, and MAVProxy (ArduPilot's ground station, typed at its
//! prompt) against the ArduPilot flavour. Each discovers the vehicle, arms it, takes off, flies
//! it in offboard/guided velocity control and lands it; the test checks the vehicle's own state,
//! not only what the ground station says.
//!
//! The scripts are `tests/gcs/*.py`. They need a Python with `mavsdk` and `MAVProxy`
//! (`FIELDPILOT_GCS_PYTHON`, else `python3`). `.ci/run` installs them into a virtualenv and sets
//! `FIELDPILOT_GCS_TESTS=1`, which makes these tests mandatory; without them and without the
//! variable they say loudly that they skipped.

mod common;

use fieldpilot::link::flavour::{Flavour, FlightMode};
use fieldpilot::mock::vehicle::{MockVehicle, VehicleConfig, VehicleState};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

fn python() -> Option<PathBuf> {
    common::python_with(
        &["FIELDPILOT_GCS_PYTHON"],
        "mavsdk, MAVProxy, pymavlink",
        "tests/gcs.rs (MAVSDK and MAVProxy fly the mock vehicle)",
        "FIELDPILOT_GCS_TESTS",
    )
}

/// What the vehicle did while the ground station flew it, from its own state.
#[derive(Debug, Default)]
struct Trace {
    max_altitude: f64,
    max_north: f64,
    modes: Vec<FlightMode>,
    armed_ever: bool,
    last: Option<VehicleState>,
}

/// One JSON line per step from the script.
fn steps(stdout: &str) -> Vec<serde_json::Value> {
    stdout
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

fn step<'a>(steps: &'a [serde_json::Value], name: &str) -> &'a serde_json::Value {
    steps
        .iter()
        .find(|s| s["step"] == name)
        .unwrap_or_else(|| panic!("the ground station never reported {name:?}: {steps:#?}"))
}

/// Runs `script` against a mock vehicle of `flavour` and returns its steps and the trace.
async fn fly(
    flavour: Flavour,
    script: &str,
    url: impl Fn(&str) -> String,
) -> Option<(Vec<serde_json::Value>, Trace)> {
    let py = python()?;
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = sock.local_addr().unwrap().to_string();
    let vehicle = MockVehicle::spawn(VehicleConfig::new(flavour), sock)
        .await
        .unwrap();
    let mut rx = vehicle.state.clone();
    let recorder = tokio::spawn(async move {
        let mut t = Trace::default();
        while rx.changed().await.is_ok() {
            let s = rx.borrow_and_update().clone();
            t.max_altitude = t.max_altitude.max(-s.pos.z);
            t.max_north = t.max_north.max(s.pos.x);
            t.armed_ever |= s.armed;
            if t.modes.last() != Some(&s.mode) {
                t.modes.push(s.mode);
            }
            t.last = Some(s);
        }
        t
    });

    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!(
        "gcs-{}-{flavour:?}-{}",
        script.trim_end_matches(".py"),
        std::process::id()
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let script_path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/gcs")
        .join(script);
    let args = (url(&addr), dir.clone());
    let out = tokio::task::spawn_blocking(move || {
        let mut child = Command::new(py)
            .arg(script_path)
            .arg(&args.0)
            .arg(&args.1)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Bounded: every step in the scripts has its own deadline; this is the backstop.
        let deadline = std::time::Instant::now() + Duration::from_secs(120);
        while child.try_wait().unwrap().is_none() {
            if std::time::Instant::now() > deadline {
                let _ = child.kill();
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        child.wait_with_output().unwrap()
    })
    .await
    .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    // Kept for a human: what the ground station printed.
    std::fs::write(dir.join("stdout.txt"), &stdout).unwrap();
    std::fs::write(dir.join("stderr.txt"), &stderr).unwrap();
    println!("{script} vs {flavour:?}:\n{stdout}");
    let tail: String = stderr.lines().rev().take(30).collect::<Vec<_>>().join("\n");
    assert!(
        out.status.success(),
        "{script} against the {flavour:?} mock failed ({}):\n{stdout}\nstderr (last lines, reversed):\n{tail}\nfiles in {}",
        out.status,
        dir.display()
    );
    vehicle.stop().await;
    let trace = recorder.await.unwrap();
    Some((steps(&stdout), trace))
}

fn check_flight(
    flavour: Flavour,
    steps: &[serde_json::Value],
    t: &Trace,
    velocity_mode: FlightMode,
) {
    assert!(t.armed_ever, "never armed: {t:?}");
    assert!(t.max_altitude > 0.9, "never reached 1 m: {t:?}");
    assert!(
        t.modes.contains(&velocity_mode),
        "{flavour:?}: never in {velocity_mode:?}: {:?}",
        t.modes
    );
    assert!(
        t.modes.contains(&FlightMode::Land),
        "never landed by LAND: {:?}",
        t.modes
    );
    let last = t.last.as_ref().unwrap();
    assert!(
        !last.armed && !last.in_air,
        "not disarmed on the ground: {last:?}"
    );
    assert!(-last.pos.z < 0.05, "not on the floor: {last:?}");
    // It flew north as commanded (0.5 m/s), and nowhere else.
    let north = step(steps, "flew_north")["north_m"].as_f64().unwrap();
    assert!(
        (0.5..1.3).contains(&north) && (t.max_north - north).abs() < 0.3,
        "north {north} m by the ground station's telemetry, {} m by the vehicle",
        t.max_north
    );
    assert!(last.pos.y.abs() < 0.1, "drifted east: {last:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mavsdk_flies_the_px4_mock_in_offboard() {
    let Some((steps, t)) = fly(Flavour::Px4, "mavsdk_flight.py", |a| {
        format!("udpout://{a}")
    })
    .await
    else {
        return;
    };
    // MAVSDK's own view: it found a PX4 autopilot (its Autopilot enum: 1 = PX4).
    assert_eq!(step(&steps, "discovered")["autopilot"], "1");
    assert_eq!(step(&steps, "ready")["armable"], true);
    step(&steps, "done");
    check_flight(Flavour::Px4, &steps, &t, FlightMode::Offboard);
    // MAVSDK's takeoff is PX4's NAV_TAKEOFF: AUTO.TAKEOFF, then the hold it ends in.
    assert!(t.modes.contains(&FlightMode::Takeoff), "{:?}", t.modes);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mavsdk_flies_the_ardupilot_mock_in_guided() {
    let Some((steps, t)) = fly(Flavour::Ardupilot, "mavsdk_flight.py", |a| {
        format!("udpout://{a}")
    })
    .await
    else {
        return;
    };
    assert_eq!(step(&steps, "discovered")["autopilot"], "2"); // ArduPilot
    step(&steps, "done");
    check_flight(Flavour::Ardupilot, &steps, &t, FlightMode::Offboard);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mavproxy_flies_the_ardupilot_mock_and_sets_a_parameter() {
    let Some((steps, t)) = fly(Flavour::Ardupilot, "mavproxy_flight.py", |a| {
        format!("udpout:{a}")
    })
    .await
    else {
        return;
    };
    // MAVProxy downloaded the parameter list, and GUID_TIMEOUT = 1.5 s took effect: its one
    // velocity command moved the vehicle ~0.75 m (0.5 m/s for 1.5 s), then it stopped by itself.
    assert!(step(&steps, "parameters")["count"].as_u64().unwrap() >= 5);
    assert_eq!(step(&steps, "param_set")["guid_timeout"], 1.5);
    step(&steps, "done");
    check_flight(Flavour::Ardupilot, &steps, &t, FlightMode::Offboard);
    let north = step(&steps, "flew_north")["north_m"].as_f64().unwrap();
    assert!(
        north < 1.1,
        "moved {north} m: GUID_TIMEOUT 1.5 s should have stopped it well before 3 s (1.5 m)"
    );
}
