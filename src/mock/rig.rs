//! The mock mocap rig: a NatNet server that behaves like Motive on the wire — answers NAT_CONNECT
//! with SERVERINFO, REQUEST_MODELDEF with MODELDEF, keeps clients alive on NAT_KEEPALIVE, and
//! streams FRAMEOFDATA at a fixed rate in its NatNet version (or the one a client asked for).
//! As Motive does (PROTOCOLS.md A1): replies come from the command socket, frames from a second
//! socket bound to the DataPort that SERVERINFO advertises — in unicast to each connected client's
//! command socket, in multicast to GROUP:DataPort (and SERVERINFO says IsMulticast and the group).
//! Plus a `fieldpilot-json` emitter. Bodies are given in NED and sent in the
//! rig's mocap axes (Y-up by default, as Motive), with optional noise, latency and frame drops.

use crate::geometry::{AxisMap, Quat, Vec3};
use crate::mocap::natnet::{self, msg, Frame, ModelName, RigidBody, ServerInfo, Version};
use crate::sim::rng::Rng;
use std::collections::{HashMap, VecDeque};
use std::net::{Ipv4Addr, SocketAddr};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::net::UdpSocket;
use tokio::sync::watch;
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// One body the rig streams.
#[derive(Clone, Debug, PartialEq)]
pub struct RigBody {
    pub id: i32,
    pub name: String,
    /// NED, m.
    pub pos: Vec3,
    pub att: Quat,
    pub tracked: bool,
}

/// How the rig behaves.
#[derive(Clone, Debug, PartialEq)]
pub struct RigConfig {
    /// The command address (Motive: port 1510; tests: `127.0.0.1:0`).
    pub bind: SocketAddr,
    /// The data port frames are sent from (unicast) or to (multicast), on the command address's
    /// IP (Motive: 1511; 0 = let the OS pick one, unicast only).
    pub data_port: u16,
    /// Stream to this multicast group instead of to each client (Motive's default).
    pub multicast: Option<Ipv4Addr>,
    pub version: Version,
    pub rate_hz: f64,
    /// The mocap axes the rig sends in.
    pub map: AxisMap,
    /// Position noise per axis, m.
    pub noise_m: f64,
    /// Delay between a frame's exposure and its transmission, s.
    pub latency_s: f64,
    /// Probability of dropping a whole frame.
    pub drop_probability: f64,
    pub seed: u64,
}

impl Default for RigConfig {
    fn default() -> Self {
        RigConfig {
            bind: SocketAddr::from(([127, 0, 0, 1], 0)),
            data_port: 0,
            multicast: None,
            version: Version::V4_1,
            rate_hz: 120.0,
            map: AxisMap::default(),
            noise_m: 0.0,
            latency_s: 0.0,
            drop_probability: 0.0,
            seed: 1,
        }
    }
}

/// The high-resolution clock the rig reports (ticks per second), as Motive's 10 MHz.
pub const RIG_CLOCK_HZ: u64 = 10_000_000;

struct Client {
    version: Version,
    last_seen: Instant,
}

/// A running rig.
pub struct Rig {
    /// The address clients connect to.
    pub addr: SocketAddr,
    /// The data port it advertises (the source port of unicast frames, the destination port of
    /// multicast ones).
    pub data_port: u16,
    bodies: watch::Sender<Vec<RigBody>>,
    frames_sent: Arc<Mutex<u64>>,
    cancel: CancellationToken,
    task: JoinHandle<()>,
}

impl Rig {
    /// Binds and starts streaming `bodies`.
    pub async fn spawn(cfg: RigConfig, bodies: Vec<RigBody>) -> std::io::Result<Rig> {
        let sock = UdpSocket::bind(cfg.bind).await?;
        let addr = sock.local_addr()?;
        let data = match cfg.multicast {
            // Multicast frames go *to* the data port; they leave from an ephemeral one, so that
            // clients on this machine can bind the data port themselves.
            Some(group) => {
                if cfg.data_port == 0 {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::InvalidInput,
                        "multicast needs a data port (clients bind it), not 0",
                    ));
                }
                if !group.is_multicast() {
                    return Err(std::io::Error::new(
                        std::io::ErrorKind::InvalidInput,
                        format!("{group} is not a multicast address"),
                    ));
                }
                UdpSocket::bind(SocketAddr::new(addr.ip(), 0)).await?
            }
            None => UdpSocket::bind(SocketAddr::new(addr.ip(), cfg.data_port)).await?,
        };
        let data_port = match cfg.multicast {
            Some(_) => cfg.data_port,
            None => data.local_addr()?.port(),
        };
        let (tx, rx) = watch::channel(bodies);
        let cancel = CancellationToken::new();
        let frames_sent = Arc::new(Mutex::new(0));
        let sockets = Sockets {
            command: sock,
            data,
            data_port,
        };
        let task = tokio::spawn(serve(cfg, sockets, rx, frames_sent.clone(), cancel.clone()));
        Ok(Rig {
            addr,
            data_port,
            bodies: tx,
            frames_sent,
            cancel,
            task,
        })
    }

    /// Replaces the streamed bodies (remove one, or clear `tracked`, to simulate a dropout).
    pub fn set_bodies(&self, bodies: Vec<RigBody>) {
        self.bodies.send_replace(bodies);
    }

    /// A sender for the streamed bodies, for a task that keeps them up to date.
    pub fn bodies_sender(&self) -> watch::Sender<Vec<RigBody>> {
        self.bodies.clone()
    }

    pub fn frames_sent(&self) -> u64 {
        self.frames_sent.lock().map_or(0, |n| *n)
    }

    /// Stops the rig and waits until its socket is closed.
    pub async fn stop(self) {
        self.cancel.cancel();
        let _ = self.task.await;
    }
}

fn to_frame(
    bodies: &[RigBody],
    cfg: &RigConfig,
    rng: &mut Rng,
    number: i32,
    t: f64,
    models_changed: bool,
) -> Frame {
    // As Motive stamps a frame: the pose is the bodies at mid-exposure (`t`), the cameras' data
    // is in 1 ms later, and the frame goes out `latency_s` after the exposure (`serve` sends it
    // then), stamped with that transmit time.
    let exposure = (t * RIG_CLOCK_HZ as f64) as u64;
    let transmit = exposure + (cfg.latency_s.max(0.0) * RIG_CLOCK_HZ as f64) as u64;
    Frame {
        frame_number: number,
        bodies: bodies
            .iter()
            .map(|b| {
                let n = Vec3::new(rng.gaussian(), rng.gaussian(), rng.gaussian());
                let p = cfg.map.position_to_mocap(b.pos + cfg.noise_m * n);
                let q = cfg.map.orientation_to_mocap(b.att);
                RigidBody {
                    id: b.id,
                    pos: [p.x as f32, p.y as f32, p.z as f32],
                    quat: q.map(|c| c as f32),
                    error: 0.0002,
                    tracked: b.tracked,
                }
            })
            .collect(),
        timecode: 0,
        timecode_sub: 0,
        timestamp_s: t,
        mid_exposure_ticks: exposure,
        data_received_ticks: (exposure + (0.001 * RIG_CLOCK_HZ as f64) as u64).min(transmit),
        transmit_ticks: transmit,
        precision_s: 0,
        precision_frac: 0,
        params: if models_changed {
            natnet::params::MODELS_CHANGED
        } else {
            0
        },
    }
}

struct Sockets {
    command: UdpSocket,
    data: UdpSocket,
    data_port: u16,
}

async fn serve(
    cfg: RigConfig,
    Sockets {
        command: sock,
        data,
        data_port,
    }: Sockets,
    bodies: watch::Receiver<Vec<RigBody>>,
    frames_sent: Arc<Mutex<u64>>,
    cancel: CancellationToken,
) {
    let start = Instant::now();
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz.clamp(1.0, 2000.0));
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let mut clients: HashMap<SocketAddr, Client> = HashMap::new();
    let mut rng = Rng::new(cfg.seed);
    let mut number: i32 = 0;
    let mut pending: VecDeque<(Instant, Frame)> = VecDeque::new();
    let mut last_names: Vec<(i32, String)> = Vec::new();
    let mut buf = vec![0u8; 2048];
    let mut out = Vec::with_capacity(2048);
    let info = |v: Version| ServerInfo {
        app_name: "Motive".into(),
        app_version: [3, 1, 0, 0],
        natnet_version: [v.major, v.minor, 0, 0],
        clock_hz: RIG_CLOCK_HZ,
        data_port,
        multicast: cfg.multicast.is_some(),
        multicast_group: cfg
            .multicast
            .unwrap_or(Ipv4Addr::new(239, 255, 42, 99))
            .octets(),
    };
    loop {
        tokio::select! {
            _ = cancel.cancelled() => return,
            r = sock.recv_from(&mut buf) => {
                let Ok((n, from)) = r else { continue };
                let Ok((id, payload)) = natnet::split_header(&buf[..n]) else { continue };
                match id {
                    msg::CONNECT => {
                        // The bitstream version can be chosen only in unicast (Motive).
                        let v = natnet::connect_requested_version(payload)
                            .filter(|v| v.is_supported() && cfg.multicast.is_none())
                            .unwrap_or(cfg.version);
                        clients.insert(from, Client { version: v, last_seen: Instant::now() });
                        let _ = sock.send_to(&natnet::encode_server_info(&info(v)), from).await;
                    }
                    msg::REQUEST_MODELDEF => {
                        let v = clients.get(&from).map_or(cfg.version, |c| c.version);
                        let models: Vec<ModelName> = bodies
                            .borrow()
                            .iter()
                            .map(|b| ModelName { id: b.id, name: b.name.clone() })
                            .collect();
                        let _ = sock.send_to(&natnet::encode_modeldef(&models, v), from).await;
                    }
                    msg::KEEPALIVE => {
                        if let Some(c) = clients.get_mut(&from) {
                            c.last_seen = Instant::now();
                        }
                    }
                    msg::DISCONNECT => {
                        clients.remove(&from);
                    }
                    _ => {
                        let _ = sock.send_to(&natnet::encode_empty(msg::UNRECOGNIZED_REQUEST), from).await;
                    }
                }
            }
            _ = ticker.tick() => {
                let now = Instant::now();
                clients.retain(|_, c| now.duration_since(c.last_seen) < Duration::from_secs(10));
                number = number.wrapping_add(1);
                let snapshot = bodies.borrow().clone();
                let names: Vec<(i32, String)> = snapshot.iter().map(|b| (b.id, b.name.clone())).collect();
                let changed = names != last_names;
                last_names = names;
                let t = now.duration_since(start).as_secs_f64();
                let frame = to_frame(&snapshot, &cfg, &mut rng, number, t, changed);
                if rng.uniform() >= cfg.drop_probability {
                    pending.push_back((now + Duration::from_secs_f64(cfg.latency_s), frame));
                }
                while pending.front().is_some_and(|(due, _)| *due <= now) {
                    let Some((_, f)) = pending.pop_front() else { break };
                    match cfg.multicast {
                        Some(group) => {
                            natnet::encode_frame(&f, cfg.version, &mut out);
                            let _ = data.send_to(&out, SocketAddr::from((group, data_port))).await;
                        }
                        None => {
                            for (addr, c) in &clients {
                                natnet::encode_frame(&f, c.version, &mut out);
                                let _ = data.send_to(&out, *addr).await;
                            }
                        }
                    }
                    if let Ok(mut n) = frames_sent.lock() {
                        *n += 1;
                    }
                }
            }
        }
    }
}

/// Sends `fieldpilot-json` datagrams of `bodies` to `target` at `rate_hz` until cancelled.
pub async fn run_json_emitter(
    target: SocketAddr,
    rate_hz: f64,
    bodies: watch::Receiver<Vec<RigBody>>,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    let bind: SocketAddr = if target.is_ipv6() {
        "[::1]:0".parse().map_err(std::io::Error::other)?
    } else {
        SocketAddr::from(([127, 0, 0, 1], 0))
    };
    let sock = UdpSocket::bind(bind).await?;
    let start = Instant::now();
    let mut ticker =
        tokio::time::interval(Duration::from_secs_f64(1.0 / rate_hz.clamp(1.0, 2000.0)));
    let mut frame: i64 = 0;
    loop {
        tokio::select! {
            _ = cancel.cancelled() => return Ok(()),
            _ = ticker.tick() => {}
        }
        frame += 1;
        let t = start.elapsed().as_secs_f64();
        let list: Vec<serde_json::Value> = bodies
            .borrow()
            .iter()
            .map(|b| {
                serde_json::json!({
                    "name": b.name, "id": b.id,
                    "pos": [b.pos.x, b.pos.y, b.pos.z],
                    "quat": [b.att.i, b.att.j, b.att.k, b.att.w],
                    "tracked": b.tracked,
                })
            })
            .collect();
        let d = serde_json::json!({"t": t, "frame": frame, "axes": "ned", "bodies": list});
        let _ = sock.send_to(d.to_string().as_bytes(), target).await;
    }
}
