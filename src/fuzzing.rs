//! The fuzzing campaign's entry points: one function per target, each taking any bytes and
//! running them through the code that meets the outside world, as the daemon does. They return
//! nothing: a target passes an input when it neither panics nor hangs nor allocates beyond the
//! campaign's bound. `fuzz/` (cargo fuzz, libFuzzer) calls them with generated inputs, and
//! `tests/fuzz_corpus.rs` replays the campaign's corpus through them on stable on every run.
//! See docs/development.md, "Fuzzing".

use crate::geometry::AxisMap;
use crate::mocap::{json, natnet, qtm, vrpn};

/// A target: any bytes in, nothing out.
pub type Target = fn(&[u8]);

/// The targets by name (the `fuzz/fuzz_targets/*.rs` names and the corpus directories).
pub const TARGETS: &[(&str, Target)] = &[
    ("natnet", natnet),
    ("qtm", qtm),
    ("vrpn", vrpn),
    ("json", json),
    ("mavlink_session", mavlink_session),
    ("config", config),
    ("http_body", http_body),
    ("recording", recording),
];

/// A NatNet datagram: its header, then the payload as every message kind and version the
/// client reads (frame of data, model definitions, server info).
pub fn natnet(data: &[u8]) {
    let mut f = natnet::Frame::default();
    for payload in [natnet::split_header(data).ok().map(|(_, p)| p), Some(data)]
        .into_iter()
        .flatten()
    {
        for v in [
            natnet::Version::V3_0,
            natnet::Version::V3_1,
            natnet::Version::V4_0,
            natnet::Version::V4_1,
            natnet::Version::new(4, 2),
        ] {
            let _ = natnet::decode_frame(payload, v, &mut f);
            let _ = natnet::decode_modeldef(payload, v);
        }
        let _ = natnet::decode_server_info(payload);
        let _ = natnet::connect_requested_version(payload);
    }
}

/// A QTM TCP byte stream (packets split as the client does), each packet as 6D data, and the
/// text parts (the 6D parameters' XML, a `StreamFrames` command).
pub fn qtm(data: &[u8]) {
    let mut f = qtm::Frame6d::default();
    let mut rest = data;
    while let Ok(Some((_, payload, used))) = qtm::split_packet(rest) {
        let _ = qtm::decode_6d(payload, &mut f);
        let text = qtm::text(payload);
        let _ = qtm::parse_6d_names(text);
        let _ = qtm::parse_stream_command(text);
        rest = rest.get(used.max(1)..).unwrap_or(&[]);
    }
    let _ = qtm::decode_6d(data, &mut f);
    let text = String::from_utf8_lossy(data);
    let _ = qtm::parse_6d_names(&text);
    let _ = qtm::parse_stream_command(&text);
}

/// A VRPN TCP byte stream: the cookie, then messages as the client splits them; each payload as
/// a description and as a tracker report.
pub fn vrpn(data: &[u8]) {
    let _ = vrpn::check_cookie(data);
    let mut names = vrpn::Names::default();
    let mut rest = data.get(vrpn::COOKIE_LEN.min(data.len())..).unwrap_or(&[]);
    while let Ok(Some((h, payload, used))) = vrpn::split_message(rest) {
        names.learn(&h, payload);
        let _ = vrpn::description_name(payload);
        let _ = vrpn::decode_pos_quat(payload);
        let _ = names.sender(h.sender);
        rest = rest.get(used.max(1)..).unwrap_or(&[]);
    }
    let _ = vrpn::decode_pos_quat(data);
}

/// A fieldpilot-json datagram.
pub fn json(data: &[u8]) {
    let _ = json::decode(data, &AxisMap::default());
}

/// Datagrams (each a 2-byte little-endian length, then that many bytes) from the vehicle's
/// address, through the UDP link's pinning and MAVLink parser into a link session, whose timer
/// runs after every eighth.
pub fn mavlink_session(data: &[u8]) {
    crate::link::session::fuzz_datagrams(&split_datagrams(data));
}

/// Splits `data` into length-prefixed datagrams (the last one takes what is left).
pub fn split_datagrams(mut data: &[u8]) -> Vec<&[u8]> {
    let mut out = Vec::new();
    while data.len() >= 2 && out.len() < 256 {
        let n = usize::from(u16::from_le_bytes([data[0], data[1]]));
        let rest = &data[2..];
        let (dg, next) = rest.split_at(n.min(rest.len()));
        out.push(dg);
        data = next;
    }
    out
}

/// A daemon configuration file (`config check`, `run --config`): parsed and validated, its
/// warnings made.
pub fn config(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(cfg) = crate::config::daemon::DaemonConfig::from_toml_str(text) {
        let _ = cfg.warnings();
        let _ = cfg.step_threads();
    }
}

/// A request body through every JSON body the API takes, and the checks after each.
pub fn http_body(data: &[u8]) {
    crate::api::fuzz_body(data);
}

/// A session recording (`record info`, `export`, `replay`): read, its steps as flight-log rows,
/// and replayed.
pub fn recording(data: &[u8]) {
    let Ok(rec) = crate::record::read::read_bytes(data) else {
        return;
    };
    for m in rec.messages.iter().filter(|m| m.topic.ends_with("/step")) {
        if let Ok(step) = serde_json::from_slice::<serde_json::Value>(&m.data) {
            let _ = crate::record::csv::row_of(&step);
        }
    }
    let _ = crate::replay::replay(&rec, &[]);
}
