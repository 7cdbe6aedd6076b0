//! The fuzzing campaign's corpus, replayed on stable on every run (docs/development.md,
//! "Fuzzing"): every input libFuzzer kept for a target (`fuzz/corpus/TARGET`, the inputs that
//! reached new code, minimised with `cargo fuzz cmin`) goes through the same entry point
//! (`fieldpilot::fuzzing`) as under the fuzzer. None may panic, and none may make the heap grow
//! past the campaign's stated bound (measured here with a counting allocator: the peak of live
//! heap bytes while the input runs, above what was live before it).
//!
//! `cargo test --test fuzz_corpus -- --ignored write_seeds` writes the campaign's seeds (valid
//! messages of every format, from the project's own encoders) into `fuzz/corpus`.

use fieldpilot::fuzzing::TARGETS;
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// The bound on one input's heap (peak live bytes above the start), B: 64 MiB.
const HEAP_BOUND: usize = 64 << 20;

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

fn grew(n: usize) {
    let live = LIVE.fetch_add(n, Ordering::Relaxed) + n;
    PEAK.fetch_max(live, Ordering::Relaxed);
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        grew(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size >= layout.size() {
            grew(new_size - layout.size());
        } else {
            LIVE.fetch_sub(layout.size() - new_size, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn corpus(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/corpus")
        .join(target)
}

/// Every target's corpus: inputs, the largest heap one took, the slowest one's time.
#[test]
fn every_input_of_the_fuzzing_corpus_runs_clean() {
    // One test, one thread: the allocator's counts are the input's alone.
    for (name, run) in TARGETS {
        let dir = corpus(name);
        let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
            .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
            .filter_map(|e| e.ok().map(|e| e.path()))
            .collect();
        files.sort();
        assert!(
            files.len() >= 10,
            "{name}: {} inputs in {}",
            files.len(),
            dir.display()
        );
        let (mut worst, mut slowest) = ((0usize, PathBuf::new()), 0.0f64);
        for f in &files {
            let data = std::fs::read(f).unwrap();
            let base = LIVE.load(Ordering::Relaxed);
            PEAK.store(base, Ordering::Relaxed);
            let t = std::time::Instant::now();
            let ok = std::panic::catch_unwind(|| run(&data));
            slowest = slowest.max(t.elapsed().as_secs_f64());
            assert!(ok.is_ok(), "{name}: {} panicked", f.display());
            let heap = PEAK.load(Ordering::Relaxed).saturating_sub(base);
            if heap > worst.0 {
                worst = (heap, f.clone());
            }
        }
        println!(
            "{name}: {} inputs, the largest heap {:.1} KiB ({}), the slowest {:.1} ms",
            files.len(),
            worst.0 as f64 / 1024.0,
            worst.1.file_name().and_then(|n| n.to_str()).unwrap_or(""),
            slowest * 1e3
        );
        assert!(
            worst.0 <= HEAP_BOUND,
            "{name}: {} took {} bytes of heap (bound {HEAP_BOUND})",
            worst.1.display(),
            worst.0
        );
    }
}

/// A MAVLink 2 frame of `msg` from system 1, as a length-prefixed datagram of the
/// `mavlink_session` target.
fn datagram(seq: u8, msgs: &[mavlink::dialects::common::MavMessage]) -> Vec<u8> {
    let mut frames = Vec::new();
    for (k, m) in msgs.iter().enumerate() {
        let h = mavlink::MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: seq.wrapping_add(k as u8),
        };
        mavlink::write_versioned_msg(&mut frames, mavlink::MavlinkVersion::V2, h, m).unwrap();
    }
    let mut out = (frames.len() as u16).to_le_bytes().to_vec();
    out.extend(frames);
    out
}

fn mavlink_seeds() -> Vec<Vec<u8>> {
    use mavlink::dialects::common::*;
    let hb = |mode: u32, status| {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            system_status: status,
            mavlink_version: 3,
        })
    };
    let ack = |command, result| {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            ..Default::default()
        })
    };
    let pos = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms: 1000,
        x: 0.1,
        y: 0.2,
        z: -1.0,
        vz: -0.3,
        ..Default::default()
    });
    let att = MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: 1000,
        yaw: 0.5,
        ..Default::default()
    });
    let ext = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
        landed_state: MavLandedState::MAV_LANDED_STATE_IN_AIR,
        ..Default::default()
    });
    let ts = MavMessage::TIMESYNC(TIMESYNC_DATA {
        tc1: 0,
        ts1: 123_456_789,
        ..Default::default()
    });
    let param = MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
        param_id: (*b"MIS_TAKEOFF_ALT\0").into(),
        param_value: 1.0,
        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        ..Default::default()
    });
    let text = MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity: MavSeverity::MAV_SEVERITY_WARNING,
        ..Default::default()
    });
    let standby = hb(0, MavState::MAV_STATE_STANDBY);
    // PX4's custom mode: main mode << 16 | sub mode << 24 (offboard 6, auto 4 / takeoff 2).
    let offboard = hb(6 << 16, MavState::MAV_STATE_ACTIVE);
    let takeoff = hb((4 << 16) | (2 << 24), MavState::MAV_STATE_ACTIVE);
    let sequences: Vec<Vec<Vec<u8>>> = vec![
        vec![datagram(0, std::slice::from_ref(&standby))],
        vec![
            datagram(0, std::slice::from_ref(&standby)),
            datagram(1, &[pos.clone(), att.clone()]),
            datagram(3, std::slice::from_ref(&ts)),
            datagram(4, &[ext.clone(), param.clone()]),
        ],
        vec![
            datagram(0, std::slice::from_ref(&standby)),
            datagram(
                1,
                &[ack(
                    MavCmd::MAV_CMD_NAV_TAKEOFF,
                    MavResult::MAV_RESULT_ACCEPTED,
                )],
            ),
            datagram(2, &[takeoff, pos.clone()]),
            datagram(
                4,
                &[ack(
                    MavCmd::MAV_CMD_DO_SET_MODE,
                    MavResult::MAV_RESULT_ACCEPTED,
                )],
            ),
            datagram(5, &[offboard]),
            datagram(5, &[text]),
        ],
        vec![
            datagram(200, std::slice::from_ref(&standby)),
            datagram(255, &[pos, att, ext]),
            datagram(
                3,
                &[ack(MavCmd::MAV_CMD_NAV_LAND, MavResult::MAV_RESULT_DENIED)],
            ),
            datagram(3, &[ts]),
        ],
    ];
    sequences.into_iter().map(|s| s.concat()).collect()
}

fn natnet_seeds() -> Vec<Vec<u8>> {
    use fieldpilot::mocap::natnet::{self, Frame, ModelName, RigidBody, ServerInfo, Version};
    let frame = Frame {
        frame_number: 5,
        bodies: (0..3)
            .map(|i| RigidBody {
                id: i,
                tracked: true,
                ..Default::default()
            })
            .collect(),
        ..Frame::default()
    };
    let mut out = Vec::new();
    for v in [Version::V3_0, Version::V3_1, Version::V4_0, Version::V4_1] {
        let mut buf = Vec::new();
        natnet::encode_frame(&frame, v, &mut buf);
        out.push(buf);
        let models = [ModelName {
            id: 1,
            name: "drone1".into(),
        }];
        out.push(natnet::encode_modeldef(&models, v));
    }
    out.push(natnet::encode_server_info(&ServerInfo {
        app_name: "Motive".into(),
        app_version: [3, 1, 0, 0],
        natnet_version: [4, 1, 0, 0],
        clock_hz: 10_000_000,
        data_port: 1511,
        multicast: false,
        multicast_group: [239, 255, 42, 99],
    }));
    out.push(natnet::encode_connect("fieldpilot", Some(Version::V4_1)));
    out
}

fn qtm_seeds() -> Vec<Vec<u8>> {
    use fieldpilot::mocap::qtm::{self, Body6d, Frame6d};
    let frame = Frame6d {
        bodies: vec![Body6d::default(); 2],
        ..Default::default()
    };
    let mut out = Vec::new();
    for residual in [false, true] {
        let mut six = Vec::new();
        qtm::encode_6d(&frame, residual, &mut six);
        let mut p = Vec::new();
        qtm::encode_packet(3, &six, &mut p);
        out.push(p);
    }
    let names = ["drone1".to_string(), "wand".to_string()];
    let mut xml = Vec::new();
    qtm::encode_text(2, &qtm::encode_6d_parameters(&names), &mut xml);
    out.push(xml);
    let mut cmd = Vec::new();
    qtm::encode_text(1, "StreamFrames AllFrames UDP:4545 6DEuler 6D", &mut cmd);
    out.push(cmd);
    out
}

fn vrpn_seeds() -> Vec<Vec<u8>> {
    use fieldpilot::mocap::vrpn::{self, Header, PosQuat};
    let mut out = Vec::new();
    for n in [1, 3] {
        let mut s = vrpn::COOKIE.to_vec();
        vrpn::encode_description(vrpn::TYPE_DESCRIPTION, 0, vrpn::POS_QUAT, 0, 0, &mut s);
        for i in 0..n {
            vrpn::encode_description(vrpn::SENDER_DESCRIPTION, i, &format!("t{i}"), 0, 0, &mut s);
            let r = PosQuat {
                sensor: 0,
                pos: [1.0, 2.0, 3.0],
                quat: [0.0, 0.0, 0.0, 1.0],
            };
            let h = Header {
                sec: 1,
                usec: 2,
                sender: i,
                kind: 0,
            };
            vrpn::encode_message(h, 0, &vrpn::encode_pos_quat(&r), &mut s);
        }
        out.push(s);
    }
    out
}

fn text_seeds(texts: &[&str]) -> Vec<Vec<u8>> {
    texts.iter().map(|t| t.as_bytes().to_vec()).collect()
}

fn config_seeds() -> Vec<Vec<u8>> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("config");
    let mut out: Vec<Vec<u8>> = std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .filter_map(|p| std::fs::read(p).ok())
        .collect();
    out.sort();
    out
}

fn recording_seeds() -> Vec<Vec<u8>> {
    // Small recordings the project's own recorder writes: a vehicle's steps, and raw NatNet.
    use fieldpilot::record::{Payload, RecordConfig, Recorder, Topic};
    use std::time::{Duration, Instant};
    let mut out = Vec::new();
    for n in [3u64, 20] {
        let dir = std::env::temp_dir().join(format!("fuzz-seed-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let cfg = RecordConfig {
            dir: Some(dir.clone()),
            ..RecordConfig::default()
        };
        let base = Instant::now();
        let mut meta = std::collections::BTreeMap::new();
        meta.insert("format_version".into(), "1".into());
        let r = Recorder::start(&cfg, base, meta).unwrap();
        let raw = r.channel(Topic::raw("/mocap/natnet/raw", "natnet"));
        let step = r.channel(Topic::json(
            "/vehicles/drone1/step",
            "fieldpilot.Step",
            "{}",
        ));
        let frame = natnet_seeds().swap_remove(6);
        for i in 0..n {
            let at = base + Duration::from_millis(10 * i);
            raw.bytes(at, &frame);
            let mode = if i == 0 { "landed" } else { "taking_off" };
            step.log(
                at,
                Payload::Json(serde_json::json!({"t_s": i as f64 * 0.01, "mode": mode,
                    "position_ned": [0.0, 0.0, -0.01 * i as f64], "link_connected": true})),
            );
        }
        r.close(Duration::from_secs(10));
        out.push(std::fs::read(r.status().path.unwrap()).unwrap());
        let _ = std::fs::remove_dir_all(&dir);
    }
    out
}

#[test]
#[ignore = "writes the campaign's seeds into fuzz/corpus"]
fn write_seeds() {
    let seeds: Vec<(&str, Vec<Vec<u8>>)> = vec![
        ("natnet", natnet_seeds()),
        ("qtm", qtm_seeds()),
        ("vrpn", vrpn_seeds()),
        (
            "json",
            text_seeds(&[
                r#"{"t": 1.5, "bodies": [{"name": "drone1", "p": [0.1, 0.2, 1.0], "q": [0, 0, 0, 1]}]}"#,
                r#"{"frame": 7, "axes": "enu", "bodies": [{"name": "wand", "p": [1, 2, 3], "q": [0, 0, 0, 1], "tracked": false}]}"#,
            ]),
        ),
        ("mavlink_session", mavlink_seeds()),
        ("config", config_seeds()),
        (
            "http_body",
            text_seeds(&[
                r#"{"altitude_m": 1.0}"#,
                r#"{"target": {"body": "wand"}, "standoff_m": 1.0, "face_target": true}"#,
                r#"{"target": {"point": [1, 2, -1]}}"#,
                r#"{"target": {"waypoints": [[0, 0, -1], [1, 0, -1]], "dwell_s": 2, "loop": true}}"#,
                r#"{"confirm": true}"#,
                r#"{"fault": "mocap_dropout", "target": "drone1", "duration_s": 2}"#,
                r#"{"position_ned": [1, 1, -1], "radius_m": 0.2}"#,
                "{}",
                " ",
            ]),
        ),
        ("recording", recording_seeds()),
    ];
    for (name, inputs) in seeds {
        let dir = corpus(name);
        std::fs::create_dir_all(&dir).unwrap();
        for (i, d) in inputs.iter().enumerate() {
            std::fs::write(dir.join(format!("seed-{i:02}")), d).unwrap();
        }
        println!("{name}: {} seeds", inputs.len());
    }
}
