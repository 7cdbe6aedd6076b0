//! Mocap datagrams (and VRPN's TCP reads, [`read_stream`]) with the kernel's receive time
//! (`SO_TIMESTAMPNS`). A frame's arrival is the moment it reached the daemon's socket, not the
//! moment the loop's thread got round to reading it: the wake-up of a sleeping thread, a
//! preemption by another program, a step of 500 vehicles still running — each is time the frame
//! spent waiting, and the daemon's `fieldpilot_mocap_to_setpoint_seconds`, the mocap-loss
//! clocks and a pose's capture time (for a source without timestamps of its own) now count it.
//!
//! The kernel stamps on `CLOCK_REALTIME`; the daemon's clocks are monotonic. A datagram's age is
//! the realtime clock now less its stamp, taken from the monotonic clock now: exact but for the
//! two clock reads (tens of nanoseconds). An age that is negative or over a second (the wall
//! clock stepped between the stamp and the read) is not believed: the read's own time is used,
//! as where the socket gives no stamp at all.

use std::io;
use std::net::SocketAddr;
use std::os::fd::{AsFd, AsRawFd};
use std::time::Duration;

/// The longest age believed: beyond it the wall clock was stepped (or the stamp is not one).
const MAX_AGE: Duration = Duration::from_secs(1);

/// Asks the kernel to stamp every datagram `sock` receives (`SO_TIMESTAMPNS`).
pub fn enable(sock: &impl AsFd) -> io::Result<()> {
    let on: libc::c_int = 1;
    // SAFETY: a valid descriptor, and `on` outlives the call with its size given.
    let r = unsafe {
        libc::setsockopt(
            sock.as_fd().as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_TIMESTAMPNS,
            std::ptr::from_ref(&on).cast(),
            std::mem::size_of::<libc::c_int>() as libc::socklen_t,
        )
    };
    if r == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// One datagram: its length in the buffer, its sender, and when it reached the socket.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Received {
    pub len: usize,
    pub from: SocketAddr,
    /// The kernel's stamp on the monotonic clock; the read's own time where there is none.
    pub at: std::time::Instant,
    /// How long the datagram waited in the socket before the read (`None`: no stamp, or one
    /// not believed).
    pub waited: Option<Duration>,
}

impl Received {
    /// When the datagram reached the socket, s after `base` (the clock of
    /// [`super::ingest::seconds_since`]).
    pub fn at_s(&self, base: impl Into<std::time::Instant>) -> f64 {
        self.at.saturating_duration_since(base.into()).as_secs_f64()
    }
}

/// Receives one datagram as `recv_from` does, with its stamp where the socket has them on.
pub async fn recv_from(sock: &tokio::net::UdpSocket, buf: &mut [u8]) -> io::Result<Received> {
    sock.async_io(tokio::io::Interest::READABLE, || recv_stamped(sock, buf))
        .await
}

/// Reads what a stream socket (VRPN's TCP) has, as `read` does, with the kernel's stamp of the
/// last segment the read took (`from`: the connection's peer, as the caller knows it). A read
/// that takes several segments is timed by the last: no earlier than it arrived, and never later
/// than the read.
pub async fn read_stream(
    sock: &tokio::net::TcpStream,
    buf: &mut [u8],
    from: SocketAddr,
) -> io::Result<Received> {
    sock.async_io(tokio::io::Interest::READABLE, || {
        // SAFETY: a stream socket has no sender's address to write (none is asked for).
        let (len, stamp) = unsafe { recvmsg_into(sock.as_raw_fd(), buf, None)? };
        Ok(received(len, from, stamp))
    })
    .await
}

/// A non-blocking `recvmsg` with room for the stamp's control message.
fn recv_stamped(sock: &tokio::net::UdpSocket, buf: &mut [u8]) -> io::Result<Received> {
    let fd = sock.as_raw_fd();
    // SAFETY: `try_init` gives storage for an address of `storage_len` bytes, which is all that
    // `recvmsg_into` lets the kernel write, and the length it leaves there is the kernel's.
    let ((len, stamp), from) = unsafe {
        socket2::SockAddr::try_init(|storage, storage_len| {
            recvmsg_into(fd, buf, Some((storage.cast(), storage_len)))
        })?
    };
    let from = from
        .as_socket()
        .ok_or_else(|| io::Error::other("a datagram from an address that is not IP"))?;
    Ok(received(len, from, stamp))
}

/// One non-blocking `recvmsg` of `fd` into `buf`, the sender's address into `name` (storage and
/// its length, updated) when given: the bytes read and the kernel's stamp, if any.
///
/// # Safety
/// `name`'s storage holds as many bytes as its length says.
unsafe fn recvmsg_into(
    fd: std::os::fd::RawFd,
    buf: &mut [u8],
    name: Option<(*mut libc::c_void, *mut libc::socklen_t)>,
) -> io::Result<(usize, Option<libc::timespec>)> {
    // Room for one `SCM_TIMESTAMPNS` (a cmsghdr and a timespec, 32 bytes on 64-bit Linux) and
    // then some, 8-aligned as a cmsghdr must be.
    let mut control = [0u64; 16];
    let mut iov = libc::iovec {
        iov_base: buf.as_mut_ptr().cast(),
        iov_len: buf.len(),
    };
    // SAFETY: `recvmsg` writes at most `msg_namelen` bytes of address into `name` (the caller's
    // promise), at most `iov_len` into `buf` and at most `msg_controllen` into `control`, all of
    // which outlive the call; the message header is zeroed first.
    let mut msg: libc::msghdr = std::mem::zeroed();
    if let Some((storage, len)) = name {
        msg.msg_name = storage;
        msg.msg_namelen = *len;
    }
    msg.msg_iov = &mut iov;
    msg.msg_iovlen = 1;
    msg.msg_control = control.as_mut_ptr().cast();
    msg.msg_controllen = std::mem::size_of_val(&control) as _;
    let n = libc::recvmsg(fd, &mut msg, libc::MSG_DONTWAIT);
    if n < 0 {
        return Err(io::Error::last_os_error());
    }
    if let Some((_, len)) = name {
        *len = msg.msg_namelen;
    }
    Ok(((n as usize).min(buf.len()), stamp_of(&msg)))
}

/// What was read, timed by its stamp where believable, else now.
fn received(len: usize, from: SocketAddr, stamp: Option<libc::timespec>) -> Received {
    let read = std::time::Instant::now();
    let waited = stamp.and_then(|s| age(s, realtime_now()));
    Received {
        len,
        from,
        at: waited.and_then(|w| read.checked_sub(w)).unwrap_or(read),
        waited,
    }
}

/// The `SCM_TIMESTAMPNS` of a message `recvmsg` filled in, if it carries one.
///
/// # Safety
/// `msg` is as `recvmsg` returned it, its control buffer still alive.
unsafe fn stamp_of(msg: &libc::msghdr) -> Option<libc::timespec> {
    let mut c = libc::CMSG_FIRSTHDR(msg);
    while !c.is_null() {
        if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SCM_TIMESTAMPNS {
            return Some(std::ptr::read_unaligned(
                libc::CMSG_DATA(c).cast::<libc::timespec>(),
            ));
        }
        c = libc::CMSG_NXTHDR(msg, c);
    }
    None
}

fn realtime_now() -> libc::timespec {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `t` is a valid timespec to write; CLOCK_REALTIME always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_REALTIME, &mut t) };
    t
}

/// How long before `now` the kernel stamped the datagram, if believable (see the module's note).
fn age(stamp: libc::timespec, now: libc::timespec) -> Option<Duration> {
    let ns = |t: libc::timespec| i128::from(t.tv_sec) * 1_000_000_000 + i128::from(t.tv_nsec);
    let d = ns(now) - ns(stamp);
    let d = u64::try_from(d).ok()?;
    let d = Duration::from_nanos(d);
    (d <= MAX_AGE).then_some(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block_on(test: impl std::future::Future<Output = ()>) {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap()
            .block_on(test);
    }

    fn ts(sec: i64, nsec: i64) -> libc::timespec {
        libc::timespec {
            tv_sec: sec,
            tv_nsec: nsec,
        }
    }

    /// Whether `got`, sent at `sent_s` (s after `base`) and read 30 ms later, was timed at its
    /// send; else the wait it was given (none before Linux stamps on arrival: see the tests).
    fn timed_at_send(got: &Received, sent_s: f64, base: std::time::Instant) -> Result<(), f64> {
        let waited = got.waited.map_or(0.0, |w| w.as_secs_f64());
        if waited < 0.029 {
            return Err(waited);
        }
        let at = got.at_s(base);
        assert!(
            (at - sent_s).abs() < 0.005,
            "arrived at {at} s, sent at {sent_s} s"
        );
        Ok(())
    }

    #[test]
    fn an_age_is_believed_from_zero_to_a_second() {
        let now = ts(1_000, 500);
        assert_eq!(age(ts(1_000, 500), now), Some(Duration::ZERO));
        assert_eq!(
            age(ts(999, 999_999_000), now),
            Some(Duration::from_nanos(1_500))
        );
        assert_eq!(age(ts(999, 500), now), Some(Duration::from_secs(1)));
        assert_eq!(age(ts(999, 499), now), None, "the wall clock stepped back");
        assert_eq!(age(ts(1_000, 501), now), None, "a stamp after the read");
    }

    #[test]
    fn a_datagram_that_waited_to_be_read_arrived_when_the_kernel_stamped_it() {
        block_on(async {
            let rx = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
            enable(&rx).unwrap();
            let tx = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
            let base = std::time::Instant::now();
            let mut buf = [0u8; 64];
            // Linux turns its receive stamping on a moment after the first socket asks (a
            // deferred switch; until then a datagram is stamped when read), so a few tries.
            let mut tries = Vec::new();
            for _ in 0..50 {
                tx.send_to(b"frame", rx.local_addr().unwrap()).unwrap();
                let sent_s = base.elapsed().as_secs_f64();
                // The reader is late, as a thread still busy with a step would be.
                std::thread::sleep(Duration::from_millis(30));
                let got = recv_from(&rx, &mut buf).await.unwrap();
                assert_eq!(&buf[..got.len], b"frame");
                assert_eq!(got.from, tx.local_addr().unwrap());
                assert!(got.waited.is_some(), "a stamp");
                match timed_at_send(&got, sent_s, base) {
                    Ok(()) => break,
                    Err(waited) => tries.push(waited),
                }
            }
            assert!(tries.len() < 50, "never stamped on arrival: {tries:?}");
            // Without stamps the read's own time.
            let plain = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
            tx.send_to(b"x", plain.local_addr().unwrap()).unwrap();
            let got = recv_from(&plain, &mut buf).await.unwrap();
            assert_eq!((got.len, got.waited), (1, None));
        });
    }

    #[test]
    fn a_stream_read_is_timed_by_its_segment_and_an_end_reads_zero() {
        block_on(async {
            let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            let server = listener.local_addr().unwrap();
            let rx = tokio::net::TcpStream::connect(server).await.unwrap();
            enable(&rx).unwrap();
            let (mut tx, _) = listener.accept().unwrap();
            let base = std::time::Instant::now();
            let mut buf = [0u8; 64];
            let mut tries = Vec::new();
            for _ in 0..50 {
                std::io::Write::write_all(&mut tx, b"report").unwrap();
                let sent_s = base.elapsed().as_secs_f64();
                std::thread::sleep(Duration::from_millis(30));
                let got = read_stream(&rx, &mut buf, server).await.unwrap();
                assert_eq!((&buf[..got.len], got.from), (&b"report"[..], server));
                match timed_at_send(&got, sent_s, base) {
                    Ok(()) => break,
                    Err(waited) => tries.push(waited),
                }
            }
            assert!(tries.len() < 50, "never stamped on arrival: {tries:?}");
            // The other side closed: a read of nothing, as `read` gives.
            drop(tx);
            let got = read_stream(&rx, &mut buf, server).await.unwrap();
            assert_eq!(got.len, 0);
        });
    }

    #[test]
    fn a_datagram_longer_than_the_buffer_is_cut_to_it() {
        block_on(async {
            let rx = tokio::net::UdpSocket::bind("[::1]:0").await.unwrap();
            enable(&rx).unwrap();
            let tx = std::net::UdpSocket::bind("[::1]:0").unwrap();
            tx.send_to(&[7u8; 100], rx.local_addr().unwrap()).unwrap();
            let mut buf = [0u8; 10];
            let got = recv_from(&rx, &mut buf).await.unwrap();
            assert_eq!(got.len, 10);
            assert_eq!(got.from, tx.local_addr().unwrap());
            assert!(got.waited.is_some());
        });
    }
}
