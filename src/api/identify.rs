//! `POST /vehicles/{name}/identify`: the in-flight identification. From hovering, the vehicle
//! flies a short, bounded manoeuvre ([`crate::tune::flight::plan`]: a step out and back along
//! each axis inside a box around the hover point, inside the geofence, clear of every obstacle
//! and other vehicle), each leg a `track` of a point through the API's own command path. It
//! aborts to hover when the vehicle leaves the box, and stops when anything else takes the
//! vehicle out of tracking (a failsafe, an operator's command). The setpoints sent and the
//! velocities measured are then fitted ([`crate::tune::identify`]) and the gains derived
//! ([`crate::tune::gains`]); `GET …/identify` answers the state and, once done, the models and
//! gains. Nothing is applied here: `POST …/gains {"source": "identify"}` does that, on request
//! ([`super::gains`]).

use super::commands::command;
use super::{authorize, parse, ApiError, Running};
use crate::geometry::Vec3;
use crate::supervisor::tick::{Operator, Target, TrackSpec};
use crate::tune::flight::{self, Keepout, Leg};
use crate::tune::identify::Segment;
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::Json;
use serde::Deserialize;
use serde_json::{json, Value};
use std::time::{Duration, Instant};

crate::api_type! {
    /// `POST …/identify`: an empty body, or the box.
    #[derive(Deserialize, Default)]
    #[serde(deny_unknown_fields)]
    pub(super) struct IdentifyBody {
        /// The box's half-width around the hover point, m (0.2–1, default 0.5).
        #[serde(default)]
        box_m: Option<f64>,
    }
}

/// A leg is flown until the vehicle holds its point this closely for [`SETTLE_S`], or for
/// [`LEG_TIMEOUT_S`] at most.
const SETTLE_M: f64 = 0.05;
const SETTLE_S: f64 = 0.5;
const LEG_TIMEOUT_S: f64 = 5.0;
/// How long a leg's status may still say hovering after its `track` was accepted.
const SWITCH_GRACE: Duration = Duration::from_secs(1);
/// The vehicle may overshoot the box by this much before the manoeuvre aborts, m.
const BOX_SLACK_M: f64 = 0.25;

pub(super) async fn start(
    State(st): State<Running>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    authorize(&st, &headers)?;
    let b: IdentifyBody = if body.iter().all(u8::is_ascii_whitespace) {
        IdentifyBody::default()
    } else {
        parse(&body)?
    };
    let box_m = b.box_m.unwrap_or(flight::BOX_DEFAULT_M);
    // A run in flight is checked first, under the lock the new run is stored with: while the
    // manoeuvre flies the vehicle is tracking its legs, and a second start must say that it is
    // running, not that the vehicle is not hovering.
    let (state, hover, legs) = {
        let mut runs = st
            .identify
            .lock()
            .map_err(|_| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", "state lock"))?;
        if runs.get(&name).is_some_and(|r| r["state"] == "running") {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "identify_running",
                format!("{name} is already flying its identification manoeuvre"),
            ));
        }
        let (hover, keep) = where_it_may_go(&st, &name)?;
        let legs = flight::plan(hover, box_m, &keep)
            .map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid", e))?;
        let state = json!({
            "vehicle": name, "state": "running", "box_m": box_m,
            "hover_ned": hover.as_slice(), "legs": legs.len(),
        });
        runs.insert(name.clone(), state.clone());
        (state, hover, legs)
    };
    tokio::spawn(run(st, name, hover, box_m, legs));
    Ok((StatusCode::ACCEPTED, Json(state)))
}

pub(super) async fn state(
    State(st): State<Running>,
    Path(name): Path<String>,
) -> Result<Json<Value>, ApiError> {
    if !st
        .supervisor
        .status
        .borrow()
        .iter()
        .any(|s| *s.name == *name)
    {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "unknown_vehicle",
            format!("no vehicle named {name:?}"),
        ));
    }
    let runs = st
        .identify
        .lock()
        .map_err(|_| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", "state lock"))?;
    Ok(Json(runs.get(&name).cloned().unwrap_or_else(
        || json!({"vehicle": name, "state": "none"}),
    )))
}

/// The hover point (the vehicle must be hovering), and what the manoeuvre must keep clear of:
/// the geofence, the obstacles (mocap and virtual) and the other vehicles.
fn where_it_may_go(st: &Running, name: &str) -> Result<(Vec3, Keepout), ApiError> {
    let status = st.supervisor.status.borrow();
    let Some(s) = status.iter().find(|s| *s.name == *name) else {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "unknown_vehicle",
            format!("no vehicle named {name:?}"),
        ));
    };
    if s.mode != crate::supervisor::machine::Mode::Hovering {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "wrong_state",
            format!("identify starts from hovering; {name} is {:?}", s.mode),
        ));
    }
    let Some(hover) = s.position_ned else {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "no_mocap",
            format!("{name} has no mocap pose"),
        ));
    };
    let lab = &st.lab;
    let v3 = |v: &Value| -> Option<Vec3> {
        let a = v.as_array()?;
        Some(Vec3::new(
            a.first()?.as_f64()?,
            a.get(1)?.as_f64()?,
            a.get(2)?.as_f64()?,
        ))
    };
    let fence = match (v3(&lab["geofence"]["min"]), v3(&lab["geofence"]["max"])) {
        (Some(lo), Some(hi)) => Some((lo, hi)),
        _ => None,
    };
    let radius_of = |n: &str| {
        lab["vehicles"]
            .as_array()
            .and_then(|a| a.iter().find(|v| v["name"] == n))
            .and_then(|v| v["radius_m"].as_f64())
            .unwrap_or(0.2)
    };
    let mut obstacles: Vec<(Vec3, f64)> = st
        .world
        .borrow()
        .bodies
        .iter()
        .filter(|b| b.role == Some(crate::mocap::world::Role::Obstacle))
        .map(|b| (b.pos, b.radius_m))
        .collect();
    obstacles.extend(
        st.supervisor
            .virtual_obstacles
            .borrow()
            .iter()
            .map(|o| (Vec3::from(o.position_ned), o.radius_m)),
    );
    obstacles.extend(
        status
            .iter()
            .filter(|o| *o.name != *name)
            .filter_map(|o| o.position_ned.map(|p| (p, radius_of(&o.name)))),
    );
    Ok((
        hover,
        Keepout {
            fence,
            obstacles,
            radius_m: radius_of(name),
        },
    ))
}

/// Flies the legs, then fits what was flown and stores the answer.
async fn run(st: Running, name: String, hover: Vec3, box_m: f64, legs: Vec<Leg>) {
    let t0 = Instant::now();
    let mut segs: [Vec<Segment>; 3] = Default::default();
    let outcome = fly(&st, &name, hover, box_m, &legs, t0, &mut segs).await;
    let mut answer = json!({
        "vehicle": name, "box_m": box_m, "hover_ned": hover.as_slice(), "legs": legs.len(),
        "duration_s": t0.elapsed().as_secs_f64(),
    });
    match outcome {
        Err(reason) => {
            tracing::warn!(vehicle = name, "identify aborted: {reason}");
            answer["state"] = json!("aborted");
            answer["reason"] = json!(reason);
        }
        Ok(()) => {
            let period = 1.0 / st.lab["rate_hz"].as_f64().unwrap_or(250.0).max(1.0);
            for (group, members) in crate::tune::data::GROUPS {
                let pooled: Vec<Segment> = members
                    .iter()
                    .flat_map(|&a| segs[a].iter().cloned())
                    .filter(|s| s.len() >= 3)
                    .collect();
                let id = crate::tune::identify::identify(&pooled);
                let gains = id
                    .model
                    .as_ref()
                    .and_then(|m| crate::tune::gains::derive(m, period));
                answer[group] = json!({"identified": id, "gains": gains});
            }
            answer["state"] = json!("done");
            tracing::info!(vehicle = name, "identify done");
        }
    }
    if let Ok(mut runs) = st.identify.lock() {
        runs.insert(name, answer);
    }
}

/// Each leg in turn: a `track` of its point, then the vehicle's status watched until it
/// holds the point (every step's setpoint and velocity kept for the fit). `Err`: why it
/// stopped (the vehicle is hovering, or in whatever a failsafe or an operator put it).
async fn fly(
    st: &Running,
    name: &str,
    hover: Vec3,
    box_m: f64,
    legs: &[Leg],
    t0: Instant,
    segs: &mut [Vec<Segment>; 3],
) -> Result<(), String> {
    let mut status = st.supervisor.status.clone();
    for axis in segs.iter_mut() {
        axis.push(Vec::new());
    }
    for leg in legs {
        let op = Operator::Track(TrackSpec {
            target: Target::Point([leg.point.x, leg.point.y, leg.point.z]),
            standoff_m: 0.0,
            face_target: false,
        });
        let _ = command(st, name, op).await.map_err(|e| {
            format!(
                "the leg to {:?} was refused: {}",
                leg.point.as_slice(),
                e.message
            )
        })?;
        let leg_start = Instant::now();
        let mut held_since: Option<Instant> = None;
        // The status published right after the command may still say hovering.
        let mut seen_tracking = false;
        while leg_start.elapsed().as_secs_f64() < LEG_TIMEOUT_S {
            tokio::select! {
                _ = st.stopping.cancelled() => return Err("the daemon is stopping".into()),
                r = tokio::time::timeout(Duration::from_secs(1), status.changed()) => {
                    if matches!(r, Ok(Err(_))) {
                        return Err("the loop stopped".into());
                    }
                }
            }
            let s = {
                let list = status.borrow_and_update();
                match list.iter().find(|s| *s.name == *name) {
                    Some(s) => (s.mode, s.position_ned, s.setpoint, s.velocity_ned),
                    None => return Err("the vehicle is gone".into()),
                }
            };
            let (mode, pos, sp, vel) = s;
            use crate::supervisor::machine::Mode;
            seen_tracking |= mode == Mode::Tracking;
            if !seen_tracking && mode == Mode::Hovering && leg_start.elapsed() < SWITCH_GRACE {
                continue;
            }
            if mode != Mode::Tracking {
                return Err(format!(
                    "the vehicle left tracking ({mode:?}): a failsafe or an operator's command"
                ));
            }
            let Some(p) = pos else { continue };
            if !flight::inside_box(hover, box_m, BOX_SLACK_M, p) {
                let _ = command(st, name, Operator::Hover).await;
                return Err(format!(
                    "the vehicle left the box ({box_m} m + {BOX_SLACK_M} m) at {:?}: hovering",
                    p.as_slice()
                ));
            }
            if let (Some(u), Some(y)) = (sp, vel) {
                let t = t0.elapsed().as_secs_f64();
                for a in 0..3 {
                    if let Some(seg) = segs[a].last_mut() {
                        seg.push((t, u[a], y[a]));
                    }
                }
            }
            if (p - leg.point).norm() < SETTLE_M {
                let since = *held_since.get_or_insert_with(Instant::now);
                if since.elapsed().as_secs_f64() >= SETTLE_S {
                    break;
                }
            } else {
                held_since = None;
            }
        }
    }
    let _ = command(st, name, Operator::Hover)
        .await
        .map_err(|e| format!("the last hover was refused: {}", e.message))?;
    Ok(())
}
