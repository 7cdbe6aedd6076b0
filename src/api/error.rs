//! The API's error body: `{"error": "<code>", "message": "…"}` and its status code, and the
//! mapping of the supervisor's typed errors to it.

use crate::supervisor::machine::Refusal;
use crate::supervisor::tick::{RequestError, VehicleFailure};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use serde_json::json;

/// An API error: status and JSON body (and, for the daemon's own passing states, when to try
/// again).
pub struct ApiError {
    pub(super) status: StatusCode,
    pub(super) code: &'static str,
    pub(super) message: String,
    /// `Retry-After`, s: only on a 503 for a state of the daemon's own that passes by itself.
    retry_after_s: Option<u32>,
}

impl ApiError {
    pub(super) fn new(
        status: StatusCode,
        code: &'static str,
        message: impl Into<String>,
    ) -> ApiError {
        ApiError {
            status,
            code,
            message: message.into(),
            retry_after_s: None,
        }
    }

    /// A 503 for the daemon's own passing state, with `Retry-After`.
    pub(super) fn retry_after(
        code: &'static str,
        message: impl Into<String>,
        secs: u32,
    ) -> ApiError {
        ApiError {
            retry_after_s: Some(secs),
            ..ApiError::new(StatusCode::SERVICE_UNAVAILABLE, code, message)
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut r = (
            self.status,
            Json(json!({"error": self.code, "message": self.message})),
        )
            .into_response();
        if let Some(s) = self.retry_after_s {
            r.headers_mut()
                .insert(axum::http::header::RETRY_AFTER, s.into());
        }
        r
    }
}

impl From<RequestError> for ApiError {
    fn from(e: RequestError) -> ApiError {
        let msg = e.to_string();
        match e {
            RequestError::UnknownVehicle(_) => {
                ApiError::new(StatusCode::NOT_FOUND, "unknown_vehicle", msg)
            }
            RequestError::Refused(Refusal::WrongState { .. }) => {
                ApiError::new(StatusCode::CONFLICT, "wrong_state", msg)
            }
            RequestError::Refused(Refusal::Invalid(_)) => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid", msg)
            }
            RequestError::Refused(Refusal::NoLink) => {
                ApiError::new(StatusCode::CONFLICT, "no_link", msg)
            }
            RequestError::Refused(Refusal::NoMocap) => {
                ApiError::new(StatusCode::CONFLICT, "no_mocap", msg)
            }
            RequestError::Refused(Refusal::TargetNotTracked) => {
                ApiError::new(StatusCode::CONFLICT, "target_not_tracked", msg)
            }
            RequestError::Refused(Refusal::UnknownTarget { .. }) => {
                ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "unknown_target", msg)
            }
            RequestError::Refused(Refusal::Settling { retry_after_s, .. }) => {
                ApiError::retry_after("settling", msg, retry_after_s)
            }
            RequestError::Vehicle(_) | RequestError::Command { .. } => match e.vehicle_failure() {
                Some(VehicleFailure::TimedOut) => {
                    ApiError::new(StatusCode::GATEWAY_TIMEOUT, "vehicle_timeout", msg)
                }
                Some(VehicleFailure::NoLink) => ApiError::new(StatusCode::CONFLICT, "no_link", msg),
                _ => ApiError::new(StatusCode::CONFLICT, "vehicle_refused", msg),
            },
            RequestError::ModeNotReported { .. } => {
                ApiError::new(StatusCode::GATEWAY_TIMEOUT, "vehicle_mode_unconfirmed", msg)
            }
            RequestError::Superseded => ApiError::new(StatusCode::CONFLICT, "superseded", msg),
        }
    }
}

crate::api_type! {
    /// `{"error": "<code>", "message": "…"}`.
    #[derive(Serialize)]
    pub(super) struct ErrorBody {
        error: String,
        message: String,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn answer(r: Refusal) -> (u16, Option<String>) {
        let resp = ApiError::from(RequestError::Refused(r)).into_response();
        let retry = resp
            .headers()
            .get(axum::http::header::RETRY_AFTER)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        (resp.status().as_u16(), retry)
    }

    #[test]
    fn only_the_daemons_own_passing_state_is_a_503_and_it_says_when_to_retry() {
        let settling = Refusal::Settling {
            why: "the vehicle has not had its mocap pose for a second yet",
            retry_after_s: 1,
        };
        assert_eq!(answer(settling), (503, Some("1".into())));
        // The vehicle's state, or the client's mistake: 4xx, nothing to retry after.
        for (r, want) in [
            (Refusal::NoLink, 409),
            (Refusal::NoMocap, 409),
            (Refusal::TargetNotTracked, 409),
            (
                Refusal::UnknownTarget {
                    name: String::new(),
                    known: vec!["wand".into()],
                },
                422,
            ),
        ] {
            assert_eq!(answer(r), (want, None));
        }
    }
}
