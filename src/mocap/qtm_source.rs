//! The Qualisys QTM real-time client (`[mocap.source] kind = "qtm"`): a TCP session to QTM's
//! little-endian port (22223) — `Version 1.25`, `GetParameters 6D` for the body names (index
//! order), `StreamFrames AllFrames UDP:<port> 6D` — and the 6D frames read from a UDP socket of
//! ours, taken from QTM's host only. The body names are asked again when QTM says the
//! measurement restarted (an event) or a frame's body count stops matching them, and no frame is
//! taken until they are in (a body never gets another's name); the session is
//! reopened (backing off to 5 s) when the TCP connection closes, QTM shuts down, or nothing has
//! come for `server_timeout_s` (a restarted QTM). Every failure is a sentence a lab can act on.

use super::ingest::{same_host, SourceConfig};
use super::qtm::{self, packet, Frame6d};
use super::session::SessionEvent;
use super::world::{World, WorldSnapshot};
use super::{BodySample, MocapFrame};
use crate::geometry::{AxisMap, Quat, Vec3};
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpStream, UdpSocket};
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// Converts a decoded 6D frame to NED body samples: mm → m, the QTM axes mapped by `map`,
/// NaN = untracked; body `i` is named `names[i]` (else known by its index as id). Updates `out`
/// in place (no allocation once it holds the rig's bodies and names).
pub fn qtm_to_mocap(f: &Frame6d, names: &[String], map: &AxisMap, out: &mut MocapFrame) {
    out.frame_number = Some(f.frame.into());
    out.timestamp_s = f.timestamp_us as f64 * 1e-6;
    out.latency_s = None;
    out.sent_s = None;
    out.bodies.truncate(f.bodies.len());
    for (i, b) in f.bodies.iter().enumerate() {
        let tracked = b.tracked();
        let (pos, att) = if tracked {
            let p = b.pos_mm.map(|v| f64::from(v) * 1e-3);
            (
                map.position(Vec3::new(p[0], p[1], p[2])),
                map.orientation(b.quat_xyzw()),
            )
        } else {
            (Vec3::zeros(), Quat::identity())
        };
        let name = names.get(i);
        match out.bodies.get_mut(i) {
            Some(dst) => {
                match (name, &mut dst.name) {
                    (Some(n), Some(d)) => d.clone_from(n),
                    (Some(n), d) => *d = Some(n.clone()),
                    (None, d) => *d = None,
                }
                dst.id = Some(i as i32);
                dst.pos = pos;
                dst.att = att;
                dst.tracked = tracked;
            }
            None => out.bodies.push(BodySample {
                id: Some(i as i32),
                name: name.cloned(),
                pos,
                att,
                tracked,
            }),
        }
    }
}

/// Why a session ended (each is logged as it reads).
#[derive(Debug, thiserror::Error)]
enum SessionEnd {
    #[error("{0}")]
    Failed(String),
    #[error("cancelled")]
    Cancelled,
}

fn failed(s: impl Into<String>) -> SessionEnd {
    SessionEnd::Failed(s.into())
}

/// The TCP side: packets in, commands out.
struct Control {
    stream: TcpStream,
    buf: Vec<u8>,
    server: std::net::SocketAddr,
}

impl Control {
    async fn send(&mut self, cmd: &str) -> Result<(), SessionEnd> {
        let mut out = Vec::with_capacity(cmd.len() + 9);
        qtm::encode_text(packet::COMMAND, cmd, &mut out);
        self.stream
            .write_all(&out)
            .await
            .map_err(|e| failed(format!("QTM at {}: sending {cmd:?}: {e}", self.server)))
    }

    /// The next whole packet (type, payload), waiting at most `wait`.
    async fn next(&mut self, wait: Duration) -> Result<Option<(u32, Vec<u8>)>, SessionEnd> {
        let deadline = Instant::now() + wait;
        loop {
            match qtm::split_packet(&self.buf) {
                Ok(Some((kind, payload, n))) => {
                    let p = payload.to_vec();
                    self.buf.drain(..n);
                    return Ok(Some((kind, p)));
                }
                Ok(None) => {}
                Err(e) => {
                    return Err(failed(format!(
                        "{} does not speak the QTM RT protocol ({e}): is this QTM's little-endian port (22223 by default; 22222 is the legacy port, 22224 big-endian)?",
                        self.server
                    )))
                }
            }
            let mut chunk = [0u8; 16_384];
            let n = match tokio::time::timeout_at(deadline, self.stream.read(&mut chunk)).await {
                Err(_) => return Ok(None),
                Ok(Ok(0)) => {
                    return Err(failed(format!(
                        "QTM at {} closed the connection",
                        self.server
                    )))
                }
                Ok(Ok(n)) => n,
                Ok(Err(e)) => return Err(failed(format!("QTM at {}: {e}", self.server))),
            };
            self.buf.extend_from_slice(&chunk[..n]);
        }
    }

    /// Sends `cmd` and waits for its answer (a command or XML packet); events met on the way
    /// are returned too, so the caller can act on them.
    async fn ask(&mut self, cmd: &str, events: &mut Vec<u8>) -> Result<(u32, String), SessionEnd> {
        self.send(cmd).await?;
        let deadline = Instant::now() + Duration::from_secs(5);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.next(left).await? {
                None => {
                    return Err(failed(format!(
                        "QTM at {} did not answer {cmd:?} within 5 s",
                        self.server
                    )))
                }
                Some((packet::EVENT, p)) => events.extend(p.first().copied()),
                Some((packet::ERROR, p)) => {
                    return Err(failed(format!("QTM refused {cmd:?}: {}", qtm::text(&p))))
                }
                Some((kind @ (packet::COMMAND | packet::XML), p)) => {
                    return Ok((kind, qtm::text(&p).to_string()))
                }
                Some(_) => {} // data or no-more-data before streaming starts
            }
        }
    }
}

/// The UDP socket the QTM frames come to; the error names the address.
pub async fn open_qtm(cfg: &SourceConfig) -> std::io::Result<UdpSocket> {
    let sock = UdpSocket::bind(cfg.bind).await.map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!("binding the QTM frame socket {}: {e}", cfg.bind),
        )
    })?;
    super::ingest::stamp_arrivals(&sock, "QTM");
    Ok(sock)
}

/// Runs the QTM client on its socket ([`open_qtm`]) until `cancel` fires.
pub async fn run_qtm(
    udp: UdpSocket,
    cfg: SourceConfig,
    mut world: World,
    tx: watch::Sender<WorldSnapshot>,
    base: Instant,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    let mut reconnect = super::ingest::Reconnect::default();
    let mut ever = false;
    loop {
        let why = match session(&cfg, &udp, &mut world, &tx, base, &cancel, &mut ever).await {
            Err(SessionEnd::Cancelled) | Ok(()) => return Ok(()),
            Err(SessionEnd::Failed(why)) => why,
        };
        if !reconnect
            .after_failure(why, cfg.server, &mut world, &tx, &cancel)
            .await
        {
            return Ok(());
        }
    }
}

/// Connects to QTM's command port and takes its greeting ("QTM RT Interface connected").
async fn connect(cfg: &SourceConfig, cancel: &CancellationToken) -> Result<Control, SessionEnd> {
    let stream = tokio::select! {
        _ = cancel.cancelled() => return Err(SessionEnd::Cancelled),
        r = tokio::time::timeout(Duration::from_secs(3), TcpStream::connect(cfg.server)) => match r {
            Err(_) => return Err(failed(format!("no answer from QTM at {} within 3 s (is the address right and the port open?)", cfg.server))),
            Ok(Err(e)) => return Err(failed(format!("cannot connect to QTM at {}: {e} (is QTM running with real-time output on, and is {} its little-endian port, 22223 by default?)", cfg.server, cfg.server.port()))),
            Ok(Ok(s)) => s,
        },
    };
    let _ = stream.set_nodelay(true);
    let mut ctl = Control {
        stream,
        buf: Vec::with_capacity(65_536),
        server: cfg.server,
    };
    match ctl.next(Duration::from_secs(3)).await? {
        Some((packet::COMMAND, _)) => Ok(ctl),
        Some((packet::ERROR, p)) => Err(failed(format!(
            "QTM at {} refused the connection: {}",
            cfg.server,
            qtm::text(&p)
        ))),
        _ => Err(failed(format!(
            "{} did not greet as QTM does (wrong port?)",
            cfg.server
        ))),
    }
}

async fn session(
    cfg: &SourceConfig,
    udp: &UdpSocket,
    world: &mut World,
    tx: &watch::Sender<WorldSnapshot>,
    base: Instant,
    cancel: &CancellationToken,
    ever: &mut bool,
) -> Result<(), SessionEnd> {
    let mut ctl = connect(cfg, cancel).await?;
    let mut events = Vec::new();
    let (_, v) = ctl
        .ask(&format!("Version {}", qtm::VERSION), &mut events)
        .await?;
    let names = ask_names(&mut ctl, &mut events).await?;
    let port = udp
        .local_addr()
        .map_err(|e| failed(format!("the UDP socket: {e}")))?
        .port();
    ctl.send(&format!("StreamFrames AllFrames UDP:{port} 6D"))
        .await?;
    world.record_session(&SessionEvent::Connected {
        names: Some(names.clone()),
    });
    if *ever {
        tracing::warn!(server = %cfg.server, "QTM reconnected (restarted?)");
        world.source_restarted();
    } else {
        tracing::info!(server = %cfg.server, answer = %v, bodies = ?names, udp_port = port, "QTM connected: streaming 6D");
    }
    *ever = true;
    let mut st = Streaming {
        server: cfg.server,
        base,
        frames: QtmFrames::new(cfg.axis_map(), names),
        last_rx: Instant::now(),
        last_names_req: Instant::now(),
    };
    let mut dbuf = vec![0u8; 65_536];
    let timeout = Duration::from_secs_f64(cfg.server_timeout_s.max(0.2));
    loop {
        events.clear();
        tokio::select! {
            _ = cancel.cancelled() => {
                let _ = ctl.send("StreamFrames Stop").await;
                return Err(SessionEnd::Cancelled);
            }
            r = ctl.next(Duration::from_millis(250)) => {
                match r? {
                    None => {}
                    Some((packet::EVENT, p)) => events.extend(p.first().copied()),
                    Some((packet::ERROR, p)) => return Err(failed(format!("QTM refused streaming 6D: {}", qtm::text(&p)))),
                    Some((packet::XML, p)) => {
                        let names = qtm::parse_6d_names(qtm::text(&p)).map_err(|e| failed(format!("QTM's 6D parameters: {e}")))?;
                        world.record_session(&SessionEvent::Names { names: names.clone() });
                        st.frames.set_names(names);
                    }
                    Some(_) => st.last_rx = Instant::now(),
                }
            }
            r = super::arrival::recv_from(udp, &mut dbuf) => {
                let Ok(got) = r else { continue };
                super::ingest::note_read_wait(world, got.waited);
                if same_host(got.from, cfg.server) {
                    world.record_raw(got.at, &dbuf[..got.len]);
                }
                if st.on_datagram(&mut ctl, world, &dbuf[..got.len], (got.from, got.at_s(st.base))).await? {
                    tx.send_modify(|s| world.publish_into(s));
                    super::ingest::let_the_loop_step().await;
                }
            }
        }
        for e in events.drain(..) {
            st.on_event(&mut ctl, world, e).await?;
        }
        if st.last_rx.elapsed() > timeout {
            return Err(failed(format!(
                "nothing from QTM at {} for {:.1} s (measurement stopped, or frames blocked on their way to UDP port {port}?)",
                cfg.server,
                timeout.as_secs_f64()
            )));
        }
    }
}

/// The frames of a QTM session into the world: the body names in index order (from the last 6D
/// parameters) and whether frames wait for new ones. The live client and `fieldpilot replay`
/// both take QTM's datagrams through it.
pub struct QtmFrames {
    map: AxisMap,
    names: Vec<String>,
    frame: Frame6d,
    mframe: MocapFrame,
    warned_count: bool,
    awaiting_names: bool,
}

/// What a datagram from QTM's host did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Taken {
    /// A 6D frame or a bad datagram: the world has news (a frame, or a count) to publish.
    Publish,
    /// A decodable 6D frame that waits for the body names: ask QTM for them again.
    AskNames,
    /// Another packet type (no more data, an event on UDP): nothing changed.
    Nothing,
}

impl QtmFrames {
    pub fn new(map: AxisMap, names: Vec<String>) -> QtmFrames {
        QtmFrames {
            map,
            names,
            frame: Frame6d::default(),
            mframe: MocapFrame::default(),
            warned_count: false,
            awaiting_names: false,
        }
    }

    /// New 6D parameters: frames are named by these and taken again.
    pub fn set_names(&mut self, names: Vec<String>) {
        self.names = names;
        self.awaiting_names = false;
    }

    /// The measurement restarted: no frame is taken until new names are in.
    pub fn await_names(&mut self) {
        self.awaiting_names = true;
    }

    /// One datagram from QTM's host, received at `received_s` (the loop's clock): a 6D frame
    /// goes into the world once its bodies and the names fit.
    pub fn take(&mut self, world: &mut World, data: &[u8], received_s: f64) -> Taken {
        let decoded = match qtm::split_packet(data) {
            Ok(Some((packet::DATA, payload, _))) => qtm::decode_6d(payload, &mut self.frame),
            Ok(Some(_)) => return Taken::Nothing,
            Ok(None) => Err(qtm::QtmError::Truncated("datagram")),
            Err(e) => Err(e),
        };
        match decoded {
            // A restarted measurement's frames may list other bodies in another order: none
            // is named until its new parameters are in.
            Ok(()) if self.awaiting_names => Taken::AskNames,
            Ok(()) if self.frame.bodies.len() != self.names.len() => {
                // Not taken until the names fit: a body must never get another's name.
                self.awaiting_names = true;
                let why = format!("QTM's 6D frames hold {} bodies but its parameters name {}: waiting for the parameters", self.frame.bodies.len(), self.names.len());
                if !self.warned_count {
                    tracing::warn!("{why}");
                    self.warned_count = true;
                }
                world.set_problem(Some(&why));
                Taken::AskNames
            }
            Ok(()) => {
                world.set_problem(self.frame.bodies.is_empty().then_some(NO_BODIES));
                qtm_to_mocap(&self.frame, &self.names, &self.map, &mut self.mframe);
                world.ingest(&self.mframe, received_s);
                Taken::Publish
            }
            Err(e) => {
                world.decode_error();
                if world.stats().decode_errors.is_power_of_two() {
                    tracing::warn!(error = %e, count = world.stats().decode_errors, "undecodable QTM datagram");
                }
                Taken::Publish
            }
        }
    }
}

/// A streaming session's state: its frames, and when QTM was last heard and last asked for the
/// names.
struct Streaming {
    server: std::net::SocketAddr,
    base: Instant,
    frames: QtmFrames,
    last_rx: Instant,
    last_names_req: Instant,
}

impl Streaming {
    /// Asks for the 6D parameters again, at most once a second.
    async fn ask_names_again(&mut self, ctl: &mut Control) -> Result<(), SessionEnd> {
        if self.last_names_req.elapsed() >= Duration::from_secs(1) {
            ctl.send("GetParameters 6D").await?;
            self.last_names_req = Instant::now();
        }
        Ok(())
    }

    /// One datagram on the UDP port: only from QTM's host; a 6D frame goes into the world once
    /// its bodies and the names fit. True when the world has news to publish.
    async fn on_datagram(
        &mut self,
        ctl: &mut Control,
        world: &mut World,
        data: &[u8],
        (from, received_s): (std::net::SocketAddr, f64),
    ) -> Result<bool, SessionEnd> {
        if !same_host(from, self.server) {
            let k = world.foreign_datagram();
            if k.is_power_of_two() {
                tracing::warn!(%from, server = %self.server, count = k, "ignoring a datagram that is not from the QTM host");
            }
            return Ok(true);
        }
        self.last_rx = Instant::now();
        match self.frames.take(world, data, received_s) {
            Taken::Nothing => Ok(false),
            Taken::Publish => Ok(true),
            Taken::AskNames => {
                self.ask_names_again(ctl).await?;
                Ok(true)
            }
        }
    }

    /// A QTM event: shutting down ends the session; a restarted measurement asks the names
    /// again.
    async fn on_event(
        &mut self,
        ctl: &mut Control,
        world: &World,
        e: u8,
    ) -> Result<(), SessionEnd> {
        if e == qtm::event::QTM_SHUTTING_DOWN {
            return Err(failed(format!("QTM at {} is shutting down", self.server)));
        }
        if qtm::event::restarts_measurement(e) {
            tracing::info!(
                event = e,
                "QTM's measurement restarted: asking for the 6D bodies again"
            );
            ctl.send("GetParameters 6D").await?;
            self.last_names_req = Instant::now();
            world.record_session(&SessionEvent::AwaitingNames);
            self.frames.await_names();
        }
        Ok(())
    }
}

const NO_BODIES: &str = "QTM has no 6DOF bodies defined: define the rigid bodies in QTM (Project Options → 6DOF Tracking) and start a measurement";

/// `GetParameters 6D` → the body names, with a clear word when there are none.
async fn ask_names(ctl: &mut Control, events: &mut Vec<u8>) -> Result<Vec<String>, SessionEnd> {
    let (kind, xml) = ctl.ask("GetParameters 6D", events).await?;
    if kind != packet::XML {
        return Err(failed(format!(
            "QTM answered GetParameters 6D with {xml:?}, not XML"
        )));
    }
    let names =
        qtm::parse_6d_names(&xml).map_err(|e| failed(format!("QTM's 6D parameters: {e}")))?;
    if names.is_empty() {
        tracing::warn!(server = %ctl.server, "{NO_BODIES}");
    }
    Ok(names)
}
