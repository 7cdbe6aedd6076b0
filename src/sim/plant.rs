//! Vehicle plants for the simulator and the mock vehicle: what a velocity setpoint does to a drone.
//!
//! - [`PlantKind::Lag`]: `τ v̇ = sat(u, v_max) − v` per axis, discretised exactly (zero-order hold).
//! - [`PlantKind::Ardrone`]: the ARDrone Simulink Development Kit's identified transfer functions
//!   (Escobar Sanabria & Mosterman, MathWorks File Exchange 43719) behind the kit's own velocity
//!   loop, with command saturation to [−1, 1] and the kit's 0.26 s delay; each channel is a small
//!   LTI system discretised exactly by the matrix exponential.
//! - [`PlantKind::Quadrotor`]: a 6-DOF rigid body — thrust along body −z **rotated by the
//!   attitude** (the paper's Newton–Euler section never rotates thrust, so its model cannot move
//!   sideways), linear drag against the air, gravity, `ω × Iω` — flown by cascaded
//!   velocity → attitude → rate loops like an autopilot's.
//!
//! Wind enters every plant ([`Wind`]); measurement noise and latency are applied by the
//! simulator's sensor ([`SensorParams`]) on top of the plant's true state.
//!
//! Frames: NED world, m, m/s, rad. Yaw is the NED heading.

use super::rng::Rng;
use crate::control::{check_nonneg, Command, ParamError};
use crate::geometry::{body_to_world_xy, world_to_body_xy, wrap_pi, Quat, QuatExt, Vec3, Vec3Ext};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Standard gravity, m/s².
pub const GRAVITY: f64 = 9.806_65;

/// Which plant model.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlantKind {
    Lag,
    Ardrone,
    Quadrotor,
}

impl PlantKind {
    pub const ALL: [PlantKind; 3] = [PlantKind::Lag, PlantKind::Ardrone, PlantKind::Quadrotor];

    pub fn name(self) -> &'static str {
        match self {
            PlantKind::Lag => "lag",
            PlantKind::Ardrone => "ardrone",
            PlantKind::Quadrotor => "quadrotor",
        }
    }
}

/// The plant's true state.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TrueState {
    /// Position, NED, m.
    pub pos: Vec3,
    /// Velocity over ground, NED, m/s.
    pub vel: Vec3,
    /// Attitude (body → NED). Roll and pitch are zero for the `lag` plant.
    pub att: Quat,
}

impl TrueState {
    pub fn yaw(&self) -> f64 {
        self.att.yaw()
    }
}

/// Parameters of the `lag` plant.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LagParams {
    /// Velocity time constant τ, s.
    pub tau_s: f64,
    /// Per-axis saturation of the commanded velocity, m/s.
    pub max_speed: f64,
    /// Yaw-rate time constant, s.
    pub yaw_tau_s: f64,
    /// Fraction of the wind velocity that ends up as steady drift (0 = wind ignored).
    pub wind_coupling: f64,
    /// Dead time between a velocity command and the start of its response, s (default 0).
    pub delay_s: f64,
    /// Steady-state velocity per commanded velocity (default 1: the vehicle flies what it is
    /// asked; an autopilot's velocity loop without integral action flies less).
    pub gain: f64,
}

impl Default for LagParams {
    fn default() -> Self {
        LagParams {
            tau_s: 1.0,
            max_speed: 3.5,
            yaw_tau_s: 0.2,
            wind_coupling: 0.3,
            delay_s: 0.0,
            gain: 1.0,
        }
    }
}

/// Parameters of the `ardrone` plant (the transfer functions themselves are the kit's).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArdroneParams {
    /// Round-trip delay of the Wi-Fi link, s (the kit identifies 0.26 s).
    pub delay_s: f64,
    /// Kit velocity loop: pitch_cmd = −k_pitch (u_ref − u).
    pub k_pitch: f64,
    /// Kit velocity loop: roll_cmd = k_roll (v_ref − v).
    pub k_roll: f64,
    /// Fraction of the horizontal wind velocity added to the ground velocity.
    pub wind_coupling: f64,
}

impl Default for ArdroneParams {
    fn default() -> Self {
        ArdroneParams {
            delay_s: 0.26,
            k_pitch: 0.5,
            k_roll: 0.4,
            wind_coupling: 0.3,
        }
    }
}

/// Parameters of the `quadrotor` plant and its autopilot loops.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QuadrotorParams {
    /// Mass, kg.
    pub mass_kg: f64,
    /// Diagonal of the inertia tensor, kg·m².
    pub inertia: [f64; 3],
    /// Linear drag coefficient against the air-relative velocity, N/(m/s).
    pub drag: f64,
    /// Maximum total thrust over weight.
    pub thrust_to_weight: f64,
    /// Maximum tilt commanded by the velocity loop, degrees.
    pub max_tilt_deg: f64,
    /// Maximum roll/pitch rate commanded by the attitude loop, rad/s.
    pub max_rate: f64,
    /// Maximum torque per axis, N·m.
    pub max_torque: [f64; 3],
    /// Motor (thrust and torque) time constant, s.
    pub motor_tau_s: f64,
    /// Velocity loop proportional gain, 1/s.
    pub vel_p: f64,
    /// Velocity loop integral gain, 1/s².
    pub vel_i: f64,
    /// Attitude loop gain, 1/s.
    pub att_p: f64,
    /// Rate loop gain, 1/s.
    pub rate_p: f64,
}

impl Default for QuadrotorParams {
    fn default() -> Self {
        QuadrotorParams {
            mass_kg: 1.5,
            inertia: [0.029, 0.029, 0.055],
            drag: 0.35,
            thrust_to_weight: 2.0,
            max_tilt_deg: 35.0,
            max_rate: 3.5,
            max_torque: [1.5, 1.5, 0.3],
            motor_tau_s: 0.02,
            vel_p: 3.0,
            vel_i: 1.0,
            att_p: 6.0,
            rate_p: 20.0,
        }
    }
}

/// Wind: a mean plus Ornstein–Uhlenbeck gusts, NED, m/s.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindParams {
    /// Mean wind velocity, NED, m/s (the velocity of the air, not its origin).
    pub mean: [f64; 3],
    /// Standard deviation of the gusts per axis, m/s.
    pub gust_std: f64,
    /// Correlation time of the gusts, s.
    pub gust_tau_s: f64,
}

impl Default for WindParams {
    fn default() -> Self {
        WindParams {
            mean: [0.0; 3],
            gust_std: 0.0,
            gust_tau_s: 2.0,
        }
    }
}

/// What the simulated mocap and velocity estimate see.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorParams {
    /// Standard deviation of the position noise per axis, m.
    pub noise_pos_m: f64,
    /// Standard deviation of the yaw noise, rad.
    pub noise_yaw_rad: f64,
    /// Measurement latency, s.
    pub latency_s: f64,
    /// Mocap rate, Hz. With noise the velocity is estimated from these samples
    /// ([`crate::control::estimate::VelocityFilter`]); without noise the true (delayed) velocity is
    /// used, which is what the paper's simulation does.
    pub rate_hz: f64,
}

impl Default for SensorParams {
    fn default() -> Self {
        SensorParams {
            noise_pos_m: 0.0,
            noise_yaw_rad: 0.0,
            latency_s: 0.0,
            rate_hz: 120.0,
        }
    }
}

/// Everything about the simulated vehicle (`[plant]` in the config).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlantParams {
    pub kind: PlantKind,
    /// Integration step, s (`None`: 5 ms for lag/ardrone, 1 ms for the quadrotor).
    pub substep_s: Option<f64>,
    pub lag: LagParams,
    pub ardrone: ArdroneParams,
    pub quadrotor: QuadrotorParams,
    pub wind: WindParams,
    pub sensor: SensorParams,
}

impl Default for PlantParams {
    fn default() -> Self {
        PlantParams {
            kind: PlantKind::Lag,
            substep_s: None,
            lag: LagParams::default(),
            ardrone: ArdroneParams::default(),
            quadrotor: QuadrotorParams::default(),
            wind: WindParams::default(),
            sensor: SensorParams::default(),
        }
    }
}

impl PlantParams {
    pub fn substep(&self) -> f64 {
        self.substep_s.unwrap_or(match self.kind {
            PlantKind::Quadrotor => 0.001,
            _ => 0.005,
        })
    }

    /// Rejects non-finite, negative and zero-where-it-matters values, naming the key.
    pub fn validate(&self) -> Result<(), ParamError> {
        if let Some(h) = self.substep_s {
            check_nonneg("plant.substep_s", h, true)?;
            if h > 0.05 {
                return Err(ParamError::new("plant.substep_s", "must be ≤ 0.05 s"));
            }
        }
        let l = &self.lag;
        check_nonneg("plant.lag.tau_s", l.tau_s, true)?;
        check_nonneg("plant.lag.max_speed", l.max_speed, true)?;
        check_nonneg("plant.lag.yaw_tau_s", l.yaw_tau_s, true)?;
        check_nonneg("plant.lag.wind_coupling", l.wind_coupling, false)?;
        check_nonneg("plant.lag.delay_s", l.delay_s, false)?;
        if l.delay_s > 2.0 {
            return Err(ParamError::new("plant.lag.delay_s", "must be ≤ 2 s"));
        }
        check_nonneg("plant.lag.gain", l.gain, true)?;
        let a = &self.ardrone;
        check_nonneg("plant.ardrone.delay_s", a.delay_s, false)?;
        check_nonneg("plant.ardrone.k_pitch", a.k_pitch, true)?;
        check_nonneg("plant.ardrone.k_roll", a.k_roll, true)?;
        check_nonneg("plant.ardrone.wind_coupling", a.wind_coupling, false)?;
        let q = &self.quadrotor;
        check_nonneg("plant.quadrotor.mass_kg", q.mass_kg, true)?;
        for (i, v) in q.inertia.iter().enumerate() {
            check_nonneg(&format!("plant.quadrotor.inertia[{i}]"), *v, true)?;
        }
        for (i, v) in q.max_torque.iter().enumerate() {
            check_nonneg(&format!("plant.quadrotor.max_torque[{i}]"), *v, true)?;
        }
        check_nonneg("plant.quadrotor.drag", q.drag, false)?;
        check_nonneg("plant.quadrotor.thrust_to_weight", q.thrust_to_weight, true)?;
        if q.thrust_to_weight <= 1.0 {
            return Err(ParamError::new(
                "plant.quadrotor.thrust_to_weight",
                "must be > 1 (the vehicle must be able to hover)",
            ));
        }
        check_nonneg("plant.quadrotor.max_tilt_deg", q.max_tilt_deg, true)?;
        if q.max_tilt_deg >= 80.0 {
            return Err(ParamError::new(
                "plant.quadrotor.max_tilt_deg",
                "must be < 80",
            ));
        }
        check_nonneg("plant.quadrotor.max_rate", q.max_rate, true)?;
        check_nonneg("plant.quadrotor.motor_tau_s", q.motor_tau_s, false)?;
        check_nonneg("plant.quadrotor.vel_p", q.vel_p, true)?;
        check_nonneg("plant.quadrotor.vel_i", q.vel_i, false)?;
        check_nonneg("plant.quadrotor.att_p", q.att_p, true)?;
        check_nonneg("plant.quadrotor.rate_p", q.rate_p, true)?;
        let w = &self.wind;
        for (i, v) in w.mean.iter().enumerate() {
            if !v.is_finite() {
                return Err(ParamError::new(
                    format!("plant.wind.mean[{i}]"),
                    "must be a finite number",
                ));
            }
        }
        check_nonneg("plant.wind.gust_std", w.gust_std, false)?;
        check_nonneg("plant.wind.gust_tau_s", w.gust_tau_s, true)?;
        let s = &self.sensor;
        check_nonneg("plant.sensor.noise_pos_m", s.noise_pos_m, false)?;
        check_nonneg("plant.sensor.noise_yaw_rad", s.noise_yaw_rad, false)?;
        check_nonneg("plant.sensor.latency_s", s.latency_s, false)?;
        check_nonneg("plant.sensor.rate_hz", s.rate_hz, true)?;
        Ok(())
    }
}

/// The wind process.
#[derive(Clone, Debug)]
pub struct Wind {
    params: WindParams,
    gust: Vec3,
    rng: Rng,
}

impl Wind {
    pub fn new(params: WindParams, seed: u64) -> Self {
        Wind {
            params,
            gust: Vec3::zeros(),
            rng: Rng::new(seed ^ 0x5749_4E44),
        }
    }

    /// Advances the gusts by `h` seconds and returns the wind velocity, NED, m/s.
    pub fn step(&mut self, h: f64) -> Vec3 {
        let p = &self.params;
        if p.gust_std > 0.0 {
            // Exact OU discretisation: stationary standard deviation gust_std.
            let a = (-h / p.gust_tau_s).exp();
            let s = p.gust_std * (1.0 - a * a).sqrt();
            let n = Vec3::new(
                self.rng.gaussian(),
                self.rng.gaussian(),
                self.rng.gaussian(),
            );
            self.gust = a * self.gust + s * n;
        }
        Vec3::from(p.mean) + self.gust
    }
}

/// A simulated vehicle.
#[derive(Clone, Debug)]
pub enum Plant {
    Lag(LagPlant),
    Ardrone(Box<ArdronePlant>),
    Quadrotor(Box<QuadrotorPlant>),
}

impl Plant {
    /// A plant at rest (hovering) at `pos` with heading `yaw`.
    pub fn new(params: &PlantParams, pos: Vec3, yaw: f64) -> Plant {
        let h = params.substep();
        match params.kind {
            PlantKind::Lag => Plant::Lag(LagPlant::new(params.lag, pos, yaw)),
            PlantKind::Ardrone => {
                Plant::Ardrone(Box::new(ArdronePlant::new(params.ardrone, pos, yaw, h)))
            }
            PlantKind::Quadrotor => {
                Plant::Quadrotor(Box::new(QuadrotorPlant::new(params.quadrotor, pos, yaw)))
            }
        }
    }

    /// Advances `h` seconds holding the setpoint `cmd` in wind `wind` (NED, m/s).
    pub fn step(&mut self, cmd: &Command, wind: Vec3, h: f64) {
        match self {
            Plant::Lag(p) => p.step(cmd, wind, h),
            Plant::Ardrone(p) => p.step(cmd, wind, h),
            Plant::Quadrotor(p) => p.step(cmd, wind, h),
        }
    }

    pub fn state(&self) -> TrueState {
        match self {
            Plant::Lag(p) => p.state(),
            Plant::Ardrone(p) => p.state(),
            Plant::Quadrotor(p) => p.state(),
        }
    }
}

/// `τ v̇ = K·sat(u(t − θ)) + c·w − v` per axis (time constant τ, gain K, dead time θ); yaw rate
/// follows its command with a first-order lag.
#[derive(Clone, Debug)]
pub struct LagPlant {
    params: LagParams,
    pos: Vec3,
    vel: Vec3,
    yaw: f64,
    yaw_rate: f64,
    /// The plant's clock, s, and the commands not yet applied (dead time): (issued at, command).
    t: f64,
    pending: VecDeque<(f64, Vec3)>,
    /// The velocity command in effect (issued `delay_s` ago).
    applied: Vec3,
}

impl LagPlant {
    pub fn new(params: LagParams, pos: Vec3, yaw: f64) -> Self {
        LagPlant {
            params,
            pos,
            vel: Vec3::zeros(),
            yaw,
            yaw_rate: 0.0,
            t: 0.0,
            pending: VecDeque::new(),
            applied: Vec3::zeros(),
        }
    }

    /// The velocity command in effect over the next `h`: the last one issued at least
    /// `delay_s` ago (to within a step).
    fn delayed(&mut self, cmd: Vec3, h: f64) -> Vec3 {
        let delay = self.params.delay_s;
        if delay <= 0.0 {
            return cmd;
        }
        self.pending.push_back((self.t, cmd));
        while let Some(&(at, c)) = self.pending.front() {
            if at > self.t - delay + 0.5 * h {
                break;
            }
            self.applied = c;
            self.pending.pop_front();
        }
        self.applied
    }

    /// Exact zero-order-hold solution over `h`: with `e = exp(−h/τ)`,
    /// `v⁺ = u + (v − u)e` and `p⁺ = p + u h + (v − u) τ (1 − e)`.
    pub fn step(&mut self, cmd: &Command, wind: Vec3, h: f64) {
        let m = self.params.max_speed;
        let c = self.delayed(cmd.vel_ned, h);
        self.t += h;
        let p = &self.params;
        let u = p.gain * c.map(|c| c.clamp(-m, m)) + p.wind_coupling * wind;
        let e = (-h / p.tau_s).exp();
        let dv = self.vel - u;
        self.pos += h * u + (p.tau_s * (1.0 - e)) * dv;
        self.vel = u + e * dv;
        let ey = (-h / p.yaw_tau_s).exp();
        let dr = self.yaw_rate - cmd.yaw_rate;
        self.yaw = wrap_pi(self.yaw + cmd.yaw_rate * h + p.yaw_tau_s * (1.0 - ey) * dr);
        self.yaw_rate = cmd.yaw_rate + ey * dr;
    }

    pub fn state(&self) -> TrueState {
        TrueState {
            pos: self.pos,
            vel: self.vel,
            att: Quat::from_euler_angles(0.0, 0.0, self.yaw),
        }
    }
}

/// A single-input LTI system `ẋ = A x + B c`, discretised exactly for a fixed step.
#[derive(Clone, Debug)]
struct Channel {
    n: usize,
    phi: Vec<f64>,
    gamma: Vec<f64>,
    x: Vec<f64>,
}

impl Channel {
    /// `a` is n×n row-major, `b` has n entries; `h` is the step.
    fn new(a: &[f64], b: &[f64], h: f64) -> Channel {
        let n = b.len();
        // exp([[A, B], [0, 0]] h) = [[Φ, Γ], [0, 1]]
        let m = n + 1;
        let mut aug = vec![0.0; m * m];
        for i in 0..n {
            for j in 0..n {
                aug[i * m + j] = a[i * n + j] * h;
            }
            aug[i * m + n] = b[i] * h;
        }
        let e = expm(&aug, m);
        let mut phi = vec![0.0; n * n];
        let mut gamma = vec![0.0; n];
        for i in 0..n {
            phi[i * n..(i + 1) * n].copy_from_slice(&e[i * m..i * m + n]);
            gamma[i] = e[i * m + n];
        }
        Channel {
            n,
            phi,
            gamma,
            x: vec![0.0; n],
        }
    }

    fn step(&mut self, c: f64) {
        let n = self.n;
        let mut next = [0.0; 8];
        for (i, slot) in next.iter_mut().enumerate().take(n) {
            let row = &self.phi[i * n..(i + 1) * n];
            *slot = row.iter().zip(&self.x).map(|(a, x)| a * x).sum::<f64>() + self.gamma[i] * c;
        }
        self.x.copy_from_slice(&next[..n]);
    }
}

/// Matrix exponential of an m×m row-major matrix: scaling and squaring with a Taylor series.
fn expm(a: &[f64], m: usize) -> Vec<f64> {
    let norm = (0..m)
        .map(|i| (0..m).map(|j| a[i * m + j].abs()).sum::<f64>())
        .fold(0.0, f64::max);
    let mut squarings = 0;
    let mut scale = 1.0;
    while norm * scale > 0.5 {
        scale *= 0.5;
        squarings += 1;
    }
    let mul = |x: &[f64], y: &[f64]| {
        let mut r = vec![0.0; m * m];
        for i in 0..m {
            for k in 0..m {
                let xik = x[i * m + k];
                for j in 0..m {
                    r[i * m + j] += xik * y[k * m + j];
                }
            }
        }
        r
    };
    let s: Vec<f64> = a.iter().map(|v| v * scale).collect();
    let mut result = vec![0.0; m * m];
    let mut term = vec![0.0; m * m];
    for i in 0..m {
        result[i * m + i] = 1.0;
        term[i * m + i] = 1.0;
    }
    for k in 1..=18 {
        term = mul(&term, &s);
        let inv = 1.0 / k as f64;
        term.iter_mut().for_each(|t| *t *= inv);
        result.iter_mut().zip(&term).for_each(|(r, t)| *r += t);
    }
    for _ in 0..squarings {
        result = mul(&result, &result);
    }
    result
}

/// Second-order attitude TF `(b1 s + b0)/(s² + a1 s + a0)` followed by a velocity TF `k/(s + p)`
/// and an integrator (displacement), as one 4-state channel: `[x1, x2, vel, disp]`.
fn tilt_channel(b1: f64, b0: f64, a1: f64, a0: f64, k: f64, p: f64, h: f64) -> Channel {
    #[rustfmt::skip]
    let a = [
        0.0,    1.0,    0.0, 0.0,
        -a0,    -a1,    0.0, 0.0,
        k * b0, k * b1, -p,  0.0,
        0.0,    0.0,    1.0, 0.0,
    ];
    Channel::new(&a, &[0.0, 1.0, 0.0, 0.0], h)
}

/// The ARDrone 2.0 as identified by the Simulink kit, behind the kit's velocity loop.
#[derive(Clone, Debug)]
pub struct ArdronePlant {
    params: ArdroneParams,
    /// pitch/pitch_cmd = (2.514s+4.866)/(s²+3.978s+11.92), u/pitch = −6.154/(s+0.665)
    pitch: Channel,
    /// roll/roll_cmd = (1.483s+3.524)/(s²+4.268s+12.69), v/roll = 4.774/(s+0.4596)
    roll: Channel,
    /// yaw/yaw_rate_cmd = 1.265/(s+0.0059)
    yaw: Channel,
    /// height/climb_cmd = (0.153s+5.153)/(s(s+5.82))
    height: Channel,
    /// Commands in flight: (pitch, roll, yaw, climb), each in [−1, 1].
    delay: VecDeque<[f64; 4]>,
    delay_steps: usize,
    pos: Vec3,
    z0: f64,
    yaw0: f64,
    wind_xy: Vec3,
    last_climb_cmd: f64,
}

const ARDRONE_CLIMB_GAIN: f64 = 5.153 / 5.82;
const ARDRONE_YAW_GAIN: f64 = 1.265;

impl ArdronePlant {
    pub fn new(params: ArdroneParams, pos: Vec3, yaw: f64, h: f64) -> Self {
        let delay_steps = (params.delay_s / h).round() as usize;
        ArdronePlant {
            params,
            pitch: tilt_channel(2.514, 4.866, 3.978, 11.92, -6.154, 0.665, h),
            roll: tilt_channel(1.483, 3.524, 4.268, 12.69, 4.774, 0.4596, h),
            yaw: Channel::new(&[-0.0059], &[1.265], h),
            height: Channel::new(&[0.0, 1.0, 0.0, -5.82], &[0.0, 1.0], h),
            delay: std::iter::repeat_n([0.0; 4], delay_steps).collect(),
            delay_steps,
            pos,
            z0: pos.z,
            yaw0: yaw,
            wind_xy: Vec3::zeros(),
            last_climb_cmd: 0.0,
        }
    }

    fn heading(&self) -> f64 {
        wrap_pi(self.yaw0 + self.yaw.x[0])
    }

    fn body_vel(&self) -> (f64, f64) {
        (self.pitch.x[2], self.roll.x[2])
    }

    pub fn step(&mut self, cmd: &Command, wind: Vec3, h: f64) {
        let psi = self.heading();
        let (u, v) = self.body_vel();
        // The kit's velocity loop sees velocity over ground (body frame).
        let (wu, wv) = world_to_body_xy(psi, self.wind_xy.x, self.wind_xy.y);
        let (u_ref, v_ref) = world_to_body_xy(psi, cmd.vel_ned.x, cmd.vel_ned.y);
        let sat = |c: f64| {
            if c.is_finite() {
                c.clamp(-1.0, 1.0)
            } else {
                0.0
            }
        };
        let fresh = [
            sat(-self.params.k_pitch * (u_ref - (u + wu))),
            sat(self.params.k_roll * (v_ref - (v + wv))),
            sat(cmd.yaw_rate / ARDRONE_YAW_GAIN),
            sat(-cmd.vel_ned.z / ARDRONE_CLIMB_GAIN),
        ];
        self.delay.push_back(fresh);
        let c = if self.delay.len() > self.delay_steps {
            self.delay.pop_front().unwrap_or(fresh)
        } else {
            [0.0; 4]
        };
        self.pitch.x[3] = 0.0;
        self.roll.x[3] = 0.0;
        let psi0 = psi;
        self.pitch.step(c[0]);
        self.roll.step(c[1]);
        self.yaw.step(c[2]);
        self.height.step(c[3]);
        self.last_climb_cmd = c[3];
        let psi_mid = psi0 + 0.5 * wrap_pi(self.heading() - psi0);
        let (dx, dy) = body_to_world_xy(psi_mid, self.pitch.x[3], self.roll.x[3]);
        self.wind_xy = self.params.wind_coupling * Vec3::new(wind.x, wind.y, 0.0);
        self.pos.x += dx + self.wind_xy.x * h;
        self.pos.y += dy + self.wind_xy.y * h;
        let hgt = 5.153 * self.height.x[0] + 0.153 * self.height.x[1];
        self.pos.z = self.z0 - hgt;
    }

    pub fn state(&self) -> TrueState {
        let psi = self.heading();
        let (u, v) = self.body_vel();
        let (vx, vy) = body_to_world_xy(psi, u, v);
        let x2 = self.height.x[1];
        let climb = 5.153 * x2 + 0.153 * (-5.82 * x2 + self.last_climb_cmd);
        // Pitch and roll angles for logging (the kit's sign: negative pitch flies forward).
        let pitch = 4.866 * self.pitch.x[0] + 2.514 * self.pitch.x[1];
        let roll = 3.524 * self.roll.x[0] + 1.483 * self.roll.x[1];
        TrueState {
            pos: self.pos,
            vel: Vec3::new(vx + self.wind_xy.x, vy + self.wind_xy.y, -climb),
            att: Quat::from_euler_angles(roll, pitch, psi),
        }
    }
}

/// A 6-DOF quadrotor with an autopilot's cascaded loops.
#[derive(Clone, Debug)]
pub struct QuadrotorPlant {
    params: QuadrotorParams,
    pos: Vec3,
    vel: Vec3,
    att: Quat,
    /// Body rates, rad/s.
    omega: Vec3,
    /// Actual (motor-lagged) thrust, N, and torque, N·m.
    thrust: f64,
    torque: Vec3,
    /// Velocity-loop integrator, m/s².
    integ: Vec3,
    yaw_sp: f64,
}

impl QuadrotorPlant {
    pub fn new(params: QuadrotorParams, pos: Vec3, yaw: f64) -> Self {
        QuadrotorPlant {
            params,
            pos,
            vel: Vec3::zeros(),
            att: Quat::from_euler_angles(0.0, 0.0, yaw),
            omega: Vec3::zeros(),
            thrust: params.mass_kg * GRAVITY,
            torque: Vec3::zeros(),
            integ: Vec3::zeros(),
            yaw_sp: yaw,
        }
    }

    /// The autopilot: velocity → desired thrust vector → attitude → body rates → torque.
    fn autopilot(&mut self, cmd: &Command, h: f64) -> (f64, Vec3) {
        let p = &self.params;
        let m = p.mass_kg;
        let v_ref = if cmd.vel_ned.is_finite() {
            cmd.vel_ned
        } else {
            Vec3::zeros()
        };
        let err = v_ref - self.vel;
        let max_i = 3.0;
        self.integ = (self.integ + p.vel_i * h * err).map(|v| v.clamp(-max_i, max_i));
        let acc = p.vel_p * err + self.integ;
        // Desired force: m (a − g ẑ); NED, so gravity is +z and thrust points up (−z).
        let t_max = p.thrust_to_weight * m * GRAVITY;
        let mut f = m * (acc - Vec3::new(0.0, 0.0, GRAVITY));
        f.z = f.z.clamp(-t_max, -0.1 * m * GRAVITY);
        let tilt_max = p.max_tilt_deg.to_radians().tan() * (-f.z);
        let fxy = f.norm_xy();
        if fxy > tilt_max {
            let s = tilt_max / fxy;
            f.x *= s;
            f.y *= s;
        }
        let f_norm = f.norm().min(t_max);
        if cmd.yaw_rate.is_finite() {
            self.yaw_sp = wrap_pi(self.yaw_sp + cmd.yaw_rate * h);
        }
        // Desired attitude: body −z along f, heading yaw_sp (Z-Y-X Euler in the yaw frame).
        let (sy, cy) = self.yaw_sp.sin_cos();
        let n = f / f_norm.max(1e-9);
        let nx = cy * n.x + sy * n.y;
        let ny = -sy * n.x + cy * n.y;
        let roll = ny.clamp(-1.0, 1.0).asin();
        let pitch = (-nx).atan2(-n.z);
        let q_d = Quat::from_euler_angles(roll, pitch, self.yaw_sp);
        // Attitude error as a rotation vector in the body frame (shortest way).
        let q_e = self.att.inverse() * q_d;
        let s = if q_e.w < 0.0 { -2.0 } else { 2.0 };
        let mut rate_sp = p.att_p * s * Vec3::new(q_e.i, q_e.j, q_e.k);
        rate_sp.x = rate_sp.x.clamp(-p.max_rate, p.max_rate);
        rate_sp.y = rate_sp.y.clamp(-p.max_rate, p.max_rate);
        rate_sp.z = rate_sp.z.clamp(-p.max_rate, p.max_rate);
        let inertia = Vec3::from(p.inertia);
        let iw = Vec3::new(
            inertia.x * self.omega.x,
            inertia.y * self.omega.y,
            inertia.z * self.omega.z,
        );
        let de = p.rate_p * (rate_sp - self.omega);
        let tq =
            Vec3::new(inertia.x * de.x, inertia.y * de.y, inertia.z * de.z) + self.omega.cross(&iw);
        let tq = Vec3::new(
            tq.x.clamp(-p.max_torque[0], p.max_torque[0]),
            tq.y.clamp(-p.max_torque[1], p.max_torque[1]),
            tq.z.clamp(-p.max_torque[2], p.max_torque[2]),
        );
        // Thrust: the desired force projected on the current body −z axis.
        let b3 = self.att.transform_vector(&Vec3::new(0.0, 0.0, -1.0));
        let thrust = f.dot(&b3).clamp(0.0, t_max);
        (thrust, tq)
    }

    pub fn step(&mut self, cmd: &Command, wind: Vec3, h: f64) {
        let (thrust_sp, torque_sp) = self.autopilot(cmd, h);
        let p = self.params;
        let a_m = if p.motor_tau_s > 0.0 {
            1.0 - (-h / p.motor_tau_s).exp()
        } else {
            1.0
        };
        self.thrust += a_m * (thrust_sp - self.thrust);
        self.torque += a_m * (torque_sp - self.torque);
        // Translational: m v̇ = R (0,0,−T) + m g ẑ − c_d (v − w).
        let f = self
            .att
            .transform_vector(&Vec3::new(0.0, 0.0, -self.thrust))
            + Vec3::new(0.0, 0.0, p.mass_kg * GRAVITY)
            - p.drag * (self.vel - wind);
        let acc = f / p.mass_kg;
        self.pos += h * self.vel + (0.5 * h * h) * acc;
        self.vel += h * acc;
        // Rotational: I ω̇ = τ − ω × I ω.
        let inertia = Vec3::from(p.inertia);
        let iw = Vec3::new(
            inertia.x * self.omega.x,
            inertia.y * self.omega.y,
            inertia.z * self.omega.z,
        );
        let rhs = self.torque - self.omega.cross(&iw);
        let domega = Vec3::new(rhs.x / inertia.x, rhs.y / inertia.y, rhs.z / inertia.z);
        let omega_mid = self.omega + (0.5 * h) * domega;
        self.omega += h * domega;
        self.att = self.att.integrate(omega_mid, h);
    }

    pub fn state(&self) -> TrueState {
        TrueState {
            pos: self.pos,
            vel: self.vel,
            att: self.att,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd(v: Vec3, r: f64) -> Command {
        Command {
            vel_ned: v,
            yaw_rate: r,
            sanitized: false,
        }
    }

    fn run(plant: &mut Plant, c: &Command, wind: Vec3, h: f64, secs: f64) {
        for _ in 0..(secs / h).round() as usize {
            plant.step(c, wind, h);
        }
    }

    #[test]
    fn expm_matches_closed_form() {
        // exp([[0, 1], [−1, 0]] t) is a rotation by t.
        let t = 2.0;
        let e = expm(&[0.0, t, -t, 0.0], 2);
        assert!((e[0] - t.cos()).abs() < 1e-12 && (e[1] - t.sin()).abs() < 1e-12);
        assert!((e[2] + t.sin()).abs() < 1e-12 && (e[3] - t.cos()).abs() < 1e-12);
    }

    #[test]
    fn lag_is_exact_first_order() {
        let params = PlantParams::default();
        let mut p = Plant::new(&params, Vec3::zeros(), 0.0);
        run(
            &mut p,
            &cmd(Vec3::new(1.0, -2.0, 5.0), 0.0),
            Vec3::zeros(),
            0.005,
            1.0,
        );
        let s = p.state();
        let e = (-1.0f64).exp();
        // v(1) = u (1 − e^{−1}); the z command saturates at 3.5 m/s.
        assert!((s.vel.x - (1.0 - e)).abs() < 1e-12);
        assert!((s.vel.y + 2.0 * (1.0 - e)).abs() < 1e-12);
        assert!((s.vel.z - 3.5 * (1.0 - e)).abs() < 1e-12);
        // p(1) = u (t − τ (1 − e^{−t})) = u e^{−1}
        assert!((s.pos.x - e).abs() < 1e-12);
        // The step size does not matter for an exact discretisation.
        let mut q = Plant::new(&params, Vec3::zeros(), 0.0);
        run(
            &mut q,
            &cmd(Vec3::new(1.0, -2.0, 5.0), 0.0),
            Vec3::zeros(),
            0.1,
            1.0,
        );
        assert!((q.state().pos - s.pos).norm() < 1e-12);
    }

    #[test]
    fn lag_drifts_with_wind() {
        let params = PlantParams::default();
        let mut p = Plant::new(&params, Vec3::zeros(), 0.0);
        run(
            &mut p,
            &cmd(Vec3::zeros(), 0.0),
            Vec3::new(2.0, 0.0, 0.0),
            0.005,
            20.0,
        );
        assert!((p.state().vel.x - 0.6).abs() < 1e-6);
    }

    #[test]
    fn ardrone_steady_state_and_delay() {
        let params = PlantParams {
            kind: PlantKind::Ardrone,
            ..PlantParams::default()
        };
        let h = params.substep();
        let mut p = Plant::new(&params, Vec3::new(0.0, 0.0, -1.0), 0.0);
        let c = cmd(Vec3::new(1.0, 0.0, -0.5), 0.0);
        // Nothing moves during the 0.26 s delay.
        run(&mut p, &c, Vec3::zeros(), h, 0.25);
        assert!(p.state().vel.norm() < 1e-9);
        run(&mut p, &c, Vec3::zeros(), h, 40.0);
        let s = p.state();
        // Kit loop: u = 0.5·9.254·(u_ref − u), so u → 4.627/5.627 u_ref (P-only loop: an offset).
        let k = 0.5 * 6.154 * 4.866 / (11.92 * 0.665);
        assert!((s.vel.x - k / (1.0 + k)).abs() < 1e-3, "{}", s.vel.x);
        // The climb command is scaled by the kit's DC gain, so climb rate is exact.
        assert!((s.vel.z + 0.5).abs() < 1e-3, "{}", s.vel.z);
        // Forward flight pitches nose down (the kit's sign convention).
        assert!(s.att.to_euler().1 < 0.0);
    }

    #[test]
    fn ardrone_flies_in_the_heading_frame() {
        let params = PlantParams {
            kind: PlantKind::Ardrone,
            ..PlantParams::default()
        };
        let h = params.substep();
        let mut p = Plant::new(&params, Vec3::zeros(), std::f64::consts::FRAC_PI_2);
        // Heading east, commanded north: the drone rolls left and moves north.
        run(
            &mut p,
            &cmd(Vec3::new(0.5, 0.0, 0.0), 0.0),
            Vec3::zeros(),
            h,
            20.0,
        );
        let s = p.state();
        let k = 0.4 * 4.774 * 3.524 / (12.69 * 0.4596);
        assert!((s.vel.x - 0.5 * k / (1.0 + k)).abs() < 1e-3, "{:?}", s.vel);
        assert!(s.vel.y.abs() < 1e-6 && s.pos.x > 4.0, "{:?}", s);
    }

    #[test]
    fn quadrotor_hovers_tracks_and_tilts() {
        let params = PlantParams {
            kind: PlantKind::Quadrotor,
            ..PlantParams::default()
        };
        let h = params.substep();
        let start = Vec3::new(0.0, 0.0, -1.0);
        let mut p = Plant::new(&params, start, 0.0);
        run(&mut p, &cmd(Vec3::zeros(), 0.0), Vec3::zeros(), h, 2.0);
        assert!((p.state().pos - start).norm() < 1e-6, "hover drifts");
        // Thrust must be rotated by the attitude for the vehicle to move sideways.
        run(
            &mut p,
            &cmd(Vec3::new(0.0, 2.0, 0.0), 0.0),
            Vec3::zeros(),
            h,
            0.3,
        );
        let (roll, pitch, _) = p.state().att.to_euler();
        assert!(roll > 0.05, "east needs positive roll, got {roll}");
        assert!(pitch.abs() < 1e-6);
        run(
            &mut p,
            &cmd(Vec3::new(0.0, 2.0, 0.0), 0.0),
            Vec3::zeros(),
            h,
            5.0,
        );
        let s = p.state();
        assert!((s.vel.y - 2.0).abs() < 0.02, "{:?}", s.vel);
        assert!((s.pos.z + 1.0).abs() < 0.05, "altitude held: {}", s.pos.z);
        // Yaw follows the yaw-rate command, lagging by rate/att_p = 0.5/6 rad.
        run(&mut p, &cmd(Vec3::zeros(), 0.5), Vec3::zeros(), h, 2.0);
        let lag = 0.5 / params.quadrotor.att_p;
        assert!(
            (p.state().yaw() - (1.0 - lag)).abs() < 0.01,
            "{}",
            p.state().yaw()
        );
    }

    #[test]
    fn quadrotor_rejects_steady_wind() {
        let params = PlantParams {
            kind: PlantKind::Quadrotor,
            ..PlantParams::default()
        };
        let mut p = Plant::new(&params, Vec3::zeros(), 0.0);
        run(
            &mut p,
            &cmd(Vec3::zeros(), 0.0),
            Vec3::new(3.0, 0.0, 0.0),
            0.001,
            15.0,
        );
        let s = p.state();
        assert!(s.vel.norm() < 0.02, "{:?}", s.vel);
        // The air moves north (+x); holding station means thrusting south: nose up (pitch > 0).
        assert!(s.att.to_euler().1 > 0.0);
    }

    #[test]
    fn wind_gusts_have_the_configured_spread() {
        let mut w = Wind::new(
            WindParams {
                mean: [1.0, 0.0, 0.0],
                gust_std: 0.5,
                gust_tau_s: 0.5,
            },
            3,
        );
        let xs: Vec<Vec3> = (0..200_000).map(|_| w.step(0.01)).collect();
        let n = xs.len() as f64;
        let mean = xs.iter().map(|v| v.x).sum::<f64>() / n;
        let sd = (xs.iter().map(|v| (v.y).powi(2)).sum::<f64>() / n).sqrt();
        assert!((mean - 1.0).abs() < 0.05, "{mean}");
        assert!((sd - 0.5).abs() < 0.05, "{sd}");
    }

    #[test]
    fn validation_names_the_key() {
        let mut p = PlantParams::default();
        p.quadrotor.mass_kg = -1.0;
        assert_eq!(p.validate().unwrap_err().key, "plant.quadrotor.mass_kg");
        let mut p = PlantParams::default();
        p.lag.tau_s = f64::NAN;
        assert_eq!(p.validate().unwrap_err().key, "plant.lag.tau_s");
    }
}
