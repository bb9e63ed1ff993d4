//! The REST API under `/api/v1` (being built).

use crate::app::AppState;

/// The REST router.
pub fn router(state: AppState) -> axum::Router {
    axum::Router::new().with_state(state)
}
