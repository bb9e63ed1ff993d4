//! The 3-UPS + UPR parallel spreader: inverse kinematics, the analytic Jacobian, joint angles and
//! the limit check. Forward kinematics, statics/dynamics, the geometry they share, the condition
//! number with the singularity guard, and the joint angles' arctangent live in the submodules.
//!
//! Frames and conventions follow `docs/MECHANISM.md`: base frame O with Z up, legs 1–4 anchored at
//! A1 = (L,0,0), A2 = (0,L,0), A3 = (−L,0,0), A4 = (0,−L,0); leg 1 is the UPR leg, whose constraints
//! leave the platform four freedoms q = (x, z, pitch β, yaw γ) with y = (x − L)·tan γ and
//! R = Rz(γ)·Ry(β). Inside this module every angle is in radians; degrees exist only at the edges.

mod angle;
mod conditioning;
mod dynamics;
mod forward;
mod geometry;

use conditioning::WarmStart;
pub use conditioning::condition_number;
pub(crate) use conditioning::singularity_guard;
pub use dynamics::{BaseMotion, MotionState, Payload};
pub use forward::FkSolution;

use crate::config::{Geometry, MechanismParams};
use crate::units::{deg_from_rad, rad_from_deg};
use angle::{angle_of, angles_of_squared};
use geometry::PoseGeometry;
use nalgebra::{Matrix4, Vector3, Vector4};

/// Number of legs (rods) of the spreader.
pub const LEGS: usize = 4;

/// Largest |pitch| or |yaw| a pose may ask for, degrees (ours). The UPR constraint
/// y = (x − L)·tan γ has a pole at 90°; well before that every joint limit is exceeded.
pub const POSE_ANGLE_LIMIT_DEG: f64 = 85.0;

/// Above this Jacobian condition number a pose is treated as singular (ours): solutions of J
/// would keep fewer than half of f64's digits, so forces there are noise, not answers.
pub const SINGULAR_CONDITION: f64 = 1.0e8;

/// Standard gravity, m/s², along −Z.
pub const GRAVITY_M_S2: f64 = 9.81;

/// Why a mechanism computation gave no answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MechanismError {
    /// An input value is not finite or is outside what the model accepts.
    #[error("{field} = {value} is out of range: {limit}")]
    InvalidInput {
        /// The input's name, as the CLI and APIs spell it.
        field: String,
        /// The value given.
        value: f64,
        /// The accepted range, in words, with its unit.
        limit: String,
    },
    /// The Jacobian is singular (or numerically so) at this pose: the rods cannot hold or move
    /// the platform in some direction, and forces would be unbounded.
    #[error(
        "the pose is singular (Jacobian condition number {condition_number:.3e} > {SINGULAR_CONDITION:e}): the rods cannot hold the platform there"
    )]
    Singular {
        /// The Jacobian's 2-norm condition number at the pose (may be infinite).
        condition_number: f64,
    },
    /// Forward kinematics did not reach the rod lengths from the initial guess.
    #[error(
        "forward kinematics did not converge: residual {residual_m:.3e} m after {iterations} iterations ({reason})"
    )]
    NotConverged {
        /// Newton iterations taken.
        iterations: usize,
        /// Norm of the rod-length error at the last iterate, m.
        residual_m: f64,
        /// Why the iteration stopped.
        reason: &'static str,
    },
}

/// A platform pose q = (x, z, pitch, yaw) in the base frame; y follows from the UPR constraint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    x_m: f64,
    z_m: f64,
    pitch_rad: f64,
    yaw_rad: f64,
}

impl Pose {
    /// A pose from metres and radians; refuses non-finite values and angles beyond
    /// [`POSE_ANGLE_LIMIT_DEG`].
    pub fn new(x_m: f64, z_m: f64, pitch_rad: f64, yaw_rad: f64) -> Result<Self, MechanismError> {
        finite("x_m", x_m)?;
        finite("z_m", z_m)?;
        angle("pitch_deg", pitch_rad)?;
        angle("yaw_deg", yaw_rad)?;
        Ok(Self {
            x_m,
            z_m,
            pitch_rad,
            yaw_rad,
        })
    }

    /// A pose from metres and degrees, the units of the CLI and the APIs.
    pub fn from_degrees(
        x_m: f64,
        z_m: f64,
        pitch_deg: f64,
        yaw_deg: f64,
    ) -> Result<Self, MechanismError> {
        Self::new(x_m, z_m, rad_from_deg(pitch_deg), rad_from_deg(yaw_deg))
    }

    /// Horizontal position of the platform centre, m.
    pub fn x_m(&self) -> f64 {
        self.x_m
    }
    /// Height of the platform centre, m.
    pub fn z_m(&self) -> f64 {
        self.z_m
    }
    /// Pitch β, rad.
    pub fn pitch_rad(&self) -> f64 {
        self.pitch_rad
    }
    /// Yaw γ, rad.
    pub fn yaw_rad(&self) -> f64 {
        self.yaw_rad
    }

    /// The generalised coordinates q = (x, z, β, γ).
    pub fn q(&self) -> Vector4<f64> {
        Vector4::new(self.x_m, self.z_m, self.pitch_rad, self.yaw_rad)
    }

    /// A pose from q, checked like [`Pose::new`].
    pub fn from_q(q: &Vector4<f64>) -> Result<Self, MechanismError> {
        Self::new(q[0], q[1], q[2], q[3])
    }
}

fn finite(field: &str, value: f64) -> Result<f64, MechanismError> {
    if value.is_finite() {
        Ok(value)
    } else {
        Err(MechanismError::InvalidInput {
            field: field.to_string(),
            value,
            limit: "must be a finite number".to_string(),
        })
    }
}

fn angle(field: &str, value_rad: f64) -> Result<f64, MechanismError> {
    if value_rad.is_finite() && deg_from_rad(value_rad).abs() <= POSE_ANGLE_LIMIT_DEG {
        Ok(value_rad)
    } else {
        Err(MechanismError::InvalidInput {
            field: field.to_string(),
            value: deg_from_rad(value_rad),
            limit: format!("must be within ±{POSE_ANGLE_LIMIT_DEG} degrees"),
        })
    }
}

/// One violated limit. Legs are numbered 1–4, as in the design note.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum Violation {
    /// A rod is shorter than `limits.rod_min_m`.
    RodTooShort {
        /// Leg 1–4.
        leg: usize,
        /// Its length, m.
        length_m: f64,
        /// The limit, m.
        min_m: f64,
    },
    /// A rod is longer than `limits.rod_max_m`.
    RodTooLong {
        /// Leg 1–4.
        leg: usize,
        /// Its length, m.
        length_m: f64,
        /// The limit, m.
        max_m: f64,
    },
    /// A U joint (at the base) is bent beyond `limits.joint_max_deg`.
    UJointAngle {
        /// Leg 1–4.
        leg: usize,
        /// Its angle from neutral, degrees.
        angle_deg: f64,
        /// The limit, degrees.
        max_deg: f64,
    },
    /// An S joint (R joint for leg 1, at the platform) is bent beyond `limits.joint_max_deg`.
    SJointAngle {
        /// Leg 1–4.
        leg: usize,
        /// Its angle from neutral, degrees.
        angle_deg: f64,
        /// The limit, degrees.
        max_deg: f64,
    },
    /// The Jacobian's condition number exceeds `limits.condition_max` (infinite when singular).
    Conditioning {
        /// The condition number.
        condition_number: f64,
        /// The limit.
        max: f64,
    },
    /// A rod force exceeds `limits.rod_force_max_n` in magnitude.
    RodForce {
        /// Leg 1–4.
        leg: usize,
        /// The force, N, positive when the rod pushes.
        force_n: f64,
        /// The limit, N.
        max_n: f64,
    },
}

impl Violation {
    /// The configuration key of the violated limit.
    pub fn constraint(&self) -> &'static str {
        match self {
            Violation::RodTooShort { .. } => "rod_min_m",
            Violation::RodTooLong { .. } => "rod_max_m",
            Violation::UJointAngle { .. } | Violation::SJointAngle { .. } => "joint_max_deg",
            Violation::Conditioning { .. } => "condition_max",
            Violation::RodForce { .. } => "rod_force_max_n",
        }
    }

    /// The leg concerned (1–4), if the limit is a leg's.
    pub fn leg(&self) -> Option<usize> {
        match *self {
            Violation::RodTooShort { leg, .. }
            | Violation::RodTooLong { leg, .. }
            | Violation::UJointAngle { leg, .. }
            | Violation::SJointAngle { leg, .. }
            | Violation::RodForce { leg, .. } => Some(leg),
            Violation::Conditioning { .. } => None,
        }
    }

    /// The offending value, in the limit's unit.
    pub fn value(&self) -> f64 {
        match *self {
            Violation::RodTooShort { length_m, .. } | Violation::RodTooLong { length_m, .. } => {
                length_m
            }
            Violation::UJointAngle { angle_deg, .. } | Violation::SJointAngle { angle_deg, .. } => {
                angle_deg
            }
            Violation::Conditioning {
                condition_number, ..
            } => condition_number,
            Violation::RodForce { force_n, .. } => force_n,
        }
    }

    /// The limit's value.
    pub fn limit(&self) -> f64 {
        match *self {
            Violation::RodTooShort { min_m, .. } => min_m,
            Violation::RodTooLong { max_m, .. } => max_m,
            Violation::UJointAngle { max_deg, .. } | Violation::SJointAngle { max_deg, .. } => {
                max_deg
            }
            Violation::Conditioning { max, .. } => max,
            Violation::RodForce { max_n, .. } => max_n,
        }
    }
}

impl std::fmt::Display for Violation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match *self {
            Violation::RodTooShort {
                leg,
                length_m,
                min_m,
            } => write!(
                f,
                "rod {leg} at {length_m:.4} m is shorter than rod_min_m {min_m} m"
            ),
            Violation::RodTooLong {
                leg,
                length_m,
                max_m,
            } => write!(
                f,
                "rod {leg} at {length_m:.4} m is longer than rod_max_m {max_m} m"
            ),
            Violation::UJointAngle {
                leg,
                angle_deg,
                max_deg,
            } => write!(
                f,
                "U joint {leg} at {angle_deg:.2}° is beyond joint_max_deg {max_deg}°"
            ),
            Violation::SJointAngle {
                leg,
                angle_deg,
                max_deg,
            } => {
                let kind = if leg == 1 { "R" } else { "S" };
                write!(
                    f,
                    "{kind} joint {leg} at {angle_deg:.2}° is beyond joint_max_deg {max_deg}°"
                )
            }
            Violation::Conditioning {
                condition_number,
                max,
            } => {
                if condition_number.is_finite() {
                    write!(
                        f,
                        "condition number {condition_number:.2} is above condition_max {max} (near a singularity)"
                    )
                } else {
                    write!(
                        f,
                        "the pose is singular (condition number infinite, condition_max {max})"
                    )
                }
            }
            Violation::RodForce {
                leg,
                force_n,
                max_n,
            } => write!(
                f,
                "rod {leg} force {force_n:.1} N is beyond rod_force_max_n ±{max_n} N"
            ),
        }
    }
}

/// Rod lengths and joint angles of one pose (inverse kinematics).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LegSolution {
    /// Rod lengths ρ1..ρ4, m.
    pub rod_lengths_m: [f64; LEGS],
    /// U-joint angles from their neutral directions, rad.
    pub u_joint_rad: [f64; LEGS],
    /// S-joint (R for leg 1) angles from their neutral directions, rad.
    pub s_joint_rad: [f64; LEGS],
}

/// Everything the limit check knows about a pose.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseAnalysis {
    /// Inverse kinematics.
    pub legs: LegSolution,
    /// The platform centre's lateral position y, m (from the UPR constraint).
    pub y_m: f64,
    /// J = ∂ρ/∂q (q in metres and radians).
    pub jacobian: Matrix4<f64>,
    /// The Jacobian's 2-norm condition number (infinite when exactly singular).
    pub condition_number: f64,
    /// Every violated kinematic limit (rod stroke, joint angles, condition number).
    pub violations: Vec<Violation>,
}

impl PoseAnalysis {
    /// True when no kinematic limit is violated.
    pub fn within_limits(&self) -> bool {
        self.violations.is_empty()
    }
}

/// The spreader with its parameters, anchors and joint neutrals precomputed.
#[derive(Debug, Clone)]
pub struct Mechanism {
    params: MechanismParams,
    base_anchors: [Vector3<f64>; LEGS],
    platform_anchors: [Vector3<f64>; LEGS],
    neutral: [Vector3<f64>; LEGS],
    /// cos and sin of `limits.joint_max_rad`, for the joint check without an angle.
    joint_limit_cos_sin: (f64, f64),
    home: Pose,
    /// The condition number's solve, started from the home pose's basis.
    conditioning: WarmStart,
}

/// Base (U-joint) anchors A1..A4 on a square of circumradius L.
fn base_anchors(g: &Geometry) -> [Vector3<f64>; LEGS] {
    let l = g.base_radius_m;
    [
        Vector3::new(l, 0.0, 0.0),
        Vector3::new(0.0, l, 0.0),
        Vector3::new(-l, 0.0, 0.0),
        Vector3::new(0.0, -l, 0.0),
    ]
}

/// Platform anchors b1..b4 in frame o: θ = 0°, 90°+ψ, 180°, 270°−ψ at radius l.
fn platform_anchors(g: &Geometry) -> [Vector3<f64>; LEGS] {
    let psi = g.skew_rad;
    let quarter = std::f64::consts::FRAC_PI_2;
    let thetas = [0.0, quarter + psi, 2.0 * quarter, 3.0 * quarter - psi];
    thetas.map(|t| Vector3::new(t.cos(), t.sin(), 0.0) * g.platform_radius_m)
}

/// Rod lengths at the home pose (x = 0, z = home height, β = γ = 0), for validating a file.
pub(crate) fn home_rod_lengths_m(g: &Geometry) -> [f64; LEGS] {
    let a = base_anchors(g);
    let b = platform_anchors(g);
    let p = Vector3::new(0.0, 0.0, g.home_height_m);
    std::array::from_fn(|i| (p + b[i] - a[i]).norm())
}

impl Mechanism {
    /// Builds the model from validated parameters.
    pub fn new(params: MechanismParams) -> Self {
        let g = &params.geometry;
        let base_anchors = base_anchors(g);
        let platform_anchors = platform_anchors(g);
        let home = Pose {
            x_m: 0.0,
            z_m: g.home_height_m,
            pitch_rad: 0.0,
            yaw_rad: 0.0,
        };
        let p = Vector3::new(0.0, 0.0, g.home_height_m);
        let neutral =
            std::array::from_fn(|i| (p + platform_anchors[i] - base_anchors[i]).normalize());
        let joint_limit_cos_sin = (
            params.limits.joint_max_rad.cos(),
            params.limits.joint_max_rad.sin(),
        );
        let conditioning = WarmStart::new(
            &PoseGeometry::new(&home, g.base_radius_m, &base_anchors, &platform_anchors).jacobian(),
        );
        Self {
            params,
            base_anchors,
            platform_anchors,
            neutral,
            joint_limit_cos_sin,
            home,
            conditioning,
        }
    }

    /// The parameters the model was built from.
    pub fn params(&self) -> &MechanismParams {
        &self.params
    }

    /// The home pose: centred, at the home height, level.
    pub fn home(&self) -> Pose {
        self.home
    }

    /// The carried person's body angle for a pitch, rad (pitch + sling mount offset).
    pub fn body_angle_rad(&self, pitch_rad: f64) -> f64 {
        pitch_rad + self.params.geometry.sling_mount_offset_rad
    }

    /// The pitch that gives a body angle, rad.
    pub fn pitch_for_body_angle_rad(&self, body_angle_rad: f64) -> f64 {
        body_angle_rad - self.params.geometry.sling_mount_offset_rad
    }

    /// The platform centre's lateral position y = (x − L)·tan γ, m.
    pub fn y_m(&self, pose: &Pose) -> f64 {
        (pose.x_m - self.params.geometry.base_radius_m) * pose.yaw_rad.tan()
    }

    #[inline(always)]
    fn geometry(&self, pose: &Pose) -> PoseGeometry {
        PoseGeometry::new(
            pose,
            self.params.geometry.base_radius_m,
            &self.base_anchors,
            &self.platform_anchors,
        )
    }

    /// Inverse kinematics: rod lengths and joint angles, in closed form.
    pub fn inverse_kinematics(&self, pose: &Pose) -> LegSolution {
        let g = self.geometry(pose);
        self.legs(&g, &self.bends(&g))
    }

    /// Rod lengths alone, m: inverse kinematics without the joint angles, for the callers that
    /// need only the rods (forward kinematics' residual, setpoints).
    pub fn rod_lengths_m(&self, pose: &Pose) -> [f64; LEGS] {
        self.geometry(pose).rod_lengths_m
    }

    /// Each joint's bend from its neutral, as the sine-like |ŝ × n| (squared) and cosine-like ŝ·n
    /// of the angle between the rod's unit vector ŝ and the neutral n: U joints first, then S (R)
    /// joints. The S (or R) joint's neutral is fixed to the platform, so it turns with R. The
    /// unit vector (not the rod vector, whose angle is the same) because at home it is the
    /// neutral bit for bit, so the home pose's joints are exactly 0.
    #[inline(always)]
    fn bends(&self, g: &PoseGeometry) -> Bends {
        let mut bends = Bends {
            cross_squared: [0.0; 2 * LEGS],
            dot: [0.0; 2 * LEGS],
        };
        for k in 0..2 * LEGS {
            let (i, neutral) = if k < LEGS {
                (k, self.neutral[k])
            } else {
                (k - LEGS, g.rotation * self.neutral[k - LEGS])
            };
            let s = &g.rod_units[i];
            bends.cross_squared[k] = s.cross(&neutral).norm_squared();
            bends.dot[k] = s.dot(&neutral);
        }
        bends
    }

    #[inline(always)]
    fn legs(&self, g: &PoseGeometry, bends: &Bends) -> LegSolution {
        let angles = angles_of_squared(&bends.cross_squared, &bends.dot);
        LegSolution {
            rod_lengths_m: g.rod_lengths_m,
            u_joint_rad: std::array::from_fn(|i| angles[i]),
            s_joint_rad: std::array::from_fn(|i| angles[LEGS + i]),
        }
    }

    /// The analytic Jacobian J = ∂ρ/∂q, row i = ŝᵢᵀ·∂Bᵢ/∂q.
    pub fn jacobian(&self, pose: &Pose) -> Matrix4<f64> {
        self.geometry(pose).jacobian()
    }

    /// The 2-norm condition number of a Jacobian of this mechanism, as [`Mechanism::analyse`]
    /// computes it: [`condition_number`]'s value, from a solve started in the home pose's
    /// eigenbasis, which settles in fewer sweeps over the workspace.
    pub fn condition_number(&self, jacobian: &Matrix4<f64>) -> f64 {
        self.conditioning.condition_number(jacobian)
    }

    /// Inverse kinematics, Jacobian, condition number and every violated kinematic limit.
    pub fn analyse(&self, pose: &Pose) -> PoseAnalysis {
        let g = self.geometry(pose);
        let bends = self.bends(&g);
        let legs = self.legs(&g, &bends);
        let jacobian = g.jacobian();
        let condition_number = self.conditioning.condition_number(&jacobian);
        let mut violations = Vec::new();
        self.kinematic_violations(&g, &bends, condition_number, |v| {
            violations.push(v);
            true
        });
        PoseAnalysis {
            legs,
            y_m: g.position.y,
            jacobian,
            condition_number,
            violations,
        }
    }

    /// True when the pose is inside every kinematic limit: the workspace test. Cheaper than
    /// [`Mechanism::analyse`]: no joint angle is computed (the joints are checked against the
    /// limit's cosine), it stops at the first violation and only then pays for the condition
    /// number. It accepts exactly the poses `analyse` finds within limits.
    pub fn is_reachable(&self, pose: &Pose) -> bool {
        let g = self.geometry(pose);
        let bends = self.bends(&g);
        let mut ok = true;
        // Condition number last: it is the expensive one.
        self.kinematic_violations(&g, &bends, f64::NAN, |_| {
            ok = false;
            false
        });
        ok && self.conditioning.condition_number(&g.jacobian()) <= self.params.limits.condition_max
    }

    /// Calls `sink` with each violated kinematic limit until it returns false. A NaN condition
    /// number skips the conditioning check. A joint angle is computed only for a joint beyond
    /// its limit, to report it.
    fn kinematic_violations(
        &self,
        g: &PoseGeometry,
        bends: &Bends,
        condition_number: f64,
        mut sink: impl FnMut(Violation) -> bool,
    ) {
        let l = &self.params.limits;
        for i in 0..LEGS {
            let leg = i + 1;
            let length_m = g.rod_lengths_m[i];
            if length_m < l.rod_min_m
                && !sink(Violation::RodTooShort {
                    leg,
                    length_m,
                    min_m: l.rod_min_m,
                })
            {
                return;
            }
            if length_m > l.rod_max_m
                && !sink(Violation::RodTooLong {
                    leg,
                    length_m,
                    max_m: l.rod_max_m,
                })
            {
                return;
            }
        }
        let (cos_max, sin_max) = self.joint_limit_cos_sin;
        for k in 0..2 * LEGS {
            if !bends.beyond(k, cos_max, sin_max) {
                continue;
            }
            let (leg, angle_deg, max_deg) = (
                k % LEGS + 1,
                deg_from_rad(bends.angle_rad(k)),
                l.joint_max_deg,
            );
            let violation = if k < LEGS {
                Violation::UJointAngle {
                    leg,
                    angle_deg,
                    max_deg,
                }
            } else {
                Violation::SJointAngle {
                    leg,
                    angle_deg,
                    max_deg,
                }
            };
            if !sink(violation) {
                return;
            }
        }
        // `!(a <= b)` so that an infinite condition number is a violation too.
        if !condition_number.is_nan() && !(condition_number <= l.condition_max) {
            sink(Violation::Conditioning {
                condition_number,
                max: l.condition_max,
            });
        }
    }

    /// Every rod force beyond `limits.rod_force_max_n`.
    pub fn force_violations(&self, rod_forces_n: &[f64; LEGS]) -> Vec<Violation> {
        let max_n = self.params.limits.rod_force_max_n;
        rod_forces_n
            .iter()
            .enumerate()
            .filter(|(_, f)| !(f.abs() <= max_n))
            .map(|(i, &force_n)| Violation::RodForce {
                leg: i + 1,
                force_n,
                max_n,
            })
            .collect()
    }
}

/// The angles θ ∈ [0, π] between the eight pairs (ŝ, n) of a pose's joints, U joints first, held
/// as |ŝ × n|² = (|ŝ|·|n|·sin θ)² and ŝ·n = |ŝ|·|n|·cos θ, one array each so that the angles are
/// computed side by side.
#[derive(Debug, Clone, Copy)]
struct Bends {
    cross_squared: [f64; 2 * LEGS],
    dot: [f64; 2 * LEGS],
}

impl Bends {
    /// Joint k's θ, rad: the arctangent of |ŝ × n| and ŝ·n, which keeps its precision near 0,
    /// where the arccosine of a dot product loses half of it. The same value, bit for bit, as
    /// the one [`angles_of_squared`] gives inverse kinematics.
    #[inline]
    fn angle_rad(&self, k: usize) -> f64 {
        angle_of(self.cross_squared[k].sqrt(), self.dot[k])
    }

    /// Joint k's θ > θmax, for θmax ∈ (0, π/2] given by its cosine and sine, without computing
    /// θ: |ŝ × n|·cos θmax − (ŝ·n)·sin θmax = |ŝ|·|n|·sin(θ − θmax), positive exactly when
    /// θ > θmax (θ − θmax < π). With ŝ·n ≥ 0 both sides are non-negative and are compared
    /// squared, which spares the square root; ŝ·n < 0 means θ > π/2 ≥ θmax. Not a number
    /// counts as beyond.
    #[inline]
    fn beyond(&self, k: usize, cos_max: f64, sin_max: f64) -> bool {
        let d = self.dot[k];
        if !(d >= 0.0) {
            return true;
        }
        let c2 = self.cross_squared[k];
        c2 * (cos_max * cos_max) > (d * d) * (sin_max * sin_max)
    }
}

#[cfg(test)]
mod tests;
