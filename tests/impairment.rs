//! A lab's Wi-Fi between the daemon and the vehicle: the real binary against a standalone mock
//! lab (`fieldpilot mock`, a PX4 mock flying on the mocap the daemon forwards), through the
//! tests' impairment relay ([`common::impair`]): loss (independent and in bursts), delay with
//! jitter (reordering), duplication, blackouts. What a lab must see: a whole flight completes
//! without a false failsafe, and a real outage ends in the link-loss failsafe and waits for the
//! operator. `cargo test --test impairment -- --nocapture` prints the numbers (docs/daemon.md
//! has a run's table).

mod common;

use common::impair::{Impairment, Relay};
use common::{dist, Daemon, Events, MockLab, Sample};
use std::time::{Duration, Instant};

/// MAVLink message ids counted at the relay.
const SET_POSITION_TARGET_LOCAL_NED: u32 = 84;
const HEARTBEAT: u32 = 0;
/// The vision pose PX4 is sent.
const VISION_POSITION_ESTIMATE: u32 = 102;

struct Rig {
    /// The vehicle link's relay, and the mocap's (between the rig and the daemon's NatNet
    /// client).
    relay: Relay,
    mocap: Relay,
    d: Daemon,
    _mock: MockLab,
}

/// The compose file's topology on loopback, the vehicle link through one relay (`imp` both
/// ways) and the NatNet stream through another (`mocap` on the rig's datagrams).
fn rig(
    name: &str,
    flavour: &str,
    position_source: &str,
    imp: Impairment,
    mocap: Impairment,
    seed: u64,
) -> Rig {
    rig_with(name, flavour, position_source, (imp, mocap), seed, "")
}

/// The same with `link_extra` added to the vehicle's `[vehicles.link]` (e.g. `radio_baud`).
fn rig_with(
    name: &str,
    flavour: &str,
    position_source: &str,
    (imp, mocap): (Impairment, Impairment),
    seed: u64,
    link_extra: &str,
) -> Rig {
    let mock = MockLab::start(
        1,
        &[
            "--flavour",
            flavour,
            "--position-source",
            position_source,
            "--scenario",
            "static",
        ],
    );
    let far = mock.links[0].parse().expect("the mock vehicle's address");
    let relay = Relay::start(far, imp, imp, seed);
    let rig_addr = mock.natnet.parse().expect("the mock rig's address");
    let mocap_relay = Relay::start(rig_addr, Impairment::default(), mocap, seed ^ 0x55);
    let cfg = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/docker-mock-lab.toml"),
    )
    .unwrap()
    .replace("172.28.0.11:1510", &mocap_relay.near.to_string())
    .replace(
        "\"udpout:172.28.0.11:14540\"",
        &format!("\"udpout:{}\"\n{link_extra}", relay.near),
    )
    .replace("0.0.0.0:0", "127.0.0.1:0")
    .replace("flavour = \"px4\"", &format!("flavour = \"{flavour}\""));
    assert!(cfg.contains(&format!("flavour = \"{flavour}\"")));
    assert!(
        cfg.contains(&mocap_relay.near.to_string()) && cfg.contains(&relay.near.to_string()),
        "the relays' addresses in the configuration"
    );
    let d = Daemon::with_config(&format!("{name}.toml"), &cfg);
    Rig {
        relay,
        mocap: mocap_relay,
        d,
        _mock: mock,
    }
}

fn post(d: &Daemon, path: &str, body: &str) {
    let (code, e) = d.http("POST", path, Some(body));
    assert_eq!(code, 200, "POST {path} {body}: {e}");
}

/// Lands drone1 and waits until it is landed and disarmed.
fn land(d: &Daemon, ev: &mut Events) -> Sample {
    post(d, "/vehicles/drone1/land", "{}");
    ev.until(
        "landed and disarmed",
        40.0,
        |_| {},
        |s| s.mode("drone1") == "landed" && s.vehicle("drone1")["armed"] == false,
    )
}

fn p95(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(((v.len().max(1) - 1) as f64 * 0.95).round() as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

/// Every sample of a flight must be free of failsafes and link losses, and (once flown in
/// offboard) the vehicle's own mode OFFBOARD (PX4) or GUIDED (ArduCopter): PX4's offboard
/// timeout never tripped, nor ArduCopter's guided one.
fn clean(s: &Sample, what: &str) {
    let v = s.vehicle("drone1");
    assert!(
        v["failsafe"].is_null(),
        "{what}: a failsafe on a lossy but working link: {v}"
    );
    assert_eq!(
        v["link"]["connected"], true,
        "{what}: link declared lost: {v}"
    );
    assert_ne!(s.mode("drone1"), "failsafe", "{what}: {v}");
    if matches!(s.mode("drone1").as_str(), "hovering" | "tracking") {
        assert!(
            v["vehicle_mode"] == "OFFBOARD" || v["vehicle_mode"] == "GUIDED",
            "{what}: the vehicle left offboard: {v}"
        );
    }
}

/// Follows the stream until `done`, checking every sample with [`clean`].
fn clean_until(ev: &mut Events, what: &str, secs: f64, done: impl Fn(&Sample) -> bool) -> Sample {
    ev.until(what, secs, |s| clean(s, what), done)
}

/// Take-off, 10 s of hover, a 1.5 m leg, land: all through `imp` both ways.
fn lossy_flight(name: &str, flavour: &str, imp: Impairment, seed: u64) {
    let r = rig(name, flavour, "external", imp, Impairment::default(), seed);
    let d = &r.d;
    let mut ev = d.events();
    common::ready_to_take_off(&mut ev, "drone1");
    let t0 = Instant::now();
    post(d, "/vehicles/drone1/takeoff", r#"{"altitude_m": 1.0}"#);
    let up = clean_until(&mut ev, "hovering after the take-off", 40.0, |s| {
        s.mode("drone1") == "hovering"
    });
    let took = (up.t - t0).as_secs_f64();
    // Hover: the error to the hover point, 10 s.
    let mut err = Vec::new();
    // The samples past 5 cm (time into the hover, error, position, goal), to show a failure.
    let mut off = Vec::new();
    let from = up.t;
    ev.until(
        "10 s of hover",
        15.0,
        |s| {
            clean(s, "hover");
            let v = s.vehicle("drone1");
            if let (Some(p), Some(g)) = (s.pos("drone1"), common::vec3(&v["goal"])) {
                let e = dist(p, g);
                err.push(e);
                if e > 0.05 && off.len() < 40 {
                    off.push(format!(
                        "{:.2} s: {e:.3} m at {p:.3?} for {g:.3?}",
                        (s.t - from).as_secs_f64()
                    ));
                }
            }
        },
        |s| (s.t - from).as_secs_f64() >= 10.0,
    );
    let hover_p95 = p95(&mut err);
    // A leg of 1.5 m and back to hovering there.
    let p = up.pos("drone1").unwrap();
    let to = [p[0] + 1.5, p[1], -1.0];
    post(
        d,
        "/vehicles/drone1/track",
        &format!(
            r#"{{"target": {{"point": [{}, {}, {}]}}}}"#,
            to[0], to[1], to[2]
        ),
    );
    let t1 = Instant::now();
    let there = clean_until(&mut ev, "at the leg's end", 20.0, |s| {
        s.pos("drone1").is_some_and(|q| dist(q, to) < 0.15)
    });
    let leg = (there.t - t1).as_secs_f64();
    post(d, "/vehicles/drone1/land", "{}");
    let down = clean_until(&mut ev, "landed and disarmed", 40.0, |s| {
        s.mode("drone1") == "landed" && s.vehicle("drone1")["armed"] == false
    });
    let link = &down.vehicle("drone1")["link"];
    let (to_vehicle, from_vehicle) = r.relay.counts();
    println!(
        "{name}: take-off {took:.1} s, hover error p95 {hover_p95:.3} m over {} samples, 1.5 m leg {leg:.1} s; \
         link outages 0, loss seen by sequence numbers {:.1} %, duplicates dropped {}; \
         relay to the vehicle {} datagrams, {} lost, {} duplicated; from it {}, {} lost, {} duplicated",
        err.len(),
        link["loss_pct"].as_f64().unwrap_or(f64::NAN),
        link["duplicate_messages"],
        to_vehicle.received,
        to_vehicle.lost,
        to_vehicle.duplicated,
        from_vehicle.received,
        from_vehicle.lost,
        from_vehicle.duplicated,
    );
    assert!(
        hover_p95 <= 0.15,
        "hover error p95 {hover_p95} m (take-off {took:.1} s); past 5 cm:\n{}",
        off.join("\n")
    );
    assert!(
        from_vehicle.duplicated > 0 && link["duplicate_messages"].as_u64().unwrap_or(0) > 0,
        "the vehicle's duplicates reached the link and were dropped: {link}"
    );
    // The relay did what it was set to: within 5 standard deviations of the share lost (bursts
    // of mean length b make about n/b independent draws).
    let n = from_vehicle.received.max(1) as f64;
    let lost = from_vehicle.lost as f64 / n;
    let draws = n / imp.burst.max(1.0);
    let sd = (imp.loss * (1.0 - imp.loss) / draws).sqrt();
    assert!(
        (lost - imp.loss).abs() < 5.0 * sd,
        "the relay lost {lost} of the vehicle's datagrams, set to {}",
        imp.loss
    );
    drop(ev);
    let mut daemon = r.d;
    machine_replays(&mut daemon, name, 3);
}

/// The session's recording replays the state machine as it decided on the lossy link: every
/// step's mode and actions, and every request's verdict, from the recorded link views (the
/// heartbeats' modes and ages, the commands still being retried).
fn machine_replays(d: &mut Daemon, name: &str, min_requests: u64) {
    let (out, r) = d.stop_and_replay();
    assert!(
        r.is_object(),
        "{name}: replay: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m = &r["vehicles"][0]["machine"];
    println!("{name}: the state machine replayed: {m}");
    let k = |key: &str| m[key].as_u64().unwrap_or(0);
    assert_eq!(m["replayed"], true, "{name}: {r}");
    assert_eq!(
        m["first_difference"],
        serde_json::Value::Null,
        "{name}: {m}"
    );
    assert!(
        k("steps") > 1000 && k("modes_identical") == k("steps"),
        "{name}: {m}"
    );
    assert_eq!(k("actions_identical"), k("actions"), "{name}: {m}");
    assert!(
        k("goals") > 100 && k("goals_identical") == k("goals"),
        "{name}: {m}"
    );
    assert!(k("requests") >= min_requests, "{name}: {m}");
    assert_eq!(k("requests_identical"), k("requests"), "{name}: {m}");
    assert!(out.status.success(), "{name}: the replay differs: {r}");
}

#[test]
fn a_whole_flight_at_30_percent_loss_100_ms_jitter_and_duplicates() {
    lossy_flight(
        "lossy-30-independent",
        "px4",
        Impairment::lossy(0.30, 100.0, 60.0, 0.10),
        1,
    );
}

#[test]
fn a_whole_flight_at_30_percent_loss_in_bursts() {
    lossy_flight(
        "lossy-30-bursts",
        "px4",
        Impairment::lossy(0.30, 100.0, 60.0, 0.10).with_bursts(8.0),
        2,
    );
}

#[test]
fn a_whole_flight_at_10_percent_loss_50_ms_jitter() {
    lossy_flight(
        "lossy-10-independent",
        "px4",
        Impairment::lossy(0.10, 50.0, 30.0, 0.10),
        3,
    );
}

/// Not yet reliable: 27 of 28 runs passed after the stale-heartbeat take-off fix; the failure
/// was the take-off's mode change unanswered in 10 attempts (docs/network.md).
#[test]
#[ignore = "ArduCopter at 30 % loss: 1 run in 28 the take-off's mode change is not answered in 10 attempts (docs/network.md)"]
fn an_ardupilot_flight_at_30_percent_loss_100_ms_jitter_and_duplicates() {
    lossy_flight(
        "lossy-30-ardupilot",
        "ardupilot",
        Impairment::lossy(0.30, 100.0, 60.0, 0.10),
        6,
    );
}

/// A 5 s blackout of the vehicle link while hovering: the link-loss failsafe within the link
/// timeout; the vehicle flies its own failsafe (PX4 leaves offboard 1 s after the last
/// setpoint) and reports it; when the link is back nothing is streamed (no setpoint burst, no
/// silent resume) until the operator's hover, which takes it back; then it lands.
#[test]
fn a_five_second_blackout_is_the_link_loss_failsafe_and_waits_for_the_operator() {
    let r = rig(
        "blackout",
        "px4",
        "simulated",
        Impairment::lossy(0.10, 50.0, 30.0, 0.0),
        Impairment::default(),
        4,
    );
    let d = &r.d;
    let mut ev = d.events();
    let up = common::take_off(d, &mut ev, "drone1", 1.0);
    let p0 = up.pos("drone1").unwrap();
    let t0 = Instant::now();
    r.relay.blackout(Duration::from_secs(5));
    let lost = ev.mode("drone1", "disconnected", 6.0);
    let detected = (lost.t - t0).as_secs_f64();
    assert_eq!(lost.vehicle("drone1")["failsafe"], "link_lost");
    // Link timeout 3 s, plus its 50 ms check and the stream's 0.1 s.
    assert!(
        (3.0..=3.5).contains(&detected),
        "link loss declared {detected} s into the blackout"
    );
    let back = ev.until(
        "the link back",
        10.0,
        |_| {},
        |s| s.vehicle("drone1")["link"]["connected"] == true,
    );
    let returned = (back.t - t0).as_secs_f64();
    let setpoints = |r: &Relay| {
        r.counts()
            .0
            .by_msg
            .get(&SET_POSITION_TARGET_LOCAL_NED)
            .copied()
            .unwrap_or(0)
    };
    let before = setpoints(&r.relay);
    // Three seconds of the link back: failsafe, the vehicle's own mode, no setpoint.
    let waited = ev.until(
        "3 s with the link back",
        5.0,
        |s| {
            assert_ne!(s.mode("drone1"), "hovering", "resumed by itself");
            assert_ne!(s.mode("drone1"), "tracking", "resumed by itself");
        },
        |s| (s.t - back.t).as_secs_f64() >= 3.0 && s.mode("drone1") == "failsafe",
    );
    let v = waited.vehicle("drone1");
    assert_eq!(v["failsafe"], "link_lost", "{v}");
    assert_eq!(v["link"]["connected"], true, "{v}");
    let own = v["vehicle_mode"].as_str().unwrap_or("").to_string();
    assert_eq!(
        own, "AUTO.LOITER",
        "PX4's own hold after the offboard loss: {v}"
    );
    let burst = setpoints(&r.relay) - before;
    assert_eq!(burst, 0, "setpoints streamed after the link came back");
    let p1 = waited.pos("drone1").unwrap();
    assert!(-p1[2] > 0.7, "held in the air by the vehicle: {p1:?}");
    // The operator takes it back.
    post(d, "/vehicles/drone1/hover", "{}");
    let hovering = ev.mode("drone1", "hovering", 5.0);
    // The relay counts a setpoint once it has delivered it (50 ± 30 ms later, 10 % lost).
    common::wait_until(
        "streaming again on the operator's hover",
        3,
        Duration::from_millis(20),
        || setpoints(&r.relay) > before,
    );
    println!(
        "blackout 5 s: link loss declared at {detected:.2} s, the link back at {returned:.2} s in failsafe link_lost \
         (the vehicle in {own}, {:.2} m from where it was), 0 setpoints until the operator's hover, hovering {:.2} s after it",
        dist(p0, p1),
        (hovering.t - waited.t).as_secs_f64()
    );
    land(d, &mut ev);
    // Lost, back in failsafe, taken back: the machine replays it from the recorded link views.
    drop(ev);
    let mut daemon = r.d;
    machine_replays(&mut daemon, "blackout", 3);
}

/// The rig's stream at 50 % loss (independent), then blacked out for 1 s, while hovering on
/// the mocap the daemon forwards: the hover holds through the loss (a frame every 17 ms on
/// average, the 0.25 s mocap timeout never reached); the blackout is the mocap-loss failsafe
/// (the autopilot's hold), and the frames' return, within `mocap_land_after_s` (2 s), hovering
/// again where it was: no jump, no burst of speed.
#[test]
fn mocap_at_50_percent_loss_holds_and_a_1_s_blackout_is_the_mocap_failsafe() {
    let lossy = Impairment::lossy(0.5, 0.0, 0.0, 0.0);
    let r = rig(
        "mocap-loss",
        "px4",
        "external",
        Impairment::default(),
        lossy,
        5,
    );
    let d = &r.d;
    let mut ev = d.events();
    let up = common::take_off(d, &mut ev, "drone1", 1.0);
    let mut err = Vec::new();
    ev.until(
        "10 s of hover at 50 % mocap loss",
        15.0,
        |s| {
            clean(s, "hover at 50 % mocap loss");
            if let (Some(p), Some(g)) =
                (s.pos("drone1"), common::vec3(&s.vehicle("drone1")["goal"]))
            {
                err.push(dist(p, g));
            }
        },
        |s| (s.t - up.t).as_secs_f64() >= 10.0,
    );
    let hover_p95 = p95(&mut err);
    let (_, frames) = r.mocap.counts();
    let seen = frames.lost as f64 / frames.received.max(1) as f64;
    assert!((seen - 0.5).abs() < 0.05, "{seen} of the frames lost");
    assert!(
        hover_p95 <= 0.15,
        "hover error p95 {hover_p95} m at 50 % mocap loss"
    );
    // A 1 s blackout of the rig.
    let before = ev
        .next(Duration::from_secs(1))
        .expect("a sample")
        .pos("drone1")
        .unwrap();
    let t0 = Instant::now();
    r.mocap.blackout(Duration::from_secs(1));
    let fs = ev.mode("drone1", "failsafe", 1.5);
    assert_eq!(fs.vehicle("drone1")["failsafe"], "mocap_lost");
    let lost_after = (fs.t - t0).as_secs_f64();
    // Back: hovering where it was, or — when the vehicle's own failsafe began landing it
    // meanwhile (the mock PX4's estimate lasts 0.5 s without vision) — landing, followed.
    let next = ev.until(
        "hovering or landing after the blackout",
        3.0,
        |_| {},
        |s| matches!(s.mode("drone1").as_str(), "hovering" | "landing"),
    );
    let back_after = (next.t - t0).as_secs_f64();
    let (mut far, mut fast, mut rose) = (0.0_f64, 0.0_f64, 0.0_f64);
    let mut watch = |s: &Sample| {
        if let Some(p) = s.pos("drone1") {
            far = far.max(dist([p[0], p[1], 0.0], [before[0], before[1], 0.0]));
            rose = rose.max(before[2] - p[2]);
        }
        let v = common::vec3(&s.vehicle("drone1")["velocity_ned"]).unwrap_or([0.0; 3]);
        fast = fast.max(dist(v, [0.0; 3]));
    };
    let then = next.mode("drone1");
    let own = next.vehicle("drone1")["vehicle_mode"].clone();
    if then == "hovering" {
        ev.until(
            "3 s of hover after the blackout",
            5.0,
            |s| {
                watch(s);
                assert_eq!(s.mode("drone1"), "hovering", "{}", s.vehicle("drone1"));
            },
            |s| (s.t - next.t).as_secs_f64() >= 3.0,
        );
        assert!(fast < 0.5, "{fast} m/s after the blackout");
    } else {
        assert_eq!(
            own,
            "AUTO.LAND",
            "landing because the vehicle is: {}",
            next.vehicle("drone1")
        );
        ev.until(
            "landed after the vehicle's own landing",
            40.0,
            |s| {
                watch(s);
                assert_eq!(
                    s.vehicle("drone1")["setpoint"],
                    serde_json::Value::Null,
                    "no setpoint against its landing"
                );
            },
            |s| s.mode("drone1") == "landed" && s.vehicle("drone1")["armed"] == false,
        );
    }
    println!(
        "mocap 50 % loss: hover error p95 {hover_p95:.3} m over {} samples ({:.1} % of {} frames lost); \
         1 s blackout: failsafe mocap_lost after {lost_after:.2} s, {then} after {back_after:.2} s (the vehicle in {own}), \
         within {far:.3} m of where it was horizontally, {rose:.3} m above it at most{}",
        err.len(),
        100.0 * seen,
        frames.received,
        if then == "hovering" { format!(", at most {fast:.2} m/s") } else { String::new() }
    );
    assert!(far < 0.2, "moved {far} m sideways after the blackout");
    assert!(rose < 0.05, "climbed {rose} m after the blackout");
    if then != "landing" {
        land(d, &mut ev);
    }
    // The mocap failsafe and what followed, replayed from the recorded frames' gaps.
    drop(ev);
    let mut daemon = r.d;
    machine_replays(&mut daemon, &format!("mocap blackout, then {then}"), 1);
}

/// A telemetry radio at 57 600 baud behind the Wi-Fi (5 760 B/s each way, a second's buffer, as
/// the relay's cap): a setpoint on every frame of the 120 Hz rig and the 30 Hz vision poses need
/// about twice what it carries. Unpaced, the radio's buffer fills and drops at random — the
/// vehicle's EKF loses poses and every datagram waits a second. With `radio_baud = 57600` the
/// link paces itself to it: heartbeats and commands first, then every vision pose, then as many
/// setpoints as fit; nothing waits in the radio's buffer, and a whole flight completes.
#[test]
fn a_57600_baud_radio_sends_commands_and_poses_first_and_the_flight_completes() {
    let radio = Impairment {
        bytes_per_s: 5760.0,
        ..Impairment::default()
    };
    // Unpaced, for the comparison: 10 s of hover.
    let r = rig(
        "radio-unpaced",
        "px4",
        "external",
        radio,
        Impairment::default(),
        7,
    );
    let mut ev = r.d.events();
    let up = common::take_off(&r.d, &mut ev, "drone1", 1.0);
    let (c0, t0) = (r.relay.counts().0, up.t);
    ev.until(
        "10 s of hover, unpaced",
        15.0,
        |_| {},
        |s| (s.t - t0).as_secs_f64() >= 10.0,
    );
    let c1 = r.relay.counts().0;
    let rate = |c1: &common::impair::Counts, c0: &common::impair::Counts, id: u32, s: f64| {
        (c1.by_msg.get(&id).copied().unwrap_or(0) - c0.by_msg.get(&id).copied().unwrap_or(0)) as f64
            / s
    };
    let unpaced = (
        c1.capped - c0.capped,
        c1.max_queue_s,
        rate(&c1, &c0, VISION_POSITION_ESTIMATE, 10.0),
        rate(&c1, &c0, SET_POSITION_TARGET_LOCAL_NED, 10.0),
    );
    assert!(unpaced.0 > 0, "the radio's cap does not bind: {unpaced:?}");
    drop(ev);
    drop(r);

    // Paced: a whole flight.
    let r = rig_with(
        "radio-paced",
        "px4",
        "external",
        (radio, Impairment::default()),
        8,
        "radio_baud = 57600",
    );
    let d = &r.d;
    let mut ev = d.events();
    let up = common::take_off(d, &mut ev, "drone1", 1.0);
    let (c0, t0) = (r.relay.counts().0, up.t);
    let mut err = Vec::new();
    ev.until(
        "10 s of hover, paced",
        15.0,
        |s| {
            clean(s, "hover on the radio");
            let v = s.vehicle("drone1");
            if let (Some(p), Some(g)) = (s.pos("drone1"), common::vec3(&v["goal"])) {
                err.push(dist(p, g));
            }
        },
        |s| (s.t - t0).as_secs_f64() >= 10.0,
    );
    let c1 = r.relay.counts().0;
    let hover_p95 = p95(&mut err);
    let paced = (
        c1.capped - c0.capped,
        c1.max_queue_s,
        rate(&c1, &c0, VISION_POSITION_ESTIMATE, 10.0),
        rate(&c1, &c0, SET_POSITION_TARGET_LOCAL_NED, 10.0),
        rate(&c1, &c0, HEARTBEAT, 10.0),
    );
    let p = ev
        .next(Duration::from_secs(2))
        .unwrap()
        .pos("drone1")
        .unwrap();
    let to = [p[0] + 1.5, p[1], -1.0];
    post(
        d,
        "/vehicles/drone1/track",
        &format!(
            r#"{{"target": {{"point": [{}, {}, {}]}}}}"#,
            to[0], to[1], to[2]
        ),
    );
    clean_until(&mut ev, "at the leg's end on the radio", 20.0, |s| {
        s.pos("drone1").is_some_and(|q| dist(q, to) < 0.15)
    });
    let down = land(d, &mut ev);
    let radio_state = down.vehicle("drone1")["link"]["radio"].clone();
    println!(
        "57600 baud radio, unpaced: {} datagrams dropped by the radio's buffer in 10 s of hover, the longest wait in it {:.2} s, vision poses {:.1}/s, setpoints {:.1}/s; \
         paced (radio_baud): {} dropped, the longest wait {:.3} s, vision poses {:.1}/s, setpoints {:.1}/s, heartbeats {:.1}/s, hover error p95 {hover_p95:.3} m; the link's account {radio_state}",
        unpaced.0, unpaced.1, unpaced.2, unpaced.3, paced.0, paced.1, paced.2, paced.3, paced.4
    );
    assert_eq!(paced.0, 0, "the paced link overflowed the radio");
    assert!(
        paced.1 < 0.25,
        "datagrams waited {} s in the radio",
        paced.1
    );
    assert!(paced.2 >= 27.0, "vision poses at {} Hz", paced.2);
    assert!(paced.3 >= 5.0, "setpoints at {} Hz", paced.3);
    assert!(paced.4 >= 1.5, "heartbeats at {} Hz", paced.4);
    assert!(hover_p95 <= 0.15, "hover error p95 {hover_p95} m");
    assert_eq!(radio_state["bytes_per_s"], 5184.0, "{radio_state}");
    assert!(
        radio_state["held_setpoints"].as_u64().unwrap_or(0) > 0,
        "{radio_state}"
    );
    assert_eq!(radio_state["held_poses"], 0, "{radio_state}");
}
