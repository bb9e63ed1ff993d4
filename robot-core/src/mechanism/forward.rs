//! Forward kinematics: the pose that gives four rod lengths, by damped Newton–Raphson on q from an
//! initial guess. It converges to ‖ρ(q) − ρ‖ < [`FK_TOLERANCE_M`] or says it did not; it never
//! returns a pose whose rods differ from the ones asked for.

use super::{LEGS, Mechanism, MechanismError, Pose};
use nalgebra::Vector4;

/// Convergence tolerance on the rod-length residual, m (issue: 1e-9 m).
pub const FK_TOLERANCE_M: f64 = 1e-9;
/// Newton iterations allowed before giving up (ours; a good guess needs 3–6).
pub const FK_MAX_ITERATIONS: usize = 60;
/// Largest Newton step, in metres or radians per coordinate (ours): keeps a poor guess from
/// jumping to another assembly branch.
const FK_MAX_STEP: f64 = 0.05;
/// Step halvings tried when a step does not reduce the residual (ours).
const FK_MAX_HALVINGS: usize = 30;

/// A converged forward-kinematics solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FkSolution {
    /// The pose.
    pub pose: Pose,
    /// The platform centre's lateral position y, m.
    pub y_m: f64,
    /// Newton iterations taken.
    pub iterations: usize,
    /// Final rod-length residual, m (below [`FK_TOLERANCE_M`]).
    pub residual_m: f64,
}

impl Mechanism {
    /// Solves for the pose whose rods have the given lengths, starting from `guess` (use
    /// [`Mechanism::home`] without a better one). Lengths must be within the rods' stroke.
    pub fn forward_kinematics(
        &self,
        rod_lengths_m: &[f64; LEGS],
        guess: &Pose,
    ) -> Result<FkSolution, MechanismError> {
        let l = &self.params().limits;
        for (i, &length) in rod_lengths_m.iter().enumerate() {
            if !(length >= l.rod_min_m && length <= l.rod_max_m) {
                return Err(MechanismError::InvalidInput {
                    field: format!("rod_lengths_m[{i}]"),
                    value: length,
                    limit: format!(
                        "must be within the rod stroke rod_min_m..rod_max_m = {}..{} m",
                        l.rod_min_m, l.rod_max_m
                    ),
                });
            }
        }
        self.solve_pose(rod_lengths_m, guess)
    }

    /// Newton's method without the stroke check: the simulated backend tracks its true pose with it
    /// from the last pose, where one or two iterations suffice.
    pub(crate) fn solve_pose(
        &self,
        rod_lengths_m: &[f64; LEGS],
        guess: &Pose,
    ) -> Result<FkSolution, MechanismError> {
        let target = Vector4::from_row_slice(rod_lengths_m);
        let residual_of = |pose: &Pose| Vector4::from_row_slice(&self.rod_lengths_m(pose)) - target;
        let mut pose = *guess;
        let mut residual = residual_of(&pose);
        let not_converged = |iterations, residual: &Vector4<f64>, reason| {
            Err(MechanismError::NotConverged {
                iterations,
                residual_m: residual.norm(),
                reason,
            })
        };
        for iteration in 0..=FK_MAX_ITERATIONS {
            if residual.norm() < FK_TOLERANCE_M {
                return self.accept(pose, iteration, residual.norm());
            }
            if iteration == FK_MAX_ITERATIONS {
                break;
            }
            // A singular Jacobian shows as a failed solve; a near-singular one as a huge step,
            // which the step cap and the backtracking contain.
            let Some(mut step) = self.jacobian(&pose).lu().solve(&(-residual)) else {
                return not_converged(iteration, &residual, "the Jacobian became singular");
            };
            let largest = step.amax();
            if largest > FK_MAX_STEP {
                step *= FK_MAX_STEP / largest;
            }
            // Backtrack until the residual falls: plain Newton can overshoot far from the answer.
            let mut accepted = None;
            for _ in 0..FK_MAX_HALVINGS {
                if let Ok(candidate) = Pose::from_q(&(pose.q() + step)) {
                    let r = residual_of(&candidate);
                    if r.norm() < residual.norm() {
                        accepted = Some((candidate, r));
                        break;
                    }
                }
                step *= 0.5;
            }
            match accepted {
                Some((candidate, r)) => {
                    pose = candidate;
                    residual = r;
                }
                None => {
                    return not_converged(iteration + 1, &residual, "no step reduced the error");
                }
            }
        }
        not_converged(FK_MAX_ITERATIONS, &residual, "iteration limit reached")
    }

    fn accept(
        &self,
        pose: Pose,
        iterations: usize,
        residual_m: f64,
    ) -> Result<FkSolution, MechanismError> {
        // The mirror assembly below the base also fits the rods; this robot cannot be there.
        if pose.z_m() <= 0.0 {
            return Err(MechanismError::NotConverged {
                iterations,
                residual_m,
                reason: "it reached the mirror assembly below the base; give a guess above it",
            });
        }
        Ok(FkSolution {
            y_m: self.y_m(&pose),
            pose,
            iterations,
            residual_m,
        })
    }
}
