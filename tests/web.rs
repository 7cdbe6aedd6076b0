//! The operator's web page end to end, in a real headless Chromium driven over WebDriver
//! (Debian's `chromium` + `chromium-driver`), against the real daemon on the built-in mock lab.
//! Screenshots of every step go to `target/test-output/web/`.
//!
//! `.ci/run` installs the browser and sets `FIELDPILOT_BROWSER_TESTS=1`, which makes this test
//! mandatory: without a browser it then fails. Without the variable and without a browser it
//! says loudly on the terminal that it skipped, and why.

use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

mod common;
use common::{Daemon, Killed};

/// A minimal WebDriver client (HTTP/1.1, one request per connection, JSON).
struct Driver {
    addr: String,
    session: String,
    _process: Killed,
}

fn http(addr: &str, method: &str, path: &str, body: Option<&Value>) -> Value {
    let v = try_http(addr, method, path, body)
        .unwrap_or_else(|e| panic!("WebDriver {method} {path}: {e}"));
    if let Some(e) = v["value"].get("error") {
        panic!("WebDriver {method} {path}: {e}: {}", v["value"]["message"]);
    }
    v["value"].clone()
}

fn try_http(addr: &str, method: &str, path: &str, body: Option<&Value>) -> std::io::Result<Value> {
    // chromedriver prints its port a moment before it listens.
    let t0 = Instant::now();
    let mut s = loop {
        match TcpStream::connect(addr) {
            Ok(s) => break s,
            Err(_) if t0.elapsed() < Duration::from_secs(10) => {
                std::thread::sleep(Duration::from_millis(50));
            }
            Err(e) => return Err(e),
        }
    };
    s.set_read_timeout(Some(Duration::from_secs(60)))?;
    let body = body.map(Value::to_string).unwrap_or_default();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
        body.len()
    )?;
    // chromedriver keeps the connection open: read the head, then Content-Length bytes.
    let mut r = BufReader::new(s);
    let mut len = 0usize;
    loop {
        let mut line = String::new();
        r.read_line(&mut line)?;
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            if k.eq_ignore_ascii_case("content-length") {
                len = v.trim().parse().unwrap_or(0);
            }
        }
    }
    let mut buf = vec![0; len];
    r.read_exact(&mut buf)?;
    Ok(serde_json::from_slice(&buf).unwrap_or(Value::Null))
}

fn which(prog: &str) -> Option<PathBuf> {
    std::env::var_os("PATH")?
        .to_str()?
        .split(':')
        .map(|d| Path::new(d).join(prog))
        .find(|p| p.is_file())
}

impl Driver {
    fn start(chromedriver: &Path, chromium: &Path) -> Driver {
        let mut child = Command::new(chromedriver)
            .arg("--port=0")
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("start chromedriver");
        let out = BufReader::new(child.stdout.take().unwrap());
        let mut port = None;
        let mut lines = out.lines();
        for line in lines.by_ref() {
            let line = line.unwrap();
            // "ChromeDriver was started successfully on port 42515."
            if let Some(p) = line.split("started successfully on port ").nth(1) {
                port = Some(p.trim_end_matches('.').trim().to_string());
                break;
            }
        }
        // Keep draining its output so that it never blocks on a full pipe.
        std::thread::spawn(move || lines.for_each(drop));
        let addr = format!("127.0.0.1:{}", port.expect("chromedriver's port"));
        // One profile per browser: two at once on one profile make Chromium quit.
        static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let profile =
            std::env::temp_dir().join(format!("fieldpilot-chromium-{}-{k}", std::process::id()));
        let caps = json!({"capabilities": {"alwaysMatch": {
            "browserName": "chrome",
            "goog:chromeOptions": {
                "binary": chromium,
                "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                         "--no-first-run", "--disable-background-networking",
                         "--disable-component-update", "--disable-sync",
                         "--disable-dev-shm-usage", "--window-size=1280,800",
                         format!("--user-data-dir={}", profile.display())],
            }
        }}});
        let v = http(&addr, "POST", "/session", Some(&caps));
        let session = v["sessionId"]
            .as_str()
            .expect("a WebDriver session")
            .to_string();
        Driver {
            addr,
            session,
            _process: Killed(child),
        }
    }

    fn cmd(&self, method: &str, path: &str, body: Option<Value>) -> Value {
        http(
            &self.addr,
            method,
            &format!("/session/{}{path}", self.session),
            body.as_ref(),
        )
    }

    fn goto(&self, url: &str) {
        self.cmd("POST", "/url", Some(json!({ "url": url })));
    }

    fn js(&self, script: &str) -> Value {
        self.cmd(
            "POST",
            "/execute/sync",
            Some(json!({"script": script, "args": []})),
        )
    }

    fn find(&self, css: &str) -> String {
        let v = self.cmd(
            "POST",
            "/element",
            Some(json!({"using": "css selector", "value": css})),
        );
        v[ELEMENT].as_str().unwrap().to_string()
    }

    fn click(&self, css: &str) {
        let e = self.find(css);
        self.cmd("POST", &format!("/element/{e}/click"), Some(json!({})));
    }

    fn type_into(&self, css: &str, text: &str) {
        let e = self.find(css);
        self.cmd("POST", &format!("/element/{e}/clear"), Some(json!({})));
        self.cmd(
            "POST",
            &format!("/element/{e}/value"),
            Some(json!({ "text": text })),
        );
    }

    fn key(&self, k: &str) {
        self.cmd(
            "POST",
            "/actions",
            Some(
                json!({"actions": [{"type": "key", "id": "keyboard", "actions": [
                {"type": "keyDown", "value": k}, {"type": "keyUp", "value": k}]}]}),
            ),
        );
    }

    /// Waits (bounded) until `script` returns something truthy, and returns it.
    fn wait(&self, what: &str, secs: u64, script: &str) -> Value {
        let t0 = Instant::now();
        loop {
            let v = self.js(script);
            if !(v.is_null() || v == false || v == "" || v == 0) {
                return v;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(secs),
                "timed out after {secs} s waiting for {what}; page says: {}",
                self.js("return document.getElementById('message').textContent + ' | ' + Array.from(document.querySelectorAll('.card')).map(c => c.dataset.mode + ' ' + c.innerText).join(' / ')")
            );
            // Polling the page's DOM: WebDriver has no event to await.
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn screenshot(&self, dir: &Path, name: &str) {
        let b64 = self.cmd("GET", "/screenshot", None);
        let png = base64_decode(b64.as_str().unwrap());
        assert!(png.starts_with(b"\x89PNG"), "a PNG screenshot");
        std::fs::write(dir.join(name), png).unwrap();
    }
}

impl Drop for Driver {
    fn drop(&mut self) {
        // Closes the browser; chromedriver itself is killed after.
        let _ = try_http(
            &self.addr,
            "DELETE",
            &format!("/session/{}", self.session),
            None,
        );
    }
}

fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => Some(c - b'A'),
        b'a'..=b'z' => Some(c - b'a' + 26),
        b'0'..=b'9' => Some(c - b'0' + 52),
        b'+' => Some(62),
        b'/' => Some(63),
        _ => None,
    };
    let bits: Vec<u8> = s.bytes().filter_map(val).collect();
    let mut out = Vec::with_capacity(bits.len() * 3 / 4);
    for chunk in bits.chunks(4) {
        let n = chunk
            .iter()
            .enumerate()
            .fold(0u32, |acc, (i, &b)| acc | (u32::from(b) << (18 - 6 * i)));
        let bytes = [(n >> 16) as u8, (n >> 8) as u8, n as u8];
        out.extend_from_slice(&bytes[..chunk.len().saturating_sub(1)]);
    }
    out
}

/// The browser, or why not. Mandatory under `FIELDPILOT_BROWSER_TESTS=1`.
fn browser() -> Option<(PathBuf, PathBuf)> {
    let driver = std::env::var_os("CHROMEDRIVER")
        .map(PathBuf::from)
        .or_else(|| which("chromedriver"));
    let chromium = std::env::var_os("CHROMIUM")
        .map(PathBuf::from)
        .or_else(|| which("chromium"))
        .or_else(|| which("chromium-browser"));
    match (driver, chromium) {
        (Some(d), Some(c)) => Some((d, c)),
        _ => {
            let why =
                "chromium and chromedriver not found (apt-get install chromium chromium-driver)";
            if std::env::var("FIELDPILOT_BROWSER_TESTS").as_deref() == Ok("1") {
                panic!("FIELDPILOT_BROWSER_TESTS=1 but {why}");
            }
            // Straight to the terminal, past the test harness's capture.
            let _ = writeln!(
                std::io::stderr(),
                "\n*** SKIPPED tests/web.rs (the web page in a browser): {why}. \
                 Set FIELDPILOT_BROWSER_TESTS=1 to make it mandatory (CI does). ***\n"
            );
            None
        }
    }
}

fn output_dir() -> PathBuf {
    let dir = std::env::var_os("FIELDPILOT_TEST_OUTPUT")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            Path::new(env!("CARGO_TARGET_TMPDIR"))
                .parent()
                .unwrap()
                .join("test-output")
        })
        .join("web");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

const MARKER: &str = "document.querySelector('g.vehicle[data-name=\"drone1\"]')";
const WAND: &str = "document.querySelector('path.target[data-name=\"wand\"]')";

fn mode_is(m: &str) -> String {
    format!("return document.querySelector('.card[data-name=\"drone1\"]')?.dataset.mode === '{m}'")
}

fn marker(d: &Driver, which: &str) -> [f64; 3] {
    let v = d.js(&format!(
        "const m = {which}; return m ? [+m.dataset.n, +m.dataset.e, +m.dataset.alt] : null"
    ));
    let a = v.as_array().unwrap_or_else(|| panic!("no marker {which}"));
    [0, 1, 2].map(|i| a[i].as_f64().unwrap())
}

#[test]
fn the_page_flies_the_demo() {
    let Some((chromedriver, chromium)) = browser() else {
        return;
    };
    let out = output_dir();
    let daemon = Daemon::start(&[], None);
    let url = daemon.url();
    let d = Driver::start(&chromedriver, &chromium);
    d.goto(&format!("{url}/"));
    assert_eq!(d.js("return document.title"), "fieldpilot");

    // The vehicle's marker, the wand, the obstacle, the waypoints and the fence are drawn.
    d.wait("the vehicle marker", 20, &format!("return !!{MARKER}"));
    d.wait("the wand", 10, &format!("return !!{WAND}"));
    for css in [
        "circle.obstacle",
        "rect.waypoint",
        "[data-key=fence]",
        ".vehicle-side",
    ] {
        d.wait(css, 5, &format!("return !!document.querySelector('{css}')"));
    }
    // Landed, linked, and the take-off button enabled once the pose has settled.
    d.wait("landed", 20, &mode_is("landed"));
    d.wait(
        "take-off enabled",
        10,
        "return !document.getElementById('btn-takeoff').disabled",
    );
    for b in ["btn-hover", "btn-land", "btn-track"] {
        assert_eq!(
            d.js(&format!("return document.getElementById('{b}').disabled")),
            true,
            "{b} must be disabled while landed"
        );
    }
    d.screenshot(&out, "01-loaded.png");

    // A refused command shows the API's message, and nothing changes.
    d.type_into("#altitude", "50");
    d.click("#btn-takeoff");
    let msg = d.wait(
        "the refusal",
        10,
        "const t = document.getElementById('message').textContent; return t.includes('refused') ? t : ''",
    );
    assert!(
        msg.as_str().unwrap().contains("altitude_m must be"),
        "{msg}"
    );
    d.wait(
        "the refusal in the event list",
        5,
        "return document.getElementById('log').textContent.includes('takeoff refused')",
    );
    assert_eq!(d.js(&mode_is("landed")), true);
    d.screenshot(&out, "02-refused.png");

    // The emergency stop asks first; cancelling does nothing.
    d.click("#btn-estop");
    d.wait(
        "the confirmation",
        5,
        "return !document.getElementById('modal').hidden",
    );
    d.click("#modal-cancel");
    assert_eq!(d.js("return document.getElementById('modal').hidden"), true);
    assert_eq!(d.js(&mode_is("landed")), true);

    // Take off: hovering, and the marker climbs.
    let ground = marker(&d, MARKER);
    d.type_into("#altitude", "1.0");
    d.click("#btn-takeoff");
    d.wait("hovering", 40, &mode_is("hovering"));
    d.wait(
        "the marker at altitude",
        20,
        &format!("return +{MARKER}.dataset.alt > 0.8"),
    );
    let up = marker(&d, MARKER);
    assert!(up[2] - ground[2] > 0.7, "{ground:?} → {up:?}");
    d.screenshot(&out, "03-hovering.png");

    // Identify from hovering, then apply what it derived: the page asks first, and shows the
    // gains in force as the daemon reports them.
    d.type_into("#identify-box", "0.3");
    d.wait(
        "identify enabled",
        10,
        "return !document.getElementById('btn-identify').disabled",
    );
    d.click("#btn-identify");
    d.wait(
        "identify running",
        10,
        "return document.getElementById('identify-result').textContent.includes('running')",
    );
    let done = d.wait(
        "the identification's end",
        120,
        "const t = document.getElementById('identify-result').textContent; return t.includes('running') || t.endsWith('none') ? '' : t",
    );
    assert!(done.as_str().unwrap().contains("→ λ1"), "{done}");
    d.screenshot(&out, "03b-identified.png");
    d.wait(
        "apply enabled",
        10,
        "return !document.getElementById('btn-apply-gains').disabled",
    );
    d.click("#btn-apply-gains");
    d.wait(
        "the confirmation",
        5,
        "return !document.getElementById('modal').hidden",
    );
    d.click("#modal-ok");
    let gains = d.wait(
        "the identified gains in force",
        10,
        "const t = document.getElementById('gains-now').textContent; return t.startsWith('gains (identify)') ? t : ''",
    );
    let lambda1 = done.as_str().unwrap().rsplit("λ1 ").next().unwrap();
    assert!(
        gains.as_str().unwrap().contains(&format!("λ1 {lambda1}")),
        "{gains} vs {done}"
    );
    d.wait(
        "apply disabled once applied",
        5,
        "return document.getElementById('btn-apply-gains').disabled",
    );
    d.wait("hovering after the manoeuvre", 20, &mode_is("hovering"));

    // Track the wand at 1 m: tracking, and the marker follows it.
    d.click("#target option[value='body:wand']");
    d.wait(
        "track enabled",
        5,
        "return !document.getElementById('btn-track').disabled",
    );
    d.type_into("#standoff", "1.0");
    d.click("#btn-track");
    d.wait("tracking", 10, &mode_is("tracking"));
    let start = marker(&d, MARKER);
    let t0 = Instant::now();
    let mut followed = false;
    while t0.elapsed() < Duration::from_secs(30) {
        let (m, w) = (marker(&d, MARKER), marker(&d, WAND));
        let dist = ((m[0] - w[0]).powi(2) + (m[1] - w[1]).powi(2) + (m[2] - w[2]).powi(2)).sqrt();
        let moved = ((m[0] - start[0]).powi(2) + (m[1] - start[1]).powi(2)).sqrt();
        if moved > 0.5 && (0.6..1.5).contains(&dist) {
            followed = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(followed, "the marker did not follow the wand at ~1 m");
    d.screenshot(&out, "04-tracking.png");

    // H (keyboard): hovering again.
    d.click(".card[data-name='drone1']");
    d.key("h");
    d.wait("hovering after H", 10, &mode_is("hovering"));

    // Land: landed, on the floor.
    d.click("#btn-land");
    d.wait("landed", 40, &mode_is("landed"));
    d.wait(
        "the marker on the floor",
        20,
        &format!("return +{MARKER}.dataset.alt < 0.1"),
    );
    d.screenshot(&out, "05-landed.png");

    // A daemon with a token: the page asks once, then sends it with every command.
    let guarded = Daemon::start(&[], Some("s3cret"));
    let url2 = guarded.url();
    d.js("sessionStorage.clear()");
    d.goto(&format!("{url2}/"));
    d.wait(
        "the token prompt",
        10,
        "return !document.getElementById('modal').hidden && !document.getElementById('modal-input').hidden",
    );
    d.screenshot(&out, "06-token.png");
    d.type_into("#modal-input", "s3cret");
    d.click("#modal-ok");
    d.wait("landed", 20, &mode_is("landed"));
    d.wait(
        "take-off enabled",
        10,
        "return !document.getElementById('btn-takeoff').disabled",
    );
    d.type_into("#altitude", "50");
    d.click("#btn-takeoff");
    // Past the token check: the daemon judged the altitude (422), not the token (401).
    let msg = d.wait(
        "the answer",
        10,
        "const t = document.getElementById('message').textContent; return t.includes('refused') ? t : ''",
    );
    assert!(msg.as_str().unwrap().contains("422"), "{msg}");
    for f in [
        "01-loaded.png",
        "03-hovering.png",
        "04-tracking.png",
        "05-landed.png",
    ] {
        assert!(out.join(f).is_file());
    }
}

/// Two vehicles on a tablet-sized window: both drawn and listed, no sideways scrolling, `2`
/// selects the second, and the buttons act on the selected one only.
#[test]
fn the_page_handles_two_vehicles_on_a_tablet() {
    let Some((chromedriver, chromium)) = browser() else {
        return;
    };
    let out = output_dir();
    let cfg =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/default.toml"))
            .unwrap()
            + "\n[[vehicles]]\nname = \"drone2\"\n";
    let path = common::temp_file("web-two.toml", &cfg);
    let daemon = Daemon::start(&["--config", path.to_str().unwrap()], None);
    let d = Driver::start(&chromedriver, &chromium);
    d.cmd(
        "POST",
        "/window/rect",
        Some(json!({"width": 800, "height": 1100})),
    );
    d.goto(&format!("{}/", daemon.url()));
    let card = |n: &str, m: &str| {
        format!("return document.querySelector('.card[data-name=\"{n}\"]')?.dataset.mode === '{m}'")
    };
    d.wait("drone1 landed", 20, &card("drone1", "landed"));
    d.wait("drone2 landed", 20, &card("drone2", "landed"));
    d.wait(
        "both markers",
        10,
        "return document.querySelectorAll('g.vehicle').length === 2",
    );
    let width = d.js("return [document.documentElement.scrollWidth, window.innerWidth, matchMedia('(max-width: 900px)').matches]");
    let w = width.as_array().unwrap();
    assert!(
        w[0].as_f64() <= w[1].as_f64(),
        "no horizontal scrolling on a tablet: {width}"
    );
    assert_eq!(w[2], true, "the narrow layout applies: {width}");
    assert_eq!(
        d.js("return document.getElementById('selected-name').textContent"),
        "drone1"
    );
    d.key("2");
    d.wait(
        "drone2 selected",
        5,
        "return document.getElementById('selected-name').textContent === 'drone2'",
    );
    d.wait(
        "take-off enabled for drone2",
        15,
        "return !document.getElementById('btn-takeoff').disabled",
    );
    d.click("#btn-takeoff");
    d.wait("drone2 hovering", 40, &card("drone2", "hovering"));
    assert_eq!(d.js(&card("drone1", "landed")), true, "drone1 untouched");
    d.screenshot(&out, "07-tablet-two-vehicles.png");
    d.click("#btn-land");
    d.wait("drone2 landed", 40, &card("drone2", "landed"));
}
