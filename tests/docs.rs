//! Every shell example in README.md and docs/*.md runs as written.
//!
//! Each fenced block says its language; an `sh` block is a shell example, and this test runs it,
//! a line at a time, inside a private network namespace of its own (`unshare -rn`, its own
//! loopback with multicast: the documented ports — 8080, 1510, … — are free there, and the
//! documented multicast group never leaves it). What it changes, and nothing else:
//! `cargo run --release [-- ARGS]` is the binary this test run built (`cargo` cannot run inside
//! `cargo test`, which holds the build directory), and `cargo test` itself is not run again.
//! A command that serves until stopped (the daemon, the mock rig) must come up, print its
//! first line and stay up for a second, then stop cleanly on SIGTERM (exit 0; a script's
//! background job ignores Ctrl-C). A block that talks
//! to `localhost:8080` runs with the demo daemon (`cargo run --release`) serving there, and no
//! command's answer (its last JSON) may be an API error. A block that cannot run here (root, systemd, a real lab)
//! says so to the reader: the line before it starts with `*Not run by the tests`; this test
//! lists those loudly.
//!
//! Needs `unshare` (util-linux) and `ip` (iproute2) and unprivileged user namespaces (or root);
//! `FIELDPILOT_NETNS_TESTS=1` (CI) makes it mandatory, elsewhere it says loudly that it skipped.

mod common;

use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// A fenced block of a Markdown file.
#[derive(Debug)]
struct Block {
    file: String,
    /// The line of its opening fence (1-based).
    line: usize,
    lang: String,
    lines: Vec<String>,
    /// The line before the block when it says the block is not run.
    not_run: Option<String>,
}

const NOT_RUN: &str = "*Not run by the tests";

fn markdown_files() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = vec![root.join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(root.join("docs"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "md"))
        .collect();
    docs.sort();
    files.extend(docs);
    files
}

fn blocks() -> Vec<Block> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut out = Vec::new();
    for path in markdown_files() {
        let text = std::fs::read_to_string(&path).unwrap();
        let file = path.strip_prefix(root).unwrap().display().to_string();
        let mut open: Option<Block> = None;
        let mut before = String::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.trim_start();
            match (&mut open, line.strip_prefix("```")) {
                (Some(_), Some("")) => out.extend(open.take()),
                (Some(b), _) => b.lines.push(raw.to_string()),
                (None, Some(lang)) => {
                    open = Some(Block {
                        file: file.clone(),
                        line: i + 1,
                        lang: lang.trim().to_string(),
                        lines: Vec::new(),
                        not_run: before.starts_with(NOT_RUN).then(|| before.clone()),
                    })
                }
                (None, None) => {
                    if !line.is_empty() {
                        before = line.to_string();
                    }
                }
            }
        }
        assert!(open.is_none(), "{file}: a fence is not closed");
    }
    out
}

/// Every block says what it is, so that no shell example hides as an unmarked block.
#[test]
fn every_fenced_block_names_its_language() {
    let all = blocks();
    assert!(
        all.iter().filter(|b| b.lang == "sh").count() >= 5,
        "{all:?}"
    );
    for b in &all {
        assert!(
            ["sh", "text", "json", "toml"].contains(&b.lang.as_str()),
            "{}:{}: a fenced block needs a language (sh for a shell example, text otherwise), not {:?}",
            b.file,
            b.line,
            b.lang
        );
    }
}

/// Whether this machine can make a private network namespace (as the multicast tests do).
fn can_unshare() -> bool {
    Command::new("unshare")
        .args(["-rn", "ip", "link", "set", "lo", "up"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// What a documented line becomes: the binary for `cargo run --release`; `None` for
/// `cargo test` (this very run).
fn command_of(line: &str) -> Option<String> {
    let t = line.trim();
    if t.starts_with("cargo test") {
        return None;
    }
    let cmd = if let Some(rest) = t.strip_prefix("cargo run --release --") {
        format!("\"$FP\"{rest}")
    } else if let Some(rest) = t.strip_prefix("cargo run --release") {
        format!("\"$FP\"{rest}")
    } else if let Some(rest) = t.strip_prefix("fieldpilot ") {
        format!("\"$FP\" {rest}")
    } else {
        t.to_string()
    };
    Some(cmd)
}

/// The first word after the binary: a subcommand, or none (the daemon).
fn serves(cmd: &str) -> Option<&'static str> {
    let rest = cmd.strip_prefix("\"$FP\"")?;
    let sub = rest
        .split_whitespace()
        .take_while(|w| !w.starts_with('#'))
        .next();
    match sub {
        None | Some("run") => Some("API on"),
        Some("mock") => Some("mock rig:"),
        _ => None,
    }
}

/// The shell helpers every block's script starts with.
const PRELUDE: &str = r#"
ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo || exit 90
# serve MARKER CMD…: CMD comes up (prints MARKER), stays up a second, stops on SIGTERM with 0
# (a background job of a script ignores Ctrl-C's SIGINT).
serve() {
  marker=$1; shift
  out=$(mktemp)
  "$@" >"$out" 2>&1 &
  pid=$!
  n=0
  until grep -q "$marker" "$out"; do
    n=$((n + 1))
    if [ $n -gt 600 ] || ! kill -0 $pid 2>/dev/null; then cat "$out"; echo "@@FAIL: did not come up"; return 1; fi
    sleep 0.1
  done
  sleep 1
  kill -0 $pid 2>/dev/null || { cat "$out"; echo "@@FAIL: stopped by itself"; return 1; }
  kill -TERM $pid
  wait $pid
  rc=$?
  cat "$out"
  [ $rc -eq 0 ] || { echo "@@FAIL: exit $rc after SIGTERM"; return 1; }
}
"#;

/// The script for one block (each line marked, run, its exit status printed), the lines it runs
/// and those it leaves out.
fn script(b: &Block) -> (String, Vec<String>, Vec<String>) {
    let mut s = String::from(PRELUDE);
    let (mut ran, mut left) = (Vec::new(), Vec::new());
    let needs_daemon = b.lines.iter().any(|l| l.contains("localhost:8080"));
    if needs_daemon {
        s.push_str("\"$FP\" >daemon.out 2>&1 &\ndpid=$!\nn=0\nuntil grep -q 'API on' daemon.out; do n=$((n + 1)); [ $n -gt 600 ] && { cat daemon.out; exit 91; }; sleep 0.1; done\n");
    }
    for (k, line) in b.lines.iter().enumerate() {
        if line.trim().is_empty() || line.trim_start().starts_with('#') {
            continue;
        }
        let Some(cmd) = command_of(line) else {
            left.push(format!("{}:{}: `{}`", b.file, b.line + 1 + k, line.trim()));
            continue;
        };
        s.push_str(&format!("echo '@@LINE {k}'\n"));
        match serves(&cmd) {
            Some(marker) => s.push_str(&format!("serve '{marker}' {cmd}\n")),
            None => s.push_str(&format!("{cmd}\n")),
        }
        s.push_str("echo \"\n@@RC $?\"\n");
        ran.push(line.trim().to_string());
    }
    if needs_daemon {
        s.push_str("kill -TERM $dpid; wait $dpid; echo \"@@DAEMON $?\"\n");
    }
    (s, ran, left)
}

/// Runs a block's script in a private network namespace, bounded; each line's output and status.
fn run(b: &Block, text: &str, dir: &Path) -> Vec<(usize, String, i32)> {
    let out = Command::new("timeout")
        .args(["120", "unshare", "-rn", "sh", "-c", text])
        .env("FP", common::BIN)
        .current_dir(dir)
        .output()
        .expect("run sh in a namespace");
    let all = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success() || out.status.code() == Some(1),
        "{}:{}: the block's script failed ({}): {all}\n{}",
        b.file,
        b.line,
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    if all.contains("@@DAEMON") {
        assert!(
            all.contains("@@DAEMON 0"),
            "{}:{}: the demo daemon did not stop cleanly: {all}",
            b.file,
            b.line
        );
    }
    let mut lines = Vec::new();
    for part in all.split("@@LINE ").skip(1) {
        let (k, rest) = part.split_once('\n').unwrap_or((part, ""));
        let (body, rc) = rest.rsplit_once("@@RC ").unwrap_or((rest, "-1"));
        let rc: i32 = rc
            .split_whitespace()
            .next()
            .and_then(|r| r.parse().ok())
            .unwrap_or(-1);
        lines.push((k.trim().parse().unwrap_or(0), body.to_string(), rc));
    }
    lines
}

#[test]
fn every_shell_example_runs_as_written() {
    if !can_unshare() {
        let why = "cannot create a private network namespace here (`unshare -rn` and `ip` from \
                   util-linux and iproute2, and unprivileged user namespaces or root)";
        if std::env::var("FIELDPILOT_NETNS_TESTS").as_deref() == Ok("1") {
            panic!("FIELDPILOT_NETNS_TESTS=1 but {why}");
        }
        let _ = writeln!(
            std::io::stderr(),
            "\n*** SKIPPED tests/docs.rs every_shell_example_runs_as_written: {why}. Set \
             FIELDPILOT_NETNS_TESTS=1 to make it mandatory (CI does). ***\n"
        );
        return;
    }
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("docs-examples");
    std::fs::create_dir_all(&dir).unwrap();
    let (mut ran, mut not_run) = (0, Vec::new());
    for b in blocks().iter().filter(|b| b.lang == "sh") {
        if let Some(why) = &b.not_run {
            not_run.push(format!("{}:{} ({})", b.file, b.line, why.trim_matches('*')));
            continue;
        }
        let (text, expected, left) = script(b);
        for l in left {
            let _ = writeln!(
                std::io::stderr(),
                "tests/docs.rs: {l} is this test run itself: not run again"
            );
        }
        let results = run(b, &text, &dir);
        assert_eq!(
            results.len(),
            expected.len(),
            "{}:{}: not every line ran: {results:?}",
            b.file,
            b.line
        );
        for ((k, out, rc), line) in results.iter().zip(&expected) {
            let at = format!("{}:{}", b.file, b.line + 1 + k);
            assert_eq!(*rc, 0, "{at}: `{line}` failed (exit {rc}):\n{out}");
            assert!(!out.contains("@@FAIL"), "{at}: `{line}`:\n{out}");
            // (A `--retry` prints the 503 it retried after: the command's answer is the last.)
            let last = serde_json::Deserializer::from_str(out.trim())
                .into_iter::<serde_json::Value>()
                .map_while(Result::ok)
                .last();
            assert!(
                last.is_none_or(|v| v.get("error").is_none()),
                "{at}: `{line}` got an API error:\n{out}"
            );
            ran += 1;
        }
    }
    let _ = writeln!(
        std::io::stderr(),
        "tests/docs.rs: {ran} documented commands ran as written; not run, as their docs say:"
    );
    for n in &not_run {
        let _ = writeln!(std::io::stderr(), "  *** NOT RUN: {n}");
    }
    assert!(ran >= 10, "{ran}");
}
