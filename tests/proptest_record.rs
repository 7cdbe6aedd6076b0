//! A recording damaged anywhere — bytes changed, cut short, bytes inserted — never panics the
//! reader (`fieldpilot replay`, `export`, `record info|recover`): it reads what comes before the
//! damage and names where it is.

use fieldpilot::record::read::read_bytes;
use fieldpilot::record::{Payload, RecordConfig, Recorder, Topic};
use proptest::prelude::*;
use std::time::{Duration, Instant};

/// A recording of 300 raw and 300 JSON messages, made by the recorder itself, once.
fn recording() -> &'static [u8] {
    static FILE: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    FILE.get_or_init(|| {
        let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("proptest-record-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let cfg = RecordConfig {
            dir: Some(dir.clone()),
            ..RecordConfig::default()
        };
        let base = Instant::now();
        let mut meta = std::collections::BTreeMap::new();
        meta.insert("format_version".into(), "1".into());
        let r = Recorder::start(&cfg, base, meta).unwrap();
        let raw = r.channel(Topic::raw("/mocap/natnet/raw", "natnet"));
        let js = r.channel(Topic::json(
            "/vehicles/drone1/step",
            "fieldpilot.Step",
            "{}",
        ));
        for i in 0..300u64 {
            let at = base + Duration::from_millis(i);
            raw.bytes(at, &i.to_le_bytes());
            js.log(
                at,
                Payload::Json(serde_json::json!({"i": i, "t_s": i as f64 * 1e-3})),
            );
        }
        r.close(Duration::from_secs(10));
        let path = r.status().path.unwrap();
        let b = std::fs::read(&path).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        b
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn a_damaged_recording_never_panics_the_reader(
        flips in prop::collection::vec((any::<usize>(), any::<u8>()), 0..6),
        insert in prop::option::of((any::<usize>(), prop::collection::vec(any::<u8>(), 1..64))),
        cut in any::<usize>(),
    ) {
        let whole = recording();
        let mut b = whole.to_vec();
        for (at, x) in flips {
            let i = at % b.len();
            b[i] = x;
        }
        if let Some((at, bytes)) = insert {
            let i = at % b.len();
            b.splice(i..i, bytes);
        }
        b.truncate(cut % (b.len() + 1));
        if let Ok(r) = read_bytes(&b) {
            // Complete and whole, or it says where it stopped.
            prop_assert!(r.complete || r.truncated.is_some());
            prop_assert!(r.truncated.as_deref().is_none_or(|t| t.contains("byte")), "{:?}", r.truncated);
        }
    }
}

#[test]
fn the_undamaged_recording_reads_whole() {
    let r = read_bytes(recording()).unwrap();
    assert!(r.complete, "{:?}", r.truncated);
    assert_eq!(r.messages.len(), 600);
}
