//! The cache of finished transfers' details as the records APIs serve them, dropped when a
//! record changes.

use super::{Inner, Robot, RobotError, lock};
use crate::db::TransferFilter;
use axum::body::Bytes;
use std::sync::atomic::Ordering;

impl Robot {
    /// A finished transfer's cached detail (JSON text; a copy is a reference count).
    pub fn cached_detail(&self, id: i64) -> Option<Bytes> {
        lock(&self.inner.details).get(&id).cloned()
    }

    /// The records' generation: read it before reading a record to cache.
    pub fn detail_generation(&self) -> u64 {
        self.inner.detail_generation.load(Ordering::SeqCst)
    }

    /// Caches a finished transfer's detail, read at `generation`, unless a record changed since.
    pub fn cache_detail(&self, id: i64, detail: Bytes, generation: u64) {
        let mut details = lock(&self.inner.details);
        if self.detail_generation() == generation {
            details.insert(id, detail);
        }
    }

    /// Drops a transfer's cached detail (its record changed).
    pub fn invalidate_detail(&self, id: i64) {
        self.inner.invalidate_detail(id);
    }

    /// Transfers matching a filter (for the records APIs).
    pub async fn transfers(
        &self,
        f: &TransferFilter,
        limit: i64,
        offset: i64,
    ) -> Result<(Vec<crate::db::TransferRow>, i64), RobotError> {
        Ok(self.inner.db.list_transfers(f, limit, offset).await?)
    }
}

impl Inner {
    pub(super) fn invalidate_detail(&self, id: i64) {
        let mut details = lock(&self.details);
        self.detail_generation.fetch_add(1, Ordering::SeqCst);
        details.remove(&id);
    }
}
