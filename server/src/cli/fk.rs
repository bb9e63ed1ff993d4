//! `nursebot fk`: four rod lengths (and an optional initial guess) in, the pose out.

use super::jsonl::{number, read};
use super::pose::PoseInput;
use robot_core::Mechanism;
use serde::Deserialize;
use serde_json::{Value, json};

/// One `fk` line.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct FkInput {
    /// Rods 1–4, m.
    rod_lengths_m: [f64; 4],
    /// Where to start the search (home when absent). A pose line: a pasted `pose` line's
    /// `payload_kg` is accepted and has no effect.
    #[serde(default)]
    guess: Option<PoseInput>,
}

/// Answers one input line.
pub fn answer(mechanism: &Mechanism, line: &str) -> Result<Value, String> {
    let input: FkInput = read(line)?;
    let guess = match &input.guess {
        Some(g) => g.pose()?,
        None => mechanism.home(),
    };
    let fk = mechanism
        .forward_kinematics(&input.rod_lengths_m, &guess)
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
