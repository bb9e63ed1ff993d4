//! The REST API's one error type: every refusal is a status and a JSON body
//! `{"error": {"code", "message", "field"?}}`. Bad input is a 400 naming the field, never a 500;
//! 500 bodies say only "internal error" and the details go to the log.

use crate::auth::{AuthError, FAILURE_WINDOW};
use crate::robot::RobotError;
use axum::Json;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

/// An error response.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ErrorBody {
    /// What went wrong.
    pub error: ErrorDetail,
}

/// What went wrong, in words a person can act on.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// A stable code: `malformed_json`, `invalid_argument`, `unsupported_media_type`,
    /// `payload_too_large`, `unauthenticated`, `forbidden`, `rate_limited`, `not_found`,
    /// `method_not_allowed`, `conflict`, `refused`, `no_lease`, `infeasible`, `not_simulated`,
    /// `busy`, `timeout`, `not_ready` or `internal`.
    pub code: String,
    /// What is wrong and what to do.
    pub message: String,
    /// The input at fault (`height_mm`, `from.kind`, `id`, `body` …), for bad input.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

/// A refused request.
#[derive(Debug)]
pub struct ApiError {
    status: StatusCode,
    code: &'static str,
    message: String,
    field: Option<String>,
    /// For 5xx: what happened, for the log only.
    detail: Option<String>,
}

impl ApiError {
    /// An error with a status, a code and a message.
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        Self {
            status,
            code,
            message: message.into(),
            field: None,
            detail: None,
        }
    }

    /// Bad input: 400 naming the field.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        let field = field.into();
        Self {
            message: format!("{field}: {}", message.into()),
            field: Some(field),
            ..Self::new(StatusCode::BAD_REQUEST, "invalid_argument", "")
        }
    }

    /// A body that is not JSON: 400.
    pub fn malformed(message: impl Into<String>) -> Self {
        Self {
            field: Some("body".into()),
            ..Self::new(StatusCode::BAD_REQUEST, "malformed_json", message)
        }
    }

    /// Something inside failed: 500 with an opaque body; `detail` goes to the log.
    pub fn internal(detail: impl Into<String>) -> Self {
        Self {
            detail: Some(detail.into()),
            ..Self::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                "internal error",
            )
        }
    }

    /// A record or route that does not exist: 404.
    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, "not_found", message)
    }

    /// The status.
    pub fn status(&self) -> StatusCode {
        self.status
    }

    /// The code.
    pub fn code(&self) -> &'static str {
        self.code
    }

    /// The message.
    pub fn message(&self) -> &str {
        &self.message
    }

    /// The field at fault, if any.
    pub fn field(&self) -> Option<&str> {
        self.field.as_deref()
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} {}: {}",
            self.status.as_u16(),
            self.code,
            self.message
        )
    }
}

impl From<RobotError> for ApiError {
    fn from(e: RobotError) -> Self {
        match e {
            RobotError::Invalid { field, message } => Self::invalid(field, message),
            RobotError::NotFound { .. } => Self::not_found(e.to_string()),
            RobotError::Conflict(m) => Self::new(StatusCode::CONFLICT, "conflict", m),
            RobotError::Refused(c) => Self::new(StatusCode::CONFLICT, "refused", c.to_string()),
            RobotError::NoLease(m) => Self::new(StatusCode::CONFLICT, "no_lease", m),
            RobotError::Infeasible(m) => Self::new(StatusCode::CONFLICT, "infeasible", m),
            RobotError::NotReady(m) => Self::new(StatusCode::CONFLICT, "not_ready", m),
            RobotError::Forbidden(m) => Self::new(StatusCode::FORBIDDEN, "forbidden", m),
            RobotError::NotSimulated => {
                Self::new(StatusCode::CONFLICT, "not_simulated", e.to_string())
            }
            RobotError::Busy => Self::new(StatusCode::SERVICE_UNAVAILABLE, "busy", e.to_string()),
            RobotError::Abandoned(m) => Self::new(StatusCode::SERVICE_UNAVAILABLE, "abandoned", m),
            RobotError::TooManyPlans { .. } => Self::new(
                StatusCode::TOO_MANY_REQUESTS,
                "too_many_plans",
                e.to_string(),
            ),
            RobotError::Internal(d) => Self::internal(d),
        }
    }
}

impl From<crate::db::DbError> for ApiError {
    fn from(e: crate::db::DbError) -> Self {
        RobotError::from(e).into()
    }
}

impl From<AuthError> for ApiError {
    fn from(e: AuthError) -> Self {
        match e {
            AuthError::Unauthenticated => {
                Self::new(StatusCode::UNAUTHORIZED, "unauthenticated", e.to_string())
            }
            AuthError::Forbidden { .. } => {
                Self::new(StatusCode::FORBIDDEN, "forbidden", e.to_string())
            }
            AuthError::RateLimited => {
                Self::new(StatusCode::TOO_MANY_REQUESTS, "rate_limited", e.to_string())
            }
            AuthError::Db(d) => Self::internal(format!("authenticating: {d}")),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.status.is_server_error() {
            match &self.detail {
                Some(d) => {
                    tracing::error!(status = self.status.as_u16(), code = self.code, detail = %d, "request failed")
                }
                None => {
                    tracing::warn!(status = self.status.as_u16(), code = self.code, message = %self.message, "request not served")
                }
            }
        }
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code.to_string(),
                message: self.message,
                field: self.field,
            },
        };
        let mut response = (self.status, Json(body)).into_response();
        let headers = response.headers_mut();
        match self.status {
            StatusCode::UNAUTHORIZED => {
                headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            StatusCode::TOO_MANY_REQUESTS => {
                headers.insert(
                    header::RETRY_AFTER,
                    HeaderValue::from(FAILURE_WINDOW.as_secs()),
                );
            }
            StatusCode::SERVICE_UNAVAILABLE => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
            }
            _ => {}
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use robot_core::control::CommandError;

    #[test]
    fn core_errors_map_to_statuses() {
        let cases = [
            (
                RobotError::Invalid {
                    field: "height_mm".into(),
                    message: "too tall".into(),
                },
                400,
                "invalid_argument",
            ),
            (
                RobotError::NotFound {
                    what: "patient",
                    id: 9,
                },
                404,
                "not_found",
            ),
            (RobotError::Conflict("twice".into()), 409, "conflict"),
            (
                RobotError::Refused(CommandError {
                    command: "pause",
                    phase: "idle",
                    reason: "nothing moves".into(),
                }),
                409,
                "refused",
            ),
            (RobotError::NoLease("no".into()), 409, "no_lease"),
            (RobotError::Infeasible("no".into()), 409, "infeasible"),
            (RobotError::NotSimulated, 409, "not_simulated"),
            (RobotError::Busy, 503, "busy"),
            (RobotError::NotReady("later".into()), 409, "not_ready"),
            (RobotError::Forbidden("reviewer".into()), 403, "forbidden"),
            (
                RobotError::Internal("secret detail".into()),
                500,
                "internal",
            ),
        ];
        for (e, status, code) in cases {
            let a = ApiError::from(e);
            assert_eq!((a.status().as_u16(), a.code()), (status, code), "{a}");
        }
        let a = ApiError::from(RobotError::Invalid {
            field: "height_mm".into(),
            message: "5000 is out of range".into(),
        });
        assert_eq!(a.field(), Some("height_mm"));
        assert!(a.to_string().contains("height_mm: 5000"));
        let a = ApiError::from(RobotError::Internal("secret detail".into()));
        assert!(!a.to_string().contains("secret"));
    }

    #[test]
    fn auth_errors_map_to_statuses() {
        assert_eq!(
            ApiError::from(AuthError::Unauthenticated).status(),
            StatusCode::UNAUTHORIZED
        );
        assert_eq!(
            ApiError::from(AuthError::RateLimited).status(),
            StatusCode::TOO_MANY_REQUESTS
        );
        let r = ApiError::from(AuthError::Unauthenticated).into_response();
        assert_eq!(r.headers()[header::WWW_AUTHENTICATE], "Bearer");
    }
}
