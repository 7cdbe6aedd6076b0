//! The API's error body: `{"error": "<code>", "message": "…"}` and its status code, and the
//! mapping of the supervisor's typed errors to it.

use crate::supervisor::machine::Refusal;
use crate::supervisor::tick::{RequestError, VehicleFailure};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use serde_json::json;

/// An API error: status and JSON body.
pub struct ApiError {
    status: StatusCode,
    code: &'static str,
    message: String,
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
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        (
            self.status,
            Json(json!({"error": self.code, "message": self.message})),
        )
            .into_response()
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
            RequestError::Refused(Refusal::Unavailable(_)) => {
                ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "unavailable", msg)
            }
            RequestError::Vehicle(_) | RequestError::Command { .. } => match e.vehicle_failure() {
                Some(VehicleFailure::TimedOut) => {
                    ApiError::new(StatusCode::GATEWAY_TIMEOUT, "vehicle_timeout", msg)
                }
                Some(VehicleFailure::NoLink) => {
                    ApiError::new(StatusCode::SERVICE_UNAVAILABLE, "no_link", msg)
                }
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
