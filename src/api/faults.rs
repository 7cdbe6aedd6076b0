//! `POST /mock/faults`: the mock lab's fault injection, for failsafe drills without hardware.

use super::Running;
use super::*;
use crate::openapi::Schema;
use axum::body::Bytes;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::Json;
use serde::Deserialize;
use serde_json::{json, Value};

#[derive(Deserialize)]
#[serde(deny_unknown_fields, rename_all = "snake_case")]
pub(super) enum FaultKind {
    /// The body is reported untracked by the rig (the vehicle: mocap lost; the wand: target lost).
    MocapDropout,
    /// The mock vehicle goes silent both ways (a Wi-Fi drop-out).
    LinkOutage,
    /// The pilot flips the RC mode switch to position hold: the vehicle leaves offboard/guided
    /// by itself (`duration_s` is not used).
    RcModeSwitch,
    /// The vehicle denies take-offs for `duration_s` (a failing pre-flight check).
    RefuseTakeoff,
    /// The daemon's own control loop hangs for `duration_s` (target `"loop"`): its thread
    /// blocks, as on a bug or a stuck system call, and the links' watchdog holds the vehicles,
    /// then lands them.
    LoopStall,
}

crate::api_type! {
    /// `POST /mock/faults`.
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    pub(super) struct FaultBody {
        fault: FaultKind,
        /// A body name (mocap_dropout) or a vehicle name (link_outage).
        target: String,
        duration_s: f64,
    }
}

impl Schema for FaultKind {
    fn schema() -> Value {
        json!({"type": "string", "enum": ["mocap_dropout", "link_outage", "rc_mode_switch", "refuse_takeoff", "loop_stall"]})
    }
}

/// `POST /mock/faults`: injects a fault into the in-process mock lab (failsafe drills).
pub(super) async fn mock_fault(
    State(st): State<Running>,
    headers: HeaderMap,
    body: Bytes,
) -> Result<Json<Value>, ApiError> {
    authorize(&st, &headers)?;
    let f: FaultBody = parse(&body)?;
    let Some(lab) = &st.mock else {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            "no_mock_lab",
            "faults can only be injected into the mock lab",
        ));
    };
    if !(f.duration_s.is_finite() && f.duration_s > 0.0 && f.duration_s <= FAULT_DURATION_MAX_S) {
        return Err(ApiError::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid",
            "duration_s must be more than 0 and at most 60 s",
        ));
    }
    let unknown = |what: &str| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            "unknown_target",
            format!("the mock lab has no {what} {:?}", f.target),
        )
    };
    match f.fault {
        FaultKind::LoopStall => {
            if f.target != "loop" {
                return Err(ApiError::new(
                    StatusCode::NOT_FOUND,
                    "unknown_target",
                    format!("a loop stall's target is \"loop\", not {:?}", f.target),
                ));
            }
            st.supervisor.stall_loop(f.duration_s);
        }
        FaultKind::MocapDropout => {
            if !lab.bodies.contains(&f.target) {
                return Err(unknown("body"));
            }
            let until = st.base.elapsed().as_secs_f64() + f.duration_s;
            if let Ok(mut h) = lab.hidden.lock() {
                h.push((f.target.clone(), until));
            }
        }
        FaultKind::LinkOutage | FaultKind::RcModeSwitch | FaultKind::RefuseTakeoff => {
            let Some((_, v)) = lab.vehicles.iter().find(|(n, _)| *n == f.target) else {
                return Err(unknown("vehicle"));
            };
            let d = std::time::Duration::from_secs_f64(f.duration_s);
            match f.fault {
                FaultKind::LinkOutage => v.outage(d),
                FaultKind::RcModeSwitch => {
                    v.rc_switch_to_hold();
                }
                _ => {
                    v.refuse_takeoff(true);
                    let v = v.clone();
                    tokio::spawn(async move {
                        tokio::time::sleep(d).await;
                        v.refuse_takeoff(false);
                    });
                }
            }
        }
    }
    tracing::warn!(target_name = %f.target, duration_s = f.duration_s, "mock lab: fault injected");
    Ok(Json(
        json!({"injected": true, "target": f.target, "duration_s": f.duration_s}),
    ))
}
