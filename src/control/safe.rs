//! `epfc-safe`: the project's own controller, the ePFC plus four separately switchable additions
//! that remove its known weaknesses (DESIGN.md). `pfc` and `epfc` are untouched.
//!
//! With the notation of [`super::epfc`] (n̂ the unit vector obstacle → drone, ρ_s the distance to
//! the obstacle's surface, ρ̇ = n̂·v_do, â the unit vector drone → goal):
//!
//! 1. **Target feed-forward** (`feed_forward`): `v_ff = v_t`, which removes the steady lag v_t/λ1
//!    when following a moving target.
//!    **Damping** (`damping_ratio`): for a first-order plant τ v̇ = u − v under
//!    `u = λ1 e − λ2 v` the damping ratio is ζ = (1 + λ2)/(2√(τλ1)) (DESIGN.md); the paper's λ2 = 3
//!    gives ζ = 1.15, an over-damped, slow tail. With `damping_ratio = Some(ζ)`, λ2 is
//!    `max(0, 2ζ√(τλ1) − 1)` with τ = `lag_s`; `None` keeps `gains.lambda2`.
//! 2. **Continuous, bounded repulsion** (`continuous_repulsion`): the position term becomes the
//!    gradient of `U = ½ η (1/ρ_s − 1/P*)²`, i.e. `η (1/ρ_s − 1/P*)/ρ_s² n̂` (zero *at* P*, so
//!    nothing jumps there), capped at `max_repulsion` m/s per obstacle, and weighted by a
//!    continuous approach gate `w = clamp(−ρ̇/gate_speed, 0, 1)` instead of the step `[ρ̇ < 0]`
//!    (no chatter at ρ̇ = 0). The approach-rate term \[5\] is weighted by the proximity
//!    `f = clamp((1/ρ_s − 1/P*)·1 m, 0, 1)`, so it too fades to zero at P* instead of braking the
//!    drone at full strength 5 m from an obstacle, and is capped at `max_repulsion`. The
//!    moving-obstacle term \[4\] is kept as in the ePFC, capped.
//! 3. **Saddle escape** (`saddle_escape`): for every obstacle nearer than the goal and ahead of the
//!    drone (blocking `b = max(0, −n̂·â)`), a tangential velocity
//!    `escape_gain · b · f · min(‖attraction‖, max_repulsion) · t̂`, with t̂ the horizontal direction
//!    perpendicular to n̂ on the side the drone already is (the component of n̂ across â). Exactly on
//!    the line that side is undefined; the controller then keeps the side it chose last (or the
//!    right-hand side, seen along â), so it never chatters between the two. Only the most
//!    blocking obstacle (largest `b·f`) steers the escape, so two obstacles cannot cancel it. When
//!    the safety filter holds a blocked drone still for 1 s (a gap too narrow for `r_safe`), it
//!    takes a detour at the attraction's speed instead of being pulled into the gap: round the
//!    side on which the group of obstacles blocking its line to the goal (joined by gaps under
//!    2·`r_safe`) reaches out less far across that line, following the group's boundary (the
//!    nearest obstacle's tangent; in the notch between two, the one not leading into the other,
//!    and then the one leading towards the goal), until the straight line to the goal passes
//!    every obstacle with `r_safe` to spare. A further 1 s stall reverses the side: a slow
//!    search, never a tick-to-tick chatter.
//! 4. **Safety filter** (`safety_filter`), applied **last**, after saturation: with
//!    `h = ‖p_do‖ − r − r_safe` for every obstacle (other vehicles are obstacles too), a
//!    second-order control-barrier condition that accounts for the plant's velocity lag τ
//!    (`lag_s`, plus the controller period, since the command is held for it): for τ v̇ = u − v,
//!    requiring `ψ = ḣ + αh ≥ 0` to stay invariant (`ψ̇ ≥ −αψ`) gives the half-space
//!    `n̂·u ≥ n̂·v − τ (2α ḣ + α² h)`, `ḣ = n̂·(v − v_o)` (the centripetal part of ḧ is ≥ 0 and left
//!    out, which is conservative). The command is projected onto the intersection of all these
//!    half-spaces and the speed limits (Dykstra's algorithm: the nearest such command), so no other
//!    term can break the clearance; when the constraints cannot all be met the speed limits win
//!    and `Command::sanitized` is not set — the result is still the closest admissible command.

use super::epfc::{Gains, Obstacle, Relative, Terms, VehicleState};
use super::goal::{Goal, DIRECTION_EPS};
use super::limits::Limits;
use super::{check_nonneg, ParamError};
use crate::geometry::{Vec3, Vec3Ext};
use serde::{Deserialize, Serialize};

/// A forced detour follows the boundary of obstacles whose surface is within this much beyond
/// `r_safe` (farther, it goes round the most blocking one as before), m.
const FOLLOW_WITHIN_M: f64 = 0.6;

/// Reference distance of the proximity weight f, m.
const PROXIMITY_REF_M: f64 = 1.0;

/// The options of `epfc-safe` (`[safe]` in the config).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafeParams {
    /// 1. Add the target's velocity as feed-forward.
    pub feed_forward: bool,
    /// 1. Choose λ2 for this damping ratio on a plant with lag `lag_s` (`None`: `lambda2`).
    pub damping_ratio: Option<f64>,
    /// 2. Continuous, bounded, smoothly gated repulsion.
    pub continuous_repulsion: bool,
    /// 2. η of `U = ½η(1/ρ − 1/P*)²`, m³/s.
    pub eta: f64,
    /// 2. Cap on each obstacle's repulsion terms, m/s.
    pub max_repulsion: f64,
    /// 2. Closing speed at which the continuous approach gate is fully open, m/s.
    pub gate_speed: f64,
    /// 3. Tangential saddle escape.
    pub saddle_escape: bool,
    /// 3. Escape speed as a fraction of the (capped) attraction.
    pub escape_gain: f64,
    /// 4. The control-barrier safety filter.
    pub safety_filter: bool,
    /// 4. Guaranteed clearance from every obstacle's surface, m (include the vehicle's radius).
    pub r_safe: f64,
    /// 4. Barrier rate α, 1/s.
    pub alpha: f64,
    /// 1, 4. The plant's velocity time constant τ, s (1 s for the `lag` plant).
    pub lag_s: f64,
    /// 1, 4. The plant's steady-state velocity per commanded velocity K (default 1; an
    /// identified value from `fieldpilot identify`): `τ v̇ = K u − v`.
    pub plant_gain: f64,
}

impl Default for SafeParams {
    fn default() -> Self {
        SafeParams {
            feed_forward: true,
            damping_ratio: Some(0.95),
            continuous_repulsion: true,
            eta: 1.0,
            max_repulsion: 2.0,
            gate_speed: 0.2,
            saddle_escape: true,
            escape_gain: 1.0,
            safety_filter: true,
            r_safe: 0.5,
            alpha: 2.0,
            lag_s: 1.0,
            plant_gain: 1.0,
        }
    }
}

impl SafeParams {
    pub fn validate(&self, prefix: &str) -> Result<(), ParamError> {
        let k = |n: &str| format!("{prefix}.{n}");
        if let Some(z) = self.damping_ratio {
            check_nonneg(&k("damping_ratio"), z, true)?;
        }
        check_nonneg(&k("eta"), self.eta, false)?;
        check_nonneg(&k("max_repulsion"), self.max_repulsion, true)?;
        check_nonneg(&k("gate_speed"), self.gate_speed, true)?;
        check_nonneg(&k("escape_gain"), self.escape_gain, false)?;
        check_nonneg(&k("r_safe"), self.r_safe, false)?;
        check_nonneg(&k("alpha"), self.alpha, true)?;
        check_nonneg(&k("lag_s"), self.lag_s, false)?;
        check_nonneg(&k("plant_gain"), self.plant_gain, true)?;
        if !(0.1..=10.0).contains(&self.plant_gain) {
            return Err(ParamError::new(k("plant_gain"), "0.1 to 10"));
        }
        Ok(())
    }

    /// The damping gain λ2 actually used.
    pub fn lambda2(&self, g: &Gains) -> f64 {
        match self.damping_ratio {
            // τ s² + (1 + Kλ2) s + Kλ1 = 0: ζ = (1 + Kλ2) / (2√(τKλ1)).
            Some(z) => {
                let k = self.plant_gain;
                ((2.0 * z * (self.lag_s * k * g.lambda1).sqrt() - 1.0) / k).max(0.0)
            }
            None => g.lambda2,
        }
    }
}

/// State `epfc-safe` keeps between ticks for the saddle escape.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EscapeMemory {
    /// The side chosen round the blocking obstacle: +1 right, −1 left (seen along â), 0 none.
    pub side: f64,
    /// The side was forced by a stall and no longer follows the geometry.
    pub forced: bool,
    /// How long the drone has been stalled while blocked, s.
    pub stalled_s: f64,
    /// A first stall: the next tick chooses the side of the shorter way round the obstacles
    /// that block the line to the goal (a later stall reverses the side).
    pub choose: bool,
}

impl EscapeMemory {
    /// Commanded speed under which a blocked drone counts as stalled, m/s.
    pub const STALL_SPEED: f64 = 0.05;
    /// A blocked drone stalled this long (s) takes a detour (a second stall: the other side).
    pub const STALL_FLIP_S: f64 = 1.0;

    /// Called once per tick after the command is known.
    pub fn after_tick(&mut self, command_speed: f64, dt: f64) {
        if self.side == 0.0 {
            self.stalled_s = 0.0;
            return;
        }
        // The command alone, not the measured speed: a lagging vehicle's takes seconds to decay
        // below the threshold after the safety filter has stopped commanding it forward.
        if command_speed < Self::STALL_SPEED {
            self.stalled_s += dt.max(0.0);
        } else {
            self.stalled_s = 0.0;
        }
        if self.stalled_s >= Self::STALL_FLIP_S {
            if self.forced {
                self.side = -self.side;
            } else {
                self.choose = true;
            }
            self.forced = true;
            self.stalled_s = 0.0;
        }
    }
}

/// Evaluates every `epfc-safe` term (no saturation, no filter). `memory` carries the escape side.
pub fn terms(
    g: &Gains,
    s: &SafeParams,
    state: &VehicleState,
    goal: &Goal,
    obstacles: &[Obstacle],
    memory: &mut EscapeMemory,
) -> Terms {
    let attraction = goal.attraction(state.pos, g.lambda1);
    let mut t = Terms {
        feed_forward: if s.feed_forward || g.target_feed_forward {
            goal.vel
        } else {
            Vec3::zeros()
        },
        attraction,
        damping: -s.lambda2(g) * (state.vel - goal.vel),
        ..Terms::default()
    };
    let to_goal = goal.pos - state.pos;
    let goal_dist = to_goal.norm();
    let a_hat = attraction.try_unit(DIRECTION_EPS);
    let a_mag = attraction.norm().min(s.max_repulsion);
    let mut dominant: Option<(f64, Vec3)> = None;
    // The nearest surface distance: a forced detour follows the obstacles near it.
    let mut nearest: Option<f64> = None;
    for o in obstacles {
        let r = Relative::new(state, o, g.min_distance);
        if r.rho_s > g.p_star {
            continue;
        }
        if nearest.is_none_or(|d| r.rho_s < d) {
            nearest = Some(r.rho_s);
        }
        let inv = 1.0 / r.rho_s - 1.0 / g.p_star;
        let prox = (inv * PROXIMITY_REF_M).clamp(0.0, 1.0);
        if s.continuous_repulsion {
            let w = (-r.rho_dot / s.gate_speed).clamp(0.0, 1.0);
            let mag = (s.eta * inv / (r.rho_s * r.rho_s)).min(s.max_repulsion);
            t.rep_position += (w * mag) * r.n;
            let rate = (-g.eta3 * r.rho_dot.min(0.0) * prox).min(s.max_repulsion);
            t.rep_rate += rate * r.n;
        } else {
            let gate =
                r.rho_dot < -g.approach_threshold || g.gate == super::epfc::RepulsionGate::Literal;
            let mag = (g.eta1 / (r.rho_s * r.rho_s * r.rho_s)).min(s.max_repulsion);
            t.rep_position += (if gate { mag } else { 0.0 }) * r.n;
            let rate = (-g.eta3 * r.rho_dot.min(0.0)).min(s.max_repulsion);
            t.rep_rate += rate * r.n;
        }
        if o.vel.norm_squared() > g.moving_threshold * g.moving_threshold {
            let m = r.v_do.norm().max(g.vdo_floor);
            t.rep_velocity += ((g.eta2 / (m * m * m * m)) * r.v_do).clamp_norm(s.max_repulsion);
        }
        // Saddle escape: remember the most blocking obstacle ahead that is nearer than the goal.
        if let Some(a_hat) = a_hat {
            let b = (-r.n.dot(&a_hat)).max(0.0) * prox;
            if s.saddle_escape
                && b > 0.0
                && (state.pos - o.pos).norm() < goal_dist
                && dominant.is_none_or(|(best, _)| b > best)
            {
                dominant = Some((b, r.n));
            }
        }
    }
    if let Some(escape) = forced_detour(g, s, state, goal, obstacles, memory, nearest) {
        t.escape = escape;
        return t;
    }
    match (dominant, a_hat) {
        (Some((b, n)), Some(a_hat)) => {
            if let Some(tangent) = escape_direction(n, a_hat, memory) {
                t.escape = if memory.forced {
                    attraction.norm().min(s.max_repulsion) * tangent - attraction
                } else {
                    (s.escape_gain * b * a_mag) * tangent
                };
            }
        }
        _ => *memory = EscapeMemory::default(),
    }
    t
}

/// The escape of a forced detour (`None`: none, or nothing near enough to follow). Ends the
/// detour as soon as the straight line to the goal passes every obstacle with `r_safe` to spare:
/// circling on until nothing is ahead within P* flies a wide arc.
fn forced_detour(
    g: &Gains,
    s: &SafeParams,
    state: &VehicleState,
    goal: &Goal,
    obstacles: &[Obstacle],
    memory: &mut EscapeMemory,
    nearest: Option<f64>,
) -> Option<Vec3> {
    if memory.forced && line_clear(state.pos, goal.pos, obstacles, s.r_safe) {
        *memory = EscapeMemory::default();
    }
    let attraction = goal.attraction(state.pos, g.lambda1);
    let a_hat = attraction
        .try_unit(DIRECTION_EPS)
        .filter(|_| memory.forced)?;
    if std::mem::take(&mut memory.choose) {
        let goal_dist = (goal.pos - state.pos).norm();
        memory.side = shorter_side(state.pos, a_hat, goal_dist, obstacles, s.r_safe);
    }
    let near = nearest.filter(|&d| d < s.r_safe + FOLLOW_WITHIN_M)?;
    let tangent = boundary_to_follow(
        state,
        obstacles,
        g.min_distance,
        near,
        memory.side,
        a_hat,
        s.r_safe,
    )?;
    // Stalled in a gap too narrow: follow the obstacles' boundary round, on the chosen side, at
    // the attraction's speed instead of pulling into the gap.
    Some(attraction.norm().min(s.max_repulsion) * tangent - attraction)
}

/// Whether the segment `from`–`to` keeps `margin` from every obstacle's surface.
fn line_clear(from: Vec3, to: Vec3, obstacles: &[Obstacle], margin: f64) -> bool {
    let d = to - from;
    let len2 = d.norm_squared();
    obstacles.iter().all(|o| {
        let s = if len2 > 0.0 {
            ((o.pos - from).dot(&d) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (from + s * d - o.pos).norm() >= o.radius + margin
    })
}

/// The side (+1 right, −1 left, seen along `a_hat`) on which the obstacles blocking the line
/// from `pos` to a goal `goal_dist` away are passed with the smaller detour. The obstacles that
/// block are those whose disk grown by `margin` crosses the line, and every obstacle joined to
/// them by a gap too narrow to pass (under `2·margin` between surfaces), among those alongside
/// the line; the side is the one the group reaches out to less far across the line, grown
/// disks included. Only the first [`GROUP_MAX`] obstacles are looked at (no allocation).
fn shorter_side(
    pos: Vec3,
    a_hat: Vec3,
    goal_dist: f64,
    obstacles: &[Obstacle],
    margin: f64,
) -> f64 {
    let fwd = a_hat.with_z(0.0);
    let right = Vec3::new(-a_hat.y, a_hat.x, 0.0);
    let obstacles = &obstacles[..obstacles.len().min(GROUP_MAX)];
    let mut member = [false; GROUP_MAX];
    let alongside = |o: &Obstacle| {
        let along = (o.pos - pos).dot(&fwd);
        along >= -(o.radius + margin) && along <= goal_dist + o.radius + margin
    };
    for (i, o) in obstacles.iter().enumerate() {
        let rel = o.pos - pos;
        member[i] = alongside(o) && rel.dot(&right).abs() < o.radius + margin;
    }
    for _ in 0..obstacles.len() {
        let mut grew = false;
        for (i, o) in obstacles.iter().enumerate() {
            if member[i] || !alongside(o) {
                continue;
            }
            let joined = obstacles.iter().enumerate().any(|(j, p)| {
                member[j] && (o.pos - p.pos).norm() < o.radius + p.radius + 2.0 * margin
            });
            if joined {
                member[i] = true;
                grew = true;
            }
        }
        if !grew {
            break;
        }
    }
    let (mut reach_right, mut reach_left) = (0.0_f64, 0.0_f64);
    for (i, o) in obstacles.iter().enumerate() {
        if member[i] {
            let across = (o.pos - pos).dot(&right);
            reach_right = reach_right.max(across + o.radius + margin);
            reach_left = reach_left.max(-across + o.radius + margin);
        }
    }
    if reach_right <= reach_left {
        1.0
    } else {
        -1.0
    }
}

/// The obstacle a forced detour follows round on `side` (+1 right of â, as the horizontal
/// tangent `−side · (ẑ-rotated n̂)`), among those within [`HUG_BAND_M`] of the nearest surface
/// (`near`, m): the one whose tangent leads least into the others (in the notch between two
/// obstacles, the one that leads out of it), the nearer on a tie. Returns its tangent.
fn boundary_to_follow(
    state: &VehicleState,
    obstacles: &[Obstacle],
    min_distance: f64,
    near: f64,
    side: f64,
    a_hat: Vec3,
    margin: f64,
) -> Option<Vec3> {
    // (n̂, surface distance, tangent, the obstacle), for those near enough to follow
    let candidate = |o: &'_ Obstacle| {
        let r = Relative::new(state, o, min_distance);
        let n = r.n.with_z(0.0).try_unit(DIRECTION_EPS)?;
        let tangent = -side * Vec3::new(-n.y, n.x, 0.0);
        (r.rho_s <= near + HUG_BAND_M).then_some((n, r.rho_s, tangent, *o))
    };
    // (score, surface distance, tangent)
    let mut best: Option<(f64, f64, Vec3)> = None;
    for (_, rho_s, tangent, o) in obstacles.iter().filter_map(candidate) {
        // Only a gap too narrow to pass (under 2·margin) makes another obstacle a wall.
        let score = obstacles
            .iter()
            .filter(|w| {
                let apart = (w.pos - o.pos).norm();
                apart > 1e-9 && apart < w.radius + o.radius + 2.0 * margin
            })
            .filter_map(candidate)
            .map(|c| tangent.dot(&c.0))
            .fold(1.0_f64, f64::min);
        // The one whose tangent leads out rather than into another, whatever the goal; among
        // those (and where two barely touch, both tangents along the gap), the one that leads
        // towards the goal.
        let into = if score < -INTO_TOLERANCE {
            score - 1.0
        } else {
            0.0
        };
        let score = into + TOWARD_GOAL_WEIGHT * tangent.dot(&a_hat);
        let better =
            best.is_none_or(|(s, d, _)| score > s + 1e-9 || (score > s - 1e-9 && rho_s < d));
        if better {
            best = Some((score, rho_s, tangent));
        }
    }
    best.map(|(_, _, t)| t)
}

/// Obstacles this much farther than the nearest surface are left out of the boundary a forced
/// detour follows, m.
const HUG_BAND_M: f64 = 0.15;

/// A tangent whose cosine with another wall's n̂ is below minus this leads into it.
const INTO_TOLERANCE: f64 = 0.15;

/// The weight of the progress towards the goal in [`boundary_to_follow`]'s choice.
const TOWARD_GOAL_WEIGHT: f64 = 0.3;

/// How many obstacles [`shorter_side`] groups at most.
const GROUP_MAX: usize = 64;

/// The horizontal direction round an obstacle (n̂ from it to the drone) for a drone heading along
/// `a_hat`: perpendicular to n̂, on the side the drone already is, or on the remembered side when
/// it is on the line or a stall forced the other side.
fn escape_direction(n: Vec3, a_hat: Vec3, memory: &mut EscapeMemory) -> Option<Vec3> {
    let right = Vec3::new(-a_hat.y, a_hat.x, 0.0).try_unit(DIRECTION_EPS)?;
    let mut perp = Vec3::new(-n.y, n.x, 0.0).try_unit(DIRECTION_EPS)?;
    if perp.dot(&right) < 0.0 {
        perp = -perp;
    }
    let across = (n - n.dot(&a_hat) * a_hat).with_z(0.0);
    if !memory.forced {
        match across.try_unit(1e-3) {
            Some(u) => memory.side = if u.dot(&right) >= 0.0 { 1.0 } else { -1.0 },
            None if memory.side == 0.0 => memory.side = 1.0,
            None => {}
        }
    }
    Some(memory.side * perp)
}

/// One half-space `n·u ≥ b`.
#[derive(Clone, Copy, Debug)]
struct HalfSpace {
    n: Vec3,
    b: f64,
}

impl HalfSpace {
    fn project(&self, u: Vec3) -> Vec3 {
        let gap = self.b - self.n.dot(&u);
        if gap > 0.0 {
            u + gap * self.n
        } else {
            u
        }
    }
}

/// The barrier half-space of one obstacle for a drone in `state`, with lag `tau` (s).
fn barrier(s: &SafeParams, state: &VehicleState, o: &Obstacle, tau: f64) -> HalfSpace {
    let p_do = state.pos - o.pos;
    let rho = p_do.norm();
    let n = p_do
        .try_unit(DIRECTION_EPS)
        .or_else(|| (o.vel - state.vel).try_unit(DIRECTION_EPS))
        .unwrap_or(Vec3::x());
    let h = rho - o.radius - s.r_safe;
    let h_dot = n.dot(&(state.vel - o.vel));
    let a = s.alpha;
    let b = if tau > 0.0 {
        n.dot(&state.vel) - tau * (2.0 * a * h_dot + a * a * h)
    } else {
        n.dot(&o.vel) - a * h
    };
    // τ v̇ = K u − v: the vehicle flies K times the command.
    HalfSpace {
        n,
        b: b / s.plant_gain,
    }
}

/// The speed limits as a projection: horizontal disk and vertical slab.
fn project_speed(l: &Limits, u: Vec3) -> Vec3 {
    l.cap_speed(u)
}

/// A barrier short by more than this after Dykstra is repaired, m/s.
const BARRIER_TOLERANCE: f64 = 1e-9;

/// Projects `u` onto {barrier half-spaces} ∩ {speed limits} (Dykstra). `dt` is the controller
/// period (added to the plant lag: the command is held for it).
pub fn filter(
    s: &SafeParams,
    limits: &Limits,
    state: &VehicleState,
    obstacles: &[Obstacle],
    u: Vec3,
    dt: f64,
) -> Vec3 {
    let tau = if s.lag_s > 0.0 {
        s.lag_s + dt.max(0.0)
    } else {
        0.0
    };
    let reach = limits.max_speed_xy.hypot(limits.max_speed_z);
    // The barriers and Dykstra's increments live on the stack for up to `INLINE` active
    // barriers (a lab's worth): a step allocates nothing (`tests/alloc.rs`); more spill to the
    // heap.
    const INLINE: usize = 16;
    let zero = HalfSpace {
        n: Vec3::zeros(),
        b: 0.0,
    };
    let mut inline = [zero; INLINE];
    let mut spilled: Vec<HalfSpace> = Vec::new();
    let mut k = 0;
    // A half-space with b ≤ −reach holds for every admissible command: leave it out.
    for h in obstacles
        .iter()
        .map(|o| barrier(s, state, o, tau))
        .filter(|h| h.b > -reach && h.b.is_finite() && h.n.is_finite())
    {
        if k < INLINE {
            inline[k] = h;
        } else {
            if spilled.is_empty() {
                spilled.extend_from_slice(&inline);
            }
            spilled.push(h);
        }
        k += 1;
    }
    let sets: &mut [HalfSpace] = if k <= INLINE {
        &mut inline[..k]
    } else {
        &mut spilled
    };
    // The command arrives saturated; saturating here too keeps Dykstra's start near the answer.
    let u = project_speed(limits, u);
    if sets.is_empty() {
        return u;
    }
    // Tightest first: converges faster. (The standard sort works on the stack for short slices.)
    sets.sort_by(|a, b| b.b.total_cmp(&a.b));
    let m = sets.len() + 1;
    let mut incr_inline = [Vec3::zeros(); INLINE + 1];
    let mut incr_spilled = Vec::new();
    let incr: &mut [Vec3] = if m <= INLINE + 1 {
        &mut incr_inline[..m]
    } else {
        incr_spilled.resize(m, Vec3::zeros());
        &mut incr_spilled
    };
    let mut x = u;
    for _ in 0..1000 {
        let before = x;
        for (i, set) in sets.iter().enumerate() {
            let y = x + incr[i];
            let p = set.project(y);
            incr[i] = y - p;
            x = p;
        }
        let y = x + incr[m - 1];
        let p = project_speed(limits, y);
        incr[m - 1] = y - p;
        x = p;
        if (x - before).norm_squared() < 1e-18 {
            break;
        }
    }
    // Dykstra can crawl where a barrier cuts a thin cap off the speed disk and stop short of
    // it. Repair what is still violated: along the barrier's normal, the smallest push whose
    // speed-limited result meets it (n·P(x + t·n) never decreases in t, so bisect).
    for set in sets.iter() {
        if set.n.dot(&x) < set.b - BARRIER_TOLERANCE {
            x = push_into(limits, set, x, reach);
        }
    }
    x
}

/// The speed-limited point `P(x + t·n)` with the smallest `t ≥ 0` that meets `set` (or, when
/// no admissible command does, the one that comes closest).
fn push_into(limits: &Limits, set: &HalfSpace, x: Vec3, reach: f64) -> Vec3 {
    let at = |t: f64| project_speed(limits, x + t * set.n);
    let mut hi = 4.0 * reach + (set.b - set.n.dot(&x)).abs();
    if set.n.dot(&at(hi)) < set.b {
        return at(hi);
    }
    let mut lo = 0.0;
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if set.n.dot(&at(mid)) >= set.b {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    at(hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{Controller, ControllerKind};

    fn state(p: Vec3, v: Vec3) -> VehicleState {
        VehicleState {
            pos: p,
            vel: v,
            yaw: 0.0,
        }
    }

    #[test]
    fn critical_damping_gain() {
        let s = SafeParams::default();
        // ζ = 0.95, τ = 1, λ1 = 3: λ2 = 1.9√3 − 1.
        assert!((s.lambda2(&Gains::default()) - (1.9 * 3f64.sqrt() - 1.0)).abs() < 1e-12);
        let none = SafeParams {
            damping_ratio: None,
            ..s
        };
        assert_eq!(none.lambda2(&Gains::default()), 3.0);
    }

    #[test]
    fn continuous_repulsion_is_zero_at_p_star_and_bounded() {
        let g = Gains::default();
        let s = SafeParams::default();
        let goal = Goal::point(Vec3::new(-10.0, 0.0, 0.0), 0.0);
        let mut mem = EscapeMemory::default();
        let closing = Vec3::new(1.0, 0.0, 0.0);
        let rep = |x: f64, mem: &mut EscapeMemory| {
            let o = [Obstacle::point(Vec3::new(x, 0.0, 0.0))];
            terms(&g, &s, &state(Vec3::zeros(), closing), &goal, &o, mem).rep_position
        };
        // Just inside P* = 5 m: almost nothing (the ePFC would give η1/125 = 0.008 m/s).
        assert!(rep(4.999, &mut mem).norm() < 1e-5);
        assert_eq!(rep(5.001, &mut mem), Vec3::zeros());
        // At 2 m: η (1/2 − 1/5)/4 = 0.075 m/s, pointing away (−x).
        assert!((rep(2.0, &mut mem).x + 0.075).abs() < 1e-12);
        // Very close: capped.
        assert!((rep(0.06, &mut mem).norm() - s.max_repulsion).abs() < 1e-12);
        // Not closing: the continuous gate is shut; half the gate speed: half open.
        let o = [Obstacle::point(Vec3::new(2.0, 0.0, 0.0))];
        let slow = state(Vec3::zeros(), Vec3::new(0.1, 0.0, 0.0));
        let t = terms(&g, &s, &slow, &goal, &o, &mut mem);
        assert!((t.rep_position.x + 0.5 * 0.075).abs() < 1e-12);
        let away = state(Vec3::zeros(), Vec3::new(-0.5, 0.0, 0.0));
        assert_eq!(
            terms(&g, &s, &away, &goal, &o, &mut mem).rep_position,
            Vec3::zeros()
        );
    }

    #[test]
    fn approach_rate_term_fades_with_distance() {
        let g = Gains::default();
        let s = SafeParams::default();
        let goal = Goal::point(Vec3::new(-10.0, 0.0, 0.0), 0.0);
        let mut mem = EscapeMemory::default();
        let v = state(Vec3::zeros(), Vec3::new(0.5, 0.0, 0.0));
        // At 4 m: f = (1/4 − 1/5)·1 = 0.05; −η3 ρ̇ f = 3·0.5·0.05 = 0.075 m/s, away.
        let o = [Obstacle::point(Vec3::new(4.0, 0.0, 0.0))];
        let t = terms(&g, &s, &v, &goal, &o, &mut mem);
        assert!((t.rep_rate.x + 0.075).abs() < 1e-12);
        // At 0.5 m: f = 1, capped at max_repulsion (3·0.5 = 1.5 < 2, so 1.5).
        let o = [Obstacle::point(Vec3::new(0.5, 0.0, 0.0))];
        let t = terms(&g, &s, &v, &goal, &o, &mut mem);
        assert!((t.rep_rate.x + 1.5).abs() < 1e-12);
    }

    /// Seed 1 of the random scenario, leg 2: heading south (−x) into the gap between A (west)
    /// and B (east), 0.86 m between surfaces, with C and D in a column behind B.
    fn narrow_gap() -> (Vec3, [Obstacle; 4], Goal) {
        let o = |n, e, r| Obstacle {
            pos: Vec3::new(n, e, 0.0),
            vel: Vec3::zeros(),
            radius: r,
        };
        let obstacles = [
            o(0.820, 0.549, 0.167),
            o(0.706, 1.758, 0.180),
            o(0.023, 1.746, 0.235),
            o(-0.446, 1.795, 0.118),
        ];
        (
            Vec3::new(1.056, 1.174, 0.0),
            obstacles,
            Goal::point(Vec3::new(-2.5, 1.0, 0.0), 0.0),
        )
    }

    #[test]
    fn a_stall_in_a_narrow_gap_goes_round_the_shorter_side_and_out_of_the_gap() {
        let (pos, o, goal) = narrow_gap();
        let a_hat = (goal.pos - pos).normalize();
        // West of the line (right, heading south) A alone reaches 1.28 m across it; east, the
        // column B, C, D 1.36 m: the shorter way is west.
        assert_eq!(shorter_side(pos, a_hat, 3.6, &o, 0.5), 1.0);
        // Only A: east of it (the line passes just east of A); only the column: west of it.
        assert_eq!(shorter_side(pos, a_hat, 3.6, &o[..1], 0.5), -1.0);
        assert_eq!(shorter_side(pos, a_hat, 3.6, &o[1..], 0.5), 1.0);
        // Following the boundary west from the notch means round A, not into it along B.
        let st = state(pos, Vec3::zeros());
        let rho = |i: usize| (pos - o[i].pos).norm() - o[i].radius;
        let near = rho(0).min(rho(1));
        let t = boundary_to_follow(&st, &o, 1e-3, near, 1.0, a_hat, 0.5).unwrap();
        let n_a = (pos - o[0].pos).normalize();
        assert!(t.dot(&n_a) > -1e-9, "leads into A: {t:?}");
        assert!(t.y < 0.0, "not west: {t:?}");
        // The stall forces the detour: the escape then moves west, not into the gap.
        let (g, s) = (Gains::default(), SafeParams::default());
        let mut mem = EscapeMemory {
            side: -1.0,
            forced: true,
            stalled_s: 0.0,
            choose: true,
        };
        let terms = terms(&g, &s, &st, &goal, &o, &mut mem);
        assert_eq!(mem.side, 1.0);
        assert!(!mem.choose);
        let u = terms.attraction + terms.escape;
        assert!(u.y < -0.5, "{u:?}");
    }

    #[test]
    fn in_a_notch_the_detour_never_follows_a_tangent_into_the_other_obstacle() {
        // Seed 56, leg 2: heading south into the notch between O (west) and O' (south-east),
        // 0.97 m between surfaces. Round O the tangent on the left (east) leads south, towards
        // the waypoint but into O'; round O' it leads out, north-east.
        let o = |n, e, r| Obstacle {
            pos: Vec3::new(n, e, 0.0),
            vel: Vec3::zeros(),
            radius: r,
        };
        let obstacles = [o(1.042, 0.089, 0.190), o(0.791, 1.344, 0.116)];
        let pos = Vec3::new(1.038, 0.779, 0.0);
        let a_hat = (Vec3::new(-2.5, 1.0, 0.0) - pos).normalize();
        let st = state(pos, Vec3::zeros());
        let n_o2 = (pos - obstacles[1].pos).normalize();
        let t = boundary_to_follow(&st, &obstacles, 1e-3, 0.5, -1.0, a_hat, 0.5).unwrap();
        assert!(t.dot(&n_o2) > -INTO_TOLERANCE, "into O': {t:?}");
        assert!(t.x > 0.5, "not out of the notch: {t:?}");
    }

    #[test]
    fn a_forced_detour_ends_when_the_line_to_the_goal_is_clear() {
        let (g, s) = (Gains::default(), SafeParams::default());
        let (_, o, goal) = narrow_gap();
        // West of A, the line to the goal passes A with more than r_safe to spare.
        let mut mem = EscapeMemory {
            side: 1.0,
            forced: true,
            stalled_s: 0.0,
            choose: false,
        };
        let st = state(Vec3::new(0.8, -0.3, 0.0), Vec3::zeros());
        assert!(line_clear(st.pos, goal.pos, &o, s.r_safe));
        terms(&g, &s, &st, &goal, &o, &mut mem);
        assert!(!mem.forced);
        // Still in the gap, it is not.
        let mut mem = EscapeMemory {
            side: 1.0,
            forced: true,
            stalled_s: 0.0,
            choose: false,
        };
        let (pos, _, _) = narrow_gap();
        assert!(!line_clear(pos, goal.pos, &o, s.r_safe));
        terms(&g, &s, &state(pos, Vec3::zeros()), &goal, &o, &mut mem);
        assert!(mem.forced);
    }

    #[test]
    fn the_first_stall_chooses_a_side_and_a_second_reverses_it() {
        let mut mem = EscapeMemory {
            side: -1.0,
            ..EscapeMemory::default()
        };
        for _ in 0..101 {
            mem.after_tick(0.0, 0.01);
        }
        assert!(mem.forced && mem.choose);
        mem.choose = false;
        mem.side = 1.0;
        for _ in 0..101 {
            mem.after_tick(0.0, 0.01);
        }
        assert_eq!(mem.side, -1.0);
        assert!(!mem.choose);
    }

    #[test]
    fn escape_goes_round_on_the_drones_side_and_keeps_it_on_the_line() {
        let g = Gains::default();
        let s = SafeParams::default();
        let goal = Goal::point(Vec3::new(5.0, 0.0, 0.0), 0.0);
        let o = [Obstacle::point(Vec3::new(1.0, 0.0, 0.0))];
        let mut mem = EscapeMemory::default();
        // Slightly to the east (+y) of the line: escape pushes further east.
        let t = terms(
            &g,
            &s,
            &state(Vec3::new(0.0, 0.05, 0.0), Vec3::zeros()),
            &goal,
            &o,
            &mut mem,
        );
        assert!(t.escape.y > 0.5, "{:?}", t.escape);
        assert_eq!(mem.side, 1.0);
        // Exactly on the line: the remembered side.
        let t = terms(
            &g,
            &s,
            &state(Vec3::zeros(), Vec3::zeros()),
            &goal,
            &o,
            &mut mem,
        );
        assert!(t.escape.y > 0.5);
        let mut west = EscapeMemory {
            side: -1.0,
            ..EscapeMemory::default()
        };
        let t = terms(
            &g,
            &s,
            &state(Vec3::zeros(), Vec3::zeros()),
            &goal,
            &o,
            &mut west,
        );
        assert!(t.escape.y < -0.5);
        // Past the obstacle (it is behind): no escape, memory cleared.
        let t = terms(
            &g,
            &s,
            &state(Vec3::new(2.0, 0.0, 0.0), Vec3::zeros()),
            &goal,
            &o,
            &mut mem,
        );
        assert_eq!(t.escape, Vec3::zeros());
        assert_eq!(mem.side, 0.0);
        // An obstacle beyond the goal does not deflect.
        let far = [Obstacle::point(Vec3::new(7.0, 0.0, 0.0))];
        let t = terms(
            &g,
            &s,
            &state(Vec3::zeros(), Vec3::zeros()),
            &goal,
            &far,
            &mut mem,
        );
        assert_eq!(t.escape, Vec3::zeros());
    }

    #[test]
    fn filter_projects_onto_the_barrier() {
        let s = SafeParams {
            lag_s: 0.0,
            alpha: 1.0,
            ..SafeParams::default()
        };
        let l = Limits::default();
        // 1.5 m from a point obstacle ahead: h = 1.0; first order: n·u ≥ −α h = −1 → at most
        // 1 m/s towards it.
        let o = [Obstacle::point(Vec3::new(1.5, 0.0, 0.0))];
        let st = state(Vec3::zeros(), Vec3::zeros());
        let u = filter(&s, &l, &st, &o, Vec3::new(3.0, 1.0, 0.0), 0.0);
        assert!((u - Vec3::new(1.0, 1.0, 0.0)).norm() < 1e-9, "{u:?}");
        // Away from it: untouched.
        let u = filter(&s, &l, &st, &o, Vec3::new(-3.0, 0.0, 0.0), 0.0);
        assert_eq!(u, Vec3::new(-3.0, 0.0, 0.0));
        // Two obstacles forming a corner: both constraints hold.
        let o2 = [
            Obstacle::point(Vec3::new(1.5, 0.0, 0.0)),
            Obstacle::point(Vec3::new(0.0, 1.5, 0.0)),
        ];
        let u = filter(&s, &l, &st, &o2, Vec3::new(3.0, 3.0, 0.0), 0.0);
        assert!(u.x <= 1.0 + 1e-6 && u.y <= 1.0 + 1e-6, "{u:?}");
        assert!(u.x > 0.99 && u.y > 0.99, "nearest point, not zero: {u:?}");
        // Inside the safety radius: must move out.
        let inside = state(Vec3::new(1.2, 0.0, 0.0), Vec3::zeros());
        let u = filter(&s, &l, &inside, &o, Vec3::zeros(), 0.0);
        assert!(u.x < -0.19, "{u:?}");
    }

    #[test]
    fn lag_aware_filter_brakes_early() {
        let s = SafeParams {
            alpha: 1.0,
            ..SafeParams::default()
        };
        let l = Limits::default();
        let o = [Obstacle::point(Vec3::new(3.0, 0.0, 0.0))];
        // 2.5 m from the safety surface, closing at 3 m/s with a 1 s lag: must command braking.
        let fast = state(Vec3::zeros(), Vec3::new(3.0, 0.0, 0.0));
        let u = filter(&s, &l, &fast, &o, Vec3::new(3.5, 0.0, 0.0), 0.0);
        // n = −x; b = n·v − τ(2α ḣ + α² h) = −3 − (−6 + 2.5) = 0.5 → u.x ≤ −0.5.
        assert!((u.x + 0.5).abs() < 1e-9, "{u:?}");
    }

    #[test]
    fn filter_keeps_clear_of_another_moving_vehicle() {
        let s = SafeParams {
            lag_s: 0.0,
            alpha: 1.0,
            ..SafeParams::default()
        };
        let l = Limits::default();
        let st = state(Vec3::zeros(), Vec3::zeros());
        // Another vehicle 1.5 m north coming south at 1 m/s. n = (−1, 0, 0), h = 1 m,
        // n·v_o = 1: the barrier n·u ≥ n·v_o − α h = 0 forbids any northward command.
        let other = [Obstacle {
            pos: Vec3::new(1.5, 0.0, 0.0),
            vel: Vec3::new(-1.0, 0.0, 0.0),
            radius: 0.0,
        }];
        let u = filter(&s, &l, &st, &other, Vec3::new(1.0, 0.0, 0.0), 0.0);
        assert!(u.x <= 1e-9, "{u:?}");
        // Coming faster (2 m/s): the drone has to retreat at 1 m/s.
        let fast = [Obstacle {
            vel: Vec3::new(-2.0, 0.0, 0.0),
            ..other[0]
        }];
        let u = filter(&s, &l, &st, &fast, Vec3::zeros(), 0.0);
        assert!((u.x + 1.0).abs() < 1e-9, "{u:?}");
    }

    #[test]
    fn epfc_safe_controller_is_finite_and_within_limits_when_coincident() {
        let p = Vec3::new(1.0, 1.0, -1.0);
        let goal = Goal::point(p, 0.0);
        let o = [Obstacle::point(p)];
        let mut c = Controller::new(
            ControllerKind::EpfcSafe,
            Gains::default(),
            Limits::default(),
        );
        for v in [Vec3::zeros(), Vec3::x()] {
            let cmd = c.step(&state(p, v), &goal, &o, 0.065);
            assert!(cmd.vel_ned.is_finite() && cmd.vel_ned.norm_xy() <= 3.5 + 1e-9);
            assert!(!cmd.sanitized);
        }
    }
}
