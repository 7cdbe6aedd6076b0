//! `fieldpilot replay FILE`: the recorded mocap bytes go through the same decoders and world,
//! at their recorded arrival times, and each recorded control step runs again through the
//! loop's own frame gathering, obstacle choice and controller step
//! ([`crate::supervisor::tick::replay`]). No socket, no clock: as
//! fast as the CPU allows. Each command it computes is compared bit for bit with the recorded
//! one; two replays of a file give the same hash.
//!
//! With `--set KEY=VALUE` the configuration is changed first (a gain, a limit, …): the same
//! inputs through the changed controller, and how far its setpoints are from the flown ones.
//!
//! The setpoint and vision-pose frames sent are encoded again by the link's encoders and
//! compared byte for byte ([`frames`]).
//!
//! The state machine ticks again at each recorded step, on the replayed world and the link's
//! view the step recorded (where it changed), takes each recorded operator request again, and
//! plans the step's goal, which the controller then flies; its modes, actions, verdicts and
//! goals are compared ([`MachineReport`]). A recording without the machine's inputs (an older
//! fieldpilot) flies the recorded goals. What it does not replay yet: the link's session
//! (heartbeats, commands, TIMESYNC).
//! Virtual obstacles added or removed through the API replay from the steps that first used
//! them (each such step records the list).
//!
//! Every mocap source replays: NatNet and `fieldpilot-json` from their datagrams; QTM and VRPN
//! from their datagrams or stream reads with the session events recorded between them
//! (`/mocap/KIND/session`: where a connection began, QTM's body names).

use crate::config::daemon::DaemonConfig;
use crate::control::{Goal, YawMode};
use crate::geometry::Vec3;
use crate::mocap::world::{World, WorldSnapshot};
use crate::record::read::{vec3_of, Msg, Recording};
use serde::Serialize;
use std::collections::HashMap;

pub mod frames;
pub mod plant;

/// One vehicle's replay.
#[derive(Clone, Debug, Default, Serialize)]
pub struct VehicleReplay {
    pub name: String,
    /// Recorded steps, and those that flew (a command to compare).
    pub steps: u64,
    pub flown: u64,
    /// Flown steps whose command was bit for bit the recorded one.
    pub identical: u64,
    /// The replayed setpoint against the recorded one over the flown steps, m/s.
    pub setpoint_diff_rms: f64,
    pub setpoint_diff_max: f64,
    /// The largest setpoint speed, recorded and replayed, m/s.
    pub recorded_speed_max: f64,
    pub replayed_speed_max: f64,
    /// The setpoint and vision-pose frames sent to it, encoded again and compared.
    pub frames: frames::FramesReport,
    /// Its state machine, run again on the recorded link view and operator requests.
    pub machine: MachineReport,
}

/// A vehicle's state machine, replayed: each recorded step ticks it on the replayed world and
/// the link's recorded view, each recorded operator request goes to it again, and its modes,
/// actions and verdicts are compared with the recorded ones.
#[derive(Clone, Debug, Default, Serialize)]
pub struct MachineReport {
    /// False for a recording without the machine's inputs (an older fieldpilot), or with
    /// `--plant` (the plant's flight is another world).
    pub replayed: bool,
    /// Steps ticked, and those whose mode after the tick was the recorded one.
    pub steps: u64,
    pub modes_identical: u64,
    /// Steps where the machine acted (recorded or replayed), and those whose actions were the
    /// recorded ones.
    pub actions: u64,
    pub actions_identical: u64,
    /// Steps with a goal (recorded or planned), and those whose planned goal was the recorded
    /// one, bit for bit: the controller flies the planned one.
    pub goals: u64,
    pub goals_identical: u64,
    /// Operator requests taken again, and those with the recorded verdict and actions.
    pub requests: u64,
    pub requests_identical: u64,
    /// Mode changes in the replay, from one step to the next (a request's among them).
    pub mode_changes: u64,
    pub first_difference: Option<String>,
}

/// What a replay found.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ReplayReport {
    pub vehicles: Vec<VehicleReplay>,
    /// Mocap messages decoded, and the frames the world took.
    pub mocap_messages: u64,
    pub frames: u64,
    /// The recording's span, s.
    pub span_s: f64,
    /// FNV-1a over every replayed command (vehicle, time and command bits, in order).
    pub hash: String,
    /// The first step whose command differs from the recorded one.
    pub first_difference: Option<String>,
    /// The configuration changes applied (`--set`).
    pub changed: Vec<String>,
    /// With `--plant`: each vehicle flown on the simulator's plant from the recorded start.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub plant: Vec<plant::PlantReplay>,
}

/// How to replay beyond `--set`.
#[derive(Clone, Debug, Default)]
pub struct Options {
    /// Close the loop on this plant (`--plant`).
    pub plant: Option<crate::sim::plant::PlantParams>,
    /// Where `--plant` writes each vehicle's plot and trace.
    pub out: Option<std::path::PathBuf>,
}

/// A `--set KEY=VALUE`: a dotted path into the configuration (`vehicles.drone1.gains.lambda1`,
/// `rate_hz`; a vehicle by name or index, `vehicles.*` for each), the value as TOML/JSON (a
/// number, `true`, a string).
pub fn apply_set(cfg: &mut serde_json::Value, set: &str) -> Result<(), String> {
    let (key, value) = set
        .split_once('=')
        .ok_or_else(|| format!("--set {set}: KEY=VALUE"))?;
    let value: serde_json::Value = serde_json::from_str(value.trim())
        .unwrap_or_else(|_| serde_json::Value::String(value.trim().to_string()));
    let path: Vec<&str> = key.trim().split('.').collect();
    fn set_at(
        node: &mut serde_json::Value,
        path: &[&str],
        value: &serde_json::Value,
        key: &str,
    ) -> Result<(), String> {
        let Some((first, rest)) = path.split_first() else {
            *node = value.clone();
            return Ok(());
        };
        match node {
            serde_json::Value::Array(items) => {
                let picked: Vec<&mut serde_json::Value> = if *first == "*" {
                    items.iter_mut().collect()
                } else if let Ok(i) = first.parse::<usize>() {
                    items.get_mut(i).into_iter().collect()
                } else {
                    items
                        .iter_mut()
                        .filter(|v| v.get("name").and_then(|n| n.as_str()) == Some(first))
                        .collect()
                };
                if picked.is_empty() {
                    return Err(format!("--set {key}: no {first:?} there"));
                }
                for v in picked {
                    set_at(v, rest, value, key)?;
                }
                Ok(())
            }
            serde_json::Value::Object(map) => match map.get_mut(*first) {
                Some(v) => set_at(v, rest, value, key),
                None => Err(format!("--set {key}: no key {first:?} there")),
            },
            _ => Err(format!("--set {key}: {first:?} is below a value")),
        }
    }
    set_at(cfg, &path, &value, key)
}

/// The recording's configuration, changed by `sets`.
pub fn config_of(rec: &Recording, sets: &[String]) -> anyhow::Result<DaemonConfig> {
    let meta = rec.fieldpilot_meta().map_err(anyhow::Error::msg)?;
    let text = meta
        .get("config")
        .ok_or_else(|| anyhow::anyhow!("the recording holds no configuration"))?;
    let mut v: serde_json::Value = serde_json::from_str(text)
        .map_err(|e| anyhow::anyhow!("the recorded configuration: {e}"))?;
    for s in sets {
        apply_set(&mut v, s).map_err(anyhow::Error::msg)?;
    }
    let cfg: DaemonConfig = serde_json::from_value(v)
        .map_err(|e| anyhow::anyhow!("the configuration after --set: {e}"))?;
    cfg.validate()
        .map_err(|e| anyhow::anyhow!("the configuration after --set: {e}"))?;
    Ok(cfg)
}

/// The mocap decoders' state between messages, as the live source keeps it.
enum Decoder {
    Natnet {
        version: Option<crate::mocap::natnet::Version>,
        requested: Option<crate::mocap::natnet::Version>,
        names: HashMap<i32, String>,
        clock_hz: u64,
        frame: Box<crate::mocap::natnet::Frame>,
    },
    Json,
    /// QTM's frames, once a connection is recorded (with its names).
    Qtm {
        map: crate::geometry::AxisMap,
        frames: Option<Box<crate::mocap::qtm_source::QtmFrames>>,
    },
    /// VRPN's stream, once a connection is recorded.
    Vrpn {
        source: crate::mocap::ingest::SourceConfig,
        aliases: Vec<(String, String)>,
        conn: Option<Box<crate::mocap::vrpn_source::VrpnStream>>,
        /// Connections recorded so far.
        connections: u64,
    },
}

impl Decoder {
    /// A recorded session event (`/mocap/KIND/session`), in its place between the raw messages.
    fn session(&mut self, data: &[u8], world: &mut World) -> anyhow::Result<()> {
        use crate::mocap::session::SessionEvent;
        let e = SessionEvent::from_json(data).map_err(anyhow::Error::msg)?;
        match (self, e) {
            (Decoder::Qtm { map, frames }, SessionEvent::Connected { names }) => {
                if frames.is_some() {
                    world.source_restarted();
                }
                *frames = Some(Box::new(crate::mocap::qtm_source::QtmFrames::new(
                    *map,
                    names.unwrap_or_default(),
                )));
            }
            (
                Decoder::Qtm {
                    frames: Some(f), ..
                },
                SessionEvent::Names { names },
            ) => {
                f.set_names(names);
            }
            (
                Decoder::Qtm {
                    frames: Some(f), ..
                },
                SessionEvent::AwaitingNames,
            ) => f.await_names(),
            (
                Decoder::Vrpn {
                    source,
                    aliases,
                    conn,
                    connections,
                },
                SessionEvent::Connected { .. },
            ) => {
                *conn = Some(Box::new(crate::mocap::vrpn_source::VrpnStream::new(
                    source,
                    aliases.clone(),
                    *connections > 0,
                )));
                *connections += 1;
            }
            (_, e) => anyhow::bail!("a mocap session event out of place: {e:?}"),
        }
        Ok(())
    }

    /// Decodes one recorded message into `world` at `now_s`; true when the world took a frame.
    fn feed(
        &mut self,
        data: &[u8],
        now_s: f64,
        map: &crate::geometry::AxisMap,
        world: &mut World,
        out: &mut crate::mocap::MocapFrame,
    ) -> bool {
        use crate::mocap::natnet::{self, msg};
        let before = world.stats().frames;
        match self {
            // Before its connection is recorded nothing was read; after a connection's end
            // (a bad message) nothing more is read from it.
            Decoder::Qtm { frames, .. } => {
                if let Some(f) = frames {
                    f.take(world, data, now_s);
                }
            }
            Decoder::Vrpn { conn, .. } => {
                if let Some(c) = conn {
                    if c.feed(data, now_s, world).is_err() {
                        *conn = None;
                    }
                }
            }
            Decoder::Json => match crate::mocap::json::decode(data, map) {
                Ok(f) => {
                    world.ingest(&f, now_s);
                }
                Err(_) => world.decode_error(),
            },
            Decoder::Natnet {
                version,
                requested,
                names,
                clock_hz,
                frame,
            } => {
                let Ok((id, payload)) = natnet::split_header(data) else {
                    world.decode_error();
                    return false;
                };
                match id {
                    msg::SERVERINFO => match natnet::decode_server_info(payload) {
                        Ok(i) => {
                            let v = requested.unwrap_or_else(|| i.version());
                            if v.is_supported() {
                                *version = Some(v);
                                *clock_hz = i.clock_hz;
                            }
                        }
                        Err(_) => world.decode_error(),
                    },
                    msg::MODELDEF => {
                        if let Some(v) = *version {
                            if let Ok((models, _)) = natnet::decode_modeldef(payload, v) {
                                *names = models.into_iter().map(|m| (m.id, m.name)).collect();
                            }
                        }
                    }
                    msg::FRAMEOFDATA => {
                        let Some(v) = *version else { return false };
                        if natnet::decode_frame(payload, v, frame).is_err() {
                            world.decode_error();
                            return false;
                        }
                        crate::mocap::ingest::natnet_to_mocap(frame, names, map, *clock_hz, out);
                        world.ingest(out, now_s);
                    }
                    _ => {}
                }
            }
        }
        world.stats().frames > before
    }
}

fn fnv(h: &mut u64, x: u64) {
    for b in x.to_le_bytes() {
        *h ^= u64::from(b);
        *h = h.wrapping_mul(0x0100_0000_01b3);
    }
}

/// A recorded step's goal.
fn goal_of(v: &serde_json::Value) -> Option<Goal> {
    let g = v.get("goal").filter(|g| !g.is_null())?;
    let yaw: YawMode = serde_json::from_value(g.get("yaw")?.clone()).ok()?;
    Some(Goal {
        pos: vec3_of(g.get("pos")?)?,
        vel: vec3_of(g.get("vel")?)?,
        standoff_m: g.get("standoff_m")?.as_f64()?,
        yaw,
    })
}

/// The decoder for a recording's raw mocap topic.
fn decoder_for(topic: &str, cfg: &DaemonConfig) -> anyhow::Result<Decoder> {
    Ok(match topic {
        "/mocap/natnet/raw" => Decoder::Natnet {
            version: None,
            requested: cfg
                .mocap
                .source
                .requested_version()
                .map_err(anyhow::Error::msg)?,
            names: HashMap::new(),
            clock_hz: 0,
            frame: Box::default(),
        },
        "/mocap/fieldpilot-json/raw" => Decoder::Json,
        "/mocap/qtm-rt/raw" => Decoder::Qtm {
            map: cfg.mocap.source.axis_map(),
            frames: None,
        },
        "/mocap/vrpn/raw" => Decoder::Vrpn {
            source: cfg.mocap.source.clone(),
            aliases: crate::daemon::vrpn_aliases(cfg),
            conn: None,
            connections: 0,
        },
        other => anyhow::bail!("{other}: not a mocap source this fieldpilot knows"),
    })
}

/// Whether the operator added or removed a virtual obstacle while no step recorded the list
/// (a recording of an older fieldpilot).
fn has_unrecorded_virtual_obstacles(rec: &Recording) -> bool {
    let changed = rec.messages.iter().any(|m| {
        m.topic == "/api/requests"
            && serde_json::from_slice::<serde_json::Value>(&m.data).is_ok_and(|r| {
                r["path"]
                    .as_str()
                    .is_some_and(|p| p.starts_with("/api/v1/obstacles"))
                    && r["status"].as_u64().is_some_and(|s| s < 300)
            })
    });
    let needle = b"\"virtual_obstacles\"";
    changed
        && !rec.messages.iter().any(|m| {
            m.topic.ends_with("/step") && m.data.windows(needle.len()).any(|w| w == needle)
        })
}

/// Vehicle `name`'s recorded operator requests (`/vehicles/NAME/machine`) in the order taken;
/// `None` when the recording holds no machine inputs (an older fieldpilot). A session without
/// requests has no such channel (a channel is written where first used), but its first step
/// carries the link's view.
fn machine_requests(
    rec: &Recording,
    name: &str,
) -> anyhow::Result<Option<std::collections::VecDeque<serde_json::Value>>> {
    let topic = format!("/vehicles/{name}/machine");
    if !rec.channels.contains_key(&topic) {
        let steps = format!("/vehicles/{name}/step");
        let first = rec.messages.iter().find(|m| m.topic == steps);
        let viewed = first.is_some_and(|m| {
            serde_json::from_slice::<serde_json::Value>(&m.data)
                .is_ok_and(|s| s.get("machine").is_some())
        });
        return Ok(viewed.then(Default::default));
    }
    let mut out: Vec<serde_json::Value> = rec
        .messages
        .iter()
        .filter(|m| m.topic == topic)
        .map(|m| {
            serde_json::from_slice(&m.data)
                .map_err(|e| anyhow::anyhow!("a bad record on {topic}: {e}"))
        })
        .collect::<anyhow::Result<_>>()?;
    out.sort_by_key(|r| r["after_steps"].as_u64().unwrap_or(0));
    Ok(Some(out.into()))
}

/// A replay under way.
struct Run<'a> {
    world: World,
    snapshot: WorldSnapshot,
    mframe: crate::mocap::MocapFrame,
    map: crate::geometry::AxisMap,
    decoder: Decoder,
    replayer: crate::supervisor::tick::replay::Replayer,
    /// The raw mocap messages and the source's session events, in the order recorded.
    mocap: Vec<&'a Msg>,
    session_topic: String,
    next_mocap: usize,
    wall_base_ns: u64,
    report: ReplayReport,
    /// Per vehicle: the sum of the squared setpoint differences.
    sq: Vec<f64>,
    hash: u64,
    /// The first step whose vehicle pose (from the replayed world) is not the recorded one.
    world_difference: Option<String>,
    /// Whether that difference has been named as one.
    world_reported: bool,
    /// The last replayed step's mocap time since the one before, and its mocap time, s.
    last_dt: (f64, f64),
    /// With `--plant`: the vehicles' plants.
    sims: Option<plant::Sims>,
    /// Per vehicle, each replayed step, for the frames sent after it.
    sent: Vec<Vec<frames::Sent>>,
    /// Per vehicle, its recorded operator requests not yet taken (`None`: its machine is not
    /// replayed).
    requests: Vec<Option<std::collections::VecDeque<serde_json::Value>>>,
    /// Per vehicle, the replayed mode after its last step.
    modes: Vec<Option<&'static str>>,
}

impl<'a> Run<'a> {
    fn new(rec: &'a Recording, cfg: &DaemonConfig, sets: &[String]) -> anyhow::Result<Run<'a>> {
        let wall_base_ns: u64 = rec
            .metadata
            .get("clocks")
            .and_then(|c| c.get("wall_base_ns"))
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| {
                anyhow::anyhow!("the recording has no `clocks` metadata (wall_base_ns)")
            })?;
        let raw_topic = rec
            .channels
            .keys()
            .find(|t| t.starts_with("/mocap/") && t.ends_with("/raw"))
            .cloned()
            .ok_or_else(|| anyhow::anyhow!("the recording holds no raw mocap"))?;
        let decoder = decoder_for(&raw_topic, cfg)?;
        let session_topic = raw_topic.replace("/raw", "/session");
        if has_unrecorded_virtual_obstacles(rec) {
            anyhow::bail!("the recording adds or removes virtual obstacles through the API, and its steps do not carry them (a recording of an older fieldpilot): they cannot replay");
        }
        let shared = std::sync::Arc::new(serde_json::Value::Null);
        let setups = cfg
            .vehicles
            .iter()
            .map(|v| crate::daemon::vehicle_setup(cfg, v, shared.clone(), None))
            .collect();
        Ok(Run {
            world: World::new(cfg.mocap.world.clone()),
            snapshot: WorldSnapshot::default(),
            mframe: crate::mocap::MocapFrame::default(),
            map: cfg.mocap.source.axis_map(),
            decoder,
            replayer: crate::supervisor::tick::replay::Replayer::new(setups),
            mocap: rec
                .messages
                .iter()
                .filter(|m| m.topic == raw_topic || m.topic == session_topic)
                .collect(),
            session_topic: session_topic.clone(),
            next_mocap: 0,
            wall_base_ns,
            report: ReplayReport {
                vehicles: cfg
                    .vehicles
                    .iter()
                    .map(|v| VehicleReplay {
                        name: v.name.clone(),
                        ..VehicleReplay::default()
                    })
                    .collect(),
                changed: sets.to_vec(),
                ..ReplayReport::default()
            },
            sq: vec![0.0; cfg.vehicles.len()],
            hash: 0xcbf2_9ce4_8422_2325,
            world_difference: None,
            world_reported: false,
            last_dt: (0.0, 0.0),
            sims: None,
            sent: vec![Vec::new(); cfg.vehicles.len()],
            requests: cfg
                .vehicles
                .iter()
                .map(|v| machine_requests(rec, &v.name))
                .collect::<anyhow::Result<_>>()?,
            modes: vec![None; cfg.vehicles.len()],
        })
    }

    /// Vehicle `i`'s recorded requests taken after `steps` of its steps, to its machine again.
    fn take_requests(&mut self, i: usize, steps: u64) {
        loop {
            let Some(Some(queue)) = self.requests.get_mut(i) else {
                return;
            };
            if queue
                .front()
                .is_none_or(|r| r["after_steps"].as_u64().unwrap_or(0) > steps)
            {
                return;
            }
            let Some(r) = queue.pop_front() else { return };
            let got = self.replayer.request(i, &r);
            let Some(m) = self.report.vehicles.get_mut(i).map(|v| &mut v.machine) else {
                return;
            };
            m.requests += 1;
            let diff = match got {
                Ok(v) if v.outcome == r["outcome"] && v.actions == r["actions"] => {
                    m.requests_identical += 1;
                    None
                }
                Ok(v) => Some(format!(
                    "recorded {} → {} {}, replayed {} {}",
                    r["request"], r["outcome"], r["actions"], v.outcome, v.actions
                )),
                Err(e) => Some(e),
            };
            if let Some(d) = diff {
                let t = r["t_s"].as_f64().unwrap_or(f64::NAN);
                self.machine_differs(
                    i,
                    format!("the request after step {steps} at {t:.6} s: {d}"),
                );
            }
        }
    }

    /// Vehicle `i`'s machine differs from the recording: its first difference, and the
    /// replay's when none came before (a machine's difference at a step comes before the
    /// command it changes).
    fn machine_differs(&mut self, i: usize, d: String) {
        let Some(v) = self.report.vehicles.get_mut(i) else {
            return;
        };
        if v.machine.first_difference.is_none() {
            if self.report.first_difference.is_none() {
                self.report.first_difference = Some(format!("{}'s state machine: {d}", v.name));
            }
            v.machine.first_difference = Some(d);
        }
    }

    /// Vehicle `i`'s machine ticks at its recorded `step` (the requests before it first), and
    /// plans the step's goal: `None` when the machine is not replayed (the recorded goal
    /// stands), else the goal it plans (`Some(None)`: it does not fly).
    fn tick_machine(
        &mut self,
        i: usize,
        t_s: f64,
        period: f64,
        step: &serde_json::Value,
    ) -> anyhow::Result<Option<Option<Goal>>> {
        if self.sims.is_some() || !matches!(self.requests.get(i), Some(Some(_))) {
            return Ok(None);
        }
        let done = self.report.vehicles.get(i).map_or(0, |v| v.steps);
        self.take_requests(i, done);
        let note = &step["machine"];
        let link = match note.get("link") {
            Some(l) => Some(
                serde_json::from_value(l.clone())
                    .map_err(|e| anyhow::anyhow!("a step's link view at {t_s:.6} s: {e}"))?,
            ),
            None => None,
        };
        let Some((mode, actions)) = self.replayer.decide(i, t_s, &self.snapshot, link) else {
            return Ok(None);
        };
        let goal = self.replayer.plan(i, t_s, period, &self.snapshot);
        let recorded_goal = goal_of(step);
        let recorded_actions = note
            .get("actions")
            .cloned()
            .unwrap_or_else(|| serde_json::json!([]));
        let Some(m) = self.report.vehicles.get_mut(i).map(|v| &mut v.machine) else {
            return Ok(None);
        };
        m.replayed = true;
        m.steps += 1;
        if let Some(last) = self.modes.get_mut(i) {
            if last.is_some_and(|l| l != mode) {
                m.mode_changes += 1;
            }
            *last = Some(mode);
        }
        let recorded_mode = step["mode"].as_str().unwrap_or("");
        let mut diff = None;
        if recorded_mode == mode {
            m.modes_identical += 1;
        } else {
            diff = Some(format!("mode {recorded_mode} recorded, {mode} replayed"));
        }
        let acted = recorded_actions.as_array().is_some_and(|a| !a.is_empty())
            || actions.as_array().is_some_and(|a| !a.is_empty());
        if acted {
            m.actions += 1;
            if recorded_actions == actions {
                m.actions_identical += 1;
            } else {
                diff.get_or_insert(format!(
                    "actions {recorded_actions} recorded, {actions} replayed"
                ));
            }
        }
        if goal.is_some() || recorded_goal.is_some() {
            m.goals += 1;
            if goal == recorded_goal {
                m.goals_identical += 1;
            } else {
                let show = |g: Option<Goal>| {
                    g.map_or("none".to_string(), |g| {
                        format!(
                            "{:?} moving {:?}",
                            [g.pos.x, g.pos.y, g.pos.z],
                            [g.vel.x, g.vel.y, g.vel.z]
                        )
                    })
                };
                diff.get_or_insert(format!(
                    "goal {} recorded, {} replayed",
                    show(recorded_goal),
                    show(goal)
                ));
            }
        }
        if let Some(d) = diff {
            self.machine_differs(i, format!("step {} at {t_s:.6} s: {d}", done + 1));
        }
        Ok(Some(goal))
    }

    /// The world as a step read it: every frame it had taken by then.
    fn advance_to(&mut self, frames: u64, what: &str) -> anyhow::Result<()> {
        let mut changed = false;
        while self.world.stats().frames < frames {
            let Some(d) = self.mocap.get(self.next_mocap) else {
                anyhow::bail!(
                    "{what} read {frames} frames; the recording's mocap gives {}",
                    self.world.stats().frames
                );
            };
            self.next_mocap += 1;
            if d.topic == self.session_topic {
                self.decoder.session(&d.data, &mut self.world)?;
                continue;
            }
            self.report.mocap_messages += 1;
            let now_s = std::time::Duration::from_nanos(d.log_ns.saturating_sub(self.wall_base_ns))
                .as_secs_f64();
            changed |=
                self.decoder
                    .feed(&d.data, now_s, &self.map, &mut self.world, &mut self.mframe);
        }
        if changed || self.snapshot.stats.frames != self.world.stats().frames {
            self.world.publish_into(&mut self.snapshot);
        }
        Ok(())
    }

    /// Vehicle `i`'s recorded step `m`, again.
    fn step(&mut self, i: usize, m: &Msg) -> anyhow::Result<()> {
        let step: serde_json::Value = serde_json::from_slice(&m.data)
            .map_err(|e| anyhow::anyhow!("a bad step record of {}: {e}", m.topic))?;
        let frames = step["frames"].as_u64().ok_or_else(|| {
            anyhow::anyhow!("a step record without `frames`: a recording of an older fieldpilot")
        })?;
        let t_s = step["t_s"].as_f64().unwrap_or(0.0);
        self.advance_to(frames, &format!("{}: its step at {t_s:.6} s", m.topic))?;
        if let Some(list) = step.get("virtual_obstacles") {
            self.replayer
                .set_virtual_obstacles(list)
                .map_err(|e| anyhow::anyhow!("{}: its step at {t_s:.6} s: {e}", m.topic))?;
        }
        let period = step["period_s"].as_f64().ok_or_else(|| {
            anyhow::anyhow!("a step record without `period_s`: a recording of an older fieldpilot")
        })?;
        // The goal the replayed machine plans, where it replays (else the recorded one).
        let goal = match self.tick_machine(i, t_s, period, &step)? {
            Some(planned) => planned,
            None => goal_of(&step),
        };
        if let Some(s) = &mut self.sims {
            s.before_step(i, t_s, goal.is_some(), &mut self.snapshot, &self.replayer);
        }
        let stepped = self.replayer.step(i, t_s, period, &self.snapshot, goal);
        if let Some(s) = &mut self.sims {
            let recorded = vec3_of(&step["position_ned"]).zip(vec3_of(&step["velocity_ned"]));
            let cmd = stepped.as_ref().and_then(|s| s.0);
            s.after_step(i, t_s, cmd, goal.map(|g| g.pos), recorded, &self.replayer);
        }
        // The world as the step saw it: the vehicle's recorded pose (none when its body was not
        // in the world), or where the replay went apart.
        let (p, v) = (
            vec3_of(&step["position_ned"]),
            vec3_of(&step["velocity_ned"]),
        );
        let replayed = stepped.as_ref().map(|s| (s.1.pos, s.1.vel));
        if self.world_difference.is_none() && (p.zip(v)) != replayed {
            let dt = stepped.as_ref().map_or(0.0, |s| s.2);
            self.world_difference = Some(format!(
                "the world differs first at {t_s:.6} s (frame {frames}): recorded pose {:?} velocity {:?}, replayed {:?} (dt {dt:e} s)",
                p.map(|p| [p.x, p.y, p.z]),
                v.map(|v| [v.x, v.y, v.z]),
                replayed.map(|(p, v)| ([p.x, p.y, p.z], [v.x, v.y, v.z])),
            ));
        }
        if let Some((_, b, dt)) = &stepped {
            self.last_dt = (*dt, b.t_s);
        }
        let body = stepped.as_ref().map(|s| (s.1.pos, s.1.att, s.1.vel));
        let got = stepped.and_then(|s| s.0);
        if let Some(sent) = self.sent.get_mut(i) {
            sent.push(frames::Sent {
                log_ns: m.log_ns,
                cmd: got,
                body,
            });
        }
        if let Some(c) = &got {
            fnv(&mut self.hash, i as u64);
            fnv(&mut self.hash, t_s.to_bits());
            for x in [c.vel_ned.x, c.vel_ned.y, c.vel_ned.z, c.yaw_rate] {
                fnv(&mut self.hash, x.to_bits());
            }
        }
        let recorded = vec3_of(&step["setpoint_ned"]).zip(step["yaw_rate"].as_f64());
        self.compare(i, t_s, recorded, got);
        Ok(())
    }

    fn compare(
        &mut self,
        i: usize,
        t_s: f64,
        recorded: Option<(Vec3, f64)>,
        got: Option<crate::control::Command>,
    ) {
        let Some(v) = self.report.vehicles.get_mut(i) else {
            return;
        };
        v.steps += 1;
        let diff = match (recorded, got) {
            (None, None) => None,
            (Some((rv, ry)), Some(c)) => {
                v.flown += 1;
                let d = (c.vel_ned - rv).norm();
                self.sq[i] += d * d;
                v.setpoint_diff_max = v.setpoint_diff_max.max(d);
                v.recorded_speed_max = v.recorded_speed_max.max(rv.norm());
                v.replayed_speed_max = v.replayed_speed_max.max(c.vel_ned.norm());
                let same = [c.vel_ned.x, c.vel_ned.y, c.vel_ned.z, c.yaw_rate]
                    .iter()
                    .zip([rv.x, rv.y, rv.z, ry])
                    .all(|(a, b)| a.to_bits() == b.to_bits());
                if same {
                    v.identical += 1;
                    None
                } else {
                    Some(format!(
                        "recorded setpoint {:?} yaw rate {ry:e}, replayed {:?} yaw rate {:e}",
                        [rv.x, rv.y, rv.z],
                        [c.vel_ned.x, c.vel_ned.y, c.vel_ned.z],
                        c.yaw_rate
                    ))
                }
            }
            (r, g) => Some(format!(
                "{} recorded, {} replayed",
                if r.is_some() {
                    "a setpoint"
                } else {
                    "no setpoint"
                },
                if g.is_some() { "a setpoint" } else { "none" },
            )),
        };
        // A step whose world differs is a difference even when its command does not (a step
        // that did not fly, say).
        let diff = diff.or_else(|| {
            let w = self.world_difference.as_ref()?;
            (!self.world_reported).then(|| {
                self.world_reported = true;
                w.clone()
            })
        });
        if let (Some(d), None) = (diff, &self.report.first_difference) {
            let world = self
                .world_difference
                .as_deref()
                .filter(|w| *w != d)
                .map_or(String::new(), |w| format!("; {w}"));
            let (dt, mocap_t) = self.last_dt;
            self.report.first_difference = Some(format!(
                "{} step {} at {t_s:.6} s (mocap time {mocap_t:.6} s, {dt:.6} s after the last step's): {d}{world}",
                v.name, v.steps
            ));
        }
    }

    fn finish(mut self, rec: &Recording) -> ReplayReport {
        // Requests after each vehicle's last step.
        for i in 0..self.report.vehicles.len() {
            let done = self.report.vehicles[i].steps;
            self.take_requests(i, done);
        }
        // The frames each vehicle was sent, against what the replay computed.
        for (v, sent) in self.report.vehicles.iter_mut().zip(&self.sent) {
            let topic = format!("/mavlink/{}/tx", v.name);
            let tx: Vec<&Msg> = rec.messages.iter().filter(|m| m.topic == topic).collect();
            v.frames = frames::compare(&tx, sent);
            if let (Some(d), None) = (&v.frames.first_difference, &self.report.first_difference) {
                self.report.first_difference = Some(format!("{}: {d}", v.name));
            }
        }
        for (v, s) in self.report.vehicles.iter_mut().zip(&self.sq) {
            v.setpoint_diff_rms = if v.flown > 0 {
                (s / v.flown as f64).sqrt()
            } else {
                0.0
            };
        }
        self.report.frames = self.world.stats().frames;
        let span = rec
            .messages
            .iter()
            .map(|m| m.log_ns)
            .fold((u64::MAX, 0), |(a, b), t| (a.min(t), b.max(t)));
        self.report.span_s = span.1.saturating_sub(span.0) as f64 * 1e-9;
        self.report.hash = format!("{:016x}", self.hash);
        self.report
    }
}

/// Whether `set` (`KEY=VALUE`) changes one of the gains `POST …/gains` changes, for `vehicle`.
fn sets_a_tuned_gain(set: &str, vehicle: &str) -> bool {
    let key = set.split('=').next().unwrap_or("");
    let parts: Vec<&str> = key.split('.').collect();
    matches!(
        parts.as_slice(),
        ["vehicles", v, "gains", "lambda1" | "eta3"]
            | ["vehicles", v, "safe", "damping_ratio" | "lag_s" | "plant_gain"]
            if *v == vehicle || *v == "*"
    )
}

/// Replays `rec` (its configuration changed by `sets`).
pub fn replay(rec: &Recording, sets: &[String]) -> anyhow::Result<ReplayReport> {
    replay_with(rec, sets, &Options::default())
}

/// The same, with `opts` (`--plant`).
pub fn replay_with(
    rec: &Recording,
    sets: &[String],
    opts: &Options,
) -> anyhow::Result<ReplayReport> {
    let cfg = config_of(rec, sets)?;
    let index: HashMap<String, usize> = cfg
        .vehicles
        .iter()
        .enumerate()
        .map(|(i, v)| (format!("/vehicles/{}/step", v.name), i))
        .collect();
    // Gains applied on request replay where they were, unless a `--set` names one of them for
    // that vehicle (or `*`): then the `--set` holds the whole session.
    let gains: HashMap<String, usize> = cfg
        .vehicles
        .iter()
        .enumerate()
        .filter(|(_, v)| !sets.iter().any(|s| sets_a_tuned_gain(s, &v.name)))
        .map(|(i, v)| (format!("/vehicles/{}/gains", v.name), i))
        .collect();
    let mut run = Run::new(rec, &cfg, sets)?;
    if let Some(p) = &opts.plant {
        p.validate().map_err(|e| anyhow::anyhow!("--plant: {e}"))?;
        run.sims = Some(plant::Sims::new(*p, cfg.vehicles.len()));
    }
    for m in &rec.messages {
        if let Some(&i) = index.get(&m.topic) {
            run.step(i, m)?;
        } else if let Some(&i) = gains.get(&m.topic) {
            // Gains applied on request during the session, from this point on.
            let t: crate::supervisor::tick::Tuning =
                serde_json::from_slice::<serde_json::Value>(&m.data)
                    .ok()
                    .and_then(|mut v| {
                        v.as_object_mut()?.remove("t_s");
                        serde_json::from_value(v).ok()
                    })
                    .ok_or_else(|| anyhow::anyhow!("a bad gains record on {}", m.topic))?;
            run.replayer.tune(i, &t);
        }
    }
    let sims = run.sims.take();
    let mut report = run.finish(rec);
    if let Some(s) = sims {
        let names: Vec<String> = cfg.vehicles.iter().map(|v| v.name.clone()).collect();
        report.plant = s.finish(&names, opts.out.as_deref())?;
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::sets_a_tuned_gain;

    #[test]
    fn a_set_of_a_tuned_gain_is_told_from_other_sets() {
        for (set, vehicle, want) in [
            ("vehicles.drone1.gains.lambda1=2.0", "drone1", true),
            ("vehicles.*.safe.lag_s=0.4", "drone1", true),
            ("vehicles.drone1.safe.damping_ratio=1", "drone1", true),
            ("vehicles.drone1.safe.plant_gain=0.9", "drone1", true),
            ("vehicles.drone2.gains.lambda1=2.0", "drone1", false),
            ("vehicles.drone1.gains.eta1=2.0", "drone1", false),
            ("vehicles.drone1.safe.r_safe=0.5", "drone1", false),
            ("rate_hz=100", "drone1", false),
        ] {
            assert_eq!(sets_a_tuned_gain(set, vehicle), want, "{set} for {vehicle}");
        }
    }
}
