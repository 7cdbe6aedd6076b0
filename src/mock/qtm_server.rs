//! A mock Qualisys QTM real-time server (`fieldpilot mock --qtm ADDR`): the TCP command
//! protocol on QTM's little-endian port, the 6D parameters of the mock's bodies (index order),
//! and 6D / 6D Res frames at the rig rate — over UDP when `StreamFrames … UDP:PORT` asks (to the
//! client's own host only), else over the TCP connection, as qtm-rt asks by default. Positions
//! in mm in the configured mocap axes (QTM's default is z up), rotation matrices column by
//! column, NaN for an untracked body, as QTM does.

use super::rig::RigBody;
use crate::geometry::AxisMap;
use crate::mocap::qtm::{self, packet, Body6d, Frame6d};
use std::net::SocketAddr;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream, UdpSocket};
use tokio::sync::watch;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

/// A running mock QTM.
pub struct QtmServer {
    pub addr: SocketAddr,
}

impl QtmServer {
    /// Listens on `bind` and serves every client until `cancel` fires.
    pub async fn spawn(
        bind: SocketAddr,
        rate_hz: f64,
        map: AxisMap,
        bodies: watch::Receiver<Vec<RigBody>>,
        cancel: CancellationToken,
    ) -> std::io::Result<QtmServer> {
        let listener = TcpListener::bind(bind).await?;
        let addr = listener.local_addr()?;
        let start = Instant::now();
        tokio::spawn(async move {
            loop {
                let (stream, peer) = tokio::select! {
                    _ = cancel.cancelled() => return,
                    r = listener.accept() => match r {
                        Ok(x) => x,
                        Err(_) => continue,
                    },
                };
                let client = Client {
                    stream,
                    peer,
                    rate_hz,
                    map,
                    bodies: bodies.clone(),
                    start,
                };
                tokio::spawn(client.serve(cancel.clone()));
            }
        });
        Ok(QtmServer { addr })
    }
}

struct Client {
    stream: TcpStream,
    peer: SocketAddr,
    rate_hz: f64,
    map: AxisMap,
    bodies: watch::Receiver<Vec<RigBody>>,
    start: Instant,
}

/// Where frames go while streaming.
enum Stream {
    Tcp,
    Udp(UdpSocket, SocketAddr),
}

impl Client {
    fn names(&self) -> Vec<String> {
        self.bodies
            .borrow()
            .iter()
            .map(|b| b.name.clone())
            .collect()
    }

    fn frame(&self, number: u32) -> Frame6d {
        let bodies = self.bodies.borrow();
        Frame6d {
            timestamp_us: self.start.elapsed().as_micros() as i64,
            frame: number,
            drop_rate: 0,
            out_of_sync_rate: 0,
            bodies: bodies
                .iter()
                .map(|b| {
                    if !b.tracked {
                        return Body6d {
                            pos_mm: [f32::NAN; 3],
                            rot: [f32::NAN; 9],
                            residual: Some(f32::NAN),
                        };
                    }
                    let p = self.map.position_to_mocap(b.pos);
                    Body6d {
                        pos_mm: [p.x, p.y, p.z].map(|v| (v * 1000.0) as f32),
                        rot: qtm::quat_to_columns(self.map.orientation_to_mocap(b.att)),
                        residual: Some(0.5),
                    }
                })
                .collect(),
        }
    }

    /// Answers one command: the packets to write, and a streaming change.
    async fn answer(
        &self,
        cmd: &str,
        out: &mut Vec<u8>,
        streaming: &mut Option<(Stream, bool)>,
        frame_no: u32,
    ) {
        let lower = cmd.trim().to_ascii_lowercase();
        let word = lower.split_whitespace().next().unwrap_or("");
        match word {
            "version" => match lower.split_whitespace().nth(1).and_then(|v| {
                let (a, b) = v.split_once('.')?;
                Some((a.parse::<u32>().ok()?, b.parse::<u32>().ok()?))
            }) {
                Some((1, minor)) if (8..=25).contains(&minor) => {
                    qtm::encode_text(packet::COMMAND, &format!("Version set to 1.{minor}"), out)
                }
                _ => qtm::encode_text(packet::ERROR, "Version NOT supported", out),
            },
            "qtmversion" => qtm::encode_text(
                packet::COMMAND,
                "QTM Version is 2024.1 (fieldpilot mock)",
                out,
            ),
            "byteorder" => qtm::encode_text(packet::COMMAND, "Byte order is little endian", out),
            "getstate" => qtm::encode_packet(packet::EVENT, &[qtm::event::CAPTURE_STARTED], out),
            "getparameters" => {
                let xml = if lower.contains("6d") || lower.contains("all") {
                    qtm::encode_6d_parameters(&self.names())
                } else {
                    format!(
                        "<QTM_Parameters_Ver_{v}>\n</QTM_Parameters_Ver_{v}>\n",
                        v = qtm::VERSION
                    )
                };
                let mut p = xml.into_bytes();
                p.push(0);
                qtm::encode_packet(packet::XML, &p, out);
            }
            "getcurrentframe" => match qtm::parse_stream_command(&format!(
                "streamframes {}",
                lower.trim_start_matches("getcurrentframe")
            )) {
                Some((_, res)) => qtm::encode_6d(&self.frame(frame_no), res, out),
                None => qtm::encode_text(packet::ERROR, "fieldpilot mock: only 6D and 6DRes", out),
            },
            "streamframes" if lower.split_whitespace().nth(1) == Some("stop") => {
                *streaming = None;
            }
            "streamframes" => match qtm::parse_stream_command(&lower) {
                None => qtm::encode_text(
                    packet::ERROR,
                    "fieldpilot mock: only the 6D and 6DRes components are streamed",
                    out,
                ),
                Some((None, res)) => *streaming = Some((Stream::Tcp, res)),
                Some((Some((addr, port)), res)) => {
                    // Frames go to the client's own host only (never to a third address).
                    let to = SocketAddr::new(self.peer.ip(), port);
                    let ok_addr = addr
                        .as_deref()
                        .is_none_or(|a| a.parse::<std::net::IpAddr>().ok() == Some(self.peer.ip()));
                    let bind = if to.is_ipv4() { "0.0.0.0:0" } else { "[::]:0" };
                    match (ok_addr, UdpSocket::bind(bind).await) {
                        (true, Ok(sock)) => *streaming = Some((Stream::Udp(sock, to), res)),
                        _ => qtm::encode_text(
                            packet::ERROR,
                            "fieldpilot mock: UDP streaming to another host is refused",
                            out,
                        ),
                    }
                }
            },
            _ => qtm::encode_text(packet::ERROR, "Parse error", out),
        }
    }

    async fn serve(mut self, cancel: CancellationToken) {
        let mut out = Vec::new();
        qtm::encode_text(packet::COMMAND, "QTM RT Interface connected", &mut out);
        if self.stream.write_all(&out).await.is_err() {
            return;
        }
        let mut buf: Vec<u8> = Vec::new();
        let mut chunk = [0u8; 4096];
        let mut streaming: Option<(Stream, bool)> = None;
        let mut frame_no: u32 = 0;
        let mut tick = tokio::time::interval(Duration::from_secs_f64(
            1.0 / self.rate_hz.clamp(1.0, 1000.0),
        ));
        loop {
            tokio::select! {
                _ = cancel.cancelled() => return,
                r = self.stream.read(&mut chunk) => {
                    let n = match r { Ok(0) | Err(_) => return, Ok(n) => n };
                    buf.extend_from_slice(&chunk[..n]);
                    let mut out = Vec::new();
                    loop {
                        let (kind, cmd, used) = match qtm::split_packet(&buf) {
                            Ok(Some((k, p, used))) => (k, qtm::text(p).to_string(), used),
                            Ok(None) => break,
                            Err(_) => return, // not a QTM client
                        };
                        buf.drain(..used);
                        if kind == packet::COMMAND {
                            self.answer(&cmd, &mut out, &mut streaming, frame_no).await;
                        }
                    }
                    if self.stream.write_all(&out).await.is_err() {
                        return;
                    }
                }
                _ = tick.tick() => {
                    frame_no = frame_no.wrapping_add(1);
                    let Some((to, res)) = &streaming else { continue };
                    let mut out = Vec::new();
                    qtm::encode_6d(&self.frame(frame_no), *res, &mut out);
                    match to {
                        Stream::Tcp => {
                            if self.stream.write_all(&out).await.is_err() {
                                return;
                            }
                        }
                        Stream::Udp(sock, addr) => {
                            let _ = sock.send_to(&out, *addr).await;
                        }
                    }
                }
            }
        }
    }
}
