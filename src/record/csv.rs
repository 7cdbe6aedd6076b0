//! Flight logs from a recording: `fieldpilot export csv`, and `fieldpilot report FILE.mcap`.
//! Each vehicle's recorded steps, cut into flights as the daemon cuts its CSV logs (from the
//! take-off to the landing), written as the same CSV (`crate::flightlog`): a row a step.

use super::read::{vec3_of, Recording};
use crate::flightlog::{FlightLog, Row};
use std::path::{Path, PathBuf};

const MODES: [&str; 7] = [
    "disconnected",
    "landed",
    "taking_off",
    "hovering",
    "tracking",
    "landing",
    "failsafe",
];

/// A recorded step as a flight-log row (`None`: not a step record).
pub fn row_of(step: &serde_json::Value) -> Option<Row> {
    let mode = step["mode"].as_str()?;
    let mode = MODES
        .iter()
        .find(|m| **m == mode)
        .copied()
        .unwrap_or("unknown");
    Some(Row {
        t_s: step["t_s"].as_f64()?,
        mode,
        pos: vec3_of(&step["position_ned"]),
        vel: vec3_of(&step["velocity_ned"]),
        yaw: step["yaw_rad"].as_f64(),
        goal: vec3_of(&step["goal_ned"]),
        setpoint: vec3_of(&step["setpoint_ned"]),
        nearest_obstacle_m: step["nearest_obstacle_m"].as_f64(),
        mocap_age_s: step["mocap_age_s"].as_f64(),
        link_connected: step["link_connected"].as_bool().unwrap_or(false),
    })
}

/// Writes one CSV (and its `.json`) per flight of each vehicle into `dir`; their paths.
pub fn export(rec: &Recording, dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let config: serde_json::Value = rec
        .metadata
        .get("fieldpilot")
        .and_then(|m| m.get("config"))
        .and_then(|c| serde_json::from_str(c).ok())
        .unwrap_or(serde_json::Value::Null);
    let mut out = Vec::new();
    let vehicles: Vec<String> = rec
        .channels
        .keys()
        .filter_map(|t| t.strip_prefix("/vehicles/")?.strip_suffix("/step"))
        .map(str::to_string)
        .collect();
    for v in vehicles {
        let topic = format!("/vehicles/{v}/step");
        let mut open: Option<FlightLog> = None;
        for m in rec.messages.iter().filter(|m| m.topic == topic) {
            let Some(row) = serde_json::from_slice(&m.data)
                .ok()
                .as_ref()
                .and_then(row_of)
            else {
                continue;
            };
            if open.is_none() && row.mode == "taking_off" {
                open = Some(FlightLog::create_at(
                    dir,
                    &v,
                    m.log_ns / 1_000_000_000,
                    &serde_json::json!({ "recorded": config }),
                )?);
            }
            // The daemon closes the log as the vehicle lands (the landed step is not in it).
            if row.mode == "landed" {
                if let Some(log) = open.take() {
                    out.push(log.close()?);
                }
            }
            if let Some(log) = open.as_mut() {
                log.row(&row)?;
            }
        }
        if let Some(log) = open.take() {
            out.push(log.close()?);
        }
    }
    Ok(out)
}
