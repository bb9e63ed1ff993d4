//! `nursebot fk`: four rod lengths (and an optional initial guess) in, the pose out.

use super::fields::Fields;
use super::jsonl::{number, parse};
use super::pose::{POSE_KEYS, read_pose};
use robot_core::Mechanism;
use serde_json::{Value, json};

/// Answers one input line.
pub fn answer(mechanism: &Mechanism, line: &str) -> Result<Value, String> {
    let value = parse(line)?;
    let f = Fields::object(&value, "", &["rod_lengths_m", "guess"])?;
    let rods = f.four_numbers("rod_lengths_m")?;
    // A guess is a pose object; a pasted `pose` line's payload_kg is accepted and has no effect.
    let guess = match f.object_or_none("guess", POSE_KEYS)? {
        Some(g) => read_pose(&g)?,
        None => mechanism.home(),
    };
    let fk = mechanism
        .forward_kinematics(&rods, &guess)
        .map_err(|e| e.to_string())?;
    Ok(json!({
        "x_m": number(fk.pose.x_m()),
        "y_m": number(fk.y_m),
        "z_m": number(fk.pose.z_m()),
        "pitch_deg": number(fk.pose.pitch_rad().to_degrees()),
        "yaw_deg": number(fk.pose.yaw_rad().to_degrees()),
        "iterations": fk.iterations,
        "residual_m": fk.residual_m,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use robot_core::MechanismParams;

    #[test]
    fn a_guess_with_a_bad_field_is_named() {
        let m = Mechanism::new(MechanismParams::shipped());
        let err = answer(&m, r#"{"rod_lengths_m":[0.48,0.52,0.48,0.52],"guess":{"x_m":0,"z_m":"high","pitch_deg":0}}"#).unwrap_err();
        assert!(err.contains("guess.z_m"), "{err}");
    }
}
