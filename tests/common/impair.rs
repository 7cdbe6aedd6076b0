//! A user-space impairment relay for UDP (the kernel here has no netem): it sits between two
//! peers on 127.0.0.1 and does to their datagrams what a lab's Wi-Fi does: independent or
//! bursty loss, delay with jitter (which reorders), duplication, a bandwidth cap, and
//! blackouts switched on from the test.
//!
//! `near` is the side that sends first (the daemon's `udpout` link, a mocap client): its
//! datagrams go to `far`'s peer, given at the start; the replies go back to whoever sent to
//! `near` last. Each direction has its own [`Impairment`] and a seeded random stream, so a run
//! is repeatable up to the scheduling of threads.

use std::collections::{BinaryHeap, HashMap};
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

/// What one direction of the relay does.
#[derive(Clone, Copy, Debug, Default)]
pub struct Impairment {
    /// Datagrams lost, 0–1 (the mean, with bursts too).
    pub loss: f64,
    /// The mean length of a loss burst, datagrams (≤ 1: independent losses). A two-state
    /// (Gilbert) channel: every datagram of the bad state is lost.
    pub burst: f64,
    /// Delay, s, plus a uniform jitter of ± `jitter_s` (datagrams overtake each other).
    pub delay_s: f64,
    pub jitter_s: f64,
    /// Datagrams delivered twice (the copy with its own delay), 0–1.
    pub duplicate: f64,
    /// Bytes a second (0: no cap); what does not fit in a second's queue is dropped.
    pub bytes_per_s: f64,
}

impl Impairment {
    pub fn lossy(loss: f64, delay_ms: f64, jitter_ms: f64, duplicate: f64) -> Impairment {
        Impairment {
            loss,
            delay_s: delay_ms / 1000.0,
            jitter_s: jitter_ms / 1000.0,
            duplicate,
            ..Impairment::default()
        }
    }

    pub fn with_bursts(mut self, mean_len: f64) -> Impairment {
        self.burst = mean_len;
        self
    }
}

/// What a direction saw, by MAVLink message id where the datagrams are MAVLink.
#[derive(Clone, Debug, Default)]
pub struct Counts {
    pub received: u64,
    pub lost: u64,
    pub duplicated: u64,
    pub delivered: u64,
    pub blacked_out: u64,
    /// Dropped by the bandwidth cap (its queue a second long, as a radio's buffer).
    pub capped: u64,
    /// The longest a datagram waited in the cap's queue, s.
    pub max_queue_s: f64,
    /// Delivered MAVLink frames by message id.
    pub by_msg: HashMap<u32, u64>,
}

/// xorshift64*: the relay's own repeatable random numbers.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }
}

struct Direction {
    imp: Impairment,
    rng: Rng,
    /// The Gilbert channel is in its bad state.
    bad: bool,
    /// When the bandwidth cap lets the next datagram leave.
    free_at: Instant,
    counts: Counts,
}

impl Direction {
    fn new(imp: Impairment, seed: u64) -> Direction {
        Direction {
            imp,
            rng: Rng(seed | 1),
            bad: false,
            free_at: Instant::now(),
            counts: Counts::default(),
        }
    }

    /// Whether this datagram is lost.
    fn lose(&mut self) -> bool {
        let i = self.imp;
        if i.burst > 1.0 && i.loss > 0.0 {
            // Mean burst `burst`: leave the bad state with 1/burst; enter it so that the
            // stationary share of bad datagrams is `loss`.
            let leave = 1.0 / i.burst;
            let enter = (i.loss * leave / (1.0 - i.loss).max(1e-9)).min(1.0);
            self.bad = if self.bad {
                self.rng.next() >= leave
            } else {
                self.rng.next() < enter
            };
            self.bad
        } else {
            self.rng.next() < i.loss
        }
    }

    fn delay(&mut self) -> Duration {
        let i = self.imp;
        let d = i.delay_s + i.jitter_s * (2.0 * self.rng.next() - 1.0);
        Duration::from_secs_f64(d.max(0.0))
    }

    /// When this datagram (or its copy) arrives; `None`: dropped by the cap's queue.
    fn departure(&mut self, now: Instant, len: usize) -> Option<Instant> {
        let mut at = now;
        if self.imp.bytes_per_s > 0.0 {
            let start = self.free_at.max(now);
            let wait = start.duration_since(now);
            if wait > Duration::from_secs(1) {
                self.counts.capped += 1;
                return None;
            }
            self.counts.max_queue_s = self.counts.max_queue_s.max(wait.as_secs_f64());
            self.free_at = start + Duration::from_secs_f64(len as f64 / self.imp.bytes_per_s);
            at = self.free_at;
        }
        Some(at + self.delay())
    }
}

struct Due {
    at: Instant,
    n: u64,
    to_far: bool,
    bytes: Vec<u8>,
}

impl PartialEq for Due {
    fn eq(&self, o: &Self) -> bool {
        (self.at, self.n) == (o.at, o.n)
    }
}
impl Eq for Due {}
impl PartialOrd for Due {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Due {
    // The earliest first out of a max-heap.
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        (o.at, o.n).cmp(&(self.at, self.n))
    }
}

struct Shared {
    /// To the far peer (near → far), and back.
    out: Mutex<(Direction, Direction)>,
    queue: Mutex<(BinaryHeap<Due>, u64)>,
    wake: Condvar,
    blackout_until: Mutex<Option<Instant>>,
    near_peer: Mutex<Option<SocketAddr>>,
    stop: AtomicBool,
}

/// The relay; stopped when dropped.
pub struct Relay {
    /// Where the near side sends (the daemon's link `udpout:` address).
    pub near: SocketAddr,
    shared: Arc<Shared>,
}

impl Relay {
    /// Relays between whoever sends to [`Relay::near`] and `far` (e.g. a mock vehicle's
    /// `udpin` address): `to_far` impairs the near side's datagrams, `to_near` the replies.
    pub fn start(far: SocketAddr, to_far: Impairment, to_near: Impairment, seed: u64) -> Relay {
        let near_sock = UdpSocket::bind("127.0.0.1:0").expect("bind the relay's near side");
        let far_sock = UdpSocket::bind("127.0.0.1:0").expect("bind the relay's far side");
        let near = near_sock.local_addr().unwrap();
        let shared = Arc::new(Shared {
            out: Mutex::new((
                Direction::new(to_far, seed),
                Direction::new(to_near, seed.rotate_left(17) ^ 0x9e37_79b9),
            )),
            queue: Mutex::new((BinaryHeap::new(), 0)),
            wake: Condvar::new(),
            blackout_until: Mutex::new(None),
            near_peer: Mutex::new(None),
            stop: AtomicBool::new(false),
        });
        for (sock, to_far) in [
            (near_sock.try_clone().unwrap(), true),
            (far_sock.try_clone().unwrap(), false),
        ] {
            let sh = shared.clone();
            std::thread::spawn(move || receive(sh, sock, to_far));
        }
        let sh = shared.clone();
        std::thread::spawn(move || deliver(sh, near_sock, far_sock, far));
        Relay { near, shared }
    }

    /// Drops everything both ways for `d`, starting now.
    pub fn blackout(&self, d: Duration) {
        *self.shared.blackout_until.lock().unwrap() = Some(Instant::now() + d);
    }

    /// The impairments from now on.
    pub fn set(&self, to_far: Impairment, to_near: Impairment) {
        let mut o = self.shared.out.lock().unwrap();
        o.0.imp = to_far;
        o.1.imp = to_near;
    }

    /// What each direction saw so far: (near → far, far → near).
    pub fn counts(&self) -> (Counts, Counts) {
        let o = self.shared.out.lock().unwrap();
        (o.0.counts.clone(), o.1.counts.clone())
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.shared.wake.notify_all();
    }
}

fn receive(sh: Arc<Shared>, sock: UdpSocket, to_far: bool) {
    sock.set_read_timeout(Some(Duration::from_millis(100))).ok();
    let mut buf = [0u8; 65536];
    while !sh.stop.load(Ordering::Relaxed) {
        let Ok((n, from)) = sock.recv_from(&mut buf) else {
            continue;
        };
        if to_far {
            *sh.near_peer.lock().unwrap() = Some(from);
        }
        let now = Instant::now();
        let black = sh.blackout_until.lock().unwrap().is_some_and(|t| now < t);
        let mut times = Vec::with_capacity(2);
        {
            let mut o = sh.out.lock().unwrap();
            let d = if to_far { &mut o.0 } else { &mut o.1 };
            d.counts.received += 1;
            if black {
                d.counts.blacked_out += 1;
                continue;
            }
            if d.lose() {
                d.counts.lost += 1;
                continue;
            }
            times.extend(d.departure(now, n));
            if d.rng.next() < d.imp.duplicate {
                d.counts.duplicated += 1;
                times.extend(d.departure(now, n));
            }
        }
        let mut q = sh.queue.lock().unwrap();
        for at in times {
            q.1 += 1;
            let n_ = q.1;
            q.0.push(Due {
                at,
                n: n_,
                to_far,
                bytes: buf[..n].to_vec(),
            });
        }
        sh.wake.notify_all();
    }
}

fn deliver(sh: Arc<Shared>, near: UdpSocket, far: UdpSocket, far_peer: SocketAddr) {
    let mut q = sh.queue.lock().unwrap();
    while !sh.stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        match q.0.peek().map(|d| d.at) {
            Some(at) if at <= now => {
                let Some(d) = q.0.pop() else { continue };
                drop(q);
                let sent = if d.to_far {
                    far.send_to(&d.bytes, far_peer).is_ok()
                } else {
                    let peer = *sh.near_peer.lock().unwrap();
                    peer.is_some_and(|p| near.send_to(&d.bytes, p).is_ok())
                };
                if sent {
                    let mut o = sh.out.lock().unwrap();
                    let dir = if d.to_far { &mut o.0 } else { &mut o.1 };
                    dir.counts.delivered += 1;
                    for id in mavlink_ids(&d.bytes) {
                        *dir.counts.by_msg.entry(id).or_default() += 1;
                    }
                }
                q = sh.queue.lock().unwrap();
            }
            Some(at) => q = sh.wake.wait_timeout(q, at - now).unwrap().0,
            None => {
                q = sh
                    .wake
                    .wait_timeout(q, Duration::from_millis(100))
                    .unwrap()
                    .0
            }
        }
    }
}

/// The message ids of the MAVLink frames in a datagram (v1 and v2, walked by their lengths).
pub fn mavlink_ids(b: &[u8]) -> Vec<u32> {
    let mut ids = Vec::new();
    let mut i = 0;
    while i < b.len() {
        match b[i] {
            0xFD if i + 10 <= b.len() => {
                let len = usize::from(b[i + 1]);
                let signed = b[i + 2] & 1 == 1;
                ids.push(u32::from_le_bytes([b[i + 7], b[i + 8], b[i + 9], 0]));
                i += 10 + len + 2 + if signed { 13 } else { 0 };
            }
            0xFE if i + 6 <= b.len() => {
                let len = usize::from(b[i + 1]);
                ids.push(u32::from(b[i + 5]));
                i += 6 + len + 2;
            }
            _ => break,
        }
    }
    ids
}
