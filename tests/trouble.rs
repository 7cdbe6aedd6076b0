//! Disk and clock trouble (#41): a read-only or full log directory never stops a flight — the
//! error is clear, `GET /health` shows it, the session recording still holds the flight —, a
//! very slow one delays no step and loses nothing, and a step of the wall clock (as NTP makes)
//! changes no control period, timeout or failsafe.
//!
//! The slow disk is `tests/trouble/slow_io.c`, built here with `cc` and preloaded into the
//! daemon: each write to a file under the test's directories takes 200 ms more, each fsync 1 s.
//!
//! The disks are a tmpfs mounted in a mount namespace of the test's own (`unshare -rm`); the
//! clock is libfaketime's (`LD_PRELOAD`, the wall clock only: `FAKETIME_DONT_FAKE_MONOTONIC`),
//! stepped while the vehicle hovers. `FIELDPILOT_NETNS_TESTS=1` makes the first mandatory and
//! `FIELDPILOT_FAKETIME_TESTS=1` the second (CI sets both and installs libfaketime); elsewhere
//! they say loudly that they skipped.

mod common;

use common::Daemon;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// The demo daemon writing flight logs into `dir`, a tmpfs mounted there by `mount` (a shell
/// command of `$LOGS`) inside its own mount namespace.
fn daemon_with_log_disk(dir: &std::path::Path, mount: &str) -> Daemon {
    Daemon::start_under(
        &[
            "unshare",
            "-rm",
            "sh",
            "-c",
            &format!("{mount} && exec \"$@\""),
            "sh",
        ],
        &["--log-dir", dir.to_str().unwrap()],
        None,
        &[("LOGS", dir.to_str().unwrap())],
    )
}

/// Takes off, waits until the flight logs say `failing`, checks the flight goes on and lands.
fn fly_on_a_bad_log_disk(d: &Daemon, expect: &[&str]) {
    let mut ev = d.events();
    common::take_off(d, &mut ev, "drone1", 1.0);
    let s = ev.until(
        "the flight logs failing",
        20.0,
        |_| {},
        |_| d.http("GET", "/health", None).1["flight_logs"]["state"] == "failing",
    );
    let (_, h) = d.http("GET", "/health", None);
    let err = h["flight_logs"]["error"].as_str().unwrap_or("");
    println!("flight logs: {}", h["flight_logs"]);
    assert!(expect.iter().any(|e| err.contains(e)), "{h}");
    // The flight goes on: hovering, stepping; the recording still records it.
    let before = s.vehicle("drone1")["link"]["control_steps"]
        .as_u64()
        .unwrap();
    let later = ev.until(
        "more steps with the log disk failing",
        5.0,
        |x| assert!(x.vehicle("drone1")["failsafe"].is_null(), "{x:?}"),
        |x| {
            x.vehicle("drone1")["link"]["control_steps"]
                .as_u64()
                .unwrap()
                > before + 100
        },
    );
    assert_eq!(later.mode("drone1"), "hovering");
    assert_eq!(h["recording"]["state"], "recording", "{h}");
    let (code, e) = d.http("POST", "/vehicles/drone1/land", None);
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "landed", 30.0);
    // Rate-limited: one line at the 1st, 2nd, 4th… failure, not one a row.
    let (_, h) = d.http("GET", "/health", None);
    assert!(
        h["flight_logs"]["failures"].as_u64().unwrap_or(0) >= 1,
        "{h}"
    );
}

#[test]
fn a_read_only_log_directory_is_reported_and_the_flight_goes_on() {
    if !common::can_unshare_mount("a_read_only_log_directory_is_reported_and_the_flight_goes_on") {
        return;
    }
    let dir = common::fresh_dir("ro-logs");
    let d = daemon_with_log_disk(
        &dir,
        "mount -t tmpfs tmpfs \"$LOGS\" && mount -o remount,ro \"$LOGS\"",
    );
    fly_on_a_bad_log_disk(&d, &["Read-only file system", "os error 30"]);
}

#[test]
fn a_full_log_directory_is_reported_and_the_flight_goes_on() {
    if !common::can_unshare_mount("a_full_log_directory_is_reported_and_the_flight_goes_on") {
        return;
    }
    let dir = common::fresh_dir("full-logs");
    // 16 KiB: the flight log's first half second of rows fills it.
    let d = daemon_with_log_disk(&dir, "mount -t tmpfs -o size=16384 tmpfs \"$LOGS\"");
    fly_on_a_bad_log_disk(&d, &["No space left", "os error 28"]);
}

/// A metric's value in the Prometheus text (`name` with its labels, as written).
fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
        .unwrap_or_else(|| panic!("no {name} in /metrics"))
}

/// Every write to the flight logs and the recording takes 200 ms more, every fsync 1 s (a disk
/// stalling as an SD card or a network share does): the steps keep the rig's rate and none
/// waits on the disk, no failsafe fires, the flight lands, and the logs and the recording lose
/// nothing — the writers' queues absorb the stalls.
#[test]
fn a_very_slow_log_disk_delays_no_step_and_loses_nothing() {
    let dir = common::fresh_dir("slow-disk");
    let lib = dir.join("slow_io.so");
    let src = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/trouble/slow_io.c");
    let built = std::process::Command::new("cc")
        .args(["-shared", "-fPIC", "-O2", "-o"])
        .arg(&lib)
        .arg(src)
        .arg("-ldl")
        .status()
        .expect("cc (the C compiler Rust links with) to build the slow disk");
    assert!(built.success(), "cc {src}");
    let logs = dir.join("logs");
    let slowed = dir.join("slowed.txt");
    let d = Daemon::start_with_env(
        &["--log-dir", logs.to_str().unwrap()],
        None,
        &[
            ("LD_PRELOAD", lib.to_str().unwrap()),
            // The flight logs, and the recording (in the daemon's state directory, beside).
            ("SLOW_IO_DIRS", env!("CARGO_TARGET_TMPDIR")),
            ("SLOW_IO_WRITE_MS", "200"),
            ("SLOW_IO_SYNC_MS", "1000"),
            ("SLOW_IO_LOG", slowed.to_str().unwrap()),
        ],
    );
    let mut ev = d.events();
    let up = common::take_off(&d, &mut ev, "drone1", 1.0);
    let steps = |s: &common::Sample| {
        s.vehicle("drone1")["link"]["control_steps"]
            .as_f64()
            .unwrap()
    };
    let hovered = ev.until(
        "10 s of hover on the slow disk",
        15.0,
        |x| {
            let v = x.vehicle("drone1");
            assert!(v["failsafe"].is_null(), "a failsafe on a slow disk: {v}");
            assert_eq!(x.mode("drone1"), "hovering", "{v}");
        },
        |x| (x.t - up.t).as_secs_f64() >= 10.0,
    );
    let rate = (steps(&hovered) - steps(&up)) / (hovered.t - up.t).as_secs_f64();
    let (_, m) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    let interval = metric(&m, "fieldpilot_tick_step_interval_seconds");
    let busy_max = metric(&m, "fieldpilot_tick_busy_seconds_max_ever");
    println!(
        "slow disk: {rate:.1} steps a second (a step on every frame: {:.1}), the longest step's work {:.1} ms",
        1.0 / interval,
        busy_max * 1e3
    );
    assert!(
        rate >= 0.9 / interval,
        "{rate} steps a second where the rig gives {}",
        1.0 / interval
    );
    assert!(
        busy_max < 0.15,
        "a step took {busy_max} s: did it wait on the disk (200 ms a write)?"
    );
    let (code, e) = d.http("POST", "/vehicles/drone1/land", None);
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "landed", 30.0);
    let (_, h) = d.http("GET", "/health", None);
    println!(
        "flight logs: {}, recording: {}",
        h["flight_logs"], h["recording"]
    );
    assert_eq!(h["flight_logs"]["state"], "ok", "{h}");
    assert_eq!(h["flight_logs"]["dropped_rows"], 0, "{h}");
    assert_eq!(h["recording"]["state"], "recording", "{h}");
    assert_eq!(h["recording"]["dropped"], 0, "{h}");
    // The writes slowed were the flight log's and the recording's.
    let slowed = std::fs::read_to_string(&slowed).unwrap_or_default();
    let csv = slowed.lines().filter(|l| l.ends_with(".csv")).count();
    let mcap = slowed.lines().filter(|l| l.ends_with(".mcap")).count();
    println!("slowed calls: {csv} on the flight log, {mcap} on the recording");
    assert!(csv >= 5 && mcap >= 5, "slowed: {slowed}");
    // The flight log holds the flight: a row for every step from the take-off to the landing.
    let log = std::fs::read_dir(&logs)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|x| x == "csv"))
        .expect("a flight log");
    common::wait_until(
        "the flight log closed",
        10,
        Duration::from_millis(100),
        || std::fs::read_to_string(&log).is_ok_and(|t| t.lines().count() as f64 > 10.0 * rate),
    );
}

fn libfaketime() -> Option<&'static str> {
    let found = [
        "/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1",
        "/usr/lib/aarch64-linux-gnu/faketime/libfaketime.so.1",
        "/usr/lib/faketime/libfaketime.so.1",
    ]
    .into_iter()
    .find(|p| std::path::Path::new(p).exists());
    if found.is_none() {
        if std::env::var("FIELDPILOT_FAKETIME_TESTS").as_deref() == Ok("1") {
            panic!("FIELDPILOT_FAKETIME_TESTS=1 but libfaketime is not installed");
        }
        eprintln!("\n*** SKIPPED the_wall_clock_stepping_changes_no_timing: libfaketime is not installed (Debian: libfaketime). Set FIELDPILOT_FAKETIME_TESTS=1 to make it mandatory (CI does). ***\n");
    }
    found
}

/// The wall clock steps back an hour before the take-off, then forward two hours and back three
/// while the vehicle hovers: the control steps keep their rate, the link its liveness, no
/// failsafe fires; the flight log's name shows the daemon did see the clock it was given.
#[test]
fn the_wall_clock_stepping_changes_no_timing() {
    let Some(lib) = libfaketime() else {
        return;
    };
    let dir = common::fresh_dir("clock");
    let offset = dir.join("faketime");
    std::fs::write(&offset, "+0\n").unwrap();
    let logs = dir.join("logs");
    let d = Daemon::start_with_env(
        &["--log-dir", logs.to_str().unwrap()],
        None,
        &[
            ("LD_PRELOAD", lib),
            ("FAKETIME_TIMESTAMP_FILE", offset.to_str().unwrap()),
            ("FAKETIME_NO_CACHE", "1"),
            ("FAKETIME_DONT_FAKE_MONOTONIC", "1"),
        ],
    );
    let mut ev = d.events();
    common::ready_to_take_off(&mut ev, "drone1");
    std::fs::write(&offset, "-1h\n").unwrap();
    let up = common::take_off(&d, &mut ev, "drone1", 1.0);
    let steps = |s: &common::Sample| {
        s.vehicle("drone1")["link"]["control_steps"]
            .as_f64()
            .unwrap()
    };
    let mut rates = Vec::new();
    let mut last = up.clone();
    for (at, step) in [(3.0, "+1h\n"), (6.0, "-2h\n"), (9.0, "")] {
        let s = ev.until(
            "hovering through a step of the wall clock",
            at + 5.0,
            |x| {
                let v = x.vehicle("drone1");
                assert!(v["failsafe"].is_null(), "a failsafe on a clock step: {v}");
                assert_eq!(x.mode("drone1"), "hovering", "{v}");
                assert_eq!(v["link"]["connected"], true, "{v}");
            },
            |x| (x.t - up.t).as_secs_f64() >= at,
        );
        let dt = (s.t - last.t).as_secs_f64();
        rates.push((steps(&s) - steps(&last)) / dt);
        last = s;
        if !step.is_empty() {
            std::fs::write(&offset, step).unwrap();
        }
    }
    println!("control steps a second: an hour behind {:.1}, after two hours forward {:.1}, after three back {:.1}", rates[0], rates[1], rates[2]);
    for r in &rates[1..] {
        assert!(
            (r / rates[0] - 1.0).abs() < 0.1,
            "the step rate changed with the wall clock: {rates:?}"
        );
    }
    let (code, e) = d.http("POST", "/vehicles/drone1/land", None);
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "landed", 30.0);
    // The flight log was named while the clock was an hour behind.
    let now = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or(Duration::ZERO)
        .as_secs() as i64;
    let named: Vec<i64> = std::fs::read_dir(&logs)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let n = e.file_name().to_str()?.to_string();
            n.strip_suffix(".csv")?.rsplit('-').next()?.parse().ok()
        })
        .collect();
    assert_eq!(named.len(), 1, "{named:?}");
    let behind = now - named[0];
    assert!(
        (3500..=3700).contains(&behind),
        "the log's name is {behind} s behind the real clock (libfaketime not in effect?)"
    );
}
