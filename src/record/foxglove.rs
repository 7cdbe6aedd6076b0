//! Foxglove's well-known JSON channels, so Foxglove or Lichtblick shows the lab as the page does:
//! `foxglove.FrameTransform` on `/tf` (the display frame `world`, z up, → `ned`, and `ned` →
//! each body), `foxglove.PoseInFrame` per body on `/bodies/NAME/pose`, and one
//! `foxglove.SceneUpdate` on `/scene`: each vehicle a sphere of its radius with its goal, each
//! obstacle a sphere of its radius with the controller's influence ring (P*), the geofence a box
//! of lines. Field names and required fields as in npm `@foxglove/schemas` 2.1 (its
//! `jsonschema` export; the tests validate every message against it). Time is `{sec, nsec}`.

use super::Topic;
use crate::geometry::{Quat, Vec3};
use serde_json::{json, Value};

/// The display frame: Foxglove draws z up, so `world` → `ned` turns NED (z down) upright (a
/// half turn about north, x).
pub const WORLD_FRAME: &str = "world";
pub const NED_FRAME: &str = "ned";

/// One snapshot's worth of what the scene channels show.
#[derive(Clone, Debug, Default)]
pub struct SceneInput {
    pub log_ns: u64,
    /// With the scene (`/scene`): its entities are locked to the bodies' frames and move with
    /// `/tf`, so it is written less often than the transforms.
    pub with_scene: bool,
    pub bodies: Vec<SceneBody>,
    /// Each vehicle's goal, when it has one, and its influence distance P*.
    pub vehicles: Vec<SceneVehicle>,
    pub fence: Option<(Vec3, Vec3)>,
}

#[derive(Clone, Debug)]
pub struct SceneBody {
    pub name: String,
    /// `vehicle`, `target`, `obstacle`, `unused`.
    pub role: &'static str,
    pub pos: Vec3,
    pub att: Quat,
    pub radius_m: f64,
    pub tracked: bool,
}

#[derive(Clone, Debug)]
pub struct SceneVehicle {
    pub name: String,
    pub goal: Option<Vec3>,
    pub influence_m: f64,
}

// The transforms and poses (most of the channels' messages) serialised straight from these,
// without a JSON tree.
#[derive(Clone, Copy, serde::Serialize)]
struct Time {
    sec: u64,
    nsec: u64,
}

#[derive(serde::Serialize)]
struct Xyz {
    x: f64,
    y: f64,
    z: f64,
}

impl From<Vec3> for Xyz {
    fn from(v: Vec3) -> Xyz {
        Xyz {
            x: v.x,
            y: v.y,
            z: v.z,
        }
    }
}

#[derive(serde::Serialize)]
struct Xyzw {
    x: f64,
    y: f64,
    z: f64,
    w: f64,
}

impl From<Quat> for Xyzw {
    fn from(q: Quat) -> Xyzw {
        Xyzw {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }
    }
}

#[derive(serde::Serialize)]
struct FrameTransform<'a> {
    timestamp: Time,
    parent_frame_id: &'a str,
    child_frame_id: &'a str,
    translation: Xyz,
    rotation: Xyzw,
}

#[derive(serde::Serialize)]
struct Pose {
    position: Xyz,
    orientation: Xyzw,
}

#[derive(serde::Serialize)]
struct PoseInFrame<'a> {
    timestamp: Time,
    frame_id: &'a str,
    pose: Pose,
}

fn json_bytes<T: serde::Serialize>(v: &T) -> Vec<u8> {
    serde_json::to_vec(v).unwrap_or_default()
}

fn time(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

fn v3(v: Vec3) -> Value {
    json!({"x": v.x, "y": v.y, "z": v.z})
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({"r": r, "g": g, "b": b, "a": a})
}

// Compact schemas for the file: Foxglove goes by the schema's name; the full schemas are npm
// `@foxglove/schemas`'s.
pub const FRAME_TRANSFORM_SCHEMA: &str = r#"{"title":"foxglove.FrameTransform","type":"object","properties":{"timestamp":{"type":"object"},"parent_frame_id":{"type":"string"},"child_frame_id":{"type":"string"},"translation":{"type":"object"},"rotation":{"type":"object"}}}"#;
pub const POSE_IN_FRAME_SCHEMA: &str = r#"{"title":"foxglove.PoseInFrame","type":"object","properties":{"timestamp":{"type":"object"},"frame_id":{"type":"string"},"pose":{"type":"object"}}}"#;
pub const SCENE_UPDATE_SCHEMA: &str = r#"{"title":"foxglove.SceneUpdate","type":"object","properties":{"deletions":{"type":"array"},"entities":{"type":"array"}}}"#;

impl SceneInput {
    /// Every message of this snapshot, with its topic.
    /// Every message of this snapshot, with its topic, as JSON bytes.
    pub fn messages(&self) -> Vec<(Topic, Vec<u8>)> {
        let ts = Time {
            sec: self.log_ns / 1_000_000_000,
            nsec: self.log_ns % 1_000_000_000,
        };
        let tf = || Topic::json("/tf", "foxglove.FrameTransform", FRAME_TRANSFORM_SCHEMA);
        let mut out = Vec::with_capacity(2 * self.bodies.len() + 2);
        out.push((
            tf(),
            json_bytes(&FrameTransform {
                timestamp: ts,
                parent_frame_id: WORLD_FRAME,
                child_frame_id: NED_FRAME,
                translation: Xyz::from(Vec3::zeros()),
                // Half a turn about x: north stays x, east becomes −y, down becomes −z (up).
                rotation: Xyzw {
                    x: 1.0,
                    y: 0.0,
                    z: 0.0,
                    w: 0.0,
                },
            }),
        ));
        for b in &self.bodies {
            out.push((
                tf(),
                json_bytes(&FrameTransform {
                    timestamp: ts,
                    parent_frame_id: NED_FRAME,
                    child_frame_id: &b.name,
                    translation: Xyz::from(b.pos),
                    rotation: Xyzw::from(b.att),
                }),
            ));
            out.push((
                Topic::json(
                    format!("/bodies/{}/pose", b.name),
                    "foxglove.PoseInFrame",
                    POSE_IN_FRAME_SCHEMA,
                ),
                json_bytes(&PoseInFrame {
                    timestamp: ts,
                    frame_id: NED_FRAME,
                    pose: Pose {
                        position: Xyz::from(b.pos),
                        orientation: Xyzw::from(b.att),
                    },
                }),
            ));
        }
        if self.with_scene {
            let t = time(self.log_ns);
            out.push((
                Topic::json("/scene", "foxglove.SceneUpdate", SCENE_UPDATE_SCHEMA),
                serde_json::to_vec(&self.scene(&t)).unwrap_or_default(),
            ));
        }
        out
    }

    fn scene(&self, t: &Value) -> Value {
        let largest_influence = self
            .vehicles
            .iter()
            .map(|v| v.influence_m)
            .fold(0.0, f64::max);
        let mut entities = Vec::new();
        for b in &self.bodies {
            let alpha = if b.tracked { 0.9 } else { 0.3 };
            // Drawn at the body's own origin, in its frame (`/tf` moves it).
            let o = Vec3::zeros();
            let label = vec![text(o, &b.name)];
            match b.role {
                "vehicle" => {
                    let mut spheres = vec![sphere(
                        b.pos,
                        b.radius_m.max(0.05),
                        color(0.2, 0.6, 1.0, alpha),
                    )];
                    let mut lines = Vec::new();
                    let goal = self
                        .vehicles
                        .iter()
                        .find(|v| v.name == b.name)
                        .and_then(|v| v.goal);
                    if let Some(g) = goal {
                        spheres.push(sphere(g, 0.05, color(0.2, 1.0, 0.3, 0.9)));
                        // 0 = LINE_STRIP: the vehicle to its goal.
                        lines.push(line(0, vec![b.pos, g], color(0.2, 1.0, 0.3, 0.6)));
                    }
                    entities.push(entity(
                        t,
                        format!("vehicle/{}", b.name),
                        spheres,
                        lines,
                        label,
                    ));
                }
                "obstacle" => {
                    let r = b.radius_m.max(0.02);
                    let mut lines = Vec::new();
                    if largest_influence > 0.0 {
                        // 1 = LINE_LOOP: the controller's influence distance P* round it.
                        lines.push(line(
                            1,
                            ring(b.pos, r + largest_influence),
                            color(1.0, 0.6, 0.1, 0.6),
                        ));
                    }
                    let spheres = vec![sphere(b.pos, r, color(1.0, 0.3, 0.2, alpha))];
                    entities.push(entity(
                        t,
                        format!("obstacle/{}", b.name),
                        spheres,
                        lines,
                        label,
                    ));
                }
                "target" => {
                    let spheres = vec![sphere(b.pos, 0.06, color(1.0, 0.9, 0.2, alpha))];
                    entities.push(entity(
                        t,
                        format!("target/{}", b.name),
                        spheres,
                        Vec::new(),
                        label,
                    ));
                }
                _ => {}
            }
        }
        if let Some((lo, hi)) = self.fence {
            entities.push(entity(
                t,
                "geofence".into(),
                Vec::new(),
                fence_lines(lo, hi),
                Vec::new(),
            ));
        }
        json!({"deletions": [], "entities": entities})
    }
}

/// One scene entity in `ned`, kept until the next update replaces it.
fn entity(
    t: &Value,
    id: String,
    spheres: Vec<Value>,
    lines: Vec<Value>,
    texts: Vec<Value>,
) -> Value {
    json!({
        "timestamp": t,
        "frame_id": NED_FRAME,
        "id": id,
        // 0: forever, so the last one stays.
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": false,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": spheres,
        "cylinders": [],
        "lines": lines,
        "triangles": [],
        "texts": texts,
        "models": [],
    })
}

fn pose(at: Vec3) -> Value {
    json!({"position": v3(at), "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
}

fn sphere(c: Vec3, r: f64, col: Value) -> Value {
    json!({"pose": pose(c), "size": {"x": 2.0 * r, "y": 2.0 * r, "z": 2.0 * r}, "color": col})
}

/// A line primitive: `kind` 0 = strip, 1 = loop, 2 = list of pairs.
fn line(kind: u8, points: Vec<Vec3>, col: Value) -> Value {
    json!({
        "type": kind,
        "pose": pose(Vec3::zeros()),
        "thickness": 2.0,
        "scale_invariant": true,
        "points": points.into_iter().map(v3).collect::<Vec<_>>(),
        "color": col,
        "colors": [],
        "indices": [],
    })
}

fn text(at: Vec3, s: &str) -> Value {
    json!({
        "pose": pose(at + Vec3::new(0.0, 0.0, -0.25)),
        "billboard": true,
        "font_size": 14.0,
        "scale_invariant": true,
        "color": color(1.0, 1.0, 1.0, 1.0),
        "text": s,
    })
}

/// The geofence box: its floor and ceiling as loops, the four uprights as pairs.
fn fence_lines(lo: Vec3, hi: Vec3) -> Vec<Value> {
    let c = Vec3::new;
    let floor = vec![
        c(lo.x, lo.y, hi.z),
        c(hi.x, lo.y, hi.z),
        c(hi.x, hi.y, hi.z),
        c(lo.x, hi.y, hi.z),
    ];
    let ceiling = vec![
        c(lo.x, lo.y, lo.z),
        c(hi.x, lo.y, lo.z),
        c(hi.x, hi.y, lo.z),
        c(lo.x, hi.y, lo.z),
    ];
    let grey = || color(0.7, 0.7, 0.7, 0.8);
    let uprights = floor
        .iter()
        .zip(&ceiling)
        .flat_map(|(a, b)| [*a, *b])
        .collect();
    vec![
        line(1, floor, grey()),
        line(1, ceiling, grey()),
        line(2, uprights, grey()),
    ]
}

/// A horizontal circle of `r` about `c`, 32 points.
fn ring(c: Vec3, r: f64) -> Vec<Vec3> {
    (0..32)
        .map(|k| {
            let a = k as f64 * std::f64::consts::TAU / 32.0;
            c + Vec3::new(r * a.cos(), r * a.sin(), 0.0)
        })
        .collect()
}
