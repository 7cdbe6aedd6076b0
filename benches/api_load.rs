//! The API under connection bursts, measured from outside: the real daemon (`fieldpilot run`, the
//! demo mock lab) and, in this process, three bursts of 1000 concurrent connections (all opened
//! first, then each sends `GET /api/v1/vehicles`). Reports per burst how many were served (200) and turned away (503 at
//! `[api] max_connections`), the wall time, and the daemon's RSS (VmRSS) before, after each
//! burst and 3 s after the last — the figure that must come back under 40 MB.
//!
//! `cargo bench --bench api_load` runs the default limit (64), 256 and an effectively unlimited
//! one (100000), each also with `MALLOC_ARENA_MAX=2`, for the comparison; one configuration only:
//! `cargo bench --bench api_load -- 64` (the limit) or `-- 64 arena2`.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

struct Killed(std::process::Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn rss_mb(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
        .unwrap_or(0.0)
        / 1024.0
}

/// One burst: open `n` connections first (all at once, so the daemon holds them together), then
/// send each a request and read its answer. Returns each connection's status (0 = failed).
async fn burst(addr: std::net::SocketAddr, n: usize) -> Vec<u16> {
    let connects: Vec<_> = (0..n)
        .map(|_| tokio::spawn(tokio::net::TcpStream::connect(addr)))
        .collect();
    let mut streams = Vec::with_capacity(n);
    for c in connects {
        streams.push(c.await.ok().and_then(Result::ok));
    }
    let req = format!("GET /api/v1/vehicles HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n");
    let tasks: Vec<_> = streams
        .into_iter()
        .map(|s| {
            let req = req.clone();
            tokio::spawn(async move {
                let Some(mut s) = s else { return 0 };
                // A connection over the limit may already be answered and closed: read anyway.
                let _ = s.write_all(req.as_bytes()).await;
                let mut buf = Vec::new();
                let _ =
                    tokio::time::timeout(Duration::from_secs(30), s.read_to_end(&mut buf)).await;
                String::from_utf8_lossy(&buf)
                    .split_whitespace()
                    .nth(1)
                    .and_then(|c| c.parse().ok())
                    .unwrap_or(0)
            })
        })
        .collect();
    let mut out = Vec::with_capacity(n);
    for t in tasks {
        out.push(t.await.unwrap_or(0));
    }
    out
}

fn measure(limit: usize, arena2: bool) {
    let dir = std::env::temp_dir().join(format!("fieldpilot-api-load-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let cfg = dir.join("load.toml");
    let base = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/config/default.toml"))
        .expect("config/default.toml");
    std::fs::write(
        &cfg,
        base.replace("[api]", &format!("[api]\nmax_connections = {limit}")),
    )
    .expect("write the config");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_fieldpilot"));
    cmd.args(["run", "--listen", "127.0.0.1:0", "--config"])
        .arg(&cfg)
        .env_remove("FIELDPILOT_API_TOKEN")
        .env("FIELDPILOT_LOG", "error")
        .stdout(Stdio::piped());
    if arena2 {
        cmd.env("MALLOC_ARENA_MAX", "2");
    }
    let mut child = cmd.spawn().expect("start the daemon");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout"))
        .read_line(&mut line)
        .expect("the daemon's first line");
    let child = Killed(child);
    let pid = child.0.id();
    let addr: std::net::SocketAddr = line
        .split_whitespace()
        .nth(3)
        .and_then(|a| {
            a.trim_start_matches("http://")
                .trim_end_matches("/api/v1")
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("no address in {line:?}"));
    std::thread::sleep(Duration::from_secs(2));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    let mut report = format!(
        "max_connections {limit:>6}{}: RSS start {:5.1} MB",
        if arena2 { ", MALLOC_ARENA_MAX=2" } else { "" },
        rss_mb(pid)
    );
    for round in 1..=3 {
        let t0 = Instant::now();
        let codes = rt.block_on(burst(addr, 1000));
        let ok = codes.iter().filter(|&&c| c == 200).count();
        let busy = codes.iter().filter(|&&c| c == 503).count();
        report += &format!(
            " | burst {round}: {ok} ok, {busy} 503, {} failed, {:.2} s, RSS {:5.1} MB",
            1000 - ok - busy,
            t0.elapsed().as_secs_f64(),
            rss_mb(pid)
        );
    }
    std::thread::sleep(Duration::from_secs(3));
    report += &format!(" | 3 s later RSS {:5.1} MB", rss_mb(pid));
    println!("{report}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    if let Some(limit) = args.first().and_then(|a| a.parse().ok()) {
        measure(limit, args.iter().any(|a| a == "arena2"));
        return;
    }
    for (limit, arena2) in [
        (64, false),
        (64, true),
        (256, false),
        (256, true),
        (100_000, false),
        (100_000, true),
    ] {
        measure(limit, arena2);
    }
}
