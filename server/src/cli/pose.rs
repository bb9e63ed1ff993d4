//! `nursebot pose`: one pose in, its rod lengths, joint angles, condition number, limit check and
//! quasi-static rod forces out.

use super::fields::Fields;
use super::jsonl::{number, parse};
use robot_core::mechanism::{Payload, Violation};
use robot_core::{Mechanism, Pose};
use serde_json::{Value, json};

/// The keys a pose object may have.
pub const POSE_KEYS: &[&str] = &["x_m", "z_m", "pitch_deg", "yaw_deg", "payload_kg"];

/// Reads a pose object's fields (yaw defaults to 0).
pub fn read_pose(f: &Fields) -> Result<Pose, String> {
    Pose::from_degrees(
        f.number("x_m")?,
        f.number("z_m")?,
        f.number("pitch_deg")?,
        f.number_or("yaw_deg", 0.0)?,
    )
    .map_err(|e| e.to_string())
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
    let value = parse(line)?;
    let f = Fields::object(&value, "", POSE_KEYS)?;
    let pose = read_pose(&f)?;
    let payload_kg = f.number_or("payload_kg", 0.0)?;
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
