//! Whether anyone still waits for a command that runs on a task of its own: a start is carried to
//! its end even if its request is dropped (so nothing is left half-done), but it must not move
//! the robot for a caller who has gone, or after waiting longer than the caller would. The
//! request holds a [`Presence`]; the task holds the matching [`Waiting`] and asks it before the
//! robot moves.

use std::time::{Duration, Instant};
use tokio::sync::oneshot::{self, error::TryRecvError};

/// How long a REST start may wait (for the loop, another start, its plan) before it no longer
/// moves the robot (ours: a nurse who tapped start expects the robot to move within seconds, and
/// one that moves much later surprises everyone at the bedside). gRPC callers give their own
/// deadline (`grpc-timeout`); this is the default when they give none.
pub const START_DEADLINE: Duration = Duration::from_secs(10);

/// Held by the request while its caller waits; dropped when the request is (the client went
/// away, or its deadline passed).
#[derive(Debug)]
pub struct Presence {
    _held: oneshot::Sender<()>,
}

/// The task's side: whether the caller is still there and within its deadline.
#[derive(Debug)]
pub struct Waiting {
    since: Instant,
    deadline: Instant,
    gone: oneshot::Receiver<()>,
}

/// A caller who waits until `deadline` at most.
pub fn waiting(deadline: Instant) -> (Presence, Waiting) {
    let (tx, rx) = oneshot::channel();
    (
        Presence { _held: tx },
        Waiting {
            since: Instant::now(),
            deadline,
            gone: rx,
        },
    )
}

impl Waiting {
    /// `Err` with why, once the caller has gone or waited past its deadline.
    pub fn still_wanted(&mut self) -> Result<(), String> {
        let waited = self.since.elapsed().as_secs_f64();
        if matches!(self.gone.try_recv(), Err(TryRecvError::Closed)) {
            return Err(format!(
                "the caller went away after {waited:.1} s, before the robot moved; nothing moved"
            ));
        }
        if Instant::now() >= self.deadline {
            return Err(format!(
                "waited {waited:.1} s, past the caller's deadline, before the robot could move; \
                 nothing moved: send it again"
            ));
        }
        Ok(())
    }
}

/// The deadline a gRPC caller gave in its `grpc-timeout` metadata (`<digits><unit>`, unit one of
/// H M S m u n), from `now`; `None` when absent or unreadable.
pub fn grpc_deadline(value: Option<&str>, now: Instant) -> Option<Instant> {
    let v = value?.trim();
    let (digits, unit) = v.split_at(v.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok()?;
    let d = match unit {
        "H" => Duration::from_secs(n.checked_mul(3600)?),
        "M" => Duration::from_secs(n.checked_mul(60)?),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    };
    now.checked_add(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_caller_that_goes_or_runs_out_of_time_is_not_waited_for() {
        let (presence, mut w) = waiting(Instant::now() + Duration::from_secs(60));
        assert!(w.still_wanted().is_ok());
        drop(presence);
        assert!(w.still_wanted().unwrap_err().contains("went away"));
        let (_presence, mut w) = waiting(Instant::now());
        assert!(w.still_wanted().unwrap_err().contains("deadline"));
    }

    #[test]
    fn grpc_timeouts_are_read_with_their_units() {
        let now = Instant::now();
        assert_eq!(
            grpc_deadline(Some("1500m"), now),
            Some(now + Duration::from_millis(1500))
        );
        assert_eq!(
            grpc_deadline(Some("2S"), now),
            Some(now + Duration::from_secs(2))
        );
        assert_eq!(grpc_deadline(Some("x"), now), None);
        assert_eq!(grpc_deadline(Some(""), now), None);
        assert_eq!(grpc_deadline(Some("5Q"), now), None);
        assert_eq!(grpc_deadline(None, now), None);
    }
}
