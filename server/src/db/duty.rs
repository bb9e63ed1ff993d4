//! The rods' duty-cycle budget in the database (migration 0007): each rod's used on-time and
//! when it was saved, so that a restart carries the budget on and counts the time the server
//! was down as rest.

use super::{Db, DbError};
use robot_core::mechanism::LEGS;
use sqlx::Row;

/// The rods' used on-time as last saved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SavedDuty {
    /// Used on-time of rods 1–4, s.
    pub used_s: [f64; LEGS],
    /// When it was saved, Unix milliseconds (wall time).
    pub saved_at_ms: i64,
}

/// Now, Unix milliseconds.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_millis()).unwrap_or(i64::MAX))
}

impl Db {
    /// The rods' duty budget as last saved, if it ever was (the oldest save time of the four).
    pub async fn rod_duty(&self) -> Result<Option<SavedDuty>, DbError> {
        let rows = sqlx::query("SELECT rod, used_s, saved_at_ms FROM rod_duty ORDER BY rod")
            .fetch_all(&self.pool)
            .await?;
        if rows.is_empty() {
            return Ok(None);
        }
        let mut used_s = [0.0; LEGS];
        let mut saved_at_ms = i64::MAX;
        for r in &rows {
            let rod: i64 = r.try_get("rod")?;
            let used: f64 = r.try_get("used_s")?;
            let at: i64 = r.try_get("saved_at_ms")?;
            if let Some(slot) = usize::try_from(rod - 1)
                .ok()
                .and_then(|i| used_s.get_mut(i))
            {
                *slot = used;
                saved_at_ms = saved_at_ms.min(at);
            }
        }
        Ok(Some(SavedDuty {
            used_s,
            saved_at_ms,
        }))
    }

    /// Saves the rods' used on-time, s, as of `saved_at_ms`.
    pub async fn save_rod_duty(
        &self,
        used_s: &[f64; LEGS],
        saved_at_ms: i64,
    ) -> Result<(), DbError> {
        let mut tx = self.pool.begin().await?;
        for (i, used) in used_s.iter().enumerate() {
            sqlx::query(
                "INSERT INTO rod_duty (rod, used_s, saved_at_ms) VALUES (?, ?, ?)
                 ON CONFLICT (rod) DO UPDATE SET used_s = excluded.used_s, saved_at_ms = excluded.saved_at_ms",
            )
            .bind(i as i64 + 1)
            .bind(used.max(0.0))
            .bind(saved_at_ms)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }
}

/// How often the running server saves the rods' duty budget, wall time (ours: a SIGKILL loses
/// at most this much on-time, a few seconds of a 120 s budget).
pub const SAVE_INTERVAL: std::time::Duration = std::time::Duration::from_secs(1);

impl Db {
    /// The rods' used on-time to start with: as last saved, less the rest since (the rods were
    /// still while the server was down); nothing used on a first start.
    pub async fn restored_rod_duty(
        &self,
        duty: &robot_core::config::Duty,
    ) -> Result<[f64; LEGS], DbError> {
        let Some(saved) = self.rod_duty().await? else {
            return Ok([0.0; LEGS]);
        };
        let rested_s = (now_ms() - saved.saved_at_ms).max(0) as f64 / 1000.0;
        let mut budget = robot_core::duty::DutyBudget::new(duty).with_used(saved.used_s);
        budget.rest(rested_s);
        Ok(budget.used_s())
    }

    /// Saves the duty budget of a snapshot of the loop, as of now.
    pub async fn save_rod_duty_of(
        &self,
        snapshot: &robot_core::control::Snapshot,
    ) -> Result<(), DbError> {
        self.save_rod_duty(&snapshot.duty_used_s, now_ms()).await
    }
}

/// Saves the loop's duty budget every [`SAVE_INTERVAL`] while it changes, until `stop`.
pub async fn keep_saved(
    db: Db,
    snapshot: std::sync::Arc<robot_core::control::SnapshotCell>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) {
    let mut last: Option<[f64; LEGS]> = None;
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        tokio::time::sleep(SAVE_INTERVAL).await;
        let s = snapshot.read();
        if last != Some(s.duty_used_s) {
            match db.save_rod_duty_of(&s).await {
                Ok(()) => last = Some(s.duty_used_s),
                Err(e) => tracing::warn!(error = %e, "cannot save the rods' duty budget"),
            }
        }
    }
}
