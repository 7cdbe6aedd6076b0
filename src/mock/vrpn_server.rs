//! A mock VRPN tracker server (`fieldpilot mock --vrpn ADDR`): one tracker per mock body, named
//! as the body (as Motive and Vicon Tracker name a tracker after its rigid body), each sending
//! `vrpn_Tracker Pos_Quat` for sensor 0 at the rig rate, positions in metres in the configured
//! mocap axes. Clients connect as VRPN clients do: directly over TCP (`tcp://` names, and
//! fieldpilot), or by a UDP datagram `"IP PORT"` to the server's port asking it to connect back
//! over TCP (the default of VRPN's own clients, `Name@host:port`) — the mock connects back to
//! the datagram's source host only. Everything is sent over TCP (VRPN sends over TCP when a
//! client has no UDP channel).

use super::rig::RigBody;
use crate::geometry::AxisMap;
use crate::mocap::vrpn::{self, Header, PosQuat};
use std::net::SocketAddr;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream, UdpSocket};
use tokio::sync::watch;
use tokio_util::sync::CancellationToken;

/// A running mock VRPN server.
pub struct VrpnServer {
    pub addr: SocketAddr,
}

impl VrpnServer {
    pub async fn spawn(
        bind: SocketAddr,
        rate_hz: f64,
        map: AxisMap,
        bodies: watch::Receiver<Vec<RigBody>>,
        cancel: CancellationToken,
    ) -> std::io::Result<VrpnServer> {
        let listener = TcpListener::bind(bind).await?;
        let addr = listener.local_addr()?;
        // VRPN's clients ask for a connection by UDP on the same port number.
        let udp = UdpSocket::bind(addr).await?;
        let serve = move |stream: TcpStream, cancel: CancellationToken| {
            let bodies = bodies.clone();
            tokio::spawn(serve(stream, rate_hz, map, bodies, cancel));
        };
        tokio::spawn(async move {
            let mut called_back: Vec<(SocketAddr, tokio::task::JoinHandle<()>)> = Vec::new();
            let mut buf = [0u8; 512];
            loop {
                tokio::select! {
                    _ = cancel.cancelled() => return,
                    r = listener.accept() => if let Ok((s, _)) = r {
                        serve(s, cancel.clone());
                    },
                    r = udp.recv_from(&mut buf) => {
                        let Ok((n, from)) = r else { continue };
                        let text = String::from_utf8_lossy(&buf[..n]);
                        let Some(port) = text.trim_end_matches('\0').split_whitespace().nth(1).and_then(|p| p.parse::<u16>().ok()) else { continue };
                        let back = SocketAddr::new(from.ip(), port);
                        // The request is repeated every second until connected: once per client.
                        called_back.retain(|(_, h)| !h.is_finished());
                        if called_back.iter().any(|(a, _)| *a == back) {
                            continue;
                        }
                        let c = cancel.clone();
                        let serve = serve.clone();
                        let h = tokio::spawn(async move {
                            if let Ok(s) = TcpStream::connect(back).await {
                                serve(s, c);
                            }
                        });
                        called_back.push((back, h));
                    }
                }
            }
        });
        Ok(VrpnServer { addr })
    }
}

fn now() -> (i32, i32) {
    let d = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    (d.as_secs() as i32, d.subsec_micros() as i32)
}

async fn serve(
    mut stream: TcpStream,
    rate_hz: f64,
    map: AxisMap,
    bodies: watch::Receiver<Vec<RigBody>>,
    cancel: CancellationToken,
) {
    let _ = stream.set_nodelay(true);
    if stream.write_all(vrpn::COOKIE).await.is_err() {
        return;
    }
    let mut cookie = [0u8; vrpn::COOKIE_LEN];
    let got = tokio::time::timeout(Duration::from_secs(5), stream.read_exact(&mut cookie)).await;
    if !matches!(got, Ok(Ok(_))) || vrpn::check_cookie(&cookie).is_err() {
        return;
    }
    let (mut rd, mut wr) = stream.into_split();
    // Whatever the client sends (its descriptions, pings) is read and dropped.
    let drain = tokio::spawn(async move {
        let mut sink = [0u8; 4096];
        while matches!(rd.read(&mut sink).await, Ok(n) if n > 0) {}
    });
    let pos_quat = 0i32;
    let mut announced: Vec<String> = Vec::new();
    let mut seq = 0u32;
    let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate_hz.clamp(1.0, 1000.0)));
    let mut out = Vec::with_capacity(8192);
    loop {
        tokio::select! {
            _ = cancel.cancelled() => break,
            _ = tick.tick() => {}
        }
        if drain.is_finished() {
            break;
        }
        out.clear();
        let (sec, usec) = now();
        if announced.is_empty() {
            vrpn::encode_description(
                vrpn::TYPE_DESCRIPTION,
                pos_quat,
                vrpn::POS_QUAT,
                sec,
                usec,
                &mut out,
            );
        }
        let list = bodies.borrow().clone();
        for b in &list {
            let id = match announced.iter().position(|n| *n == b.name) {
                Some(i) => i as i32,
                None => {
                    announced.push(b.name.clone());
                    let id = (announced.len() - 1) as i32;
                    vrpn::encode_description(
                        vrpn::SENDER_DESCRIPTION,
                        id,
                        &b.name,
                        sec,
                        usec,
                        &mut out,
                    );
                    id
                }
            };
            if !b.tracked {
                continue; // VRPN servers send nothing for a body they lost
            }
            let p = map.position_to_mocap(b.pos);
            let r = PosQuat {
                sensor: 0,
                pos: [p.x, p.y, p.z],
                quat: map.orientation_to_mocap(b.att),
            };
            seq = seq.wrapping_add(1);
            vrpn::encode_message(
                Header {
                    sec,
                    usec,
                    sender: id,
                    kind: pos_quat,
                },
                seq,
                &vrpn::encode_pos_quat(&r),
                &mut out,
            );
        }
        if wr.write_all(&out).await.is_err() {
            break;
        }
    }
    drain.abort();
}
