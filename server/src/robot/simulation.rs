//! The simulated backend's controls: speed factor, injected faults (refused on real hardware).

use super::{Robot, RobotError};
use crate::auth::User;
use crate::records::EventKind;
use robot_core::control::Command;
use robot_core::hardware::sim::{InjectedFault, SimHandle};
use serde_json::json;

impl Robot {
    fn sim(&self) -> Result<&SimHandle, RobotError> {
        self.inner.sim.as_ref().ok_or(RobotError::NotSimulated)
    }

    /// Sets the simulated time factor (0 = as fast as possible).
    pub async fn set_speed(&self, user: &User, factor: f64) -> Result<f64, RobotError> {
        self.sim()?;
        if self.inner.on_bus && factor != 1.0 {
            // Drives on a bus move in wall time: robot time must be wall time too.
            return Err(RobotError::Invalid {
                field: "factor".into(),
                message: format!(
                    "{factor}: devices are on a fieldbus, which runs in real time; only 1 is accepted"
                ),
            });
        }
        if !(factor == 0.0 || (0.1..=1000.0).contains(&factor)) {
            return Err(RobotError::Invalid {
                field: "factor".into(),
                message: format!("{factor} is out of range: 0.1–1000, or as fast as possible"),
            });
        }
        self.inner.speed.set(factor);
        // Robot time is wall time only at speed 1; elsewhere the wall-time watchdog alone keeps
        // the dead-man.
        let _ = self.send(Command::RequireHeartbeat(factor == 1.0)).await;
        self.note_heartbeat();
        self.audit(
            Some(user),
            EventKind::Simulation,
            "set_speed",
            json!({"factor": factor}),
        )
        .await;
        Ok(factor)
    }

    /// Injects a fault `T` seconds of robot time from now.
    pub async fn inject_fault(&self, user: &User, spec: &str) -> Result<f64, RobotError> {
        let sim = self.sim()?;
        let mut fault = InjectedFault::parse(spec).map_err(|m| RobotError::Invalid {
            field: "spec".into(),
            message: m,
        })?;
        fault.at_s += self.snapshot().t_s;
        sim.inject(fault);
        self.audit(
            Some(user),
            EventKind::Simulation,
            "inject_fault",
            json!({"spec": spec, "at_s": fault.at_s}),
        )
        .await;
        Ok(fault.at_s)
    }

    /// Clears every injected fault.
    pub async fn clear_faults(&self, user: &User) -> Result<(), RobotError> {
        self.sim()?.clear_faults();
        self.audit(Some(user), EventKind::Simulation, "clear_faults", json!({}))
            .await;
        Ok(())
    }
}
