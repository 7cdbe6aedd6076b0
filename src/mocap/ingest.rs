//! The socket tasks: datagrams in, decoded at the edge, fed to the [`World`], published as a
//! [`WorldSnapshot`] on a `watch` (latest value, never a queue). A bad datagram is counted and
//! dropped; nothing a sender does can stop the task.
//!
//! NatNet unicast follows the SDK clients: NAT_CONNECT from an ephemeral socket to the server's
//! command port, SERVERINFO gives the version, frames arrive on the same socket, NAT_KEEPALIVE
//! every second, MODELDEF re-requested when the frame parameters say models changed or an unknown
//! id appears. With no packet for `server_timeout_s` the client reconnects (a restarted Motive).
//! With `multicast`, frames are read from a socket bound to the data port that joined the group.

use super::natnet::{self, msg, Frame, ModelName, Version};
use super::world::{World, WorldSnapshot};
use super::{json, BodySample, MocapFrame};
use crate::geometry::{AxisMap, UpAxis, Vec3};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::net::{Ipv4Addr, SocketAddr};
use std::time::Duration;
use tokio::net::UdpSocket;
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// Where the mocap data comes from (`[mocap]` in the daemon's config).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SourceConfig {
    /// `natnet` or `json`.
    pub kind: SourceKind,
    /// NatNet: the server's command address (Motive: port 1510).
    pub server: SocketAddr,
    /// Local address to bind (NatNet: the command socket; json: where datagrams arrive).
    pub bind: SocketAddr,
    /// NatNet: ask the server for this bitstream version (`None`: the server's).
    pub version: Option<String>,
    /// NatNet multicast: join this group and read frames on `data_port`.
    pub multicast: Option<MulticastConfig>,
    /// The mocap's up axis and yaw offset (degrees).
    pub up_axis: UpAxis,
    pub yaw_offset_deg: f64,
    /// Reconnect after this long without a packet from the server, s.
    pub server_timeout_s: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SourceKind {
    Natnet,
    Json,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MulticastConfig {
    #[serde(default = "default_group")]
    pub group: Ipv4Addr,
    #[serde(default = "default_interface")]
    pub interface: Ipv4Addr,
    #[serde(default = "default_data_port")]
    pub data_port: u16,
}

fn default_group() -> Ipv4Addr {
    Ipv4Addr::new(239, 255, 42, 99)
}
fn default_interface() -> Ipv4Addr {
    Ipv4Addr::UNSPECIFIED
}
fn default_data_port() -> u16 {
    1511
}

impl Default for SourceConfig {
    fn default() -> Self {
        SourceConfig {
            kind: SourceKind::Natnet,
            server: SocketAddr::from(([127, 0, 0, 1], 1510)),
            bind: SocketAddr::from(([0, 0, 0, 0], 0)),
            version: None,
            multicast: None,
            up_axis: UpAxis::Y,
            yaw_offset_deg: 0.0,
            server_timeout_s: 2.0,
        }
    }
}

impl SourceConfig {
    pub fn axis_map(&self) -> AxisMap {
        AxisMap {
            up: self.up_axis,
            yaw_offset: self.yaw_offset_deg.to_radians(),
        }
    }

    pub fn requested_version(&self) -> Result<Option<Version>, String> {
        self.version.as_deref().map(str::parse).transpose()
    }
}

/// Seconds on the monotonic clock since `base`.
pub fn seconds_since(base: Instant) -> f64 {
    base.elapsed().as_secs_f64()
}

/// Converts a decoded NatNet frame to NED body samples (names from MODELDEF where known).
pub fn natnet_to_mocap(
    f: &Frame,
    names: &HashMap<i32, String>,
    map: &AxisMap,
    clock_hz: u64,
    out: &mut MocapFrame,
) {
    out.frame_number = Some(f.frame_number.into());
    out.timestamp_s = f.timestamp_s;
    out.latency_s = f.latency_s(clock_hz);
    // Update in place: names are cloned into the existing strings, so a steady stream allocates
    // nothing.
    out.bodies.truncate(f.bodies.len());
    for (i, b) in f.bodies.iter().enumerate() {
        let p = Vec3::new(b.pos[0].into(), b.pos[1].into(), b.pos[2].into());
        let q = [b.quat[0], b.quat[1], b.quat[2], b.quat[3]].map(f64::from);
        let name = names.get(&b.id);
        let sample = BodySample {
            id: Some(b.id),
            name: None,
            pos: map.position(p),
            att: map.orientation(q),
            tracked: b.tracked,
        };
        match out.bodies.get_mut(i) {
            Some(dst) => {
                match (name, &mut dst.name) {
                    (Some(n), Some(d)) => d.clone_from(n),
                    (Some(n), d) => *d = Some(n.clone()),
                    (None, d) => *d = None,
                }
                dst.id = sample.id;
                dst.pos = sample.pos;
                dst.att = sample.att;
                dst.tracked = sample.tracked;
            }
            None => out.bodies.push(BodySample {
                name: name.cloned(),
                ..sample
            }),
        }
    }
}

/// Runs a NatNet client until `cancel` fires.
pub async fn run_natnet(
    cfg: SourceConfig,
    mut world: World,
    tx: watch::Sender<WorldSnapshot>,
    base: Instant,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    let map = cfg.axis_map();
    let requested = cfg
        .requested_version()
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
    let sock = UdpSocket::bind(cfg.bind).await?;
    let data = match &cfg.multicast {
        Some(m) => {
            let s = UdpSocket::bind(SocketAddr::from((Ipv4Addr::UNSPECIFIED, m.data_port))).await?;
            s.join_multicast_v4(m.group, m.interface)?;
            Some(s)
        }
        None => None,
    };
    let timeout = Duration::from_secs_f64(cfg.server_timeout_s.max(0.1));
    let mut info: Option<natnet::ServerInfo> = None;
    let mut ever_connected = false;
    let mut version: Option<Version> = None;
    let mut names: HashMap<i32, String> = HashMap::new();
    let mut last_rx: Option<Instant> = None;
    let mut last_connect: Option<Instant> = None;
    let mut last_modeldef_req: Option<Instant> = None;
    let mut ticker = tokio::time::interval(Duration::from_millis(250));
    let mut keepalive = tokio::time::interval(Duration::from_secs(1));
    let mut buf = vec![0u8; 65536];
    let mut dbuf = vec![0u8; 65536];
    let mut frame = Frame::default();
    let mut mframe = MocapFrame::default();
    let connect = natnet::encode_connect("fieldpilot", requested);
    let modeldef_req = natnet::encode_empty(msg::REQUEST_MODELDEF);
    let keepalive_msg = natnet::encode_empty(msg::KEEPALIVE);
    loop {
        let online = last_rx.is_some_and(|t| t.elapsed() < timeout) && info.is_some();
        if !online && last_connect.is_none_or(|t| t.elapsed() >= Duration::from_millis(500)) {
            if info.is_some() {
                info = None; // the server went away: reconnect and re-learn its version
            }
            let _ = sock.send_to(&connect, cfg.server).await;
            last_connect = Some(Instant::now());
        }
        let (n, from, on_data) = tokio::select! {
            _ = cancel.cancelled() => {
                let _ = sock.send_to(&natnet::encode_empty(msg::DISCONNECT), cfg.server).await;
                return Ok(());
            }
            _ = ticker.tick() => continue,
            _ = keepalive.tick() => {
                if info.is_some() {
                    let _ = sock.send_to(&keepalive_msg, cfg.server).await;
                }
                continue;
            }
            r = sock.recv_from(&mut buf) => match r {
                Ok((n, from)) => (n, from, false),
                Err(_) => continue,
            },
            r = async { match &data { Some(d) => d.recv_from(&mut dbuf).await, None => std::future::pending().await } } => match r {
                Ok((n, from)) => (n, from, true),
                Err(_) => continue,
            },
        };
        let datagram = if on_data { &dbuf[..n] } else { &buf[..n] };
        // Only the configured server speaks to the command socket.
        if !on_data && from != cfg.server {
            world.decode_error();
            if world.stats().decode_errors.is_power_of_two() {
                tracing::warn!(%from, server = %cfg.server, "ignoring a datagram from an unexpected sender");
            }
            continue;
        }
        let now = Instant::now();
        let (id, payload) = match natnet::split_header(datagram) {
            Ok(x) => x,
            Err(e) => {
                world.decode_error();
                if world.stats().decode_errors.is_power_of_two() {
                    tracing::warn!(%from, error = %e, count = world.stats().decode_errors, "undecodable NatNet datagram");
                }
                continue;
            }
        };
        last_rx = Some(now);
        match id {
            msg::SERVERINFO => match natnet::decode_server_info(payload) {
                Ok(i) => {
                    let v = requested.unwrap_or_else(|| i.version());
                    if !v.is_supported() {
                        world.decode_error();
                        continue;
                    }
                    version = Some(v);
                    if info.is_none() && ever_connected {
                        tracing::warn!(server = %cfg.server, "NatNet server reconnected (restarted?)");
                        world.source_restarted();
                    } else if info.is_none() {
                        tracing::info!(server = %cfg.server, app = %i.app_name, version = %v, "NatNet server connected");
                    }
                    ever_connected = true;
                    info = Some(i);
                    let _ = sock.send_to(&modeldef_req, cfg.server).await;
                    last_modeldef_req = Some(now);
                }
                Err(_) => world.decode_error(),
            },
            msg::MODELDEF => {
                let Some(v) = version else { continue };
                match natnet::decode_modeldef(payload, v) {
                    Ok((models, _)) => {
                        names = models
                            .into_iter()
                            .map(|ModelName { id, name }| (id, name))
                            .collect();
                    }
                    Err(_) => world.decode_error(),
                }
            }
            msg::FRAMEOFDATA => {
                let Some(v) = version else { continue };
                match natnet::decode_frame(payload, v, &mut frame) {
                    Ok(()) => {
                        let unknown = frame.bodies.iter().any(|b| !names.contains_key(&b.id));
                        let changed = frame.params & natnet::params::MODELS_CHANGED != 0;
                        if (unknown || changed)
                            && last_modeldef_req
                                .is_none_or(|t| t.elapsed() >= Duration::from_secs(1))
                        {
                            let _ = sock.send_to(&modeldef_req, cfg.server).await;
                            last_modeldef_req = Some(now);
                        }
                        let clock = info.as_ref().map_or(0, |i| i.clock_hz);
                        natnet_to_mocap(&frame, &names, &map, clock, &mut mframe);
                        world.ingest(&mframe, now.duration_since(base).as_secs_f64());
                        tx.send_modify(|s| world.publish_into(s));
                    }
                    Err(e) => {
                        world.decode_error();
                        if world.stats().decode_errors.is_power_of_two() {
                            tracing::warn!(error = %e, count = world.stats().decode_errors, "undecodable NatNet frame");
                        }
                        tx.send_modify(|s| world.publish_into(s));
                    }
                }
            }
            _ => {}
        }
    }
}

/// Runs a `fieldpilot-json` receiver on `socket` until `cancel` fires.
pub async fn run_json(
    socket: UdpSocket,
    map: AxisMap,
    mut world: World,
    tx: watch::Sender<WorldSnapshot>,
    base: Instant,
    cancel: CancellationToken,
) {
    let mut buf = vec![0u8; 65536];
    loop {
        let n = tokio::select! {
            _ = cancel.cancelled() => return,
            r = socket.recv_from(&mut buf) => match r {
                Ok((n, _)) => n,
                Err(_) => continue,
            },
        };
        let now = seconds_since(base);
        match json::decode(&buf[..n], &map) {
            Ok(f) => {
                world.ingest(&f, now);
            }
            Err(e) => {
                world.decode_error();
                if world.stats().decode_errors.is_power_of_two() {
                    tracing::warn!(error = %e, count = world.stats().decode_errors, "rejected fieldpilot-json datagram");
                }
            }
        }
        tx.send_modify(|s| world.publish_into(s));
    }
}
