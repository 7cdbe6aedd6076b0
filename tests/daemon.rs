//! The real daemon (`fieldpilot run`, built-in demo: an in-process mock lab), driven only
//! through its HTTP API over loopback, with a port chosen by the OS.

use serde_json::Value;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

mod common;
use common::Daemon;

fn start() -> Daemon {
    Daemon::start(&[], None)
}

fn http(d: &Daemon, method: &str, path: &str, body: Option<&str>) -> (u16, Value) {
    d.http(method, path, body)
}

fn wait_for(d: &Daemon, what: &str, secs: u64, pred: impl Fn(&Value) -> bool) -> Value {
    let t0 = Instant::now();
    loop {
        let (code, v) = http(d, "GET", "/vehicles/drone1", None);
        assert_eq!(code, 200);
        if pred(&v) {
            return v;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "timed out waiting for {what}: {v}"
        );
        std::thread::sleep(Duration::from_millis(50)); // polling an HTTP API: there is no event to await
    }
}

fn wand(d: &Daemon) -> [f64; 3] {
    let (_, w) = http(d, "GET", "/world", None);
    let b = w["bodies"]
        .as_array()
        .unwrap()
        .iter()
        .find(|b| b["name"] == "wand")
        .unwrap()
        .clone();
    let p = b["position_ned"].as_array().unwrap();
    [
        p[0].as_f64().unwrap(),
        p[1].as_f64().unwrap(),
        p[2].as_f64().unwrap(),
    ]
}

#[test]
fn the_demo_flies_through_the_api() {
    let d = start();
    let (code, h) = http(&d, "GET", "/health", None);
    assert_eq!((code, h["status"].as_str()), (200, Some("ok")));
    let v = wait_for(&d, "landed and linked", 20, |v| {
        v["mode"] == "landed" && v["link"]["connected"] == true
    });
    for key in [
        "name",
        "mode",
        "armed",
        "link",
        "mocap",
        "position_ned",
        "velocity_ned",
        "yaw_rad",
        "goal",
        "setpoint",
        "battery",
    ] {
        assert!(v.get(key).is_some(), "missing {key} in {v}");
    }
    let (code, list) = http(&d, "GET", "/vehicles", None);
    assert_eq!((code, list.as_array().map(Vec::len)), (200, Some(1)));
    // Every role is in the world once the mock rig's first frames are in.
    let t0 = Instant::now();
    loop {
        let (_, w) = http(&d, "GET", "/world", None);
        let roles: Vec<String> = w["bodies"]
            .as_array()
            .unwrap()
            .iter()
            .filter_map(|b| b["role"].as_str().map(str::to_string))
            .collect();
        if ["vehicle", "target", "obstacle"]
            .iter()
            .all(|r| roles.iter().any(|x| x == r))
        {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "{roles:?}");
        std::thread::sleep(Duration::from_millis(50));
    }

    // Prometheus metrics and the SSE stream.
    let mut m = TcpStream::connect(&d.addr).unwrap();
    write!(
        m,
        "GET /api/v1/metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut text = String::new();
    m.read_to_string(&mut text).unwrap();
    assert!(
        text.contains("fieldpilot_vehicle_mode{vehicle=\"drone1\",mode=\"landed\"} 1"),
        "{text}"
    );
    assert!(text.contains("fieldpilot_mocap_frames_total"));
    assert!(
        text.contains("fieldpilot_flight_log_dropped_total 0"),
        "{text}"
    );
    let sse = std::thread::spawn({
        let addr = d.addr.clone();
        move || {
            let mut s = TcpStream::connect(&addr).unwrap();
            s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            write!(s, "GET /api/v1/events HTTP/1.1\r\nHost: localhost\r\n\r\n").unwrap();
            let mut seen = String::new();
            let mut buf = [0u8; 4096];
            let t0 = Instant::now();
            // Until two takeoff-related mode events arrive (or 40 s).
            while t0.elapsed() < Duration::from_secs(40) && seen.matches("event: mode").count() < 2
            {
                match s.read(&mut buf) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => seen.push_str(&String::from_utf8_lossy(&buf[..n])),
                }
            }
            seen
        }
    });

    // Virtual obstacles: add, list, see in /world, delete.
    let (code, o) = http(
        &d,
        "POST",
        "/obstacles",
        Some("{\"position_ned\": [2.0, -2.0, -1.0], \"radius_m\": 0.2}"),
    );
    assert_eq!(code, 201, "{o}");
    let id = o["id"].as_u64().unwrap();
    let (_, list) = http(&d, "GET", "/obstacles", None);
    assert_eq!(list.as_array().map(Vec::len), Some(1));
    let (_, w) = http(&d, "GET", "/world", None);
    assert!(w["bodies"]
        .as_array()
        .unwrap()
        .iter()
        .any(|b| b["name"] == format!("virtual-{id}")));
    let (code, _) = http(
        &d,
        "POST",
        "/obstacles",
        Some("{\"position_ned\": [2.0, -2.0, -1.0], \"radius_m\": -1}"),
    );
    assert_eq!(code, 422);
    let mut del = TcpStream::connect(&d.addr).unwrap();
    write!(
        del,
        "DELETE /api/v1/obstacles/{id} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut resp = String::new();
    del.read_to_string(&mut resp).unwrap();
    assert!(resp.starts_with("HTTP/1.1 204"), "{resp}");
    let (code, _) = http(&d, "DELETE", "/obstacles/999", None);
    assert_eq!(code, 404);

    // Bad requests change nothing.
    for (method, path, body, want) in [
        (
            "POST",
            "/vehicles/drone1/takeoff",
            Some("{\"altitude_m\": NaN}"),
            400,
        ),
        ("POST", "/vehicles/drone1/takeoff", Some("{not json"), 400),
        (
            "POST",
            "/vehicles/drone1/takeoff",
            Some("{\"altitude\": 1}"),
            422,
        ),
        (
            "POST",
            "/vehicles/drone1/takeoff",
            Some("{\"altitude_m\": 99}"),
            422,
        ),
        ("POST", "/vehicles/drone1/land", None, 409),
        ("POST", "/vehicles/drone1/hover", None, 409),
        // A track target the mocap does not know is the client's mistake, whatever the state.
        (
            "POST",
            "/vehicles/drone1/track",
            Some("{\"target\": {\"body\": \"\"}}"),
            422,
        ),
        ("POST", "/vehicles/nobody/land", None, 404),
        ("GET", "/vehicles/nobody", None, 404),
        (
            "POST",
            "/vehicles/drone1/emergency-stop",
            Some("{\"confirm\": false}"),
            422,
        ),
    ] {
        let (code, e) = http(&d, method, path, body);
        assert_eq!(code, want, "{method} {path} {body:?}: {e}");
        assert!(e["error"].is_string() && e["message"].is_string(), "{e}");
    }
    assert_eq!(wait_for(&d, "still landed", 1, |_| true)["mode"], "landed");

    // Take off: answered once the vehicle accepted it (and only once its pose has been
    // forwarded for a second).
    wait_for(&d, "pose forwarded", 20, |v| {
        v["mocap"]["forwarded_s"].as_f64().is_some_and(|t| t > 1.2)
    });
    let (code, _) = http(
        &d,
        "POST",
        "/vehicles/drone1/takeoff",
        Some("{\"altitude_m\": 1.0}"),
    );
    assert_eq!(code, 200);
    let v = wait_for(&d, "hovering", 30, |v| v["mode"] == "hovering");
    assert!(v["position_ned"][2].as_f64().unwrap() < -0.85, "{v}");
    let (code, _) = http(
        &d,
        "POST",
        "/vehicles/drone1/takeoff",
        Some("{\"altitude_m\": 1.0}"),
    );
    assert_eq!(code, 409, "no second take-off");
    let events = sse.join().unwrap();
    assert!(events.contains("event: state"), "{events}");
    assert!(
        events.contains("\"to\":\"taking_off\"") && events.contains("\"to\":\"hovering\""),
        "{events}"
    );

    // Track the moving wand from 1 m, facing it.
    let (code, e) = http(
        &d,
        "POST",
        "/vehicles/drone1/track",
        Some("{\"target\": {\"body\": \"wand\"}, \"standoff_m\": 1.0, \"face_target\": true}"),
    );
    assert_eq!(code, 200, "{e}");
    let t0 = Instant::now();
    let mut good = 0;
    let mut closest = f64::INFINITY;
    while t0.elapsed() < Duration::from_secs(40) && good < 20 {
        let (_, v) = http(&d, "GET", "/vehicles/drone1", None);
        let w = wand(&d);
        if let Some(p) = v["position_ned"].as_array() {
            let p: Vec<f64> = p.iter().map(|x| x.as_f64().unwrap()).collect();
            let dist =
                ((p[0] - w[0]).powi(2) + (p[1] - w[1]).powi(2) + (p[2] - w[2]).powi(2)).sqrt();
            closest = closest.min(dist);
            if v["mode"] == "tracking" && (dist - 1.0).abs() < 0.3 {
                good += 1;
            }
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(good >= 20, "did not settle at the standoff");
    assert!(closest > 0.6, "came within {closest} m of the wand");

    // Waypoints: visited in order; malformed targets are 422.
    for bad in [
        "{\"target\": {}}",
        "{\"target\": {\"body\": \"wand\", \"dwell_s\": 1}}",
        "{\"target\": {\"waypoints\": []}}",
        "{\"target\": {\"point\": [1e9, 0, -1]}}",
    ] {
        let (code, e) = http(&d, "POST", "/vehicles/drone1/track", Some(bad));
        assert_eq!(code, 422, "{bad}: {e}");
    }
    let (code, e) = http(
        &d,
        "POST",
        "/vehicles/drone1/track",
        Some("{\"target\": {\"waypoints\": [[0.5, -0.5, -1.0], [0.0, 0.5, -1.2]], \"dwell_s\": 0.5, \"loop\": false}}"),
    );
    assert_eq!(code, 200, "{e}");
    wait_for(&d, "at the last waypoint", 40, |v| {
        v["position_ned"].as_array().is_some_and(|p| {
            let p: Vec<f64> = p.iter().filter_map(Value::as_f64).collect();
            (p[0] - 0.0).abs() < 0.15 && (p[1] - 0.5).abs() < 0.15 && (p[2] + 1.2).abs() < 0.15
        })
    });

    // Land, with an empty JSON-typed body (as `curl --json ''` or a client with no body sends):
    // a land is never refused for a missing `{}`.
    let (code, e) = http(&d, "POST", "/vehicles/drone1/land", Some(""));
    assert_eq!(code, 200, "{e}");
    let v = wait_for(&d, "landed", 40, |v| v["mode"] == "landed");
    assert_eq!(v["armed"], false);
}

#[test]
fn config_check_accepts_the_shipped_files_and_names_bad_keys() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    for f in [
        "default.toml",
        "lab-px4-optitrack.toml",
        "lab-ardupilot-json.toml",
        "lab-qtm.toml",
        "lab-vicon-vrpn.toml",
        "docker-mock-lab.toml",
        "lab-ros2-bridge.toml",
    ] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_fieldpilot"))
            .env_remove("FIELDPILOT_API_TOKEN")
            .args(["config", "check"])
            .arg(root.join("config").join(f))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{f}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // The file is the built-in demo.
    let file = fieldpilot::daemon::DaemonConfig::from_toml_str(
        &std::fs::read_to_string(root.join("config/default.toml")).unwrap(),
    )
    .unwrap();
    assert_eq!(file, fieldpilot::daemon::DaemonConfig::demo());
    for (src, key) in [
        ("rate_hz = 5000.0\n[[vehicles]]\nname = \"a\"\n", "rate_hz"),
        (
            "[api]\nlisten = \"0.0.0.0:8080\"\n[[mocap.world.bodies]]\nname = \"a\"\nrole = \"vehicle\"\n[[vehicles]]\nname = \"a\"\n",
            "api.listen",
        ),
        // A vehicle whose mocap body is not configured would never get a pose.
        (
            "[[mocap.world.bodies]]\nname = \"cf1\"\nrole = \"vehicle\"\n[[vehicles]]\nname = \"a\"\nbody = \"cf2\"\n",
            "vehicles[0].body",
        ),
        ("[api]\ntoken = \"\"\n[[vehicles]]\nname = \"a\"\n[mock]\nenabled = true\n", "api.token"),
        ("[mocap.source]\nkind = \"json\"\nallow = [\"lab-pc\"]\n[[vehicles]]\nname = \"a\"\n", "source.allow"),
        ("[[vehicles]]\nname = \"a b\"\n", "vehicles[0].name"),
        (
            "[[vehicles]]\nname = \"a\"\nlink.telemetry_hz = 0.0\n[mock]\nenabled = true\n",
            "vehicles[0].link.telemetry_hz",
        ),
        ("[[vehicles]]\nname = \"a\"\nspeed = 3\n", "vehicles.speed"),
        // Two vehicles on one udpin port are told apart by their system ids only.
        (
            "[[mocap.world.bodies]]\nname = \"a\"\nrole = \"vehicle\"\n[[mocap.world.bodies]]\nname = \"b\"\nrole = \"vehicle\"\n[[vehicles]]\nname = \"a\"\nlink.address = \"udpin:0.0.0.0:14550\"\n[[vehicles]]\nname = \"b\"\nlink.address = \"udpin:0.0.0.0:14550\"\n",
            "vehicles[0].link.target_system",
        ),
        (
            "[[mocap.world.bodies]]\nname = \"a\"\nrole = \"vehicle\"\n[[mocap.world.bodies]]\nname = \"b\"\nrole = \"vehicle\"\n[[vehicles]]\nname = \"a\"\nlink = { address = \"udpin:0.0.0.0:14550\", target_system = 3 }\n[[vehicles]]\nname = \"b\"\nlink = { address = \"udpin:0.0.0.0:14550\", target_system = 3 }\n",
            "system 3 is also vehicles[1]",
        ),
    ] {
        let (ok, err) = config_check("bad-daemon.toml", src);
        assert!(!ok, "{src}");
        assert!(err.contains(key), "{key} not named: {err}");
    }
}

/// `config check` on a file: (success, stderr).
fn config_check(name: &str, toml: &str) -> (bool, String) {
    let p = common::temp_file(name, toml);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_fieldpilot"))
        .env_remove("FIELDPILOT_API_TOKEN")
        .args(["config", "check"])
        .arg(&p)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A telemetry radio at 57 600 baud carries about 5 kB/s: a setpoint on every frame of a fast rig
/// and the 30 Hz vision poses do not fit. `config check` accepts the file but says so, with the
/// rate that fits; at that rate, or on a faster line, it says nothing.
#[test]
fn config_check_warns_when_a_serial_link_cannot_carry_the_rates() {
    let file = |rate: &str, baud: u32| {
        format!(
            "{rate}[[mocap.world.bodies]]\nname = \"cf1\"\nrole = \"vehicle\"\n[[vehicles]]\nname = \"cf1\"\nlink.address = \"serial:/dev/ttyUSB0:{baud}\"\n"
        )
    };
    let (ok, err) = config_check("radio.toml", &file("", 57_600));
    assert!(ok, "{err}");
    assert!(
        err.contains("warning:") && err.contains("57600 baud") && err.contains("250 Hz"),
        "{err}"
    );
    let fits: f64 = err
        .split("set rate_hz to at most ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no rate that fits in: {err}"));
    assert!((10.0..100.0).contains(&fits), "{fits}");
    let (ok, err) = config_check(
        "radio-fits.toml",
        &file(&format!("rate_hz = {fits}\n"), 57_600),
    );
    assert!(ok && !err.contains("warning"), "at {fits} Hz: {err}");
    let (ok, err) = config_check("usb.toml", &file("", 921_600));
    assert!(ok && !err.contains("warning"), "921600 baud: {err}");
    // A radio behind a UDP bridge (`radio_baud`): the same budget, and what goes first.
    let udp = |extra: &str| {
        format!(
            "[[mocap.world.bodies]]\nname = \"cf1\"\nrole = \"vehicle\"\n[[vehicles]]\nname = \"cf1\"\n[vehicles.link]\naddress = \"udpout:192.168.4.1:14555\"\n{extra}"
        )
    };
    let (ok, err) = config_check("sik.toml", &udp("radio_baud = 57600\n"));
    assert!(ok, "{err}");
    assert!(
        err.contains("radio (radio_baud) at 57600 baud")
            && err.contains("heartbeats and commands first, then every vision pose"),
        "{err}"
    );
    let (ok, err) = config_check("sik-fast.toml", &udp("radio_baud = 921600\n"));
    assert!(ok && !err.contains("warning"), "921600 baud: {err}");
    let (ok, err) = config_check("sik-slow.toml", &udp("radio_baud = 300\n"));
    assert!(!ok && err.contains("radio_baud"), "{err}");
    let (ok, err) = config_check(
        "serial-radio.toml",
        &file("", 57_600).replace(
            "link.address = \"serial:/dev/ttyUSB0:57600\"\n",
            "link.address = \"serial:/dev/ttyUSB0:57600\"\nlink.radio_baud = 57600\n",
        ),
    );
    assert!(!ok && err.contains("paces a UDP link"), "{err}");
}

/// Without `[[vehicles]]` the daemon is the lab's world alone (a mocap bridge, a rig check): the
/// API, the page and the metrics serve the rig's bodies; there is nothing to fly.
#[test]
fn a_daemon_without_vehicles_serves_the_world() {
    let demo = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/default.toml"),
    )
    .unwrap();
    let cfg = demo.split("[[vehicles]]").next().unwrap().to_string();
    let (ok, err) = config_check("no-vehicles.toml", &cfg);
    assert!(ok, "{err}");
    let d = Daemon::with_config("no-vehicles.toml", &cfg);
    let (code, v) = d.http("GET", "/vehicles", None);
    assert_eq!((code, v), (200, serde_json::json!([])));
    let (code, e) = d.http("POST", "/vehicles/drone1/land", Some(""));
    assert_eq!(
        (code, e["error"].as_str()),
        (404, Some("unknown_vehicle")),
        "{e}"
    );
    common::wait_until(
        "the wand in the world",
        20,
        Duration::from_millis(100),
        || {
            let (_, w) = d.http("GET", "/world", None);
            w["bodies"]
                .as_array()
                .is_some_and(|b| b.iter().any(|b| b["name"] == "wand"))
        },
    );
    let (code, text) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    assert_eq!(code, 200);
    assert!(text.contains("fieldpilot_mocap_frames_total"), "{text}");
    let (code, page) = common::http_text(&d.addr, "GET", "/", None);
    assert_eq!(code, 200);
    assert!(page.contains("<html"), "{page}");
}

#[test]
fn logs_can_be_json_lines_filtered_by_module() {
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_fieldpilot"))
        .args(["run", "--listen", "127.0.0.1:0"])
        .env("FIELDPILOT_LOG_FORMAT", "json")
        .env("FIELDPILOT_LOG", "warn,fieldpilot::link=info")
        .env_remove("FIELDPILOT_API_TOKEN")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let err = child.stderr.take().unwrap();
    let _kill = common::Killed(child);
    use std::io::BufRead as _;
    // The first line is the link's "vehicle detected" (info, fieldpilot::link) as JSON: the
    // NatNet client's "connected" (info, fieldpilot::mocap), logged about a second earlier, was
    // filtered out at warn.
    let line = std::io::BufReader::new(err)
        .lines()
        .next()
        .unwrap()
        .unwrap();
    let v: Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("{line}: {e}"));
    assert_eq!(v["level"], "INFO", "{v}");
    assert!(
        v["target"]
            .as_str()
            .unwrap()
            .starts_with("fieldpilot::link"),
        "{v}"
    );
    assert!(v["fields"]["message"].is_string(), "{v}");
}

#[test]
fn openapi_describes_every_route_from_the_types() {
    let d = start();
    let (code, doc) = http(&d, "GET", "/openapi.json", None);
    assert_eq!(code, 200);
    assert_eq!(doc["openapi"], "3.1.0");
    let paths = doc["paths"].as_object().unwrap();
    assert!(paths.len() >= 14, "{}", paths.len());
    for (path, ops) in paths {
        for (method, op) in ops.as_object().unwrap() {
            let concrete = path
                .trim_start_matches("/api/v1")
                .replace("{name}", "drone1")
                .replace("{id}", "999");
            if concrete == "/events" {
                continue; // a stream: checked in the_demo_flies_through_the_api
            }
            let body = op.get("requestBody").map(|_| "{\"bogus\": 1}");
            let (code, v) = http(&d, &method.to_uppercase(), &concrete, body);
            // Routed: never 405, and a 404 only as the API's own JSON error.
            assert_ne!(code, 405, "{method} {path}");
            assert!(
                code != 404 || v["error"].is_string(),
                "{method} {path} is not routed"
            );
            if body.is_some() {
                // deny_unknown_fields in the schema and in the handler alike.
                let schema = &op["requestBody"]["content"]["application/json"]["schema"];
                assert_eq!(schema["additionalProperties"], false, "{method} {path}");
                assert!(code == 422 || code == 404, "{method} {path}: {code} {v}");
            }
        }
    }
    let vehicle = &paths["/api/v1/vehicles/{name}"]["get"]["responses"]["200"]["content"]
        ["application/json"]["schema"];
    let (_, live) = http(&d, "GET", "/vehicles/drone1", None);
    let documented: Vec<&String> = vehicle["properties"].as_object().unwrap().keys().collect();
    let sent: Vec<&String> = live.as_object().unwrap().keys().collect();
    assert_eq!(documented, sent, "the schema lists exactly the fields sent");
    let takeoff = &paths["/api/v1/vehicles/{name}/takeoff"]["post"]["requestBody"]["content"]
        ["application/json"]["schema"];
    assert_eq!(takeoff["required"], serde_json::json!(["altitude_m"]));
    let track = &paths["/api/v1/vehicles/{name}/track"]["post"]["requestBody"]["content"]
        ["application/json"]["schema"];
    assert_eq!(track["required"], serde_json::json!(["target"]));
    // Exactly one of the three target forms, with the handler's ranges.
    let forms = track["properties"]["target"]["oneOf"].as_array().unwrap();
    assert_eq!(forms.len(), 3);
    assert!(forms[2]["properties"]["loop"].is_object());
    assert_eq!(forms[1]["properties"]["point"]["items"]["maximum"], 100.0);
    assert_eq!(track["properties"]["standoff_m"]["maximum"], 10.0);
    assert_eq!(takeoff["properties"]["altitude_m"]["minimum"], 0.2);
    assert_eq!(takeoff["properties"]["altitude_m"]["maximum"], 10.0);
    let stop = &paths["/api/v1/vehicles/{name}/emergency-stop"]["post"]["requestBody"]["content"]
        ["application/json"]["schema"];
    assert_eq!(stop["properties"]["confirm"]["const"], true);
    // The real content types, and 204 without a body.
    assert!(
        paths["/api/v1/metrics"]["get"]["responses"]["200"]["content"]["text/plain"].is_object()
    );
    assert!(
        paths["/api/v1/events"]["get"]["responses"]["200"]["content"]["text/event-stream"]
            .is_object()
    );
    let deleted = &paths["/api/v1/obstacles/{id}"]["delete"]["responses"]["204"];
    assert!(
        deleted.is_object() && deleted.get("content").is_none(),
        "{deleted}"
    );
    // No token here: no security requirement, no 401.
    assert!(doc.get("components").is_none());
    assert!(paths["/api/v1/vehicles/{name}/land"]["post"]
        .get("security")
        .is_none());
}

/// The demo with flight logs into a fresh directory of its own.
fn logging_daemon(name: &str) -> (Daemon, std::path::PathBuf) {
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("{name}-logs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let base = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/default.toml"),
    )
    .unwrap();
    let toml = format!("log_dir = {:?}\n{base}", dir.display().to_string());
    (Daemon::with_config(&format!("{name}.toml"), &toml), dir)
}

/// The only flight log in `dir`: (time_s, mode, pos_d) of every complete row.
fn flight_log(dir: &std::path::Path) -> Vec<(f64, String, f64)> {
    let csvs: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "csv"))
        .collect();
    assert_eq!(csvs.len(), 1, "one flight, one log: {csvs:?}");
    assert!(csvs[0].with_extension("json").exists());
    std::fs::read_to_string(&csvs[0])
        .unwrap()
        .lines()
        .skip(1)
        .filter(|l| l.split(',').count() == 18) // a torn last line is not a row
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            (
                f[0].parse().unwrap(),
                f[1].to_string(),
                f[4].parse().unwrap(),
            )
        })
        .collect()
}

/// Waits for the daemon process to exit by itself.
fn exit_status(d: &mut Daemon, secs: u64) -> std::process::ExitStatus {
    let end = Instant::now() + Duration::from_secs(secs);
    loop {
        if let Some(s) = d.process.0.try_wait().unwrap() {
            return s;
        }
        assert!(Instant::now() < end, "the daemon did not exit in {secs} s");
        std::thread::sleep(Duration::from_millis(20)); // a child's exit has no event to await here
    }
}

#[test]
fn sigterm_lands_the_vehicle_flushes_the_log_and_exits_0() {
    let (mut d, dir) = logging_daemon("sigterm");
    let mut ev = d.events();
    common::take_off(&d, &mut ev, "drone1", 1.0);
    let pid = d.process.0.id().to_string();
    let sent = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    assert!(sent.success());
    // It lands first (the SSE stream shows it), then exits 0.
    ev.mode("drone1", "landing", 10.0);
    let status = exit_status(&mut d, 40);
    assert_eq!(status.code(), Some(0), "exit status {status}");
    let rows = flight_log(&dir);
    let modes: Vec<&str> = rows.iter().map(|r| r.1.as_str()).collect();
    for m in ["taking_off", "hovering", "landing"] {
        assert!(modes.contains(&m), "{m} missing from the log");
    }
    let (t, mode, down) = rows.last().unwrap().clone();
    assert_eq!(mode, "landing", "the log ends with the landing");
    assert!(
        down > -0.15,
        "the last row is on the floor: pos_d {down} at {t} s"
    );
    println!(
        "SIGTERM: landed and exited 0; the log holds {} rows, the last at {down:.3} m down",
        rows.len()
    );
}

#[test]
fn kill_9_loses_at_most_the_last_second_of_the_log() {
    let (mut d, dir) = logging_daemon("kill9");
    let mut ev = d.events();
    common::ready_to_take_off(&mut ev, "drone1");
    let asked = Instant::now();
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/takeoff",
        Some("{\"altitude_m\": 1.0}"),
    );
    assert_eq!(code, 200, "{e}");
    // Fly a few seconds (hovering), then SIGKILL: no chance to flush anything.
    let end = Instant::now() + Duration::from_secs(4);
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        ev.next(left);
    }
    d.process.0.kill().unwrap();
    let killed = Instant::now();
    d.process.0.wait().unwrap();
    let rows = flight_log(&dir);
    let logged = rows.last().unwrap().0 - rows[0].0;
    // The log opened after `asked`: what it covers vs what it could have covered.
    let lost = (killed - asked).as_secs_f64() - logged;
    println!(
        "kill -9: {} rows covering {logged:.2} s of a {:.2} s flight on disk (lost at most {lost:.2} s)",
        rows.len(),
        (killed - asked).as_secs_f64()
    );
    assert!(lost <= 1.0, "lost {lost:.2} s of log");
    assert!(rows.iter().any(|r| r.1 == "hovering"));
}

#[test]
fn garbage_and_foreign_mavlink_on_the_vehicle_socket_are_counted_and_ignored() {
    let d = start();
    let v = wait_for(&d, "landed and linked", 20, |v| {
        v["mode"] == "landed" && v["link"]["connected"] == true
    });
    // The daemon says where its link to drone1 listens; noise goes there.
    let local = v["link"]["local_address"].as_str().expect("a UDP link");
    let port: u16 = local.rsplit(':').next().unwrap().parse().unwrap();
    let to = std::net::SocketAddr::from(([127, 0, 0, 1], port));
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let noise = b"\x00\x01not mavlink \xfd\x05 and a truncated frame";
    for _ in 0..3 {
        s.send_to(noise, to).unwrap();
    }
    // A well-formed heartbeat from a system the daemon does not fly (a second mock autopilot's).
    s.send_to(&autopilot_heartbeat(42), to).unwrap();
    let want = 3 * noise.len() as u64;
    let v = wait_for(&d, "the rejections counted", 10, |v| {
        v["link"]["garbage_bytes"].as_u64() >= Some(want)
            && v["link"]["foreign_messages"].as_u64() >= Some(1)
    });
    assert_eq!(
        v["link"]["garbage_bytes"], want,
        "every bad byte, no more: {v}"
    );
    assert_eq!(v["link"]["connected"], true);
    let (_, metrics) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    assert!(
        metrics.contains(&format!(
            "fieldpilot_vehicle_link_garbage_bytes_total{{vehicle=\"drone1\"}} {want}"
        )),
        "{metrics}"
    );
    // Nothing else changed: the vehicle still flies.
    let mut ev = d.events();
    common::take_off(&d, &mut ev, "drone1", 1.0);
    let (code, e) = d.http("POST", "/vehicles/drone1/land", Some("{}"));
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "landed", 30.0);
}

/// The daemon on a `udpin` link (the vehicle sends to it, as a PX4 `MAV_x_CONFIG` towards a
/// ground station does), a separate mock lab whose vehicle sends to that port, and a program on
/// the same network flooding heartbeats at 1 kHz from another port — a foreign system and the
/// vehicle's own system id: the hovering vehicle keeps hovering at its altitude, the attacker
/// receives nothing, and the daemon counts both kinds.
#[test]
fn a_udpin_link_flooded_by_foreign_and_spoofed_heartbeats_keeps_its_vehicle() {
    use std::io::BufRead;
    // The daemon's link port, chosen before either process starts (each needs the other's).
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut mock = std::process::Command::new(common::BIN)
        .args(["mock", "--natnet", "127.0.0.1:0", "--natnet-data-port", "0"])
        .args(["--mavlink", &format!("udpout:127.0.0.1:{port}")])
        .args(["--flavour", "px4", "--position-source", "external"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(mock.stdout.take().unwrap()).lines();
    let natnet = lines
        .by_ref()
        .map_while(Result::ok)
        .find_map(|l| {
            l.strip_prefix("mock rig: NatNet ")
                .and_then(|r| r.split_whitespace().nth(2).map(str::to_string))
        })
        .expect("the mock rig's address");
    std::thread::spawn(move || lines.for_each(drop));
    let _mock = common::Killed(mock);
    let cfg = std::fs::read_to_string(format!(
        "{}/config/docker-mock-lab.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap()
    .replace("172.28.0.11:1510", &natnet)
    .replace(
        "udpout:172.28.0.11:14540",
        &format!("udpin:127.0.0.1:{port}"),
    )
    .replace("0.0.0.0:0", "127.0.0.1:0");
    assert!(cfg.contains("udpin:127.0.0.1:"), "{cfg}");
    let d = Daemon::with_config("udpin-flood.toml", &cfg);
    let mut ev = d.events();
    common::take_off(&d, &mut ev, "drone1", 1.0);
    let v = wait_for(&d, "linked and pinned", 10, |v| {
        v["link"]["peer_address"].is_string()
    });
    let vehicle_addr = v["link"]["peer_address"].as_str().unwrap().to_string();

    let (foreign, spoofed) = (autopilot_heartbeat(99), autopilot_heartbeat(1));
    let attacker = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    attacker.set_nonblocking(true).unwrap();
    let to = std::net::SocketAddr::from(([127, 0, 0, 1], port));
    let t0 = Instant::now();
    let mut sent = 0u32;
    let mut lowest = f64::INFINITY;
    while t0.elapsed() < Duration::from_secs(3) {
        for f in [&foreign, &spoofed] {
            let _ = attacker.send_to(f, to);
        }
        sent += 1;
        if sent.is_multiple_of(100) {
            let (_, v) = http(&d, "GET", "/vehicles/drone1", None);
            assert_eq!(v["mode"], "hovering", "{v}");
            lowest = lowest.min(-v["position_ned"][2].as_f64().unwrap_or(0.0));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let v = wait_for(&d, "the flood counted", 5, |v| {
        v["link"]["spoofed_messages"].as_u64() >= Some(1000)
            && v["link"]["foreign_messages"].as_u64() >= Some(1000)
    });
    println!(
        "udpin flood: {sent} pairs sent in 3 s, counted {} spoofed and {} foreign; lowest altitude {lowest:.2} m",
        v["link"]["spoofed_messages"], v["link"]["foreign_messages"]
    );
    assert_eq!(v["mode"], "hovering");
    assert_eq!(
        v["link"]["peer_address"],
        vehicle_addr.as_str(),
        "never diverted"
    );
    assert!(lowest > 0.8, "kept its altitude: lowest {lowest} m");
    let mut buf = [0u8; 2048];
    assert!(
        attacker.recv_from(&mut buf).is_err(),
        "the attacker received nothing"
    );
    let (code, e) = http(&d, "POST", "/vehicles/drone1/land", None);
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "landed", 30.0);
}

/// A PX4 mock autopilot's HEARTBEAT from system `sys`, as one MAVLink 2 frame.
fn autopilot_heartbeat(sys: u8) -> Vec<u8> {
    use fieldpilot::mock::vehicle::{Autopilot, VehicleConfig};
    let ap = Autopilot::new(VehicleConfig {
        system_id: sys,
        ..VehicleConfig::new(fieldpilot::link::flavour::Flavour::Px4)
    });
    let mut frame = Vec::new();
    mavlink::write_versioned_msg(
        &mut frame,
        mavlink::MavlinkVersion::V2,
        mavlink::MavHeader {
            system_id: u32::from(sys),
            component_id: 1,
            sequence: 0,
        },
        &ap.heartbeat(),
    )
    .unwrap();
    frame
}

/// A router in front of a swarm, as mavlink-router or `MAVProxy --out` would be on a lab's
/// companion PC: what the vehicles send to its vehicle side leaves for the daemon from its one
/// ground-station-side socket, and whatever the daemon sends is handed to every vehicle it has
/// heard (a vehicle must pick out what is addressed to it).
struct Router {
    /// Where the vehicles send.
    vehicle_side: std::net::SocketAddr,
    /// The address the daemon sees every vehicle's frames come from.
    gcs_side: std::net::SocketAddr,
    done: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl Router {
    fn start(to: std::net::SocketAddr) -> Router {
        use std::net::UdpSocket;
        use std::sync::atomic::{AtomicBool, Ordering};
        use std::sync::{Arc, Mutex};
        let v = UdpSocket::bind("127.0.0.1:0").unwrap();
        let g = UdpSocket::bind("127.0.0.1:0").unwrap();
        for s in [&v, &g] {
            s.set_read_timeout(Some(Duration::from_millis(100)))
                .unwrap();
        }
        let router = Router {
            vehicle_side: v.local_addr().unwrap(),
            gcs_side: g.local_addr().unwrap(),
            done: Arc::new(AtomicBool::new(false)),
        };
        let heard: Arc<Mutex<Vec<std::net::SocketAddr>>> = Arc::default();
        let (v2, g2, heard2, done) = (
            v.try_clone().unwrap(),
            g.try_clone().unwrap(),
            heard.clone(),
            router.done.clone(),
        );
        std::thread::spawn(move || {
            let mut buf = [0u8; 2048];
            while !done.load(Ordering::Relaxed) {
                if let Ok((n, from)) = v2.recv_from(&mut buf) {
                    let mut h = heard2.lock().unwrap();
                    if !h.contains(&from) {
                        h.push(from);
                    }
                    drop(h);
                    let _ = g2.send_to(&buf[..n], to);
                }
            }
        });
        let done = router.done.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 2048];
            while !done.load(Ordering::Relaxed) {
                if let Ok((n, _)) = g.recv_from(&mut buf) {
                    for to in heard.lock().unwrap().iter() {
                        let _ = v.send_to(&buf[..n], to);
                    }
                }
            }
        });
        router
    }
}

impl Drop for Router {
    fn drop(&mut self) {
        self.done.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

/// Two vehicles behind one router on one `udpin` port: the daemon sorts the frames by system
/// id, so one vehicle takes off while the other stays disarmed on the floor, then both fly and
/// land, each pinned to the router's address.
#[test]
fn two_vehicles_behind_one_router_share_a_udpin_port() {
    use std::io::BufRead;
    let port = std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let router = Router::start(std::net::SocketAddr::from(([127, 0, 0, 1], port)));
    let mut mock = std::process::Command::new(common::BIN)
        .args(["mock", "--natnet", "127.0.0.1:0", "--natnet-data-port", "0"])
        .args(["--mavlink", &format!("udpout:{}", router.vehicle_side)])
        .args(["--vehicles", "2", "--shared-port", "--flavour", "px4"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = std::io::BufReader::new(mock.stdout.take().unwrap()).lines();
    let natnet = lines
        .by_ref()
        .map_while(Result::ok)
        .find_map(|l| {
            l.strip_prefix("mock rig: NatNet ")
                .and_then(|r| r.split_whitespace().nth(2).map(str::to_string))
        })
        .expect("the mock rig's address");
    std::thread::spawn(move || lines.for_each(drop));
    let _mock = common::Killed(mock);
    let link = |sys: u8| {
        format!(
            "[[vehicles]]\nname = \"drone{sys}\"\nflavour = \"px4\"\n[vehicles.link]\naddress = \"udpin:127.0.0.1:{port}\"\ntarget_system = {sys}\n"
        )
    };
    let cfg = format!(
        "rate_hz = 50.0\n[api]\nlisten = \"127.0.0.1:0\"\n[mocap.source]\nkind = \"natnet\"\nserver = \"{natnet}\"\nbind = \"127.0.0.1:0\"\nup_axis = \"y\"\n\
         [[mocap.world.bodies]]\nname = \"drone1\"\nrole = \"vehicle\"\n[[mocap.world.bodies]]\nname = \"drone2\"\nrole = \"vehicle\"\n{}{}",
        link(1),
        link(2)
    );
    let d = Daemon::with_config("shared-udpin.toml", &cfg);
    let mut ev = d.events();
    let s = common::take_off(&d, &mut ev, "drone2", 1.0);
    let gcs_side = router.gcs_side.to_string();
    for name in ["drone1", "drone2"] {
        let v = s.vehicle(name);
        assert_eq!(v["link"]["peer_address"], gcs_side.as_str(), "{name}: {v}");
        assert_eq!(v["link"]["spoofed_messages"], 0, "{name}: {v}");
    }
    // drone1 heard none of drone2's commands: still disarmed on the floor.
    let v1 = s.vehicle("drone1");
    assert_eq!(v1["mode"], "landed", "{v1}");
    assert_eq!(v1["armed"], false, "{v1}");
    let z1 = s.pos("drone1").expect("drone1's pose")[2];
    assert!(z1.abs() < 0.1, "drone1 on the floor: z {z1}");
    let z2 = s.pos("drone2").expect("drone2's pose")[2];
    assert!(-z2 > 0.8, "drone2 hovering: z {z2}");
    // Now both fly, and both land.
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/takeoff",
        Some("{\"altitude_m\": 1.5}"),
    );
    assert_eq!(code, 200, "{e}");
    let s = ev.mode("drone1", "hovering", 40.0);
    assert_eq!(s.mode("drone2"), "hovering");
    for name in ["drone1", "drone2"] {
        let (code, e) = d.http("POST", &format!("/vehicles/{name}/land"), Some("{}"));
        assert_eq!(code, 200, "{name}: {e}");
    }
    ev.mode("drone1", "landed", 30.0);
    ev.mode("drone2", "landed", 30.0);
}

/// The mocap source opens its socket on its own thread; a port another program holds (say, a
/// second NatNet client on the lab PC) still stops the daemon at start, naming the address,
/// instead of a daemon that never sees a pose: for fieldpilot-json, NatNet and QTM alike.
#[test]
fn a_mocap_port_in_use_stops_the_daemon_at_start_and_names_it() {
    let held = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let bind = held.local_addr().unwrap();
    for kind in ["json", "natnet", "qtm"] {
        let src = format!(
            "[mocap.source]\nkind = \"{kind}\"\nserver = \"127.0.0.1:9\"\nbind = \"{bind}\"\n[[mocap.world.bodies]]\nname = \"a\"\nrole = \"vehicle\"\n[[vehicles]]\nname = \"a\"\nlink.address = \"udpout:127.0.0.1:9\"\n"
        );
        let p = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("mocap-port-in-use-{kind}.toml"));
        std::fs::write(&p, src).unwrap();
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_fieldpilot"))
            .env_remove("FIELDPILOT_API_TOKEN")
            .args(["run", "--listen", "127.0.0.1:0", "--config"])
            .arg(&p)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        let t0 = std::time::Instant::now();
        let status = loop {
            if let Some(s) = child.try_wait().unwrap() {
                break s;
            }
            if t0.elapsed() > std::time::Duration::from_secs(20) {
                let _ = child.kill();
                panic!("{kind}: the daemon kept running without its mocap socket");
            }
            std::thread::sleep(std::time::Duration::from_millis(50));
        };
        let mut err = String::new();
        std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
        assert!(!status.success(), "{kind}: {err}");
        assert!(
            err.contains(&bind.to_string()),
            "{kind}: the address is not named: {err}"
        );
    }
    drop(held);
}

fn loop_priority_metric(d: &Daemon) -> f64 {
    let (code, text) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    assert_eq!(code, 200);
    text.lines()
        .find_map(|l| l.strip_prefix("fieldpilot_loop_realtime_priority "))
        .and_then(|v| v.trim().parse().ok())
        .expect("fieldpilot_loop_realtime_priority in /metrics")
}

/// `realtime_priority`: where the OS allows it, the loop's thread — and only it — runs
/// SCHED_FIFO at that priority (the kernel's own report), and `/metrics` says so; where the OS
/// refuses (no CAP_SYS_NICE, RLIMIT_RTPRIO 0), the daemon says 0 and flies at normal priority.
/// Either way the API is served on a thread of its own (`fieldpilot-api`), at normal priority.
#[test]
fn the_loop_thread_runs_sched_fifo_where_the_os_allows_it() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let demo = std::fs::read_to_string(root.join("config/default.toml")).unwrap();
    let path = common::temp_file("realtime.toml", &format!("realtime_priority = 7\n{demo}"));
    let args = ["--config", path.to_str().unwrap()];
    let check = |d: &Daemon, expect_refused: bool| {
        let pid = d.process.0.id();
        let got = loop_priority_metric(d);
        let (policy, priority) =
            common::thread_sched(pid, "fieldpilot-loop").expect("the loop thread");
        if got > 0.0 {
            assert!(!expect_refused, "granted without the privilege");
            assert_eq!(got, 7.0);
            assert_eq!(
                (policy, priority),
                (1, 7),
                "SCHED_FIFO at 7, as the kernel says"
            );
            let others = common::thread_sched(pid, "tokio-rt-worker").expect("a runtime thread");
            assert_eq!(others, (0, 0), "the runtime's threads run normally");
        } else {
            assert_eq!((policy, priority), (0, 0), "refused: normal scheduling");
            println!("realtime_priority refused here (not privileged)");
        }
        assert_eq!(
            common::thread_sched(pid, "fieldpilot-api"),
            Some((0, 0)),
            "the API on its own thread, at normal priority"
        );
        let mut ev = d.events();
        common::take_off(d, &mut ev, "drone1", 1.0);
    };
    check(&Daemon::start(&args, None), false);
    // Without the privilege, forced: no CAP_SYS_NICE, an RTPRIO limit of 0 (where the tools are
    // there and this runs as root; otherwise the start above was already the unprivileged case).
    let root_user = std::fs::read_to_string("/proc/self/status")
        .unwrap_or_default()
        .lines()
        .any(|l| l.starts_with("Uid:") && l.split_whitespace().nth(1) == Some("0"));
    let tools = ["prlimit", "setpriv"].iter().all(|t| {
        std::process::Command::new(t)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success())
    });
    if root_user && tools {
        let wrapper = [
            "prlimit",
            "--rtprio=0:0",
            "--",
            "setpriv",
            "--inh-caps=-sys_nice",
            "--bounding-set=-sys_nice",
            "--",
        ];
        check(&Daemon::start_under(&wrapper, &args, None, &[]), true);
    }
}
