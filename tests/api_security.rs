//! The API beside a browser and on a shared network, tried as an attacker's page or program would,
//! against the real daemon over loopback: cross-site "simple" requests (text/plain, an HTML form,
//! a foreign Origin) on every mutating endpoint are refused and change nothing; a DNS-rebinding
//! Host is refused, reads included; same-origin JSON works; every error is JSON; the token is
//! checked as RFC 9110 says; the connection and event-stream limits answer 503 JSON.

mod common;

use common::Daemon;
use serde_json::Value;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::Duration;

/// A raw HTTP/1.1 request with the given extra header lines: (status, headers, body).
fn raw(
    addr: &str,
    method: &str,
    path: &str,
    headers: &[&str],
    body: &str,
) -> (u16, String, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    let mut req = format!("{method} {path} HTTP/1.1\r\nConnection: close\r\n");
    if !headers
        .iter()
        .any(|h| h.to_ascii_lowercase().starts_with("host:"))
    {
        req.push_str(&format!("Host: {addr}\r\n"));
    }
    for h in headers {
        req.push_str(h);
        req.push_str("\r\n");
    }
    req.push_str(&format!("Content-Length: {}\r\n\r\n{body}", body.len()));
    s.write_all(req.as_bytes()).unwrap();
    let mut resp = String::new();
    let _ = s.read_to_string(&mut resp);
    let (head, body) = resp.split_once("\r\n\r\n").unwrap_or((&resp, ""));
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("no status in {resp:?}"));
    (status, head.to_ascii_lowercase(), body.to_string())
}

fn json_error(head: &str, body: &str) -> Value {
    assert!(
        head.contains("content-type: application/json"),
        "an error must be JSON: {head}\n{body}"
    );
    let v: Value = serde_json::from_str(body).unwrap_or_else(|e| panic!("{e}: {body:?}"));
    assert!(v["error"].is_string() && v["message"].is_string(), "{v}");
    v
}

/// Every mutating endpoint with a body that would act if accepted.
const MUTATING: &[(&str, &str, &str)] = &[
    (
        "POST",
        "/api/v1/vehicles/drone1/takeoff",
        r#"{"altitude_m": 1.0}"#,
    ),
    ("POST", "/api/v1/vehicles/drone1/hover", "{}"),
    ("POST", "/api/v1/vehicles/drone1/land", "{}"),
    (
        "POST",
        "/api/v1/vehicles/drone1/track",
        r#"{"target": {"body": "wand"}}"#,
    ),
    (
        "POST",
        "/api/v1/vehicles/drone1/emergency-stop",
        r#"{"confirm": true}"#,
    ),
    (
        "POST",
        "/api/v1/obstacles",
        r#"{"position_ned": [1, 1, -1], "radius_m": 0.3}"#,
    ),
    (
        "POST",
        "/api/v1/mock/faults",
        r#"{"fault": "mocap_dropout", "target": "drone1", "duration_s": 5}"#,
    ),
];

/// The demo daemon once its mock vehicle is linked and landed.
fn linked(token: Option<&str>) -> Daemon {
    let d = Daemon::start(&[], token);
    d.events().mode("drone1", "landed", 20.0);
    d
}

fn state(d: &Daemon) -> (String, bool, usize) {
    let (_, v) = d.http("GET", "/vehicles/drone1", None);
    let (_, o) = d.http("GET", "/obstacles", None);
    (
        v["mode"].as_str().unwrap_or("").to_string(),
        v["armed"].as_bool().unwrap_or(true),
        o.as_array().map_or(0, Vec::len),
    )
}

#[test]
fn cross_site_requests_are_refused_and_change_nothing() {
    let d = linked(None);
    let before = state(&d);
    assert_eq!(before, ("landed".to_string(), false, 0));
    let evil = "Origin: https://evil.example";
    for &(method, path, body) in MUTATING {
        for (headers, want, what) in [
            // fetch(..., {mode: "no-cors", body}) from another page: text/plain, its Origin.
            (
                vec!["Content-Type: text/plain", evil],
                403,
                "no-cors text/plain",
            ),
            // The same without the Origin (an old browser): text/plain is not JSON.
            (vec!["Content-Type: text/plain"], 415, "text/plain"),
            // An HTML form post.
            (
                vec![
                    "Content-Type: application/x-www-form-urlencoded",
                    "Sec-Fetch-Site: cross-site",
                ],
                403,
                "form",
            ),
            (
                vec!["Content-Type: multipart/form-data; boundary=x"],
                415,
                "multipart form",
            ),
            // JSON from a foreign origin (it would need a preflight, which is refused too).
            (
                vec!["Content-Type: application/json", evil],
                403,
                "foreign JSON",
            ),
            (
                vec!["Content-Type: application/json", "Origin: null"],
                403,
                "sandboxed JSON",
            ),
            // No content type at all.
            (vec![], 415, "no content type"),
        ] {
            let (code, head, resp) = raw(&d.addr, method, path, &headers, body);
            assert_eq!(code, want, "{what} {method} {path}: {resp}");
            json_error(&head, &resp);
        }
        // An empty form post (hover/land took one before).
        let (code, head, resp) = raw(
            &d.addr,
            method,
            path,
            &["Content-Type: application/x-www-form-urlencoded"],
            "",
        );
        assert_eq!(code, 415, "empty form {method} {path}: {resp}");
        json_error(&head, &resp);
        // The preflight a foreign page would need for JSON.
        let (code, head, resp) = raw(
            &d.addr,
            "OPTIONS",
            path,
            &[evil, "Access-Control-Request-Method: POST"],
            "",
        );
        assert_eq!(code, 403, "preflight {path}: {resp}");
        assert!(!head.contains("access-control-allow-origin"), "{head}");
    }
    assert_eq!(state(&d), before, "nothing changed");
    let (_, metrics) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    for reason in ["forbidden_origin", "unsupported_media_type"] {
        assert!(
            metrics.contains(&format!(
                "fieldpilot_api_refused_requests_total{{reason=\"{reason}\"}}"
            )),
            "{reason} counted: {metrics}"
        );
    }

    // Commands without options take an empty JSON-typed body as they take `{}`: the answer is
    // the same (here the landed vehicle's 409 for hover), never a 400 for the missing `{}`.
    for path in [
        "/api/v1/vehicles/drone1/hover",
        "/api/v1/vehicles/drone1/land",
    ] {
        let (with_braces, _, _) = raw(
            &d.addr,
            "POST",
            path,
            &["Content-Type: application/json"],
            "{}",
        );
        let (code, head, resp) = raw(
            &d.addr,
            "POST",
            path,
            &["Content-Type: application/json"],
            "",
        );
        assert_eq!(code, with_braces, "{path}: {resp}");
        assert_ne!(code, 400, "{path}: {resp}");
        if code >= 400 {
            assert_ne!(
                json_error(&head, &resp)["error"],
                "malformed",
                "{path}: {resp}"
            );
        }
        // A body with something in it is still checked.
        for (body, want) in [("{\"x\": 1}", 422), ("{", 400)] {
            let (code, _, resp) = raw(
                &d.addr,
                "POST",
                path,
                &["Content-Type: application/json"],
                body,
            );
            assert_eq!(code, want, "{path} {body}: {resp}");
        }
    }

    // The page's own origin, JSON: accepted (the obstacle is added).
    let own = format!("Origin: http://{}", d.addr);
    let (code, _, resp) = raw(
        &d.addr,
        "POST",
        "/api/v1/obstacles",
        &[
            "Content-Type: application/json; charset=utf-8",
            &own,
            "Sec-Fetch-Site: same-origin",
        ],
        r#"{"position_ned": [1, 1, -1], "radius_m": 0.3}"#,
    );
    assert_eq!(code, 201, "{resp}");
    assert_eq!(state(&d).2, 1);
}

#[test]
fn a_rebinding_host_is_refused_reads_included() {
    let d = linked(None);
    for path in ["/api/v1/vehicles", "/api/v1/world", "/", "/api/v1/events"] {
        let (code, head, resp) = raw(&d.addr, "GET", path, &["Host: attacker.example:8080"], "");
        assert_eq!(code, 421, "{path}: {resp}");
        json_error(&head, &resp);
    }
    let (code, head, resp) = raw(
        &d.addr,
        "POST",
        "/api/v1/vehicles/drone1/takeoff",
        &["Host: attacker.example", "Content-Type: application/json"],
        r#"{"altitude_m": 1.0}"#,
    );
    assert_eq!(code, 421, "{resp}");
    json_error(&head, &resp);
    // Addresses and localhost are this daemon whatever the port (a published container port).
    for host in [
        "127.0.0.1:1",
        "localhost",
        "[::1]:8080",
        "[::ffff:127.0.0.1]:9",
    ] {
        let (code, _, resp) = raw(
            &d.addr,
            "GET",
            "/api/v1/health",
            &[&format!("Host: {host}")],
            "",
        );
        assert_eq!(code, 200, "{host}: {resp}");
    }
    // A foreign origin cannot read either.
    let (code, head, resp) = raw(
        &d.addr,
        "GET",
        "/api/v1/vehicles",
        &["Origin: http://evil.example"],
        "",
    );
    assert_eq!(code, 403, "{resp}");
    assert!(!head.contains("access-control-allow-origin"));
    assert_eq!(state(&d).0, "landed");
}

#[test]
fn configured_names_and_origins_are_allowed_with_cors() {
    let toml = std::fs::read_to_string(format!(
        "{}/config/default.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap()
    .replace(
        "[api]",
        "[api]\nallowed_hosts = [\"fieldpilot.lab\"]\nallowed_origins = [\"http://dash.lab:3000\"]",
    );
    assert!(
        toml.contains("allowed_origins"),
        "config/default.toml has an [api] table"
    );
    let d = Daemon::with_config("allowed-origins.toml", &toml);
    let (code, _, resp) = raw(
        &d.addr,
        "GET",
        "/api/v1/health",
        &["Host: fieldpilot.lab:8080"],
        "",
    );
    assert_eq!(code, 200, "{resp}");
    let (code, head, _) = raw(
        &d.addr,
        "OPTIONS",
        "/api/v1/obstacles",
        &[
            "Origin: http://dash.lab:3000",
            "Access-Control-Request-Method: POST",
        ],
        "",
    );
    assert_eq!(code, 204);
    assert!(
        head.contains("access-control-allow-origin: http://dash.lab:3000"),
        "{head}"
    );
    assert!(
        head.contains("access-control-allow-headers: content-type, authorization"),
        "{head}"
    );
    let (code, head, resp) = raw(
        &d.addr,
        "POST",
        "/api/v1/obstacles",
        &[
            "Origin: http://dash.lab:3000",
            "Content-Type: application/json",
        ],
        r#"{"position_ned": [1, 1, -1], "radius_m": 0.3}"#,
    );
    assert_eq!(code, 201, "{resp}");
    assert!(
        head.contains("access-control-allow-origin: http://dash.lab:3000"),
        "{head}"
    );
    let (code, _, _) = raw(
        &d.addr,
        "GET",
        "/api/v1/health",
        &["Origin: http://dash.lab:3001"],
        "",
    );
    assert_eq!(code, 403);
}

#[test]
fn every_error_is_json() {
    let d = Daemon::start(&[], None);
    let big = format!(
        r#"{{"position_ned": [1, 1, -1], "radius_m": 0.3, "x": "{}"}}"#,
        "a".repeat(20_000)
    );
    for (method, path, headers, body, want) in [
        ("GET", "/nowhere", vec![], String::new(), 404),
        ("GET", "/api/v1/nowhere", vec![], String::new(), 404),
        (
            "PUT",
            "/api/v1/vehicles",
            vec!["Content-Type: application/json"],
            "{}".to_string(),
            405,
        ),
        (
            "GET",
            "/api/v1/vehicles/drone1/takeoff",
            vec![],
            String::new(),
            405,
        ),
        (
            "POST",
            "/api/v1/obstacles",
            vec!["Content-Type: application/json"],
            big,
            413,
        ),
        (
            "DELETE",
            "/api/v1/obstacles/not-a-number",
            vec![],
            String::new(),
            400,
        ),
        (
            "DELETE",
            "/api/v1/obstacles/99999999999",
            vec![],
            String::new(),
            400,
        ),
        ("GET", "/api/v1/vehicles/nobody", vec![], String::new(), 404),
        (
            "POST",
            "/api/v1/vehicles/drone1/takeoff",
            vec!["Content-Type: application/json"],
            "{bad".to_string(),
            400,
        ),
    ] {
        let (code, head, resp) = raw(&d.addr, method, path, &headers, &body);
        assert_eq!(code, want, "{method} {path}: {resp}");
        json_error(&head, &resp);
    }
}

#[test]
fn the_token_is_compared_as_rfc_9110_says() {
    let d = linked(Some("s3cret-token"));
    let takeoff = |auth: Option<&str>| {
        let mut h = vec!["Content-Type: application/json".to_string()];
        if let Some(a) = auth {
            h.push(format!("Authorization: {a}"));
        }
        let h: Vec<&str> = h.iter().map(String::as_str).collect();
        raw(&d.addr, "POST", "/api/v1/vehicles/drone1/hover", &h, "{}").0
    };
    assert_eq!(takeoff(None), 401);
    assert_eq!(takeoff(Some("Bearer wrong")), 401);
    assert_eq!(takeoff(Some("Bearer s3cret-toke")), 401);
    assert_eq!(takeoff(Some("Basic s3cret-token")), 401);
    assert_eq!(takeoff(Some("Bearer")), 401);
    // Accepted: any case of the scheme; the vehicle is landed, so hovering is refused with 409.
    for a in [
        "Bearer s3cret-token",
        "bearer s3cret-token",
        "BEARER  s3cret-token",
    ] {
        assert_eq!(takeoff(Some(a)), 409, "{a}");
    }
    // With a token the document says mutating operations need it; without one it does not.
    let (_, doc) = d.http("GET", "/openapi.json", None);
    let op = &doc["paths"]["/api/v1/vehicles/{name}/hover"]["post"];
    assert_eq!(op["security"], serde_json::json!([{"bearer": []}]));
    assert!(op["responses"]["401"].is_object());
    let open = Daemon::start(&[], None);
    let (_, doc) = open.http("GET", "/openapi.json", None);
    let op = &doc["paths"]["/api/v1/vehicles/{name}/hover"]["post"];
    assert!(op.get("security").is_none(), "{op}");
    assert!(op["responses"].get("401").is_none(), "{op}");
}

#[test]
fn empty_tokens_are_refused_at_load_and_in_config_check() {
    use std::process::Command;
    let run = |args: &[&str], env: Option<&str>| {
        let mut c = Command::new(common::BIN);
        c.args(args).env_remove("FIELDPILOT_API_TOKEN");
        if let Some(t) = env {
            c.env("FIELDPILOT_API_TOKEN", t);
        }
        c.output().unwrap()
    };
    let empty = common::temp_file(
        "empty-token.toml",
        &std::fs::read_to_string(format!(
            "{}/config/default.toml",
            env!("CARGO_MANIFEST_DIR")
        ))
        .unwrap()
        .replace("[api]", "[api]\ntoken = \"\""),
    );
    let path = empty.to_str().unwrap();
    for (args, env) in [
        (vec!["config", "check", path], None),
        (
            vec!["run", "--config", path, "--listen", "127.0.0.1:0"],
            None,
        ),
        (vec!["run", "--listen", "127.0.0.1:0"], Some("")),
        (vec!["run", "--listen", "0.0.0.0:0"], Some("  ")),
    ] {
        let out = run(&args, env);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} {env:?} was accepted");
        assert!(
            err.contains("api.token") && err.contains("empty"),
            "{args:?}: {err}"
        );
    }
    // IPv4-mapped loopback is loopback: no token needed, and it serves.
    let mut child = common::Killed(
        Command::new(common::BIN)
            .args(["run", "--listen", "[::ffff:127.0.0.1]:0"])
            .env_remove("FIELDPILOT_API_TOKEN")
            .stdout(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.0.stdout.take().unwrap()),
        &mut line,
    )
    .unwrap();
    assert!(line.contains("API on http://[::ffff:127.0.0.1]:"), "{line}");
    let addr = line
        .split_whitespace()
        .nth(3)
        .unwrap()
        .trim_start_matches("http://")
        .trim_end_matches("/api/v1");
    let (code, _, resp) = raw(addr, "GET", "/api/v1/health", &[], "");
    assert_eq!(code, 200, "{resp}");
}

#[test]
fn the_connection_and_event_stream_limits_answer_503_json() {
    let toml = std::fs::read_to_string(format!(
        "{}/config/default.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap()
    .replace("[api]", "[api]\nmax_connections = 4\nmax_event_streams = 2");
    let d = Daemon::with_config("limits.toml", &toml);
    // Two event streams are served; a third is refused at once; closing one frees its place.
    let open_stream = || {
        let mut s = TcpStream::connect(&d.addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        write!(s, "GET /api/v1/events HTTP/1.1\r\nHost: {}\r\n\r\n", d.addr).unwrap();
        let mut head = [0u8; 12];
        s.read_exact(&mut head).unwrap();
        (String::from_utf8_lossy(&head).to_string(), s)
    };
    let (a, sa) = open_stream();
    let (b, _sb) = open_stream();
    assert!(a.contains("200") && b.contains("200"), "{a} {b}");
    let (code, head, body) = raw(&d.addr, "GET", "/api/v1/events", &[], "");
    assert_eq!(code, 503, "{body}");
    assert_eq!(json_error(&head, &body)["error"], "too_many_event_streams");
    drop(sa);
    let t0 = std::time::Instant::now();
    loop {
        let (code, _, _) = raw(&d.addr, "GET", "/api/v1/health", &[], "");
        assert_eq!(code, 200);
        let (_, m) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
        if m.contains("fieldpilot_api_event_streams 1") {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the closed stream is never let go: {m}"
        );
        std::thread::sleep(Duration::from_millis(50)); // polling: no event tells us
    }
    drop(_sb);
    // Four idle connections hold every place: the fifth is answered 503 JSON and closed.
    let idle: Vec<TcpStream> = (0..4)
        .map(|_| TcpStream::connect(&d.addr).unwrap())
        .collect();
    let t0 = std::time::Instant::now();
    let refused = loop {
        let (code, head, body) = raw(&d.addr, "GET", "/api/v1/health", &[], "");
        if code == 503 {
            break (head, body);
        }
        // The two streams' connections may still be closing.
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "never at the limit: {code}"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(
        json_error(&refused.0, &refused.1)["error"],
        "too_many_connections"
    );
    drop(idle);
    let t0 = std::time::Instant::now();
    while raw(&d.addr, "GET", "/api/v1/health", &[], "").0 != 200 {
        assert!(t0.elapsed() < Duration::from_secs(10), "places never freed");
        std::thread::sleep(Duration::from_millis(50));
    }
}
