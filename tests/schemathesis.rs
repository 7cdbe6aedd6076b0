//! schemathesis (PyPI, pinned in CI's virtualenv) against the running daemon, with and without a
//! token: it reads `/api/v1/openapi.json`, generates requests from it (examples, coverage,
//! fuzzing and stateful phases, bounded), and checks that no request is answered with an
//! undocumented server error, that every status, content type and response body is the one the
//! document states, and that a 503 carries its `Retry-After`. The event stream is left out (it
//! never ends). The only 5xx allowed (`tests/schemathesis/schemathesis.toml`) is the documented
//! 503 with `Retry-After`, for the daemon's own passing state: a client's mistake is a 4xx.
//!
//! Needs `st` from schemathesis 4.32.5 beside `FIELDPILOT_PEER_PYTHON` (else on PATH);
//! `FIELDPILOT_SCHEMATHESIS_TESTS=1` (CI) makes it mandatory, elsewhere it says loudly that it
//! skipped.

mod common;

use common::Daemon;
use std::io::Write as _;
use std::path::PathBuf;
use std::process::{Command, Stdio};

fn schemathesis() -> Option<PathBuf> {
    let st = std::env::var_os("FIELDPILOT_PEER_PYTHON")
        .map(PathBuf::from)
        .and_then(|py| py.parent().map(|d| d.join("st")))
        .filter(|p| p.exists())
        .unwrap_or_else(|| PathBuf::from("st"));
    let ok = Command::new(&st)
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success() && String::from_utf8_lossy(&o.stdout).contains("4.32.5"));
    if ok {
        return Some(st);
    }
    let why = format!(
        "{} is not schemathesis 4.32.5 (pip install schemathesis==4.32.5, or set FIELDPILOT_PEER_PYTHON to a virtualenv's python that has it)",
        st.display()
    );
    if std::env::var("FIELDPILOT_SCHEMATHESIS_TESTS").as_deref() == Ok("1") {
        panic!("FIELDPILOT_SCHEMATHESIS_TESTS=1 but {why}");
    }
    let _ = writeln!(
        std::io::stderr(),
        "\n*** SKIPPED tests/schemathesis.rs: {why}. Set FIELDPILOT_SCHEMATHESIS_TESTS=1 to make it mandatory (CI does). ***\n"
    );
    None
}

fn run(st: &PathBuf, token: Option<&str>) {
    let d = Daemon::start(&[], token);
    d.events().mode("drone1", "landed", 20.0);
    let config = format!(
        "{}/tests/schemathesis/schemathesis.toml",
        env!("CARGO_MANIFEST_DIR")
    );
    let mut cmd = Command::new(st);
    cmd.arg("--config-file")
        .arg(&config)
        .arg("run")
        .arg(format!("http://{}/api/v1/openapi.json", d.addr))
        .args([
            "--checks",
            "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance,response_headers_conformance",
            "--exclude-path",
            "/api/v1/events",
            "--max-examples",
            "15",
            "--seed",
            "1",
            "--request-timeout",
            "20",
            "--max-time",
            "45",
        ])
        .current_dir(env!("CARGO_TARGET_TMPDIR"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    if let Some(t) = token {
        cmd.args(["--header", &format!("Authorization: Bearer {t}")]);
    }
    let out = cmd.output().expect("run schemathesis");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: Vec<&str> = text.lines().rev().take(25).collect();
    let _ = writeln!(
        std::io::stderr(),
        "{}",
        summary.into_iter().rev().collect::<Vec<_>>().join("\n")
    );
    assert!(
        out.status.success(),
        "schemathesis found failures (token: {}):\n{text}",
        token.is_some()
    );
    assert!(text.contains("passed"), "{text}");
}

#[test]
fn schemathesis_finds_nothing_without_a_token() {
    if let Some(st) = schemathesis() {
        run(&st, None);
    }
}

#[test]
fn schemathesis_finds_nothing_with_a_token() {
    if let Some(st) = schemathesis() {
        run(&st, Some("schemathesis-token"));
    }
}
