//! `GET /world`, `GET /lab` and `/obstacles`: the mocap world as the daemon sees it, what the page
//! draws that does not move, and the operator's virtual obstacles.

use super::Running;
use super::*;
use crate::geometry::Vec3Ext;
use crate::mocap::world::Role;
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::Json;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

pub(super) async fn world(State(st): State<Running>) -> Json<WorldView> {
    Json(world_view(&st))
}

/// The static layout: geofence, waypoints, vehicles' radii and influence distances.
pub(super) async fn lab(State(st): State<Running>) -> Json<Value> {
    Json(Value::clone(&st.lab))
}

/// Every mocap body with its role, then the virtual obstacles, and the mocap source's health.
pub(super) fn world_view(st: &Running) -> WorldView {
    let now = st.base.elapsed().as_secs_f64();
    // The loop's mocap source writes this snapshot at the rig's rate: the read lock is held
    // for the copy into the views only, not for the JSON (with 500 bodies, formatting them
    // under it kept the loop thread waiting to publish a frame).
    let w = st.world.borrow();
    let mut bodies: Vec<BodyView> = w
        .bodies
        .iter()
        .map(|b| BodyView {
            name: b.key.clone(),
            id: b.id,
            role: match b.role {
                Some(Role::Vehicle) => "vehicle",
                Some(Role::Target) => "target",
                Some(Role::Obstacle) => "obstacle",
                None => "unused",
            }
            .into(),
            position_ned: b.pos.to_array(),
            velocity_ned: b.vel.to_array(),
            yaw_rad: b.yaw,
            quat_wxyz: [b.att.w, b.att.i, b.att.j, b.att.k],
            tracked: b.tracked && b.is_fresh(now, MOCAP_TIMEOUT_S),
            age_s: b.age(now),
            radius_m: b.radius_m,
        })
        .collect();
    let mocap = MocapStatsView {
        rate_hz: w.stats.rate_hz,
        frames: w.stats.frames,
        decode_errors: w.stats.decode_errors,
        foreign_datagrams: w.stats.foreign_datagrams,
        dropped_frames: w.stats.dropped_frames,
        problem: w.stats.problem.clone(),
    };
    drop(w);
    for o in st.supervisor.virtual_obstacles.borrow().iter() {
        bodies.push(BodyView {
            name: format!("virtual-{}", o.id),
            id: None,
            role: "obstacle".into(),
            position_ned: o.position_ned,
            velocity_ned: [0.0; 3],
            yaw_rad: 0.0,
            quat_wxyz: [1.0, 0.0, 0.0, 0.0],
            tracked: true,
            age_s: 0.0,
            radius_m: o.radius_m,
        });
    }
    WorldView { bodies, mocap }
}

crate::api_type! {
    /// `POST /obstacles`.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub(super) struct NewObstacle {
        position_ned: [f64; 3],
        radius_m: f64,
    }
}

pub(super) async fn list_obstacles(State(st): State<Running>) -> Json<Value> {
    Json(json!(*st.supervisor.virtual_obstacles.borrow()))
}

pub(super) async fn add_obstacle(
    State(st): State<Running>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    authorize(&st, &headers)?;
    let o: NewObstacle = parse(&body)?;
    if o.position_ned
        .iter()
        .any(|c| !c.is_finite() || c.abs() > POINT_LIMIT_M)
        || !(o.radius_m.is_finite() && (0.0..=OBSTACLE_RADIUS_MAX_M).contains(&o.radius_m))
    {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid",
            "position_ned within 100 m and radius_m 0 to 10 m",
        ));
    }
    let mut created = None;
    st.supervisor.virtual_obstacles.send_modify(|list| {
        if list.len() < 1000 {
            let id = list.iter().map(|x| x.id).max().map_or(1, |m| m + 1);
            let v = crate::supervisor::tick::VirtualObstacle {
                id,
                position_ned: o.position_ned,
                radius_m: o.radius_m,
            };
            list.push(v);
            created = Some(v);
        }
    });
    match created {
        Some(v) => Ok((StatusCode::CREATED, Json(json!(v)))),
        None => Err(ApiError::new(
            StatusCode::CONFLICT,
            "too_many",
            "at most 1000 virtual obstacles",
        )),
    }
}

pub(super) async fn delete_obstacle(
    State(st): State<Running>,
    headers: HeaderMap,
    Path(id): Path<u32>,
) -> Result<StatusCode, ApiError> {
    authorize(&st, &headers)?;
    let mut found = false;
    st.supervisor.virtual_obstacles.send_modify(|list| {
        let before = list.len();
        list.retain(|x| x.id != id);
        found = list.len() != before;
    });
    if found {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "unknown_obstacle",
            format!("no virtual obstacle {id}"),
        ))
    }
}

crate::api_type! {
    #[derive(Serialize)]
    pub(super) struct BodyView {
        name: String,
        id: Option<i32>,
        /// vehicle, target, obstacle or unused.
        role: String,
        position_ned: [f64; 3],
        velocity_ned: [f64; 3],
        /// Heading, rad, clockwise from north (NED), whatever the rig's axes.
        yaw_rad: f64,
        /// Attitude (body → NED) as w, x, y, z.
        quat_wxyz: [f64; 4],
        tracked: bool,
        age_s: f64,
        radius_m: f64,
    }
}

crate::api_type! {
    #[derive(Serialize)]
    pub(super) struct MocapStatsView {
        rate_hz: f64,
        frames: u64,
        decode_errors: u64,
        /// Datagrams from senders other than the configured mocap server, dropped.
        foreign_datagrams: u64,
        dropped_frames: u64,
        /// Why the mocap source is not streaming (cannot connect, refused, no bodies), while
        /// it is not.
        problem: Option<String>,
    }
}

crate::api_type! {
    /// `GET /world`, SSE `world`.
    #[derive(Serialize)]
    pub(super) struct WorldView {
        bodies: Vec<BodyView>,
        mocap: MocapStatsView,
    }
}
