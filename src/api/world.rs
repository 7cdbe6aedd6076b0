//! `GET /world`, `GET /lab` and `/obstacles`: the mocap world as the daemon sees it, what the page
//! draws that does not move, and the operator's virtual obstacles.

use super::Running;
use super::*;
use crate::geometry::Vec3Ext;
use crate::mocap::world::Role;
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use axum::Json;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

pub(super) async fn world(State(st): State<Running>) -> Response {
    json_bytes(world_json(&st).1)
}

/// `GET /world`'s JSON as the SSE `world` event sends it too, shared by the requests and streams
/// of one moment: made again once the mocap world or the virtual obstacles changed, or after
/// `WorldJson::FOR` (the bodies' ages move on). The page's streams tick together, so with
/// several open the 500 bodies are formatted once a tick, not once a stream.
pub struct WorldJson {
    world: tokio::sync::watch::Receiver<crate::mocap::world::WorldSnapshot>,
    obstacles: tokio::sync::watch::Receiver<Vec<crate::supervisor::tick::VirtualObstacle>>,
    /// When the last one was made, the SSE `world` event, and the JSON in it.
    last: Option<(std::time::Instant, Bytes, Bytes)>,
}

impl WorldJson {
    /// How long one made is shared at most: the streams of one tick.
    const FOR: std::time::Duration = std::time::Duration::from_millis(5);

    pub fn new(
        world: tokio::sync::watch::Receiver<crate::mocap::world::WorldSnapshot>,
        obstacles: tokio::sync::watch::Receiver<Vec<crate::supervisor::tick::VirtualObstacle>>,
    ) -> WorldJson {
        WorldJson {
            world,
            obstacles,
            last: None,
        }
    }
}

impl WorldJson {
    /// The SSE `world` event and its JSON as of `now`: the ones made last if nothing changed
    /// and they are younger than `WorldJson::FOR`, else made now with `make` (which writes
    /// the JSON into the event).
    fn latest(
        &mut self,
        now: std::time::Instant,
        make: impl FnOnce(&mut Vec<u8>) -> serde_json::Result<()>,
    ) -> (Bytes, Bytes) {
        let changed = self.world.has_changed().unwrap_or(false)
            || self.obstacles.has_changed().unwrap_or(false);
        if let (false, Some((made, event, json))) = (changed, &self.last) {
            if now.saturating_duration_since(*made) < WorldJson::FOR {
                return (event.clone(), json.clone());
            }
        }
        // Seen before it is made: a change meanwhile makes the next one anew.
        self.world.mark_unchanged();
        self.obstacles.mark_unchanged();
        let hint = self.last.as_ref().map_or(0, |l| l.1.len());
        let mut ev = super::events::EventBuf::new("world", hint + hint / 8 + 64);
        if make(ev.data()).is_err() {
            ev.replace_data(b"null");
        }
        let (event, json) = ev.finish();
        self.last = Some((now, event.clone(), json.clone()));
        (event, json)
    }
}

/// [`WorldJson::latest`] of the daemon's: the SSE `world` event and `GET /world`'s JSON.
pub(super) fn world_json(st: &Running) -> (Bytes, Bytes) {
    st.world_json
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .latest(std::time::Instant::now(), |out| {
            serde_json::to_writer(out, &world_view(st))
        })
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

/// A new obstacle's ranges.
pub(super) fn check_obstacle(o: &NewObstacle) -> Result<(), ApiError> {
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
    Ok(())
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
    check_obstacle(&o)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_world_is_shared_for_one_moment_and_made_again_on_a_change() {
        let (world, wrx) = tokio::sync::watch::channel(Default::default());
        let (obstacles, orx) = tokio::sync::watch::channel(Vec::new());
        let mut cache = WorldJson::new(wrx, orx);
        let t0 = std::time::Instant::now();
        let made = std::cell::Cell::new(0);
        let mut at = |t: std::time::Instant| {
            let (event, json) = cache.latest(t, |out| {
                made.set(made.get() + 1);
                serde_json::to_writer(out, &made.get())
            });
            assert_eq!(event, format!("event: world\ndata: {}\n\n", made.get()));
            json
        };
        assert_eq!(at(t0), "1");
        assert_eq!(at(t0 + std::time::Duration::from_millis(4)), "1");
        // The bodies' ages move on.
        assert_eq!(at(t0 + std::time::Duration::from_millis(6)), "2");
        let t1 = t0 + std::time::Duration::from_millis(7);
        world.send_modify(|w: &mut crate::mocap::world::WorldSnapshot| w.seq += 1);
        assert_eq!(at(t1), "3");
        obstacles.send_modify(|o: &mut Vec<crate::supervisor::tick::VirtualObstacle>| o.clear());
        assert_eq!(at(t1), "4");
        assert_eq!(at(t1), "4");
    }
}
