//! `nursebot pose`: one pose in, its rod lengths, joint angles, condition number, limit check and
//! quasi-static rod forces out.

use super::jsonl::{number, read};
use robot_core::mechanism::{Payload, Violation};
use robot_core::{Mechanism, Pose};
use serde::Deserialize;
use serde_json::{Value, json};

/// One `pose` line, and the `guess` of an `fk` line: a pose and, for the forces, a payload.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseInput {
    /// Platform centre forward of the base, m.
    pub x_m: f64,
    /// Platform centre height, m.
    pub z_m: f64,
    /// Pitch β, degrees.
    pub pitch_deg: f64,
    /// Yaw γ, degrees (0 when absent).
    #[serde(default)]
    pub yaw_deg: Option<f64>,
    /// The carried load for the quasi-static forces, kg (0 when absent).
    #[serde(default)]
    pub payload_kg: Option<f64>,
}

impl PoseInput {
    /// The pose, checked.
    pub fn pose(&self) -> Result<Pose, String> {
        Pose::from_degrees(
            self.x_m,
            self.z_m,
            self.pitch_deg,
            self.yaw_deg.unwrap_or(0.0),
        )
        .map_err(|e| e.to_string())
    }
}

/// A violation as JSON: the limit's key, the leg (1–4) if any, the value, the limit, and words.
pub fn violation_json(v: &Violation) -> Value {
    json!({
        "constraint": v.constraint(),
        "leg": v.leg(),
        "value": number(v.value()),
        "limit": v.limit(),
        "message": v.to_string(),
    })
}

/// Answers one input line.
pub fn answer(mechanism: &Mechanism, line: &str) -> Result<Value, String> {
    let input: PoseInput = read(line)?;
    let pose = input.pose()?;
    let payload_kg = input.payload_kg.unwrap_or(0.0);
    // Quasi-static forces do not depend on the payload's inertia, so its length is not needed.
    let payload = Payload::new(payload_kg, 0.0).map_err(|e| e.to_string())?;

    let analysis = mechanism.analyse(&pose);
    let mut violations = analysis.violations.clone();
    let (forces, forces_error) = match mechanism.static_forces(&pose, &payload) {
        Ok(f) => {
            violations.extend(mechanism.force_violations(&f));
            (json!(f), Value::Null)
        }
        Err(e) => (Value::Null, json!(e.to_string())),
    };
    let legs = &analysis.legs;
    let mut out = json!({
        "rod_lengths_m": legs.rod_lengths_m,
        "u_joint_deg": legs.u_joint_rad.map(f64::to_degrees),
        "s_joint_deg": legs.s_joint_rad.map(f64::to_degrees),
        "condition_number": number(analysis.condition_number),
        "within_limits": violations.is_empty(),
        "violations": violations.iter().map(violation_json).collect::<Vec<_>>(),
        "rod_forces_n": forces,
        "y_m": number(analysis.y_m),
    });
    if !forces_error.is_null() {
        out["rod_forces_error"] = forces_error;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use robot_core::MechanismParams;

    fn mech() -> Mechanism {
        Mechanism::new(MechanismParams::shipped())
    }

    #[test]
    fn a_home_pose_is_answered_within_limits() {
        let out = answer(
            &mech(),
            r#"{"x_m":0,"z_m":0.46,"pitch_deg":0,"payload_kg":70}"#,
        )
        .unwrap();
        assert_eq!(out["within_limits"], true);
        assert_eq!(out["rod_lengths_m"].as_array().unwrap().len(), 4);
        assert!(out["rod_forces_n"][0].as_f64().unwrap() > 0.0);
    }

    #[test]
    fn bad_fields_are_named() {
        let m = mech();
        assert!(
            answer(&m, r#"{"x_m":0,"pitch_deg":0}"#)
                .unwrap_err()
                .contains("`z_m`")
        );
        assert!(
            answer(&m, r#"{"x_m":0,"z_m":0.4,"pitch_deg":0,"payload_kg":-3}"#)
                .unwrap_err()
                .contains("payload_kg")
        );
        assert!(
            answer(&m, r#"{"x_m":0,"z_m":0.4,"pitch_deg":0,"yaw":3}"#)
                .unwrap_err()
                .contains("unknown field `yaw`")
        );
    }
}
