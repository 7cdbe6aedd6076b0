//! The session recording, read by programs fieldpilot did not write: a whole mock flight
//! (take off, track the wand round the obstacle, land) is recorded; PyPI `mcap` reads it with
//! CRC validation and its per-channel counts equal the daemon's own; every Foxglove channel's
//! JSON validates against npm `@foxglove/schemas`' JSON schemas; pymavlink parses its raw
//! MAVLink and reads the exported tlog with the same message counts. A recording killed with
//! `-9` reads back up to its last second, and `fieldpilot record recover` makes it whole; a full
//! disk stops the recording, never the flight.
//!
//! The readers need a Python with `mcap`, `jsonschema` and `pymavlink`
//! (`FIELDPILOT_GCS_PYTHON`, else `python3`) and the schemas as `NAME.json` files in
//! `FIELDPILOT_FOXGLOVE_SCHEMAS`. `.ci/run` installs both and sets
//! `FIELDPILOT_RECORDING_PEER_TESTS=1`, which makes these tests mandatory; without them they
//! say loudly that they skipped.

mod common;

use common::{Daemon, Sample};
use serde_json::Value;
use std::io::BufRead as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn python() -> Option<PathBuf> {
    common::python_with(
        &["FIELDPILOT_GCS_PYTHON"],
        "mcap, jsonschema, pymavlink",
        "tests/recording.rs (PyPI mcap, jsonschema and pymavlink read the recordings)",
        "FIELDPILOT_RECORDING_PEER_TESTS",
    )
}

fn schemas() -> Option<PathBuf> {
    let dir = std::env::var_os("FIELDPILOT_FOXGLOVE_SCHEMAS").map(PathBuf::from);
    match dir {
        Some(d) if d.join("SceneUpdate.json").is_file() => Some(d),
        _ => {
            let why = "FIELDPILOT_FOXGLOVE_SCHEMAS is not a directory of @foxglove/schemas' NAME.json files";
            if std::env::var("FIELDPILOT_RECORDING_PEER_TESTS").as_deref() == Ok("1") {
                panic!("FIELDPILOT_RECORDING_PEER_TESTS=1 but {why}");
            }
            eprintln!("\n*** SKIPPED tests/recording.rs (Foxglove schemas): {why}. ***\n");
            None
        }
    }
}

/// A demo daemon (`fieldpilot run`, the built-in mock lab) whose log (JSON lines on stderr) is
/// collected: the recorder's last line carries its counters.
struct Logged {
    d: Daemon,
    log: std::sync::Arc<std::sync::Mutex<Vec<Value>>>,
}

fn start_logged(args: &[&str]) -> Logged {
    let state = common::fresh_dir("rec-state");
    let mut child = Command::new(common::BIN)
        .args(["run", "--listen", "127.0.0.1:0"])
        .args(args)
        .env("XDG_STATE_HOME", &state)
        .env("FIELDPILOT_LOG_FORMAT", "json")
        .env_remove("FIELDPILOT_API_TOKEN")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the daemon");
    let log = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let err = child.stderr.take().unwrap();
    let sink = log.clone();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(err).lines().map_while(Result::ok) {
            if let Ok(v) = serde_json::from_str::<Value>(&line) {
                sink.lock().unwrap().push(v);
            }
        }
    });
    let addr = common::api_address(&mut child);
    Logged {
        d: Daemon {
            process: common::Killed(child),
            addr,
            state,
        },
        log,
    }
}

impl Logged {
    /// The first log line whose message is `msg` (waiting up to `secs` for it).
    fn line(&self, msg: &str, secs: f64) -> Value {
        let end = Instant::now() + Duration::from_secs_f64(secs);
        loop {
            if let Some(v) = self
                .log
                .lock()
                .unwrap()
                .iter()
                .find(|v| v["fields"]["message"] == msg)
            {
                return v.clone();
            }
            assert!(Instant::now() < end, "no log line {msg:?} in {secs} s");
            std::thread::sleep(Duration::from_millis(20)); // the log has no event to await
        }
    }

    fn stop(&mut self) {
        self.d.stop();
    }
}

fn run_json(cmd: &mut Command) -> Value {
    let out = cmd.output().expect("run");
    assert!(
        out.status.success(),
        "{cmd:?}: {}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "{cmd:?} printed no JSON ({e}): {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// The recording's metadata records, by name, as JSON (our own reader).
fn rec_meta(path: &Path) -> Value {
    serde_json::to_value(&fieldpilot::record::read::read_file(path).unwrap().metadata).unwrap()
}

fn fieldpilot(args: &[&str]) -> std::process::Output {
    Command::new(common::BIN).args(args).output().unwrap()
}

#[test]
fn a_mock_flight_is_recorded_and_tools_we_did_not_write_read_it() {
    let (Some(py), Some(schemas)) = (python(), schemas()) else {
        return;
    };
    let live_logs = common::fresh_dir("live-logs");
    let mut l = start_logged(&["--log-dir", live_logs.to_str().unwrap(), "--tlog"]);
    let d = &l.d;
    let (_, h) = d.http("GET", "/health", None);
    assert_eq!(h["recording"]["state"], "recording", "{h}");
    let path = PathBuf::from(h["recording"]["path"].as_str().unwrap());
    assert!(
        path.starts_with(d.state.join("fieldpilot/recordings")),
        "{path:?}"
    );
    let start = l.line("recording this session", 5.0);
    assert_eq!(start["fields"]["path"], path.display().to_string());

    // Take off, track the wand round its rectangle (past the obstacle) for a while, land.
    let mut ev = d.events();
    common::take_off(d, &mut ev, "drone1", 1.0);
    // New gains while hovering: the replay must apply them where they were.
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/gains",
        Some(r#"{"lambda1": 2.5, "damping_ratio": 1.0, "lag_s": 0.35, "plant_gain": 1.0}"#),
    );
    assert_eq!(code, 200, "{e}");
    assert_eq!(e["source"], "request", "{e}");
    let (code, e) = d.http(
        "POST",
        "/vehicles/drone1/track",
        Some(r#"{"target": {"body": "wand"}}"#),
    );
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "tracking", 5.0);
    // A virtual obstacle for a while, near the wand's rectangle: the replay must use it from
    // the step that first did, and drop it where it was removed.
    let (code, o) = d.http(
        "POST",
        "/obstacles",
        Some(r#"{"position_ned": [0.5, -0.5, -1.0], "radius_m": 0.1}"#),
    );
    assert_eq!(code, 201, "{o}");
    let end = Instant::now() + Duration::from_secs(3);
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        ev.next(left);
    }
    let (code, e) = common::http_text(
        &d.addr,
        "DELETE",
        &format!("/api/v1/obstacles/{}", o["id"]),
        None,
    );
    assert_eq!(code, 204, "{e}");
    let end = Instant::now() + Duration::from_secs(3);
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        ev.next(left);
    }
    let (code, e) = d.http("POST", "/vehicles/drone1/land", None);
    assert_eq!(code, 200, "{e}");
    let landed: Sample = ev.mode("drone1", "landed", 30.0);
    let steps = landed.vehicle("drone1")["link"]["control_steps"]
        .as_u64()
        .unwrap();
    l.stop();
    let closed = l.line("recording closed", 5.0);
    let own: serde_json::Map<String, Value> =
        serde_json::from_str(closed["fields"]["counts"].as_str().unwrap()).unwrap();
    assert_eq!(common::recordings(&l.d.state), vec![path.clone()]);

    // PyPI mcap, with CRCs validated: the same channels and counts as the daemon's own.
    let got = run_json(
        Command::new(&py)
            .arg("tests/recording/check_mcap.py")
            .arg(&path)
            .arg(&schemas),
    );
    println!("mcap reader: {got}");
    assert_eq!(got["profile"], "fieldpilot");
    assert_eq!(
        got["counts"],
        Value::Object(own.clone()),
        "per-channel counts"
    );
    assert_eq!(got["statistics_channels"], Value::Object(own.clone()));
    let total: u64 = own.values().filter_map(Value::as_u64).sum();
    assert_eq!(got["statistics_messages"], total);
    assert_eq!(closed["fields"]["messages"], total);
    assert_eq!(closed["fields"]["dropped"], 0);
    for topic in [
        "/mocap/natnet/raw",
        "/mavlink/drone1/rx",
        "/mavlink/drone1/tx",
        "/api/requests",
        "/vehicles/drone1/step",
        "/vehicles/drone1/mode",
        "/tf",
        "/scene",
        "/bodies/drone1/pose",
        "/bodies/wand/pose",
        "/bodies/obstacle1/pose",
    ] {
        assert!(
            own.get(topic).and_then(Value::as_u64).unwrap_or(0) > 0,
            "{topic} empty"
        );
    }
    // Every step of the flight, at least (the loop also steps before and after it).
    assert!(own["/vehicles/drone1/step"].as_u64().unwrap() >= steps);
    // Foxglove's schemas accept every message of its channels.
    assert_eq!(got["invalid"], serde_json::json!([]), "schema violations");
    for s in [
        "foxglove.FrameTransform",
        "foxglove.PoseInFrame",
        "foxglove.SceneUpdate",
    ] {
        assert!(got["foxglove"][s].as_u64().unwrap_or(0) > 0, "no {s}");
    }
    assert_eq!(got["mavlink_bad"], 0, "pymavlink found bad MAVLink bytes");
    for t in [
        "rx:HEARTBEAT",
        "rx:LOCAL_POSITION_NED",
        "rx:COMMAND_ACK",
        "tx:HEARTBEAT",
        "tx:SET_POSITION_TARGET_LOCAL_NED",
        "tx:VISION_POSITION_ESTIMATE",
        "tx:COMMAND_LONG",
    ] {
        assert!(got["mavlink_types"][t].as_u64().unwrap_or(0) > 0, "no {t}");
    }
    assert_eq!(
        got["metadata_names"],
        serde_json::json!(["clocks", "fieldpilot", "timesync"])
    );
    let timesync = &rec_meta(&path)["timesync"];
    assert!(
        timesync["drone1.clock_offset_s"]
            .as_str()
            .and_then(|s| s.parse::<f64>().ok())
            .is_some(),
        "{timesync}"
    );
    assert_eq!(got["has_config"], true);

    // Our own reader: the decisions and the requests, as they happened.
    let rec = fieldpilot::record::read::read_file(&path).unwrap();
    assert!(
        rec.complete && rec.truncated.is_none(),
        "{:?}",
        rec.truncated
    );
    let modes: Vec<String> = rec
        .messages
        .iter()
        .filter(|m| m.topic == "/vehicles/drone1/mode")
        .map(|m| serde_json::from_slice::<Value>(&m.data).unwrap()["to"].to_string())
        .collect();
    for m in ["taking_off", "hovering", "tracking", "landing", "landed"] {
        assert!(modes.contains(&format!("\"{m}\"")), "{m} not in {modes:?}");
    }
    let json_on = |topic: &str| -> Vec<Value> {
        rec.messages
            .iter()
            .filter(|m| m.topic == topic)
            .map(|m| serde_json::from_slice(&m.data).unwrap())
            .collect()
    };
    let requests = json_on("/api/requests");
    let paths: Vec<&str> = requests
        .iter()
        .map(|r| r["path"].as_str().unwrap())
        .collect();
    assert_eq!(
        paths,
        [
            "/api/v1/vehicles/drone1/takeoff",
            "/api/v1/vehicles/drone1/gains",
            "/api/v1/vehicles/drone1/track",
            "/api/v1/obstacles",
            "/api/v1/obstacles/1",
            "/api/v1/vehicles/drone1/land"
        ]
    );
    let gains = json_on("/vehicles/drone1/gains");
    assert_eq!(gains.len(), 1, "{gains:?}");
    assert_eq!(gains[0]["lambda1"], 2.5, "{gains:?}");
    for r in &requests {
        let want = match r["method"].as_str() {
            Some("DELETE") => 204,
            _ if r["path"] == "/api/v1/obstacles" => 201,
            _ => 200,
        };
        assert_eq!(r["status"], want, "{r}");
        assert!(
            r["remote"].as_str().unwrap().starts_with("127.0.0.1:"),
            "{r}"
        );
    }
    assert!(requests[2]["body"].as_str().unwrap().contains("wand"));
    // Log time is the loop's clock anchored to the wall clock: within the test's own span.
    let (first, last) = (rec.messages[0].log_ns, rec.messages.last().unwrap().log_ns);
    let wall = |t: std::time::SystemTime| {
        t.duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64
    };
    assert!(last > first && last <= wall(std::time::SystemTime::now()));

    // The tlog, through pymavlink's mavutil (MAVExplorer's reader): the same frames as
    // pymavlink found in the recording's raw datagrams.
    let out_dir = common::fresh_dir("tlogs");
    let out = fieldpilot(&[
        "export",
        "tlog",
        path.to_str().unwrap(),
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stem = path.file_stem().unwrap().to_string_lossy();
    let tlog = out_dir.join(format!("{stem}-drone1.tlog"));
    let t = run_json(
        Command::new(&py)
            .arg("tests/recording/read_tlog.py")
            .arg(&tlog),
    );
    println!("tlog: {t}");
    let mut want = std::collections::BTreeMap::<String, u64>::new();
    for (k, n) in got["mavlink_types"].as_object().unwrap() {
        let ty = k.split_once(':').unwrap().1.to_string();
        *want.entry(ty).or_default() += n.as_u64().unwrap();
    }
    let have: std::collections::BTreeMap<String, u64> =
        serde_json::from_value(t["types"].clone()).unwrap();
    assert_eq!(have, want, "tlog message counts");
    assert_eq!(t["backwards"], 0, "tlog time goes back");
    let span_s = t["last"].as_f64().unwrap() - t["first"].as_f64().unwrap();
    assert!(span_s > 10.0, "the tlog spans {span_s} s");
    // The live tlog (`run --tlog`), written beside the recording as the frames came: the same
    // frames, in time order, as the export.
    let live = path.with_file_name(format!("{stem}-drone1.tlog"));
    let lt = run_json(
        Command::new(&py)
            .arg("tests/recording/read_tlog.py")
            .arg(&live),
    );
    println!("live tlog: {lt}");
    assert_eq!(lt["types"], t["types"], "live tlog message counts");
    assert_eq!(lt["backwards"], 0, "the live tlog's time goes back");
    assert_eq!(lt["first"], t["first"]);
    assert_eq!(lt["last"], t["last"]);

    replays_bit_for_bit(&path, &rec);

    // The recording holds the flight log: `export csv` writes the daemon's own CSV again, row
    // for row, and `report` reads the recording.
    let csv_dir = common::fresh_dir("csv");
    let out = fieldpilot(&[
        "export",
        "csv",
        path.to_str().unwrap(),
        "--out",
        csv_dir.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let csvs = |dir: &Path| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap()
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "csv"))
            .collect();
        v.sort();
        v
    };
    let (live, exported) = (csvs(&live_logs), csvs(&csv_dir));
    assert_eq!(
        (live.len(), exported.len()),
        (1, 1),
        "{live:?} {exported:?}"
    );
    let (a, b) = (
        std::fs::read_to_string(&live[0]).unwrap(),
        std::fs::read_to_string(&exported[0]).unwrap(),
    );
    assert!(a.lines().count() > 500);
    assert_eq!(a, b, "the exported flight log differs from the daemon's");
    // Named by when the flight took off (the recording's clock and the log thread's may fall
    // on either side of a second).
    let took_off = |p: &Path| -> i64 {
        let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        stem.rsplit('-')
            .next()
            .and_then(|t| t.parse().ok())
            .unwrap_or(0)
    };
    assert!(
        (took_off(&live[0]) - took_off(&exported[0])).abs() <= 1,
        "{live:?} {exported:?}"
    );
    let out = fieldpilot(&["report", "--json", path.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let r: Value = serde_json::from_slice(&out.stdout).unwrap();
    let tracking = r["modes"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m[0] == "tracking")
        .and_then(|m| m[1].as_f64());
    assert!(tracking.is_some_and(|t| t > 5.0), "{r}");
}

/// `fieldpilot replay`: the recorded mocap through the decoders and world, every recorded step
/// through the controller again, each command bit for bit the flown one; twice the same hash.
/// A changed gain gives other setpoints (and still exits 0); a tampered step is named.
fn replays_bit_for_bit(path: &Path, rec: &fieldpilot::record::read::Recording) {
    let replay = |extra: &[&str]| {
        let out = fieldpilot(&[&["replay", "--json", path.to_str().unwrap()], extra].concat());
        assert!(
            out.status.success(),
            "replay {extra:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice::<Value>(&out.stdout).unwrap()
    };
    let a = replay(&[]);
    let b = replay(&[]);
    println!("replay: {a}");
    let v = &a["vehicles"][0];
    assert_eq!(v["name"], "drone1");
    assert!(v["flown"].as_u64().unwrap() > 500, "{v}");
    assert_eq!(v["identical"], v["flown"], "{a}");
    assert_eq!(a["first_difference"], Value::Null);
    assert_eq!(a["hash"], b["hash"], "two replays, two hashes");
    // The frames sent, encoded again from the replay: every setpoint a step sent, and every
    // vision pose, byte for byte.
    let f = &v["frames"];
    let n = |k: &str| f[k].as_u64().unwrap();
    assert!(n("setpoints") > 500 && n("poses") > 200, "{f}");
    assert_eq!(n("setpoints_identical"), n("setpoints_compared"), "{f}");
    assert!(
        n("setpoints_compared") + n("setpoints_held") == n("setpoints"),
        "{f}"
    );
    assert!(n("setpoints_held") <= 2, "{f}");
    assert_eq!(n("poses_identical"), n("poses"), "{f}");
    assert!(a["frames"].as_u64().unwrap() > 500);
    // The state machine again: every step's tick on the replayed world and the recorded link
    // view gives the recorded mode and actions, and the take-off, track and land requests the
    // recorded verdicts.
    let m = &v["machine"];
    let k = |key: &str| m[key].as_u64().unwrap();
    assert_eq!(m["replayed"], true, "{m}");
    assert_eq!(k("steps"), v["steps"].as_u64().unwrap(), "{m}");
    assert_eq!(k("modes_identical"), k("steps"), "{m}");
    assert_eq!(k("actions_identical"), k("actions"), "{m}");
    assert!(k("actions") >= 1, "the climb's switch to offboard: {m}");
    // Each flown step's goal planned again (the hover point, the wand tracked), bit for bit:
    // the controller flew those.
    assert_eq!(k("goals"), v["flown"].as_u64().unwrap(), "{m}");
    assert_eq!(k("goals_identical"), k("goals"), "{m}");
    assert!(k("requests") >= 3, "take-off, track, land: {m}");
    assert_eq!(k("requests_identical"), k("requests"), "{m}");
    assert!(
        k("mode_changes") >= 4,
        "landed, taking off, hovering, tracking, landing: {m}"
    );
    machine_tampering_is_named(rec);
    let what_if = replay(&["--set", "vehicles.drone1.gains.lambda1=2.0"]);
    let w = &what_if["vehicles"][0];
    assert!(w["setpoint_diff_rms"].as_f64().unwrap() > 0.01, "{w}");
    assert!(w["identical"].as_u64().unwrap() < v["flown"].as_u64().unwrap());
    assert_ne!(what_if["hash"], a["hash"]);
    // A step whose recorded setpoint was changed is the first difference, named.
    let mut tampered = rec.clone();
    let k = tampered
        .messages
        .iter()
        .position(|m| {
            m.topic == "/vehicles/drone1/step"
                && serde_json::from_slice::<Value>(&m.data).unwrap()["setpoint_ned"].is_array()
        })
        .unwrap();
    let mut step: Value = serde_json::from_slice(&tampered.messages[k].data).unwrap();
    step["setpoint_ned"][0] = serde_json::json!(step["setpoint_ned"][0].as_f64().unwrap() + 1e-12);
    tampered.messages[k].data = serde_json::to_vec(&step).unwrap();
    let r = fieldpilot::replay::replay(&tampered, &[]).unwrap();
    let d = r.first_difference.expect("the tampered step is found");
    assert!(d.starts_with("drone1 step"), "{d}");
    // A setpoint frame whose vx was changed by one unit in the last place (its CRC made
    // again: a frame as valid as the sent one) is named.
    let mut forged = rec.clone();
    let k = forged
        .messages
        .iter()
        .rposition(|m| m.topic == "/mavlink/drone1/tx" && m.data.len() == 65)
        .unwrap();
    let mut reader = mavlink::MavlinkReader::with_capacity(280, &forged.messages[k].data[..]);
    let raw = reader
        .read_any_raw_message_signed::<mavlink::dialects::common::MavMessage>(None)
        .unwrap();
    let header = mavlink::MavHeader {
        system_id: raw.system_id(),
        component_id: raw.component_id(),
        sequence: raw.sequence(),
    };
    use mavlink::Message as _;
    let mut msg = mavlink::dialects::common::MavMessage::parse(
        raw.version(),
        raw.message_id(),
        raw.payload(),
    )
    .unwrap();
    let mavlink::dialects::common::MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = &mut msg else {
        panic!("not a setpoint: {msg:?}");
    };
    d.vx = f32::from_bits(d.vx.to_bits() ^ 1);
    let mut out = Vec::new();
    mavlink::write_versioned_msg(&mut out, mavlink::MavlinkVersion::V2, header, &msg).unwrap();
    forged.messages[k].data = out;
    let r = fieldpilot::replay::replay(&forged, &[]).unwrap();
    let d = r.first_difference.expect("the forged frame is found");
    assert!(d.starts_with("drone1: the setpoint frame"), "{d}");
    assert_eq!(
        r.vehicles[0].frames.setpoints_identical + 1,
        r.vehicles[0].frames.setpoints_compared
    );
    // The virtual obstacle: the steps where it came and went carry the list, and without them
    // the replay flies other setpoints (so it was the one in force).
    let mut lists = Vec::new();
    let mut blind = rec.clone();
    for m in blind
        .messages
        .iter_mut()
        .filter(|m| m.topic == "/vehicles/drone1/step")
    {
        let mut step: Value = serde_json::from_slice(&m.data).unwrap();
        if let Some(l) = step.as_object_mut().unwrap().remove("virtual_obstacles") {
            lists.push(l.as_array().unwrap().len());
            m.data = serde_json::to_vec(&step).unwrap();
        }
    }
    assert_eq!(lists, vec![1, 0], "the list each change carried");
    // (Without the lists, a recording that changed them is refused as an older one's.)
    let e = fieldpilot::replay::replay(&blind, &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("older fieldpilot"), "{e}");
    blind.messages.retain(|m| {
        !(m.topic == "/api/requests"
            && serde_json::from_slice::<Value>(&m.data).unwrap()["path"]
                .as_str()
                .unwrap()
                .starts_with("/api/v1/obstacles"))
    });
    let r = fieldpilot::replay::replay(&blind, &[]).unwrap();
    assert!(r.first_difference.is_some(), "{r:?}");
    plant_what_ifs(&replay);
}

/// The machine's recorded inputs altered: a link view that says the link was lost, and a
/// take-off request that observed no mocap. Each is named as the first difference.
fn machine_tampering_is_named(rec: &fieldpilot::record::read::Recording) {
    // A step in flight (hovering or tracking) whose link view says the link was lost: the
    // machine goes to `disconnected` where the recording flew on.
    let mut lost = rec.clone();
    let k = lost
        .messages
        .iter()
        .position(|m| {
            m.topic == "/vehicles/drone1/step"
                && serde_json::from_slice::<Value>(&m.data).unwrap()["mode"] == "tracking"
        })
        .expect("a tracking step");
    let mut step: Value = serde_json::from_slice(&lost.messages[k].data).unwrap();
    let link = serde_json::json!({"connected": false, "armed": true, "on_ground": false,
        "vehicle_mode": "offboard", "heartbeat_age_s": 0.1, "commands_busy": false});
    step["machine"] = serde_json::json!({ "link": link });
    lost.messages[k].data = serde_json::to_vec(&step).unwrap();
    let r = fieldpilot::replay::replay(&lost, &[]).unwrap();
    let d = r.first_difference.expect("the lost link is found");
    assert!(
        d.starts_with("drone1's state machine: step")
            && d.contains("mode tracking recorded, disconnected replayed"),
        "{d}"
    );
    assert!(r.vehicles[0].machine.modes_identical < r.vehicles[0].machine.steps);
    // The take-off request as if it had observed no mocap: the replayed machine refuses it.
    let mut blind = rec.clone();
    let k = blind
        .messages
        .iter()
        .position(|m| {
            m.topic == "/vehicles/drone1/machine"
                && serde_json::from_slice::<Value>(&m.data).unwrap()["request"]["request"]
                    == "takeoff"
        })
        .expect("the take-off's record");
    let mut req: Value = serde_json::from_slice(&blind.messages[k].data).unwrap();
    assert_eq!(req["outcome"], "accepted", "{req}");
    req["observation"]["mocap_age_s"] = Value::Null;
    blind.messages[k].data = serde_json::to_vec(&req).unwrap();
    let r = fieldpilot::replay::replay(&blind, &[]).unwrap();
    let d = r.first_difference.expect("the refused take-off is found");
    assert!(
        d.starts_with("drone1's state machine: the request after step") && d.contains("NoMocap"),
        "{d}"
    );
    // Without its requests (the channel gone, as in a session with none), the machine still
    // ticks on the steps' link views, and never taking off is the first difference.
    let mut deaf = rec.clone();
    deaf.messages
        .retain(|m| m.topic != "/vehicles/drone1/machine");
    deaf.channels.remove("/vehicles/drone1/machine");
    let r = fieldpilot::replay::replay(&deaf, &[]).unwrap();
    assert!(
        r.vehicles[0].machine.replayed,
        "{:?}",
        r.vehicles[0].machine
    );
    assert_eq!(r.vehicles[0].machine.requests, 0);
    let d = r.first_difference.expect("the missing take-off is found");
    assert!(
        d.starts_with("drone1's state machine: step")
            && d.contains("mode taking_off recorded, landed replayed"),
        "{d}"
    );
}

/// `fieldpilot replay --plant`: the loop closed on the simulator's plants from the recorded
/// start. The mock vehicle flew the quadrotor plant, so that plant flies nearly the recorded
/// flight; a slow lag plant (τ 1 s) falls behind it and the goal.
fn plant_what_ifs(replay: &dyn Fn(&[&str]) -> Value) {
    let out = common::fresh_dir("plant-out");
    let q = replay(&["--plant", "quadrotor", "--out", out.to_str().unwrap()]);
    let again = replay(&["--plant", "quadrotor"]);
    assert_eq!(q["hash"], again["hash"], "deterministic");
    let q = &q["plant"][0];
    let lag = replay(&["--plant", "lag"]);
    let lag = &lag["plant"][0];
    println!("plant quadrotor: {q}\nplant lag: {lag}");
    assert_eq!(q["name"], "drone1");
    assert_eq!(q["segments"], 1, "hover and track: one flown segment");
    assert!(q["steps"].as_u64().unwrap() > 500, "{q}");
    let diff = |v: &Value| v["position_diff_rms_m"].as_f64().unwrap();
    assert!(diff(q) < 0.05, "the mock's own plant: {q}");
    assert!(diff(q) > 0.0, "the plant, not the recorded pose: {q}");
    assert!(diff(lag) > 3.0 * diff(q), "{lag}");
    let err = |v: &Value| v["simulated"]["goal_error_rms_m"].as_f64().unwrap();
    assert!(err(lag) > err(q), "{lag}");
    let flown = q["recorded"]["goal_error_rms_m"].as_f64().unwrap();
    assert!((err(q) - flown).abs() < 0.05, "{q}");
    assert!(
        q["simulated"]["min_clearance_m"].as_f64().unwrap() > 0.3,
        "{q}"
    );
    for ext in ["svg", "csv"] {
        let f = out.join(format!("drone1.plant-quadrotor.{ext}"));
        let text = std::fs::read_to_string(&f).unwrap_or_else(|e| panic!("{f:?}: {e}"));
        assert!(text.len() > 1000, "{f:?}");
    }
}

#[test]
fn a_recording_killed_with_9_reads_to_its_last_second_and_is_recovered() {
    let py = python();
    let mut l = start_logged(&[]);
    let d = &l.d;
    let mut ev = d.events();
    common::take_off(d, &mut ev, "drone1", 1.0);
    let end = Instant::now() + Duration::from_secs(3);
    while let Some(left) = end.checked_duration_since(Instant::now()) {
        ev.next(left);
    }
    let (_, h) = d.http("GET", "/health", None);
    let path = PathBuf::from(h["recording"]["path"].as_str().unwrap());
    l.d.process.0.kill().unwrap();
    let killed = std::time::SystemTime::now();
    l.d.process.0.wait().unwrap();
    let rec = fieldpilot::record::read::read_file(&path).unwrap();
    let why = rec
        .truncated
        .clone()
        .expect("a killed recording is cut short");
    assert!(!rec.complete);
    assert!(why.contains("byte"), "names the offset: {why}");
    let last_ns = rec.messages.iter().map(|m| m.log_ns).max().unwrap();
    let killed_ns = killed
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64;
    let lost_s = killed_ns.saturating_sub(last_ns) as f64 * 1e-9;
    println!(
        "kill -9: {} messages read back, the last {lost_s:.2} s before the kill ({why})",
        rec.messages.len()
    );
    // A chunk is closed every second; allow for the kill's own latency.
    assert!(lost_s < 1.5, "lost {lost_s:.2} s");
    assert!(
        rec.messages
            .iter()
            .any(|m| m.topic == "/vehicles/drone1/mode"
                && m.data.windows(8).any(|w| w == b"hovering"))
    );

    let fixed = path.with_file_name("recovered.mcap");
    let out = fieldpilot(&[
        "record",
        "recover",
        path.to_str().unwrap(),
        "--out",
        fixed.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let again = fieldpilot::record::read::read_file(&fixed).unwrap();
    assert!(again.complete, "{:?}", again.truncated);
    assert_eq!(again.counts(), rec.counts());
    let info = fieldpilot(&["record", "info", "--json", fixed.to_str().unwrap()]);
    let info: Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(info["complete"], true);
    assert_eq!(info["messages"], rec.messages.len());
    if let (Some(py), Some(schemas)) = (py, schemas()) {
        let got = run_json(
            Command::new(&py)
                .arg("tests/recording/check_mcap.py")
                .arg(&fixed)
                .arg(&schemas),
        );
        let want: std::collections::BTreeMap<String, u64> = rec.counts();
        let have: std::collections::BTreeMap<String, u64> =
            serde_json::from_value(got["counts"].clone()).unwrap();
        assert_eq!(have, want, "PyPI mcap reads the recovered file whole");
    }
}

/// A recording directory on a 256 KiB tmpfs (its own mount namespace, `unshare -rm`): the
/// disk fills within seconds; the recording stops with its reason, the API and `/metrics` say
/// so, and the vehicle flies on and lands.
#[test]
fn a_full_disk_stops_the_recording_not_the_flight() {
    if !common::can_unshare_mount("a_full_disk_stops_the_recording_not_the_flight") {
        return;
    }
    let d = Daemon::start_under(
        &[
            "unshare",
            "-rm",
            "sh",
            "-c",
            "mount -t tmpfs -o size=262144 tmpfs \"$XDG_STATE_HOME\" && exec \"$@\"",
            "sh",
        ],
        &[],
        None,
        &[],
    );
    let mut ev = d.events();
    common::take_off(&d, &mut ev, "drone1", 1.0);
    let s = ev.until(
        "the recording failed",
        60.0,
        |_| {},
        |_| d.http("GET", "/health", None).1["recording"]["state"] == "failed",
    );
    let (_, h) = d.http("GET", "/health", None);
    let err = h["recording"]["error"].as_str().unwrap_or("");
    println!("full disk: {err}");
    assert!(
        err.contains("No space left") || err.contains("os error 28"),
        "{h}"
    );
    // The flight goes on: hovering, stepping.
    let before = s.vehicle("drone1")["link"]["control_steps"]
        .as_u64()
        .unwrap();
    let later = ev.until(
        "more steps after the disk filled",
        5.0,
        |_| {},
        |x| {
            x.vehicle("drone1")["link"]["control_steps"]
                .as_u64()
                .unwrap()
                > before + 100
        },
    );
    assert_eq!(later.mode("drone1"), "hovering");
    let (_, m) = common::http_text(&d.addr, "GET", "/api/v1/metrics", None);
    assert!(m.lines().any(|l| l == "fieldpilot_recording 0"), "{m}");
    let dropped: f64 = m
        .lines()
        .find_map(|l| l.strip_prefix("fieldpilot_record_dropped_total "))
        .and_then(|v| v.parse().ok())
        .unwrap();
    assert!(dropped > 0.0);
    let (code, e) = d.http("POST", "/vehicles/drone1/land", None);
    assert_eq!(code, 200, "{e}");
    ev.mode("drone1", "landed", 30.0);
}
