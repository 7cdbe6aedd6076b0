//! The VRPN tracker client (`[mocap.source] kind = "vrpn"`): a TCP-only VRPN connection to the
//! server (Vicon Tracker, Motive, NOKOV, or `vrpn_server`; port 3883), as a VRPN client
//! connecting with `tcp://` does: both sides write the cookie, the server describes its senders
//! (one tracker per rigid body, named as the rig names it) and message types, then streams
//! `vrpn_Tracker Pos_Quat` reports, which become body samples named by the tracker (or by the
//! `[[mocap.world.bodies]]` entry whose `tracker` names it). Only the configured sensor (0 by
//! default) is read. The connection is reopened (backing off to 5 s) when it closes or nothing
//! has come for `server_timeout_s`.

use super::ingest::SourceConfig;
use super::session::SessionEvent;
use super::vrpn::{self, Names};
use super::world::{World, WorldSnapshot};
use super::{BodySample, MocapFrame};
use std::time::Duration;
use tokio::io::AsyncWriteExt;
use tokio::net::TcpStream;
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// Runs the VRPN client until `cancel` fires. `aliases` maps a tracker name to the body name
/// the world knows it by.
pub async fn run_vrpn(
    cfg: SourceConfig,
    aliases: Vec<(String, String)>,
    mut world: World,
    tx: watch::Sender<WorldSnapshot>,
    base: Instant,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    let mut reconnect = super::ingest::Reconnect::default();
    let mut ever = false;
    loop {
        let Some(why) = session(&cfg, &aliases, &mut world, &tx, base, &cancel, &mut ever).await
        else {
            return Ok(());
        };
        if !reconnect
            .after_failure(why, cfg.server, &mut world, &tx, &cancel)
            .await
        {
            return Ok(());
        }
    }
}

/// Connects to the VRPN server and sends our cookie; `Err(None)` when cancelled.
async fn connect(
    server: std::net::SocketAddr,
    cancel: &CancellationToken,
) -> Result<TcpStream, Option<String>> {
    let mut stream = tokio::select! {
        _ = cancel.cancelled() => return Err(None),
        r = tokio::time::timeout(Duration::from_secs(3), TcpStream::connect(server)) => match r {
            Err(_) => return Err(Some(format!("no answer from the VRPN server at {server} within 3 s"))),
            Ok(Err(e)) => return Err(Some(format!("cannot connect to the VRPN server at {server}: {e} (is the rig's VRPN output on, and is {} its port, 3883 by default?)", server.port()))),
            Ok(Ok(s)) => s,
        },
    };
    let _ = stream.set_nodelay(true);
    super::ingest::stamp_arrivals(&stream, "vrpn");
    if let Err(e) = stream.write_all(vrpn::COOKIE).await {
        return Err(Some(format!("VRPN server at {server}: {e}")));
    }
    Ok(stream)
}

/// One connection; `None` when cancelled, else why it ended.
async fn session(
    cfg: &SourceConfig,
    aliases: &[(String, String)],
    world: &mut World,
    tx: &watch::Sender<WorldSnapshot>,
    base: Instant,
    cancel: &CancellationToken,
    ever: &mut bool,
) -> Option<String> {
    let server = cfg.server;
    let stream = match connect(server, cancel).await {
        Ok(s) => s,
        Err(why) => return why,
    };
    let mut chunk = vec![0u8; 65_536];
    world.record_session(&SessionEvent::Connected { names: None });
    let mut conn = VrpnStream::new(cfg, aliases.to_vec(), *ever);
    let timeout = Duration::from_secs_f64(cfg.server_timeout_s.max(0.2));
    loop {
        let got = tokio::select! {
            _ = cancel.cancelled() => return None,
            r = tokio::time::timeout(timeout, super::arrival::read_stream(&stream, &mut chunk, server)) => match r {
                Err(_) => return Some(format!("nothing from the VRPN server at {server} for {:.1} s", timeout.as_secs_f64())),
                Ok(Ok(got)) if got.len == 0 => return Some(format!("the VRPN server at {server} closed the connection")),
                Ok(Ok(got)) => got,
                Ok(Err(e)) => return Some(format!("VRPN server at {server}: {e}")),
            },
        };
        // The reports read now arrived with the last segment of this read.
        super::ingest::note_read_wait(world, got.waited);
        world.record_raw(got.at, &chunk[..got.len]);
        let fed = match conn.feed(&chunk[..got.len], got.at_s(base), world) {
            Ok(fed) => fed,
            Err(e) => return Some(format!("{server}: {e}")),
        };
        if fed.connected {
            if *ever {
                tracing::warn!(%server, "VRPN server reconnected (restarted?)");
            } else {
                tracing::info!(%server, "VRPN server connected");
            }
            *ever = true;
        }
        if fed.published {
            tx.send_modify(|s| world.publish_into(s));
            super::ingest::let_the_loop_step().await;
        }
    }
}

/// One connection's byte stream into the world: the server's cookie, then its messages. The
/// live client and `fieldpilot replay` both read VRPN's stream through it.
pub struct VrpnStream {
    buf: Vec<u8>,
    cookie_ok: bool,
    /// A connection after the first: the world restarts its tracks when the cookie is in.
    reconnect: bool,
    reports: Reports,
}

/// What one read of the stream did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Fed {
    /// The server's cookie was accepted with this read.
    pub connected: bool,
    /// A frame went into the world.
    pub published: bool,
}

impl VrpnStream {
    /// A new connection to the server of `cfg`; `aliases` maps a tracker name to the body name
    /// the world knows it by.
    pub fn new(cfg: &SourceConfig, aliases: Vec<(String, String)>, reconnect: bool) -> VrpnStream {
        VrpnStream {
            buf: Vec::with_capacity(65_536),
            cookie_ok: false,
            reconnect,
            reports: Reports {
                map: cfg.axis_map(),
                sensor: cfg.sensor,
                aliases,
                names: Names::default(),
                mframe: MocapFrame::default(),
                frame_len: 0,
                frames: 0,
                received_s: 0.0,
            },
        }
    }

    /// The bytes of one read, which reached the socket at `received_s` (the loop's clock). The
    /// error ends the connection: a wrong cookie or a bad message.
    pub fn feed(
        &mut self,
        bytes: &[u8],
        received_s: f64,
        world: &mut World,
    ) -> Result<Fed, String> {
        let mut fed = Fed::default();
        self.reports.received_s = received_s;
        self.buf.extend_from_slice(bytes);
        if !self.cookie_ok {
            if self.buf.len() < vrpn::COOKIE_LEN {
                return Ok(fed);
            }
            vrpn::check_cookie(&self.buf[..vrpn::COOKIE_LEN])
                .map_err(|e| format!("{e} (wrong port?)"))?;
            self.buf.drain(..vrpn::COOKIE_LEN);
            self.cookie_ok = true;
            if self.reconnect {
                world.source_restarted();
            }
            fed.connected = true;
        }
        let used = self
            .reports
            .read(&self.buf, world)
            .map_err(|e| format!("the VRPN server sent a bad message ({e})"))?;
        if self.reports.frame_len > 0 {
            world.set_problem(None);
            self.reports.finish(world);
            fed.published = true;
        }
        self.buf.drain(..used);
        Ok(fed)
    }
}

/// The tracker reports of a connection, gathered into frames: the reports of one server cycle
/// arrive together and make one frame of several bodies (a body seen twice starts the next).
struct Reports {
    map: crate::geometry::AxisMap,
    sensor: i32,
    aliases: Vec<(String, String)>,
    names: Names,
    mframe: MocapFrame,
    /// Bodies in the frame being gathered.
    frame_len: usize,
    frames: u64,
    /// When the bytes being read reached the socket, s after `base` (the kernel's stamp).
    received_s: f64,
}

impl Reports {
    /// The frame gathered so far, into the world.
    fn finish(&mut self, world: &mut World) {
        flush(
            &mut self.mframe,
            &mut self.frame_len,
            &mut self.frames,
            self.received_s,
            world,
        );
    }

    /// The whole messages at the start of `buf`: descriptions learnt, tracker reports of the
    /// configured sensor gathered. Returns the bytes used.
    fn read(&mut self, buf: &[u8], world: &mut World) -> Result<usize, vrpn::VrpnError> {
        let mut used = 0usize;
        while let Some((h, payload, len)) = vrpn::split_message(&buf[used..])? {
            used += len;
            if self.names.learn(&h, payload) {
                if h.kind == vrpn::SENDER_DESCRIPTION {
                    tracing::info!(
                        tracker = self.names.sender(h.sender).unwrap_or("?"),
                        "VRPN tracker announced"
                    );
                }
                continue;
            }
            if h.kind < 0 || self.names.kind(h.kind) != Some(vrpn::POS_QUAT) {
                continue;
            }
            let r = match vrpn::decode_pos_quat(payload) {
                Ok(r) => r,
                Err(e) => {
                    world.decode_error();
                    if world.stats().decode_errors.is_power_of_two() {
                        tracing::warn!(error = %e, "undecodable VRPN tracker report");
                    }
                    continue;
                }
            };
            if r.sensor != self.sensor {
                continue;
            }
            let Some(tracker) = self.names.sender(h.sender) else {
                continue;
            };
            let name = self
                .aliases
                .iter()
                .find(|(t, _)| t == tracker)
                .map_or(tracker, |(_, n)| n.as_str());
            let seen = self.mframe.bodies[..self.frame_len]
                .iter()
                .any(|b| b.name.as_deref() == Some(name));
            if self.frame_len > 0 && seen {
                flush(
                    &mut self.mframe,
                    &mut self.frame_len,
                    &mut self.frames,
                    self.received_s,
                    world,
                );
            }
            add_report(
                &r,
                name,
                h.time_s(),
                &self.map,
                &mut self.mframe,
                self.frame_len,
            );
            self.frame_len += 1;
        }
        Ok(used)
    }
}

/// The first `frame_len` bodies of `mframe` as frame number `frames + 1`, received at
/// `received_s`, into the world.
fn flush(
    mframe: &mut MocapFrame,
    frame_len: &mut usize,
    frames: &mut u64,
    received_s: f64,
    world: &mut World,
) {
    *frames += 1;
    finish_frame(mframe, *frame_len, *frames);
    world.ingest(mframe, received_s);
    *frame_len = 0;
}

/// Puts a tracker report at `out.bodies[i]` (reusing the slot and its name's string): position
/// in metres and quaternion x, y, z, w in the rig's axes, mapped to NED.
pub fn add_report(
    r: &vrpn::PosQuat,
    name: &str,
    time_s: f64,
    map: &crate::geometry::AxisMap,
    out: &mut MocapFrame,
    i: usize,
) {
    use crate::geometry::Vec3;
    out.timestamp_s = time_s;
    out.latency_s = None;
    out.sent_s = None;
    let pos = map.position(Vec3::new(r.pos[0], r.pos[1], r.pos[2]));
    let att = map.orientation(r.quat);
    match out.bodies.get_mut(i) {
        Some(b) => {
            match &mut b.name {
                Some(n) if n == name => {}
                Some(n) => {
                    n.clear();
                    n.push_str(name);
                }
                n => *n = Some(name.to_string()),
            }
            b.id = None;
            b.pos = pos;
            b.att = att;
            b.tracked = true;
        }
        None => out.bodies.push(BodySample {
            id: None,
            name: Some(name.to_string()),
            pos,
            att,
            tracked: true,
        }),
    }
}

/// Ends a frame of `len` bodies (the slots after it are kept for reuse, not sent).
fn finish_frame(out: &mut MocapFrame, len: usize, number: u64) {
    out.frame_number = Some(number as i64);
    out.bodies.truncate(len);
}
