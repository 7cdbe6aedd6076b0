//! The `fieldpilot-json` source: one UDP datagram = one JSON object, so a lab can bridge Vicon,
//! Qualisys or ROS with a ten-line script. **Pure** decoder; the schema is in docs/mocap.md:
//!
//! ```json
//! {"t": 12.345, "frame": 1021, "axes": "z",
//!  "bodies": [{"name": "cf1", "id": 1, "pos": [0.1, 0.2, 1.0], "quat": [0, 0, 0, 1], "tracked": true}]}
//! ```
//!
//! `t` (s, the source's clock) and `bodies[].name`/`pos` (m) are required; `frame` (integer),
//! `axes` (`"y"`, `"z"` or `"ned"`: the frame the numbers are in; default: the source's configured
//! `up_axis`), `id`, `quat` (x, y, z, w; default identity) and `tracked` (default true) are
//! optional. Unknown keys are rejected so that a typo is not silently ignored.

use super::{BodySample, MocapFrame};
use crate::geometry::{AxisMap, UpAxis, Vec3};
use serde::Deserialize;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Datagram {
    t: f64,
    #[serde(default)]
    frame: Option<i64>,
    #[serde(default)]
    axes: Option<UpAxis>,
    bodies: Vec<Body>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Body {
    name: String,
    #[serde(default)]
    id: Option<i32>,
    pos: [f64; 3],
    #[serde(default = "identity")]
    quat: [f64; 4],
    #[serde(default = "yes")]
    tracked: bool,
}

fn identity() -> [f64; 4] {
    [0.0, 0.0, 0.0, 1.0]
}

fn yes() -> bool {
    true
}

/// Why a datagram was rejected.
#[derive(Debug, thiserror::Error)]
pub enum JsonError {
    #[error("not a fieldpilot-json object: {0}")]
    Parse(#[from] serde_json::Error),
    #[error("more than {max} bodies in one datagram")]
    TooManyBodies { max: usize },
}

/// Bodies per datagram above this are treated as an attack or a bug.
pub const MAX_BODIES: usize = 1000;

/// Decodes one datagram, mapping its axes to NED with `default_map` unless it names its own
/// `axes` (the yaw offset of `default_map` applies either way).
pub fn decode(datagram: &[u8], default_map: &AxisMap) -> Result<MocapFrame, JsonError> {
    let d: Datagram = serde_json::from_slice(datagram)?;
    if d.bodies.len() > MAX_BODIES {
        return Err(JsonError::TooManyBodies { max: MAX_BODIES });
    }
    let map = AxisMap {
        up: d.axes.unwrap_or(default_map.up),
        yaw_offset: default_map.yaw_offset,
    };
    Ok(MocapFrame {
        frame_number: d.frame,
        timestamp_s: d.t,
        latency_s: None,
        sent_s: None,
        bodies: d
            .bodies
            .into_iter()
            .map(|b| BodySample {
                id: b.id,
                name: Some(b.name),
                pos: map.position(Vec3::from(b.pos)),
                att: map.orientation(b.quat),
                tracked: b.tracked,
            })
            .collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_and_maps_axes() {
        let map = AxisMap::default(); // y-up
        let f = decode(
            br#"{"t": 1.5, "frame": 7, "bodies": [{"name": "cf1", "pos": [1, 2, 3]},
                 {"name": "wand", "id": 4, "pos": [0, 0, 0], "quat": [0, 0, 0, 1], "tracked": false}]}"#,
            &map,
        )
        .unwrap();
        assert_eq!(f.timestamp_s, 1.5);
        assert_eq!(f.frame_number, Some(7));
        assert_eq!(f.bodies[0].pos, Vec3::new(1.0, 3.0, -2.0));
        assert!(f.bodies[0].tracked && !f.bodies[1].tracked);
        assert_eq!(f.bodies[1].id, Some(4));
        // A source that says its numbers are z-up.
        let f = decode(
            br#"{"t": 0, "axes": "z", "bodies": [{"name": "a", "pos": [1, 2, 3]}]}"#,
            &map,
        )
        .unwrap();
        assert_eq!(f.bodies[0].pos, Vec3::new(1.0, -2.0, -3.0));
    }

    #[test]
    fn rejects_bad_datagrams() {
        let map = AxisMap::default();
        for bad in [
            &b"not json"[..],
            br#"{"bodies": []}"#,
            br#"{"t": 1, "bodies": [{"name": "a"}]}"#,
            br#"{"t": 1, "bodies": [{"name": "a", "pos": [1, 2]}]}"#,
            br#"{"t": 1, "bodies": [{"name": "a", "postion": [1, 2, 3]}]}"#,
            br#"{"t": 1, "axes": "x", "bodies": []}"#,
            br#"{"t": "soon", "bodies": []}"#,
            b"",
        ] {
            assert!(
                decode(bad, &map).is_err(),
                "{}",
                String::from_utf8_lossy(bad)
            );
        }
    }
}
