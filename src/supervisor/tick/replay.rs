//! The control step again on recorded inputs (`fieldpilot replay`): the same vehicles
//! (`new_vehicle`), the same frame gathering, obstacle choice and controller step
//! (`Frame::gather`, `gather_obstacles`, `control`) as the loop runs, on a world the
//! caller rebuilt from the recorded mocap bytes; the state machine's tick (`decide`'s
//! observation, on the link's recorded view), its operator requests and the goal's planning
//! (`plan_goal`) too. No link, no socket, no clock: the step's time is the recorded one.

use super::*;
use crate::control::Command;

/// A recorded step's context: its time, interval and world, the virtual obstacles in force; no
/// flight logs, no new-frame time.
fn replay_context<'a>(
    snapshot: &'a WorldSnapshot,
    t_s: f64,
    period: f64,
    base: Instant,
    virtual_obstacles: &'a [VirtualObstacle],
) -> StepContext<'a> {
    StepContext {
        snapshot,
        now: t_s,
        mocap_base: base,
        period,
        virtual_obstacles,
        virtual_changed: None,
        logs: None,
        first_new_frame_s: None,
    }
}

/// The loop's vehicles, stepped one recorded step at a time.
pub struct Replayer {
    vs: Vec<Vehicle>,
    frame: Frame,
    lane: Lane,
    /// The (time, frames) the frame was last gathered for: a step of all vehicles gathers once.
    gathered: Option<(u64, u64)>,
    base: Instant,
    /// The virtual obstacles in force, as the recorded steps carried them.
    virtual_obstacles: Vec<VirtualObstacle>,
}

impl Replayer {
    /// The vehicles of `setups` (in the configuration's order, as the loop numbers them).
    pub fn new(setups: Vec<VehicleSetup>) -> Replayer {
        let vs = setups
            .into_iter()
            .enumerate()
            .map(|(i, s)| new_vehicle(i, s, crate::link::session::LinkHandle::detached()))
            .collect();
        Replayer {
            vs,
            frame: Frame::default(),
            lane: Lane::default(),
            gathered: None,
            base: Instant::now(),
            virtual_obstacles: Vec::new(),
        }
    }

    pub fn vehicles(&self) -> usize {
        self.vs.len()
    }

    /// Vehicle `i`'s mocap body (its key in the world).
    pub fn body_key(&self, i: usize) -> Option<&str> {
        self.vs.get(i).map(|v| v.setup.body.as_str())
    }

    /// The distance from `pos` to the nearest obstacle's surface (the mocap obstacles of the
    /// last gathered frame and the virtual ones), m; `None` without obstacles.
    pub fn nearest_obstacle_m(&self, pos: Vec3) -> Option<f64> {
        let virt = self
            .virtual_obstacles
            .iter()
            .map(|o| (Vec3::from(o.position_ned), o.radius_m));
        self.frame
            .obstacle_bodies
            .iter()
            .copied()
            .chain(virt)
            .map(|(o, r)| (pos - o).norm() - r)
            .min_by(f64::total_cmp)
    }

    /// The virtual obstacles changed, as a recorded step carried them (`{id, position_ned,
    /// radius_m}` each); the error says what is wrong with the list.
    pub fn set_virtual_obstacles(&mut self, list: &serde_json::Value) -> Result<(), String> {
        self.virtual_obstacles = serde_json::from_value(list.clone())
            .map_err(|e| format!("a step's virtual obstacles: {e}"))?;
        self.gathered = None;
        Ok(())
    }

    /// Vehicle `i`'s gains changed, as a recorded `POST …/gains` changed them.
    pub fn tune(&mut self, i: usize, t: &Tuning) {
        if let Some(v) = self.vs.get_mut(i) {
            set_tuning(v, t);
        }
    }

    /// Vehicle `i`'s step at `t_s` on `snapshot`, the loop stepping every `period` s (its
    /// recorded interval: the controller's `dt` when the frames' own is implausible): the
    /// vehicle's body as the step saw it and the `dt` since its last flown step (`None` when its
    /// body is not in the snapshot), with the controller's command when the step flew (`goal`
    /// given), as the loop computed it.
    pub fn step(
        &mut self,
        i: usize,
        t_s: f64,
        period: f64,
        snapshot: &WorldSnapshot,
        goal: Option<Goal>,
    ) -> Option<(Option<Command>, BodyState, f64)> {
        let ctx = replay_context(snapshot, t_s, period, self.base, &self.virtual_obstacles);
        let key = (t_s.to_bits(), snapshot.stats.frames);
        if self.gathered != Some(key) {
            self.frame.gather(&mut self.vs, &ctx);
            self.gathered = Some(key);
        }
        let v = self.vs.get_mut(i)?;
        let b = body_of(v, snapshot)?;
        let last = v.last_step_t_s;
        let Some(goal) = goal else {
            return Some((None, b.clone(), b.t_s - last));
        };
        gather_obstacles(v, b, &self.frame, &mut self.lane);
        let cmd = control(v, b, &goal, &self.lane.obstacles, ctx.period);
        Some((Some(cmd), b.clone(), b.t_s - last))
    }
}

/// The state machine's verdict on a recorded operator request, replayed: the outcome
/// (`"accepted"` or the refusal) and the actions, as `/vehicles/NAME/machine` records them.
#[derive(Clone, Debug, PartialEq)]
pub struct Verdict {
    pub outcome: serde_json::Value,
    pub actions: serde_json::Value,
}

impl Replayer {
    /// Vehicle `i`'s state machine ticks at its recorded step at `t_s` on `snapshot`, as the
    /// loop's `decide` ticks it: the observation from the world (the vehicle's and its target's
    /// bodies, the geofence) and the link's view, `link` where the step recorded a change, else
    /// the last one. The mode after the tick, and its actions (as JSON, as recorded).
    pub fn decide(
        &mut self,
        i: usize,
        t_s: f64,
        snapshot: &WorldSnapshot,
        link: Option<LinkView>,
    ) -> Option<(&'static str, serde_json::Value)> {
        let v = self.vs.get_mut(i)?;
        if link.is_some() {
            v.last_link = link;
        }
        let view = v.last_link.clone().unwrap_or_default();
        let me = body_of(v, snapshot);
        let o = observe_with(v, me, snapshot, t_s, &view);
        let actions = v.machine.tick(&o);
        Some((mode_name(v.machine.mode), serde_json::json!(actions)))
    }

    /// The goal vehicle `i` flies at its step at `t_s`, planned as the loop plans it (the hover
    /// point, or the tracked body, point or waypoint): `None` when the machine does not fly it.
    pub fn plan(
        &mut self,
        i: usize,
        t_s: f64,
        period: f64,
        snapshot: &WorldSnapshot,
    ) -> Option<Goal> {
        let ctx = replay_context(snapshot, t_s, period, self.base, &self.virtual_obstacles);
        let v = self.vs.get_mut(i)?;
        if !v.machine.flies() {
            return None;
        }
        let b = body_of(v, snapshot)?.clone();
        Some(plan_goal(v, &b, &ctx))
    }

    /// Vehicle `i`'s machine takes a recorded operator request (a `/vehicles/NAME/machine`
    /// record: the request and what it observed) again: its verdict, and the track it then
    /// flies, as the request task keeps it.
    pub fn request(&mut self, i: usize, rec: &serde_json::Value) -> Result<Verdict, String> {
        let v = self
            .vs
            .get_mut(i)
            .ok_or_else(|| format!("no vehicle {i}"))?;
        let req: Request = serde_json::from_value(rec["request"].clone())
            .map_err(|e| format!("a machine record's request: {e}"))?;
        let o: Observation = serde_json::from_value(rec["observation"].clone())
            .map_err(|e| format!("a machine record's observation: {e}"))?;
        let track: Option<TrackSpec> = serde_json::from_value(rec["track"].clone())
            .map_err(|e| format!("a machine record's track: {e}"))?;
        let decided = v.machine.request(req, &o);
        let j = machine_request_json(v.steps_recorded, &req, &o, track.as_ref(), &decided);
        if decided.is_ok() {
            follow(v, &req, track, o.now_s);
        }
        Ok(Verdict {
            outcome: j["outcome"].clone(),
            actions: j["actions"].clone(),
        })
    }
}
