//! `POST /vehicles/{name}/gains`: new `epfc-safe` gains for one vehicle, on request only —
//! the ones the vehicle's last in-flight identification derived (`{"source": "identify"}`), or
//! given outright. Taken while the vehicle is landed or hovering, never in a manoeuvre; a fit
//! that could not support gains (no model, or no gains within the margins) gives none to apply.
//! `GET …/gains` answers the gains in force and where they came from. Each change is logged,
//! counted with the API's requests, and recorded (`/vehicles/NAME/gains`, which `fieldpilot
//! replay` applies again).

use super::commands::command;
use super::{authorize, parse, ApiError, Running};
use crate::supervisor::tick::{Operator, Tuning};
use axum::body::Bytes;
use axum::extract::{Path, State};
use axum::http::{HeaderMap, StatusCode};
use axum::Json;
use serde::Deserialize;
use serde_json::{json, Value};

crate::api_type! {
    /// `POST …/gains`: `{"source": "identify"}` (the gains the vehicle's last identification
    /// derived, for its horizontal group, which the obstacles' avoidance acts in), or the four
    /// gains.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub(super) struct GainsBody {
        /// `identify`, or absent with the four gains given.
        #[serde(default)]
        source: Option<String>,
        #[serde(default)]
        lambda1: Option<f64>,
        #[serde(default)]
        damping_ratio: Option<f64>,
        #[serde(default)]
        lag_s: Option<f64>,
        #[serde(default)]
        plant_gain: Option<f64>,
        /// Optional with the four: the approach-rate repulsion (unchanged when absent).
        #[serde(default)]
        eta3: Option<f64>,
    }
}

fn invalid(why: impl Into<String>) -> ApiError {
    ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid", why.into())
}

fn unknown(name: &str) -> ApiError {
    ApiError::new(
        StatusCode::NOT_FOUND,
        "unknown_vehicle",
        format!("no vehicle named {name:?}"),
    )
}

/// The gains the configuration gives `name` (`None`: it does not fly `epfc-safe`).
fn configured(st: &Running, name: &str) -> Result<Option<Value>, ApiError> {
    let v = st.lab["vehicles"]
        .as_array()
        .and_then(|a| a.iter().find(|v| v["name"] == name))
        .ok_or_else(|| unknown(name))?;
    Ok(v.get("gains").filter(|g| !g.is_null()).cloned())
}

/// What `identify` derived for `name`, or why there is nothing to apply.
fn identified(st: &Running, name: &str) -> Result<Tuning, ApiError> {
    let none = |why: String| ApiError::new(StatusCode::CONFLICT, "no_identified_gains", why);
    let runs = st
        .identify
        .lock()
        .map_err(|_| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", "state lock"))?;
    let Some(run) = runs.get(name) else {
        return Err(none(format!(
            "{name} has not flown an identification (POST …/identify)"
        )));
    };
    if run["state"] != "done" {
        return Err(none(format!(
            "{name}'s identification is {}, not done",
            run["state"]
        )));
    }
    let group = &run["horizontal"];
    let g = &group["gains"];
    if g.is_null() {
        let why = group["identified"]["refused"]
            .as_str()
            .map(str::to_string)
            .unwrap_or_else(|| "no gains keep the margins on the model".into());
        return Err(none(format!(
            "{name}'s identification gives no gains to apply: {why}"
        )));
    }
    serde_json::from_value(json!({
        "lambda1": g["lambda1"], "damping_ratio": g["damping_ratio"],
        "lag_s": g["lag_s"], "plant_gain": g["plant_gain"], "eta3": g["eta3"],
    }))
    .map_err(|e| none(format!("{name}'s identification's gains: {e}")))
}

pub(super) async fn apply(
    State(st): State<Running>,
    Path(name): Path<String>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    let b: GainsBody = parse(&body)?;
    let before = in_force(&st, &name)?;
    let given = [b.lambda1, b.damping_ratio, b.lag_s, b.plant_gain];
    let (t, source) =
        match (b.source.as_deref(), given) {
            (Some("identify"), [None, None, None, None]) if b.eta3.is_none() => {
                (identified(&st, &name)?, "identify")
            }
            (Some("identify"), _) => {
                return Err(invalid(
                    "either {\"source\": \"identify\"} or the four gains, not both",
                ))
            }
            (Some(other), _) => {
                return Err(invalid(format!(
                    "source {other:?}: the only source is \"identify\""
                )))
            }
            (None, [Some(lambda1), Some(damping_ratio), Some(lag_s), Some(plant_gain)]) => (
                Tuning {
                    lambda1,
                    damping_ratio,
                    lag_s,
                    plant_gain,
                    eta3: b.eta3,
                },
                "request",
            ),
            (None, _) => return Err(invalid(
                "give lambda1, damping_ratio, lag_s and plant_gain, or {\"source\": \"identify\"}",
            )),
        };
    // η3 not given: the one in force stays, and is said.
    let mut t = t;
    if t.eta3.is_none() {
        t.eta3 = before["gains"]["eta3"].as_f64();
    }
    let _ = command(&st, &name, Operator::Tune(t)).await?;
    tracing::info!(
        vehicle = name,
        source,
        lambda1 = t.lambda1,
        damping_ratio = t.damping_ratio,
        lag_s = t.lag_s,
        plant_gain = t.plant_gain,
        eta3 = t.eta3,
        "gains applied on request"
    );
    let now = json!({
        "vehicle": name, "source": source, "gains": t,
        "applied_unix_s": std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0),
    });
    if let Ok(mut applied) = st.gains.lock() {
        applied.insert(name.clone(), now.clone());
    }
    let mut answer = now;
    answer["previous"] = before;
    Ok(Json(answer))
}

/// The gains in force: the last applied, else the configuration's.
fn in_force(st: &Running, name: &str) -> Result<Value, ApiError> {
    let configured = configured(st, name)?;
    let applied = st
        .gains
        .lock()
        .map_err(|_| ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "busy", "state lock"))?
        .get(name)
        .cloned();
    Ok(applied.unwrap_or_else(
        || json!({"vehicle": name, "source": "configuration", "gains": configured}),
    ))
}

pub(super) async fn state(
    State(st): State<Running>,
    Path(name): Path<String>,
) -> Result<Json<Value>, ApiError> {
    in_force(&st, &name).map(Json)
}
