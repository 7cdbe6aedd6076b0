//! Shared by the integration tests that drive the real binary: start it, speak HTTP to its API,
//! and follow its SSE stream.
#![allow(dead_code)] // each test file uses a different part

pub mod impair;

use serde_json::Value;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

pub const BIN: &str = env!("CARGO_BIN_EXE_fieldpilot");

/// A child process killed when dropped.
pub struct Killed(pub Child);

impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// A standalone mock lab (`fieldpilot mock`) on OS-chosen loopback ports: its NatNet rig and
/// `vehicles` mock vehicles waiting on `udpin`.
pub struct MockLab {
    pub process: Killed,
    /// The rig's NatNet command address.
    pub natnet: String,
    /// Each vehicle's MAVLink address (`host:port`).
    pub links: Vec<String>,
}

impl MockLab {
    /// `fieldpilot mock --natnet 127.0.0.1:0 --natnet-data-port 0 --mavlink udpin:127.0.0.1:0
    /// --vehicles N` plus
    /// `args`; returns once it has printed every address.
    pub fn start(vehicles: usize, args: &[&str]) -> MockLab {
        MockLab::start_with(
            &["--natnet", "127.0.0.1:0", "--natnet-data-port", "0"],
            vehicles,
            args,
        )
    }

    /// The same with the rig's own arguments (`natnet`, e.g. a multicast group).
    pub fn start_with(natnet: &[&str], vehicles: usize, args: &[&str]) -> MockLab {
        MockLab::spawn(natnet, "udpin:127.0.0.1:0", vehicles, args)
    }

    /// The mock lab with all its vehicles reporting to one ground-station port, `to` (`udpout`,
    /// `--shared-port`: as drones behind a router do); `links` stays empty.
    pub fn start_reporting_to(to: &str, vehicles: usize, args: &[&str]) -> MockLab {
        let args = [args, &["--shared-port"]].concat();
        MockLab::spawn(
            &["--natnet", "127.0.0.1:0", "--natnet-data-port", "0"],
            &format!("udpout:{to}"),
            vehicles,
            &args,
        )
    }

    fn spawn(natnet: &[&str], mavlink: &str, vehicles: usize, args: &[&str]) -> MockLab {
        let n = vehicles.to_string();
        let mut child = Command::new(BIN)
            .arg("mock")
            .args(natnet)
            .args(["--mavlink", mavlink])
            .args(["--vehicles", &n])
            .args(args)
            .stdout(Stdio::piped())
            .spawn()
            .expect("start the mock lab");
        let out = BufReader::new(child.stdout.take().unwrap());
        let process = Killed(child);
        let (mut natnet, mut links, mut started) = (None, Vec::new(), 0);
        let mut lines = out.lines();
        for line in lines.by_ref() {
            let line = line.unwrap();
            // "mock rig: NatNet 4.1 on 127.0.0.1:PORT at …", "mock vehicle N (px4): MAVLink
            // udpin 127.0.0.1:PORT" or "… MAVLink udpout:HOST:PORT"
            if let Some(rest) = line.strip_prefix("mock rig: NatNet ") {
                natnet = rest.split_whitespace().nth(2).map(str::to_string);
            }
            if line.starts_with("mock vehicle ") && line.contains("): MAVLink ") {
                started += 1;
            }
            if let Some(a) = line.split("MAVLink udpin ").nth(1) {
                links.push(a.trim().to_string());
            }
            if natnet.is_some() && started == vehicles {
                break;
            }
        }
        std::thread::spawn(move || lines.for_each(drop));
        MockLab {
            process,
            natnet: natnet.expect("the mock printed its NatNet address"),
            links,
        }
    }
}

/// The daemon, on an OS-chosen loopback port.
pub struct Daemon {
    pub process: Killed,
    /// host:port of the API.
    pub addr: String,
    /// Its `XDG_STATE_HOME`: its session recordings are in `fieldpilot/recordings` below.
    pub state: PathBuf,
}

/// The API address a starting daemon prints on its first line ("fieldpilot: API on
/// http://127.0.0.1:PORT/api/v1 (mock lab)").
pub fn api_address(child: &mut Child) -> String {
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    line.split_whitespace()
        .nth(3)
        .unwrap_or_else(|| panic!("{line:?}"))
        .trim_start_matches("http://")
        .trim_end_matches("/api/v1")
        .to_string()
}

/// A fresh directory under the test's temporary directory.
pub fn fresh_dir(what: &str) -> PathBuf {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let p = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("{what}-{}-{n}", std::process::id()));
    let _ = std::fs::remove_dir_all(&p);
    std::fs::create_dir_all(&p).unwrap();
    p
}

impl Daemon {
    /// `fieldpilot run --listen 127.0.0.1:0 ARGS…`, with `FIELDPILOT_API_TOKEN` = `token`.
    pub fn start(args: &[&str], token: Option<&str>) -> Daemon {
        Daemon::start_with_env(args, token, &[])
    }

    /// The same with extra environment variables (e.g. `FIELDPILOT_LOG`).
    pub fn start_with_env(args: &[&str], token: Option<&str>, env: &[(&str, &str)]) -> Daemon {
        Daemon::start_under(&[], args, token, env)
    }

    /// Started by `wrapper` (a program and its arguments, e.g. `prlimit --rtprio=0 --`), which
    /// runs the daemon's command line.
    pub fn start_under(
        wrapper: &[&str],
        args: &[&str],
        token: Option<&str>,
        env: &[(&str, &str)],
    ) -> Daemon {
        let mut cmd = match wrapper.split_first() {
            Some((program, rest)) => {
                let mut c = Command::new(program);
                c.args(rest).arg(BIN);
                c
            }
            None => Command::new(BIN),
        };
        // Each daemon records into a directory of its own (not the user's state directory).
        let state = fresh_dir("state");
        cmd.env("XDG_STATE_HOME", &state);
        cmd.envs(env.iter().copied());
        cmd.args(["run", "--listen", "127.0.0.1:0"])
            .args(args)
            .stdout(Stdio::piped())
            .env_remove("FIELDPILOT_API_TOKEN");
        if let Some(t) = token {
            cmd.env("FIELDPILOT_API_TOKEN", t);
        }
        let mut child = cmd.spawn().expect("start the daemon");
        let addr = api_address(&mut child);
        Daemon {
            process: Killed(child),
            addr,
            state,
        }
    }

    /// With a config file written from `toml` into the test's temporary directory.
    pub fn with_config(name: &str, toml: &str) -> Daemon {
        let path = temp_file(name, toml);
        Daemon::start(&["--config", path.to_str().unwrap()], None)
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    pub fn http(&self, method: &str, path: &str, body: Option<&str>) -> (u16, Value) {
        http(&self.addr, method, path, body)
    }

    pub fn events(&self) -> Events {
        Events::open(&self.addr)
    }

    /// Stops the daemon as systemd or Ctrl-C does (SIGTERM) and waits for it to exit 0, its
    /// recording closed.
    pub fn stop(&mut self) {
        let pid = self.process.0.id().to_string();
        assert!(Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success());
        let end = Instant::now() + Duration::from_secs(40);
        loop {
            if let Some(s) = self.process.0.try_wait().unwrap() {
                assert_eq!(s.code(), Some(0), "exit status {s}");
                return;
            }
            assert!(Instant::now() < end, "the daemon did not exit");
            std::thread::sleep(Duration::from_millis(20)); // a child's exit has no event here
        }
    }

    /// Its session recordings, oldest first.
    pub fn recordings(&self) -> Vec<PathBuf> {
        recordings(&self.state)
    }

    /// Stops the daemon and replays its session's recording (`fieldpilot replay --json`): the
    /// command's output and its report (`null` when it printed none).
    pub fn stop_and_replay(&mut self) -> (std::process::Output, Value) {
        self.stop();
        let out = Command::new(BIN)
            .args(["replay", "--json"])
            .arg(&self.recordings()[0])
            .output()
            .unwrap();
        let r = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
        (out, r)
    }
}

/// The session recordings of a daemon whose `XDG_STATE_HOME` is `state`, oldest first.
pub fn recordings(state: &std::path::Path) -> Vec<PathBuf> {
    let dir = state.join("fieldpilot/recordings");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    v.sort();
    v
}

pub fn temp_file(name: &str, text: &str) -> PathBuf {
    let p = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// One request per connection to `/api/v1{path}`: status and JSON body (`Null` if none).
pub fn http(addr: &str, method: &str, path: &str, body: Option<&str>) -> (u16, Value) {
    let (status, text) = http_text(addr, method, &format!("/api/v1{path}"), body);
    (status, serde_json::from_str(&text).unwrap_or(Value::Null))
}

/// The same for any path; the body as text.
pub fn http_text(addr: &str, method: &str, path: &str, body: Option<&str>) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
    // Commands without options carry `{}` (the API takes JSON only for anything that changes
    // state); other methods send no body.
    let body = body.unwrap_or(if method == "POST" { "{}" } else { "" });
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut resp = String::new();
    s.read_to_string(&mut resp).unwrap();
    let status: u16 = resp.split_whitespace().nth(1).unwrap().parse().unwrap();
    let text = resp.split_once("\r\n\r\n").map_or("", |x| x.1).to_string();
    (status, text)
}

/// A vehicle's state from the SSE stream, with the time it arrived.
#[derive(Clone, Debug)]
pub struct Sample {
    pub t: Instant,
    pub vehicles: Value,
    pub world: Value,
}

impl Sample {
    pub fn vehicle(&self, name: &str) -> &Value {
        self.vehicles
            .as_array()
            .and_then(|a| a.iter().find(|v| v["name"] == name))
            .unwrap_or(&Value::Null)
    }

    pub fn pos(&self, name: &str) -> Option<[f64; 3]> {
        vec3(&self.vehicle(name)["position_ned"])
    }

    pub fn body(&self, name: &str) -> Option<[f64; 3]> {
        self.world["bodies"]
            .as_array()?
            .iter()
            .find(|b| b["name"] == name)
            .and_then(|b| vec3(&b["position_ned"]))
    }

    pub fn mode(&self, name: &str) -> String {
        self.vehicle(name)["mode"]
            .as_str()
            .unwrap_or("")
            .to_string()
    }
}

pub fn vec3(v: &Value) -> Option<[f64; 3]> {
    let a = v.as_array()?;
    Some([
        a.first()?.as_f64()?,
        a.get(1)?.as_f64()?,
        a.get(2)?.as_f64()?,
    ])
}

pub fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The daemon's `/events` stream, read by a thread: `state` + `world` pairs become samples;
/// the other events are kept by name.
pub struct Events {
    rx: mpsc::Receiver<(String, Value)>,
    world: Value,
    pub other: Vec<(String, Value)>,
}

impl Events {
    pub fn open(addr: &str) -> Events {
        let mut s = TcpStream::connect(addr).unwrap();
        write!(s, "GET /api/v1/events HTTP/1.1\r\nHost: {addr}\r\n\r\n").unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut event = String::new();
            for line in BufReader::new(s).lines() {
                let Ok(line) = line else { return };
                // Chunked transfer: size lines are hex digits only; SSE lines have a colon.
                if let Some(e) = line.strip_prefix("event: ") {
                    event = e.to_string();
                } else if let Some(d) = line.strip_prefix("data: ") {
                    let v = serde_json::from_str(d).unwrap_or(Value::Null);
                    if tx.send((std::mem::take(&mut event), v)).is_err() {
                        return;
                    }
                }
            }
        });
        Events {
            rx,
            world: Value::Null,
            other: Vec::new(),
        }
    }

    /// The next state sample (with the latest world), or `None` after `timeout`.
    pub fn next(&mut self, timeout: Duration) -> Option<Sample> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.checked_duration_since(Instant::now())?;
            let (name, v) = self.rx.recv_timeout(left).ok()?;
            match name.as_str() {
                "world" => self.world = v,
                "state" => {
                    return Some(Sample {
                        t: Instant::now(),
                        vehicles: v,
                        world: self.world.clone(),
                    })
                }
                _ => self.other.push((name, v)),
            }
        }
    }

    /// Samples until `pred` holds (returned) or `secs` pass (panics with `what`). Every sample
    /// seen on the way goes to `each`.
    pub fn until(
        &mut self,
        what: &str,
        secs: f64,
        mut each: impl FnMut(&Sample),
        pred: impl Fn(&Sample) -> bool,
    ) -> Sample {
        let deadline = Instant::now() + Duration::from_secs_f64(secs);
        let mut last = None;
        while let Some(left) = deadline.checked_duration_since(Instant::now()) {
            let Some(s) = self.next(left) else { break };
            each(&s);
            if pred(&s) {
                return s;
            }
            last = Some(s);
        }
        panic!(
            "timed out after {secs} s waiting for {what}; last state: {}",
            last.map(|s| s.vehicles.to_string()).unwrap_or_default()
        );
    }

    /// Waits until `vehicle` is in `mode`.
    pub fn mode(&mut self, vehicle: &str, mode: &str, secs: f64) -> Sample {
        self.until(
            &format!("{vehicle} {mode}"),
            secs,
            |_| {},
            |s| s.mode(vehicle) == mode,
        )
    }
}

/// Waits until `vehicle` is landed with its pose forwarded for over a second (what a take-off
/// needs; 503 before).
pub fn ready_to_take_off(ev: &mut Events, vehicle: &str) -> Sample {
    ev.until(
        &format!("{vehicle} landed with its pose forwarded"),
        30.0,
        |_| {},
        |s| {
            s.mode(vehicle) == "landed"
                && s.vehicle(vehicle)["mocap"]["forwarded_s"]
                    .as_f64()
                    .is_some_and(|t| t > 1.2)
        },
    )
}

/// Takes off once the daemon accepts it (the pose must have been forwarded for a second: 503
/// until then), and waits for `hovering`.
pub fn take_off(d: &Daemon, ev: &mut Events, vehicle: &str, altitude_m: f64) -> Sample {
    ready_to_take_off(ev, vehicle);
    let (code, e) = d.http(
        "POST",
        &format!("/vehicles/{vehicle}/takeoff"),
        Some(&format!("{{\"altitude_m\": {altitude_m}}}")),
    );
    assert_eq!(code, 200, "take-off: {e}");
    ev.mode(vehicle, "hovering", 40.0)
}

/// `FIELDPILOT_BENCH_RECORD=0`: a `[record] enabled = false` table to append to a bench's daemon
/// configuration (the session recording off, for its cost side by side); nothing otherwise.
pub fn record_table_from_env() -> &'static str {
    match std::env::var("FIELDPILOT_BENCH_RECORD").as_deref() {
        Ok("0") => "\n[record]\nenabled = false\n",
        _ => "",
    }
}

/// What a bench says about the recording: `recording on` or `recording off`.
pub fn record_label() -> &'static str {
    match record_table_from_env() {
        "" => "recording on",
        _ => "recording off",
    }
}

/// A daemon config line `key = N` from the environment variable `var` (a bench's knob, e.g.
/// `FIELDPILOT_BENCH_REALTIME`), or nothing when it is unset or not a small integer.
pub fn config_line_from_env(var: &str, key: &str) -> String {
    std::env::var(var)
        .ok()
        .and_then(|v| v.parse::<u8>().ok())
        .map_or(String::new(), |n| format!("{key} = {n}\n"))
}

/// The first of `env_vars` (else `python3`) that can import `imports` (comma-separated), or
/// `None` after a loud SKIPPED line for `what` — a panic instead when `mandatory_var` is `1`.
pub fn python_with(
    env_vars: &[&str],
    imports: &str,
    what: &str,
    mandatory_var: &str,
) -> Option<PathBuf> {
    let py = env_vars
        .iter()
        .find_map(std::env::var_os)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("python3"));
    let ok = Command::new(&py)
        .args(["-c", &format!("import {imports}")])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if ok {
        return Some(py);
    }
    let why = format!(
        "{} cannot import {imports} (pip install them, or set {} to a Python that has them)",
        py.display(),
        env_vars.first().copied().unwrap_or("a variable")
    );
    if std::env::var(mandatory_var).as_deref() == Ok("1") {
        panic!("{mandatory_var}=1 but {why}");
    }
    let _ = writeln!(
        std::io::stderr(),
        "\n*** SKIPPED {what}: {why}. Set {mandatory_var}=1 to make it mandatory (CI does). ***\n"
    );
    None
}

/// utime + stime of a process, s (the benchmarks' CPU share of one core).
pub fn cpu_s(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    // Fields after the command name (which is in parentheses).
    let rest = stat.rsplit_once(')').map_or("", |x| x.1);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    // utime and stime are fields 14 and 15 (1-based), i.e. 11 and 12 after the name.
    (ticks(11) + ticks(12)) / 100.0 // USER_HZ = 100 on Linux
}

/// The ids of a process's threads named `name` (`/proc/PID/task/*/comm`), sorted.
pub fn threads_named(pid: u32, name: &str) -> Vec<u32> {
    let mut tids: Vec<u32> = std::fs::read_dir(format!("/proc/{pid}/task"))
        .map(|tasks| {
            tasks
                .filter_map(Result::ok)
                .filter(|t| {
                    std::fs::read_to_string(t.path().join("comm")).is_ok_and(|c| c.trim() == name)
                })
                .filter_map(|t| t.file_name().to_str()?.parse().ok())
                .collect()
        })
        .unwrap_or_default();
    tids.sort_unstable();
    tids
}

/// The CPU time of a process's threads named `name`, s (`/proc/PID/task/TID/schedstat`: in ns,
/// where `stat` counts 10 ms ticks).
pub fn threads_cpu_s(pid: u32, name: &str) -> f64 {
    threads_named(pid, name)
        .iter()
        .filter_map(|t| std::fs::read_to_string(format!("/proc/{pid}/task/{t}/schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<f64>().ok())
        .sum::<f64>()
        / 1e9
}

/// The CPU time of each of a process's threads, s, and the times they went to sleep (voluntary
/// context switches: each is a wake-up later), summed by thread name (`/proc/PID/task/TID/comm`,
/// `schedstat` and `status`), for a breakdown of where its CPU goes.
pub fn cpu_by_thread_name(pid: u32) -> std::collections::BTreeMap<String, (f64, u64)> {
    let mut by = std::collections::BTreeMap::new();
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return by;
    };
    for t in tasks.filter_map(Result::ok) {
        let (Ok(name), Ok(stat), Ok(status)) = (
            std::fs::read_to_string(t.path().join("comm")),
            std::fs::read_to_string(t.path().join("schedstat")),
            std::fs::read_to_string(t.path().join("status")),
        ) else {
            continue;
        };
        let ns = stat
            .split_whitespace()
            .next()
            .and_then(|v| v.parse::<f64>().ok());
        let sleeps = status
            .lines()
            .find_map(|l| l.strip_prefix("voluntary_ctxt_switches:"))
            .and_then(|v| v.trim().parse::<u64>().ok());
        let e = by.entry(name.trim().to_string()).or_insert((0.0, 0));
        e.0 += ns.unwrap_or(0.0) / 1e9;
        e.1 += sleeps.unwrap_or(0);
    }
    by
}

/// The scheduling policy (0 normal, 1 `SCHED_FIFO`) and real-time priority of a process's first
/// thread named `name`, as the kernel reports them (`/proc/PID/task/TID/stat`).
pub fn thread_sched(pid: u32, name: &str) -> Option<(u32, u32)> {
    let tid = *threads_named(pid, name).first()?;
    let stat = std::fs::read_to_string(format!("/proc/{pid}/task/{tid}/stat")).ok()?;
    // After "(comm)": field 3 on, so field k is at index k - 3.
    let rest: Vec<&str> = stat.rsplit_once(')')?.1.split_whitespace().collect();
    let field = |k: usize| rest.get(k - 3).and_then(|v| v.parse::<u32>().ok());
    Some((field(41)?, field(40)?))
}

/// A field of `/proc/PID/status` in kB (`"VmRSS:"`, `"VmHWM:"`); 0 if absent.
pub fn status_kb(pid: u32, key: &str) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix(key))
        .and_then(|v| v.split_whitespace().next()?.parse().ok())
        .unwrap_or(0.0)
}

/// The resident set of a process, MB.
pub fn rss_mb(pid: u32) -> f64 {
    status_kb(pid, "VmRSS:") / 1024.0
}

/// Whether a user + mount namespace can be made here (`unshare -rm`, for a tmpfs of the test's
/// own); if not, a loud SKIPPED line naming `test` — a panic instead under
/// `FIELDPILOT_NETNS_TESTS=1` (CI).
pub fn can_unshare_mount(test: &str) -> bool {
    let ok = Command::new("unshare")
        .args(["-rm", "true"])
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        if std::env::var("FIELDPILOT_NETNS_TESTS").as_deref() == Ok("1") {
            panic!("FIELDPILOT_NETNS_TESTS=1 but `unshare -rm` fails here");
        }
        eprintln!("\n*** SKIPPED {test}: `unshare -rm` (user + mount namespace) fails here. ***\n");
    }
    ok
}

/// Polls `f` every `poll` until it holds; panics naming `what` after `secs` seconds.
pub fn wait_until(what: &str, secs: u64, poll: Duration, mut f: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !f() {
        assert!(
            t0.elapsed() < Duration::from_secs(secs),
            "timed out: {what}"
        );
        std::thread::sleep(poll);
    }
}

/// Inside a new network namespace: its loopback up, with multicast on and a route for
/// 224.0.0.0/4 (multicast mocap, DDS discovery).
pub fn loopback_with_multicast() {
    for args in [
        &["link", "set", "lo", "up"][..],
        &["link", "set", "lo", "multicast", "on"],
        &["route", "add", "224.0.0.0/4", "dev", "lo"],
    ] {
        let s = Command::new("ip").args(args).status().expect("run ip");
        assert!(s.success(), "ip {args:?} inside the namespace: {s}");
    }
}

/// Set inside the copy of a test that runs in its own network namespace.
const IN_NETNS: &str = "FIELDPILOT_TEST_IN_NETNS";

/// Runs the named test of `file` (this test binary) again inside a new user + network namespace, with its own
/// loopback brought up for multicast. Returns true when the caller is the copy inside.
pub fn inside_a_private_network_namespace(file: &str, test: &str) -> bool {
    if std::env::var_os(IN_NETNS).is_some() {
        loopback_with_multicast();
        return true;
    }
    let can = Command::new("unshare")
        .args(["-rn", "ip", "link", "set", "lo", "up"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !can {
        let why = "cannot create a private network namespace here (`unshare -rn` and `ip` from \
                   util-linux and iproute2, and unprivileged user namespaces or root)";
        if std::env::var("FIELDPILOT_NETNS_TESTS").as_deref() == Ok("1") {
            panic!("FIELDPILOT_NETNS_TESTS=1 but {why}");
        }
        let _ = writeln!(
            std::io::stderr(),
            "\n*** SKIPPED {file} {test}: {why}. Set FIELDPILOT_NETNS_TESTS=1 to make it \
             mandatory (CI does). ***\n"
        );
        return false;
    }
    let exe = std::env::current_exe().expect("the test binary");
    let out = Command::new("unshare")
        .arg("-rn")
        .arg(exe)
        .args(["--exact", test, "--nocapture", "--test-threads", "1"])
        .env(IN_NETNS, "1")
        .output()
        .expect("run the test inside the namespace");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = writeln!(std::io::stderr(), "{text}");
    assert!(
        out.status.success() && text.contains("1 passed"),
        "{test} inside the namespace failed"
    );
    false
}
