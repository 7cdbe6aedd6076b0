//! The deployment files: `docker/compose.yaml`'s two services (the daemon and a separate
//! `fieldpilot mock`) run here as two processes on loopback with `config/docker-mock-lab.toml`,
//! its addresses pointed at the mock; the Dockerfile builds with the command CI runs; every
//! config file the compose files and the systemd unit name exists and validates.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

mod common;
use common::http;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn read(p: &str) -> String {
    std::fs::read_to_string(root().join(p)).unwrap_or_else(|e| panic!("{p}: {e}"))
}

fn wait_mode(addr: &str, mode: &str, secs: u64) {
    let t0 = Instant::now();
    loop {
        let (_, v) = http(addr, "GET", "/vehicles/drone1", None);
        if v["mode"] == mode && v["link"]["connected"] == true {
            return;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "timed out waiting for {mode}: {v}"
        );
        std::thread::sleep(Duration::from_millis(50)); // polling an HTTP API: no event to await
    }
}

#[test]
fn the_compose_topology_flies_on_loopback() {
    let bin = env!("CARGO_BIN_EXE_fieldpilot");
    // The compose file's mock service, on OS-chosen loopback ports.
    let mock = common::MockLab::start(1, &["--flavour", "px4", "--position-source", "external"]);
    let (natnet, mavlink) = (mock.natnet.clone(), mock.links[0].clone());
    let cfg = read("config/docker-mock-lab.toml")
        .replace("172.28.0.11:1510", &natnet)
        .replace("172.28.0.11:14540", &mavlink)
        .replace("0.0.0.0:0", "127.0.0.1:0");
    assert!(!cfg.contains("172.28."), "every compose address replaced");
    let path = Path::new(env!("CARGO_TARGET_TMPDIR")).join("docker-mock-lab-loopback.toml");
    std::fs::write(&path, cfg).unwrap();

    // The compose file's fieldpilot service.
    let daemon = common::Daemon::start(&["--config", path.to_str().unwrap()], None);
    let addr = daemon.addr.clone();

    // The image's health check.
    let h = Command::new(bin)
        .args(["health", "--api", &addr])
        .output()
        .unwrap();
    assert!(h.status.success(), "{}", String::from_utf8_lossy(&h.stderr));

    wait_mode(&addr, "landed", 20);
    // Take-off waits for a second of forwarded pose.
    let t0 = Instant::now();
    loop {
        let (code, v) = http(
            &addr,
            "POST",
            "/vehicles/drone1/takeoff",
            Some(r#"{"altitude_m": 1.0}"#),
        );
        if code == 200 {
            break;
        }
        assert!(
            code == 503 && t0.elapsed() < Duration::from_secs(10),
            "{code} {v}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    wait_mode(&addr, "hovering", 30);
    let (_, v) = http(&addr, "GET", "/vehicles/drone1", None);
    let alt = -v["position_ned"][2].as_f64().unwrap();
    assert!(alt > 0.8, "hovering at {alt} m");
    let (_, w) = http(&addr, "GET", "/world", None);
    let roles: Vec<(String, String)> = w["bodies"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| {
            (
                b["name"].as_str().unwrap_or("").to_string(),
                b["role"].as_str().unwrap_or("").to_string(),
            )
        })
        .collect();
    for (n, r) in [
        ("drone1", "vehicle"),
        ("target", "target"),
        ("obstacle1", "obstacle"),
    ] {
        assert!(
            roles.iter().any(|(a, b)| a == n && b == r),
            "{n} as {r} in {roles:?}"
        );
    }
    let (code, _) = http(&addr, "POST", "/vehicles/drone1/land", None);
    assert_eq!(code, 200);
    wait_mode(&addr, "landed", 40);
    drop(daemon);
    drop(mock);
    // Nothing answers any more: the health check fails.
    let h = Command::new(bin)
        .args(["health", "--api", &addr, "--timeout", "1"])
        .output()
        .unwrap();
    assert!(!h.status.success());
}

#[test]
fn the_dockerfile_builds_against_the_lock_file_as_ci_does() {
    let dockerfile = read("docker/Dockerfile");
    let ci = read(".ci/run");
    let builds: Vec<&str> = dockerfile
        .lines()
        .filter(|l| !l.trim_start().starts_with('#'))
        .filter_map(|l| l.split("cargo build").nth(1))
        .map(|rest| rest.trim_end_matches('\\').trim())
        .collect();
    assert!(!builds.is_empty());
    for b in builds {
        assert_eq!(b, "--release --locked", "Dockerfile: cargo build {b}");
    }
    assert!(
        ci.lines().any(|l| l.trim() == "cargo build --locked"),
        ".ci/run builds against the lock file, as the Dockerfile does"
    );
    // What it copies exists.
    for l in dockerfile.lines() {
        if let Some(rest) = l.strip_prefix("COPY ") {
            if rest.starts_with("--from") {
                continue;
            }
            let parts: Vec<&str> = rest.split_whitespace().collect();
            for src in &parts[..parts.len() - 1] {
                assert!(root().join(src).exists(), "Dockerfile copies {src}");
            }
        }
    }
    assert!(dockerfile.contains("USER fieldpilot"), "non-root");
    assert!(dockerfile.contains("HEALTHCHECK"));
}

#[test]
fn the_deployment_files_name_configs_that_validate() {
    let bin = env!("CARGO_BIN_EXE_fieldpilot");
    let unit = read("config/fieldpilot.service");
    for key in [
        "ExecStart=",
        "User=fieldpilot",
        "Restart=",
        "KillSignal=SIGTERM",
    ] {
        assert!(unit.contains(key), "fieldpilot.service has {key}");
    }
    // Every /etc/fieldpilot/NAME.toml the image ships comes from config/ and validates.
    for text in [read("docker/compose.yaml"), read("docker/Dockerfile")] {
        for word in text.split(|c: char| c == '"' || c.is_whitespace()) {
            if let Some(name) = word.strip_prefix("/etc/fieldpilot/") {
                if name.ends_with(".toml") && name != "lab.toml" {
                    let out = Command::new(bin)
                        .env_remove("FIELDPILOT_API_TOKEN")
                        .args(["config", "check"])
                        .arg(root().join("config").join(name))
                        .output()
                        .unwrap();
                    assert!(
                        out.status.success(),
                        "{name}: {}",
                        String::from_utf8_lossy(&out.stderr)
                    );
                }
            }
        }
    }
}
