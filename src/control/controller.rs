//! A controller instance: one of the laws ([`super::epfc`]'s PFC and ePFC, [`super::safe`]'s
//! `epfc-safe`), then the geofence, saturation, slew limit and yaw shared by all of them, and
//! `epfc-safe`'s safety filter last. PURE.

use super::epfc::{terms, ControllerKind, Gains, Obstacle, VehicleState};
use super::goal::{Goal, YawGains};
use super::limits::{Fence, Limits};
use super::safe::{self, EscapeMemory, SafeParams};
use super::Command;
use crate::geometry::{Vec3, Vec3Ext};

/// A controller instance: parameters plus the previous command (for the slew limit).
#[derive(Clone, Debug)]
pub struct Controller {
    pub kind: ControllerKind,
    pub gains: Gains,
    pub limits: Limits,
    pub yaw: YawGains,
    pub fence: Option<Fence>,
    /// Options of `epfc-safe` (ignored by the other laws).
    pub safe: SafeParams,
    escape: EscapeMemory,
    prev: Vec3,
}

impl Controller {
    pub fn new(kind: ControllerKind, gains: Gains, limits: Limits) -> Self {
        Controller {
            kind,
            gains,
            limits,
            yaw: YawGains::default(),
            fence: None,
            safe: SafeParams::default(),
            escape: EscapeMemory::default(),
            prev: Vec3::zeros(),
        }
    }

    pub fn with_safe(mut self, safe: SafeParams) -> Self {
        self.safe = safe;
        self
    }

    pub fn with_fence(mut self, fence: Option<Fence>) -> Self {
        self.fence = fence;
        self
    }

    pub fn with_yaw(mut self, yaw: YawGains) -> Self {
        self.yaw = yaw;
        self
    }

    /// The centre distance, m, beyond which an obstacle of radius `radius` moving at up to
    /// `obstacle_speed` contributes nothing to a step of a vehicle moving at `own_speed`: the
    /// field terms act within P* of its surface; `epfc-safe`'s safety filter drops a barrier
    /// with `b ≤ −reach`, which bounds `h` (see [`safe::filter`]). A caller that leaves out
    /// only obstacles farther than this gets exactly the command it would get with all of them
    /// (the supervisor's neighbour grid relies on it; tested below). Infinite when no bound
    /// holds (α = 0).
    pub fn reach_m(&self, own_speed: f64, obstacle_speed: f64, radius: f64) -> f64 {
        let field = self.gains.p_star + radius;
        if self.kind != ControllerKind::EpfcSafe || !self.safe.safety_filter {
            return field;
        }
        let s = &self.safe;
        let (a, vs, vo) = (s.alpha, own_speed.abs(), obstacle_speed.abs());
        let reach = self.limits.max_speed_xy.hypot(self.limits.max_speed_z);
        // b = n·v_o − a·h (no lag) or n·v_s − τ(2a·ḣ + a²h) with τ ≥ lag_s and
        // |ḣ| ≤ |v_s| + |v_o|; b > −reach bounds h from above, loosest at the smallest τ.
        let h = if a <= 0.0 {
            f64::INFINITY
        } else if s.lag_s > 0.0 {
            (reach + vs) / (s.lag_s * a * a) + 2.0 * (vs + vo) / a
        } else {
            (reach + vo) / a
        };
        let filter = h + radius + s.r_safe;
        // A hair of slack for rounding.
        let r = field.max(filter);
        if r.is_finite() {
            r * (1.0 + 1e-9) + 1e-9
        } else {
            f64::INFINITY
        }
    }

    /// Forgets the previous command (after a mode change the slew limit starts from `v`).
    pub fn reset(&mut self, v: Vec3) {
        self.prev = if v.is_finite() { v } else { Vec3::zeros() };
        self.escape = EscapeMemory::default();
    }

    /// One control step, `dt` seconds after the previous one. Always returns a finite command
    /// within [`Limits`]; a non-finite intermediate (which finite inputs cannot produce short of
    /// overflow) yields zero velocity with `sanitized` set.
    pub fn step(
        &mut self,
        state: &VehicleState,
        goal: &Goal,
        obstacles: &[Obstacle],
        dt: f64,
    ) -> Command {
        let mut goal = *goal;
        if let Some(f) = &self.fence {
            goal.pos = f.clamp_point(goal.pos);
        }
        let raw = match self.kind {
            ControllerKind::EpfcSafe => safe::terms(
                &self.gains,
                &self.safe,
                state,
                &goal,
                obstacles,
                &mut self.escape,
            )
            .sum(),
            kind => terms(kind, &self.gains, state, &goal, obstacles).sum(),
        };
        let mut cmd = self.finish(state, &goal, raw, dt);
        // The safety filter comes last, after every limit, so nothing can undo it.
        if self.kind == ControllerKind::EpfcSafe
            && self.safe.safety_filter
            && state.pos.is_finite()
            && state.vel.is_finite()
        {
            let v = safe::filter(&self.safe, &self.limits, state, obstacles, cmd.vel_ned, dt);
            if v.is_finite() {
                cmd.vel_ned = v;
                self.prev = v;
            }
        }
        if self.kind == ControllerKind::EpfcSafe {
            self.escape.after_tick(cmd.vel_ned.norm(), dt);
        }
        cmd
    }

    /// Applies fence, speed cap, slew limit and yaw to a raw velocity. Shared by every control law.
    pub fn finish(&mut self, state: &VehicleState, goal: &Goal, raw: Vec3, dt: f64) -> Command {
        let mut sanitized = false;
        let mut v = if raw.is_finite() {
            raw
        } else {
            sanitized = true;
            Vec3::zeros()
        };
        if let (Some(f), true) = (&self.fence, state.pos.is_finite()) {
            v = f.limit_velocity(state.pos, v);
        }
        v = self.limits.cap_speed(v);
        v = self.limits.slew(self.prev, v, dt);
        if !v.is_finite() {
            sanitized = true;
            v = Vec3::zeros();
        }
        self.prev = v;
        let yr = goal.yaw_rate(state.pos, state.yaw, &self.yaw);
        let yaw_rate = if yr.is_finite() {
            self.limits.cap_yaw_rate(yr)
        } else {
            sanitized = true;
            0.0
        };
        Command {
            vel_ned: v,
            yaw_rate,
            sanitized,
        }
    }
}
