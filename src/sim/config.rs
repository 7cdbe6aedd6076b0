//! `fieldpilot sim`'s configuration: TOML → validated [`SimConfig`] (every key checked, errors
//! naming it; loaded by `crate::config::load`).

use super::plant::PlantParams;
use super::scenario::ScenarioParams;
use crate::control::goal::YawGains;
use crate::control::{Fence, Gains, Limits, ParamError, SafeParams};
use serde::{Deserialize, Serialize};

/// Simulation timing and bookkeeping (`[sim]`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimParams {
    /// Controller period, s (the paper's 0.065 s).
    pub period_s: f64,
}

impl Default for SimParams {
    fn default() -> Self {
        SimParams { period_s: 0.065 }
    }
}

/// Everything `fieldpilot sim` reads. The defaults are DESIGN.md's reproduction parameters.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// ePFC/PFC gains.
    pub controller: Gains,
    /// Options of `epfc-safe`.
    pub safe: SafeParams,
    /// Output saturation.
    pub limits: Limits,
    /// Yaw loop.
    pub yaw: YawGains,
    /// Optional box geofence.
    pub fence: Option<Fence>,
    /// Vehicle model, wind, sensor.
    pub plant: PlantParams,
    pub sim: SimParams,
    pub scenario: ScenarioParams,
}

impl SimConfig {
    // (loaded from TOML by `SimConfig::from_toml_str` and `SimConfig::load`, in
    // `crate::config::load`)

    /// Range checks every value, naming the first offending key.
    pub fn validate(&self) -> Result<(), ParamError> {
        self.controller.validate("controller")?;
        self.safe.validate("safe")?;
        self.limits.validate("limits")?;
        crate::control::check_nonneg("yaw.k_psi", self.yaw.k_psi, false)?;
        crate::control::check_nonneg("yaw.deadband_m", self.yaw.deadband_m, false)?;
        if let Some(f) = &self.fence {
            f.validate("fence")?;
        }
        self.plant.validate()?;
        crate::control::check_nonneg("sim.period_s", self.sim.period_s, true)?;
        if self.sim.period_s > 1.0 {
            return Err(ParamError::new("sim.period_s", "must be ≤ 1 s"));
        }
        if self.plant.substep() > self.sim.period_s {
            return Err(ParamError::new(
                "plant.substep_s",
                "must not be longer than sim.period_s",
            ));
        }
        self.scenario.validate()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_an_empty_file_gives_them() {
        let cfg = SimConfig::from_toml_str("").unwrap();
        assert_eq!(cfg, SimConfig::default());
        assert_eq!(cfg.controller.lambda1, 3.0);
        assert_eq!(cfg.sim.period_s, 0.065);
    }

    #[test]
    fn values_are_read() {
        let cfg = SimConfig::from_toml_str(
            "[controller]\nlambda1 = 2.0\ngate = \"literal\"\n[plant]\nkind = \"quadrotor\"\n\
             [plant.quadrotor]\nmass_kg = 2.5\n[sim]\nperiod_s = 0.02\n",
        )
        .unwrap();
        assert_eq!(cfg.controller.lambda1, 2.0);
        assert_eq!(cfg.controller.gate, crate::control::RepulsionGate::Literal);
        assert_eq!(cfg.plant.quadrotor.mass_kg, 2.5);
        assert_eq!(cfg.sim.period_s, 0.02);
    }

    fn err_key(src: &str) -> String {
        let e = SimConfig::from_toml_str(src).unwrap_err();
        assert!(e.to_string().contains(e.key().unwrap_or("?")), "{e}");
        e.key().unwrap_or("<none>").to_string()
    }

    #[test]
    fn bad_values_name_their_key() {
        assert_eq!(
            err_key("[controller]\nlambda2 = -1.0\n"),
            "controller.lambda2"
        );
        assert_eq!(err_key("[controller]\np_star = 0.0\n"), "controller.p_star");
        assert_eq!(err_key("[controller]\neta1 = nan\n"), "controller.eta1");
        assert_eq!(
            err_key("[controller]\nlambda9 = 1.0\n"),
            "controller.lambda9"
        );
        assert_eq!(
            err_key("[controller]\nlambda1 = \"fast\"\n"),
            "controller.lambda1"
        );
        assert_eq!(
            err_key("[plant.lag]\ntau_s = inf\n[sim]\nperiod_s = 0.1\n"),
            "plant.lag.tau_s"
        );
        assert_eq!(err_key("[sim]\nperiod_s = -0.065\n"), "sim.period_s");
        assert_eq!(err_key("[nonsense]\nx = 1\n"), "nonsense");
    }
}
