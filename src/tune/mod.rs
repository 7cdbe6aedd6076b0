//! Gains for any airframe: the vehicle's velocity loop identified from its own flight
//! ([`identify`]), read from a flight log ([`data`]); `fieldpilot identify` ([`identify_log`]).

pub mod data;
pub mod flight;
pub mod gains;
pub mod identify;

use identify::{Identified, Segment};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// One axis group's identification in a flight log, and its plot.
#[derive(Clone, Debug, Serialize)]
pub struct GroupResult {
    pub group: &'static str,
    #[serde(flatten)]
    pub identified: Identified,
    /// Measured against modelled velocity (the segment with the most excitation).
    pub plot: Option<PathBuf>,
}

/// `fieldpilot identify LOG`: each axis group of the flight log identified, with a plot beside
/// the log (`LOG.identify-GROUP.svg`) for every model found.
pub fn identify_log(log: &Path) -> anyhow::Result<Vec<GroupResult>> {
    let text =
        std::fs::read_to_string(log).map_err(|e| anyhow::anyhow!("{}: {e}", log.display()))?;
    let axes = data::axis_segments(&text).map_err(|e| anyhow::anyhow!("{}: {e}", log.display()))?;
    let mut out = Vec::new();
    for (group, members) in data::GROUPS {
        let segs: Vec<Segment> = members
            .iter()
            .flat_map(|&a| axes[a].iter().cloned())
            .collect();
        let identified = identify::identify(&segs);
        let plot = match &identified.model {
            Some(m) => {
                let spread = |s: &Segment| {
                    let n = s.len().max(1) as f64;
                    let mean = s.iter().map(|x| x.1).sum::<f64>() / n;
                    s.iter().map(|x| (x.1 - mean).powi(2)).sum::<f64>()
                };
                let best = segs.iter().max_by(|a, b| spread(a).total_cmp(&spread(b)));
                match best {
                    Some(seg) => {
                        let path = log.with_extension(format!("identify-{group}.svg"));
                        let title = format!(
                            "{group}: τ {:.3} s, dead time {:.3} s, gain {:.2}, fit {:.1} %",
                            m.tau_s, m.dead_time_s, m.gain, m.fit_pct
                        );
                        crate::plot::response(&path, &title, seg, &identify::simulate(m, seg))?;
                        Some(path)
                    }
                    None => None,
                }
            }
            None => None,
        };
        out.push(GroupResult {
            group,
            identified,
            plot,
        });
    }
    Ok(out)
}

/// What `fieldpilot sim --tune` found and set.
#[derive(Clone, Debug, Serialize)]
pub struct SimTuning {
    pub horizontal: Identified,
    pub vertical: Identified,
    pub gains: gains::Tuned,
}

/// Identifies the simulator's plant from a simulated identification flight and sets the gains
/// derived from its horizontal response in `cfg` (λ1, and `[safe]`'s damping ratio, lag and
/// plant gain). The error says why no gains were derived.
pub fn tune_sim(cfg: &mut crate::sim::config::SimConfig) -> Result<SimTuning, String> {
    let [n, e, d] = crate::sim::run::identification_flight(cfg);
    let horizontal = identify::identify(&[n, e]);
    let vertical = identify::identify(&[d]);
    let Some(model) = horizontal.model else {
        return Err(format!(
            "the identification flight did not identify the horizontal response: {}",
            horizontal.refused.clone().unwrap_or_default()
        ));
    };
    let Some(g) = gains::derive(&model, cfg.sim.period_s) else {
        return Err(format!(
            "no gains keep the margins on τ {:.3} s, dead time {:.3} s, gain {:.2}",
            model.tau_s, model.dead_time_s, model.gain
        ));
    };
    cfg.controller.lambda1 = g.lambda1;
    cfg.controller.eta3 = g.eta3;
    cfg.safe.damping_ratio = Some(g.damping_ratio);
    cfg.safe.lag_s = g.lag_s;
    cfg.safe.plant_gain = g.plant_gain;
    Ok(SimTuning {
        horizontal,
        vertical,
        gains: g,
    })
}

#[cfg(test)]
mod tests {
    use crate::control::ControllerKind;
    use crate::sim::config::SimConfig;
    use crate::sim::plant::PlantKind;
    use crate::sim::run::run;
    use crate::sim::scenario::{Scenario, ScenarioKind};

    /// A closed-loop flight of the paper's course (no identification manoeuvre: the
    /// controller's own setpoints are the input) identifies the `lag` plant's time constant,
    /// dead time and gain within 10 %.
    #[test]
    fn the_paper_course_in_closed_loop_identifies_the_lag_plant() {
        for (tau, delay, gain) in [(0.5, 0.05, 0.9), (0.2, 0.0, 1.2), (0.8, 0.08, 0.7)] {
            let mut cfg = SimConfig::default();
            cfg.plant.kind = PlantKind::Lag;
            cfg.plant.lag.tau_s = tau;
            cfg.plant.lag.delay_s = delay;
            cfg.plant.lag.gain = gain;
            let sc = Scenario::build(ScenarioKind::Paper, &cfg.scenario);
            let r = run(&cfg, &sc, ControllerKind::EpfcSafe);
            let segs: Vec<super::identify::Segment> = (0..2)
                .map(|a| {
                    r.log
                        .iter()
                        .map(|s| (s.t_s, s.cmd.vel_ned[a], s.vel[a]))
                        .collect()
                })
                .collect();
            let id = super::identify::identify(&segs);
            let m = id.model.unwrap_or_else(|| panic!("{:?}", id.refused));
            assert!((m.tau_s - tau).abs() <= 0.1 * tau, "{m:?} for τ {tau}");
            assert!((m.gain - gain).abs() <= 0.1 * gain, "{m:?} for K {gain}");
            assert!(
                (m.dead_time_s - delay).abs() <= (0.1 * delay).max(0.005),
                "{m:?} for θ {delay}"
            );
        }
    }
}
