//! `GET /api/v1/metrics` read by a Prometheus text parser the project did not write: the
//! official Python client's (`prometheus_client.parser`, PyPI, pinned in CI's virtualenv). The
//! daemon runs the mock lab with two vehicles, one of them hovering, so that every kind of
//! family has samples; the parser must take the whole exposition, every family must come as
//! one group with its declared type (the format's rule: all lines of a metric together, one
//! `TYPE` line), and the values must be the vehicles' own state.
//!
//! Needs `prometheus_client` beside `FIELDPILOT_PEER_PYTHON` (else `python3`);
//! `FIELDPILOT_MOCAP_PEER_TESTS=1` (CI) makes it mandatory, elsewhere it says loudly that it
//! skipped.

mod common;

use common::Daemon;
use serde_json::Value;
use std::io::Write as _;
use std::path::Path;
use std::process::{Command, Stdio};

/// Parses the exposition with `prometheus_client` and prints every family as JSON: name, type,
/// samples (name, labels, value). A malformed exposition makes the parser raise.
const PARSE: &str = r#"
import json, sys
from prometheus_client.parser import text_string_to_metric_families
text = sys.stdin.read()
out = []
for f in text_string_to_metric_families(text):
    out.append({"name": f.name, "type": f.type,
                "samples": [[s.name, s.labels, s.value] for s in f.samples]})
print(json.dumps(out))
"#;

fn parse(py: &Path, text: &str) -> Vec<Value> {
    let mut child = Command::new(py)
        .args(["-c", PARSE])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run the parser");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(text.as_bytes())
        .expect("write the exposition");
    let out = child.wait_with_output().expect("the parser's output");
    assert!(
        out.status.success(),
        "prometheus_client refused the exposition: {}\n{text}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice::<Value>(&out.stdout)
        .expect("the parser's JSON")
        .as_array()
        .cloned()
        .expect("a list of families")
}

/// The value of the sample `name` with `labels` (all of them), if there is one.
fn value(families: &[Value], name: &str, labels: &[(&str, &str)]) -> Option<f64> {
    families
        .iter()
        .flat_map(|f| f["samples"].as_array().cloned().unwrap_or_default())
        .find(|s| s[0] == name && labels.iter().all(|(k, v)| s[1][*k].as_str() == Some(*v)))
        .and_then(|s| s[2].as_f64())
}

#[test]
fn the_official_prometheus_parser_reads_every_family_once_with_its_type() {
    let Some(py) = common::python_with(
        &["FIELDPILOT_PEER_PYTHON"],
        "prometheus_client",
        "tests/prometheus.rs (prometheus_client parses /metrics)",
        "FIELDPILOT_MOCAP_PEER_TESTS",
    ) else {
        return;
    };
    let cfg =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/default.toml"))
            .expect("config/default.toml")
            + "\n[[vehicles]]\nname = \"drone2\"\n";
    let d = Daemon::with_config("prometheus-two.toml", &cfg);
    let mut ev = d.events();
    ev.mode("drone2", "landed", 30.0);
    common::take_off(&d, &mut ev, "drone1", 1.0);
    // A refused command, so that the rejection counter has a sample.
    let (code, _) = d.http(
        "POST",
        "/vehicles/drone2/track",
        Some("{\"target\": {\"point\": [0, 0, -1]}}"),
    );
    assert_eq!(code, 409, "tracking a landed vehicle is refused");
    let (code, text) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    assert_eq!(code, 200);
    let families = parse(&py, &text);

    // One group per family: a name the parser yields twice was split by other lines.
    let mut names: Vec<&str> = families.iter().filter_map(|f| f["name"].as_str()).collect();
    let all = names.len();
    names.sort_unstable();
    names.dedup();
    assert_eq!(
        names.len(),
        all,
        "a family comes in more than one group: {families:#?}"
    );
    // Every family declared (none "unknown"), with the type it is.
    let kind = |n: &str| {
        families
            .iter()
            .find(|f| f["name"] == n)
            .and_then(|f| f["type"].as_str())
            .unwrap_or_else(|| panic!("no family {n} in {names:?}"))
            .to_string()
    };
    let untyped: Vec<_> = families
        .iter()
        .filter(|f| f["type"] == "unknown")
        .map(|f| &f["name"])
        .collect();
    assert!(untyped.is_empty(), "families without a TYPE: {untyped:?}");
    assert_eq!(kind("fieldpilot_vehicle_armed"), "gauge");
    assert_eq!(kind("fieldpilot_tick_busy_seconds"), "summary");
    assert_eq!(kind("fieldpilot_tick_cpu_seconds"), "summary");
    // (the parser names a counter without its _total suffix)
    assert_eq!(kind("fieldpilot_mocap_frames"), "counter");
    assert_eq!(kind("fieldpilot_api_rejected_commands"), "counter");

    // The values are the vehicles' own state, one series each.
    let v = |name: &str, vehicle: &str| value(&families, name, &[("vehicle", vehicle)]);
    assert_eq!(v("fieldpilot_vehicle_armed", "drone1"), Some(1.0));
    assert_eq!(v("fieldpilot_vehicle_armed", "drone2"), Some(0.0));
    assert_eq!(v("fieldpilot_vehicle_link_connected", "drone2"), Some(1.0));
    assert_eq!(
        value(
            &families,
            "fieldpilot_vehicle_mode",
            &[("vehicle", "drone1"), ("mode", "hovering")]
        ),
        Some(1.0)
    );
    assert_eq!(
        value(
            &families,
            "fieldpilot_vehicle_mode",
            &[("vehicle", "drone2"), ("mode", "landed")]
        ),
        Some(1.0)
    );
    let busy_p99 = value(
        &families,
        "fieldpilot_tick_busy_seconds",
        &[("quantile", "0.99")],
    )
    .expect("step work p99");
    assert!(busy_p99 > 0.0 && busy_p99 < 1.0, "{busy_p99}");
    let steps = value(&families, "fieldpilot_tick_busy_seconds_count", &[]).expect("step count");
    assert!(steps > 10.0, "{steps}");
    // A step's CPU time is never more than its wall time: the CPU time is measured in one step
    // of four, so its median is within the steps' spread of wall times.
    let cpu_p50 = value(
        &families,
        "fieldpilot_tick_cpu_seconds",
        &[("quantile", "0.5")],
    )
    .expect("step CPU p50");
    assert!(
        cpu_p50 > 0.0 && cpu_p50 <= busy_p99 * 1.01 + 1e-5,
        "{cpu_p50} vs {busy_p99}"
    );
    let cpu_steps =
        value(&families, "fieldpilot_tick_cpu_seconds_count", &[]).expect("CPU sample count");
    assert!(
        (cpu_steps - steps / 4.0).abs() <= 2.0,
        "{cpu_steps} CPU samples for {steps} steps"
    );
    let latency = value(
        &families,
        "fieldpilot_mocap_to_setpoint_seconds",
        &[("vehicle", "drone1"), ("quantile", "0.5")],
    )
    .expect("drone1's mocap → setpoint p50");
    assert!(latency > 0.0 && latency < 0.1, "{latency}");
    let waits = value(&families, "fieldpilot_mocap_read_wait_seconds_count", &[]);
    assert!(
        waits.is_some_and(|n| n > 10.0),
        "the mocap datagrams' waits in their socket: {waits:?}"
    );
    // The mock rig is NatNet: each frame's transmit time on its clock judges the network's
    // delay (a sample of the arrival jitter), its latency the rest.
    let jitter = value(
        &families,
        "fieldpilot_mocap_arrival_jitter_seconds_count",
        &[],
    );
    assert!(
        jitter.is_some_and(|n| n > 10.0),
        "NatNet frames timed by their transmit time: {jitter:?}"
    );
    assert!(value(&families, "fieldpilot_mocap_frames_total", &[]).is_some_and(|n| n > 10.0));
    assert!(
        value(&families, "fieldpilot_api_rejected_commands_total", &[]).is_some_and(|n| n >= 1.0),
        "the refused track is counted"
    );
}
