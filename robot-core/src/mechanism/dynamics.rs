//! Statics and inverse dynamics by virtual work (paper §5.1, design note "Statics and dynamics").
//!
//! For every virtual displacement δq the rods' work Fᵀ·J·δq balances the work of every body's
//! applied-plus-inertial wrench W_b through its Jacobian J_b, so Jᵀ·F = −Σ_b J_bᵀ·W_b with
//! W_b = [m_b·g − m_b·a_b ; −I_b·ω̇_b − ω_b × I_b·ω_b]. Bodies: the platform (centre of mass at its
//! centre), the payload (a slender rod of the patient's height along the platform's x axis, centre
//! of mass at `mass.payload_com_m`), and the four legs (point masses on the leg axis at
//! `mass.leg_com_from_base_m` from the U joint; the file gives them no inertia). J is square here,
//! so F is unique; a singular J is refused rather than answered with unbounded forces.
//!
//! A moving base ([`BaseMotion`]: the lift, the slide, the chassis and its vibration accelerate the
//! spreader's base frame, the slewing device turns it) changes only the bodies' absolute
//! accelerations: for a point at r with relative velocity v and acceleration a in the base frame,
//! a_abs = a_B + α_B × r + ω_B × (ω_B × r) + 2·ω_B × v + a, and a body's absolute angular velocity
//! and acceleration are ω_B + ω and α_B + ω_B × ω + ω̇. The virtual displacements stay relative
//! to the base (the base's axes are driven, not free), so J and every J_b are unchanged.

use super::{
    GRAVITY_M_S2, LEGS, Mechanism, MechanismError, Pose, condition_number, geometry::PoseGeometry,
    singularity_guard,
};
use nalgebra::{Matrix3, Matrix3x4, Vector3, Vector4};

/// The person carried by the sling.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Payload {
    mass_kg: f64,
    height_m: f64,
    /// Where the person's centre of mass sits relative to `mass.payload_com_m`, frame o, m.
    com_offset_m: Vector3<f64>,
}

impl Payload {
    /// A payload of this mass and body length (the length sets its inertia only).
    pub fn new(mass_kg: f64, height_m: f64) -> Result<Self, MechanismError> {
        for (field, value) in [("payload_kg", mass_kg), ("payload_height_m", height_m)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(MechanismError::InvalidInput {
                    field: field.to_string(),
                    value,
                    limit: "must be a finite number, zero or more".to_string(),
                });
            }
        }
        Ok(Self {
            mass_kg,
            height_m,
            com_offset_m: Vector3::zeros(),
        })
    }

    /// An empty sling.
    pub fn none() -> Self {
        Self {
            mass_kg: 0.0,
            height_m: 0.0,
            com_offset_m: Vector3::zeros(),
        }
    }

    /// The same payload with its centre of mass moved by `offset_m` (frame o) from the mechanism
    /// file's `mass.payload_com_m`: a real person does not sit where the model assumes.
    pub fn with_com_offset(self, offset_m: [f64; 3]) -> Self {
        Self {
            com_offset_m: Vector3::from(offset_m),
            ..self
        }
    }

    /// Mass, kg.
    pub fn mass_kg(&self) -> f64 {
        self.mass_kg
    }
}

/// A pose with its velocity q̇ and acceleration q̈ (m/s, rad/s; m/s², rad/s²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionState {
    /// Where the platform is.
    pub pose: Pose,
    /// q̇ = (ẋ, ż, β̇, γ̇).
    pub velocity: Vector4<f64>,
    /// q̈.
    pub acceleration: Vector4<f64>,
}

impl MotionState {
    /// The platform held still at a pose.
    pub fn at_rest(pose: Pose) -> Self {
        Self {
            pose,
            velocity: Vector4::zeros(),
            acceleration: Vector4::zeros(),
        }
    }
}

/// The motion of the spreader's base frame (where the U joints sit) relative to the floor,
/// expressed in the base frame: what the lift, the slide, the chassis (with its vibration) and
/// the slewing device add to the platform's own motion. The slewing axis is the base frame's
/// vertical axis through its origin (ours).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaseMotion {
    /// Acceleration of the base frame's origin, m/s², base-frame components.
    pub acceleration_m_s2: Vector3<f64>,
    /// Angular velocity of the base frame, rad/s.
    pub angular_velocity_rad_s: Vector3<f64>,
    /// Angular acceleration of the base frame, rad/s².
    pub angular_acceleration_rad_s2: Vector3<f64>,
}

impl BaseMotion {
    /// A base standing still.
    pub fn still() -> Self {
        Self {
            acceleration_m_s2: Vector3::zeros(),
            angular_velocity_rad_s: Vector3::zeros(),
            angular_acceleration_rad_s2: Vector3::zeros(),
        }
    }

    /// The base carried by the robot's axes: `horizontal_m_s2` along the transfer line (chassis
    /// plus slide), `vertical_m_s2` upwards (lift plus vibration), turned by the slewing device to
    /// `slew_rad` at `slew_rate_rad_s` and `slew_accel_rad_s2`. The floor-frame acceleration is
    /// rotated into the (slewed) base frame.
    pub fn of_axes(
        horizontal_m_s2: f64,
        vertical_m_s2: f64,
        slew_rad: f64,
        slew_rate_rad_s: f64,
        slew_accel_rad_s2: f64,
    ) -> Self {
        let (s, c) = slew_rad.sin_cos();
        Self {
            acceleration_m_s2: Vector3::new(
                c * horizontal_m_s2,
                -s * horizontal_m_s2,
                vertical_m_s2,
            ),
            angular_velocity_rad_s: Vector3::new(0.0, 0.0, slew_rate_rad_s),
            angular_acceleration_rad_s2: Vector3::new(0.0, 0.0, slew_accel_rad_s2),
        }
    }

    /// The absolute acceleration of a point at `r` (from the base origin) moving with `v` and
    /// `a` relative to the base.
    fn absolute(&self, r: &Vector3<f64>, v: &Vector3<f64>, a: &Vector3<f64>) -> Vector3<f64> {
        let w = &self.angular_velocity_rad_s;
        a + self.acceleration_m_s2
            + self.angular_acceleration_rad_s2.cross(r)
            + w.cross(&w.cross(r))
            + w.cross(v) * 2.0
    }
}

impl Mechanism {
    /// Quasi-static holding forces, N, positive when a rod pushes.
    pub fn static_forces(
        &self,
        pose: &Pose,
        payload: &Payload,
    ) -> Result<[f64; LEGS], MechanismError> {
        self.inverse_dynamics(&MotionState::at_rest(*pose), payload)
    }

    /// Rod forces, N (positive when pushing), that drive the platform through `state`.
    pub fn inverse_dynamics(
        &self,
        state: &MotionState,
        payload: &Payload,
    ) -> Result<[f64; LEGS], MechanismError> {
        self.inverse_dynamics_on(state, payload, &BaseMotion::still())
    }

    /// Rod forces, N, that drive the platform through `state` while its base moves with `base`.
    pub fn inverse_dynamics_on(
        &self,
        state: &MotionState,
        payload: &Payload,
        base: &BaseMotion,
    ) -> Result<[f64; LEGS], MechanismError> {
        let g = self.geometry(&state.pose);
        let jacobian = g.jacobian();
        singularity_guard(&jacobian)?;
        let load = self.generalised_load(&g, state, payload, base);
        // The guard has shown J invertible; the LU solve is backward stable where an explicit
        // inverse would not be.
        let forces =
            jacobian
                .transpose()
                .lu()
                .solve(&(-load))
                .ok_or_else(|| MechanismError::Singular {
                    condition_number: condition_number(&jacobian),
                })?;
        Ok([forces[0], forces[1], forces[2], forces[3]])
    }

    /// Inverse dynamics without the conditioning check, for the simulated backend's force
    /// sensors: near a singularity it answers the large forces a real rod would see.
    pub(crate) fn inverse_dynamics_unchecked(
        &self,
        state: &MotionState,
        payload: &Payload,
        base: &BaseMotion,
    ) -> Result<[f64; LEGS], MechanismError> {
        let g = self.geometry(&state.pose);
        let load = self.generalised_load(&g, state, payload, base);
        let forces =
            g.jacobian()
                .transpose()
                .lu()
                .solve(&(-load))
                .ok_or(MechanismError::Singular {
                    condition_number: f64::INFINITY,
                })?;
        Ok([forces[0], forces[1], forces[2], forces[3]])
    }

    /// The carried mass, kg, that measured holding forces at a pose imply, whatever the
    /// payload's centre of mass. By virtual work the payload's generalised gravity load is
    /// J_cᵀ·m·g = m·J_pᵀ·g + Ωᵀ·(m·r_c × g); gravity is vertical, so its z component is −m·g
    /// exactly and the centre of mass enters only the moments. Hence
    /// m = [Jᵀ·(F_measured − F_empty)]_z / g, with F_empty the forces holding the empty sling.
    /// For a platform at rest.
    pub fn payload_mass_from_forces_kg(
        &self,
        pose: &Pose,
        measured_n: &[f64; LEGS],
    ) -> Result<f64, MechanismError> {
        let empty = self.static_forces(pose, &Payload::none())?;
        let delta = Vector4::from(*measured_n) - Vector4::from(empty);
        let generalised = self.geometry(pose).jacobian().transpose() * delta;
        Ok(generalised[1] / GRAVITY_M_S2)
    }

    /// Rod speeds ρ̇ = J·q̇, m/s.
    pub fn rod_speeds_m_s(&self, pose: &Pose, velocity: &Vector4<f64>) -> [f64; LEGS] {
        let v = self.jacobian(pose) * velocity;
        [v[0], v[1], v[2], v[3]]
    }

    /// Σ_b J_bᵀ·W_b: the generalised force of gravity and inertia on q.
    fn generalised_load(
        &self,
        g: &PoseGeometry,
        state: &MotionState,
        payload: &Payload,
        base: &BaseMotion,
    ) -> Vector4<f64> {
        let m = &self.params().mass;
        let gravity = Vector3::new(0.0, 0.0, -GRAVITY_M_S2);
        let qd = &state.velocity;
        let qdd = &state.acceleration;
        let omega_jac = &g.angular_jacobian;

        // Angular velocity and acceleration: ω = Ω·q̇, ω̇ = Ω·q̈ + (∂Ω/∂γ)·β̇·γ̇.
        let omega = omega_jac * qd;
        let d_omega_d_yaw = Vector3::new(-omega_jac[(1, 2)], omega_jac[(0, 2)], 0.0);
        let omega_dot = omega_jac * qdd + d_omega_d_yaw * (qd[2] * qd[3]);

        // Platform centre acceleration: p̈ = (∂p/∂q)·q̈ plus the curvature of y = (x − L)·tan γ.
        let sec2 = 1.0 + g.tan_yaw * g.tan_yaw;
        let (xd, yawd) = (qd[0], qd[3]);
        let p_curvature =
            2.0 * xd * yawd * sec2 + 2.0 * g.x_minus_l * sec2 * g.tan_yaw * yawd * yawd;
        let p_dd = g.position_jacobian * qdd + Vector3::new(0.0, p_curvature, 0.0);

        // Absolute angular velocity and acceleration of the platform (and payload).
        let w_b = base.angular_velocity_rad_s;
        let omega_abs = w_b + omega;
        let omega_dot_abs = base.angular_acceleration_rad_s2 + w_b.cross(&omega) + omega_dot;
        let rotational = |inertia_body: Matrix3<f64>| -> Vector4<f64> {
            let inertia = g.rotation * inertia_body * g.rotation.transpose();
            let moment = -(inertia * omega_dot_abs) - omega_abs.cross(&(inertia * omega_abs));
            omega_jac.transpose() * moment
        };

        // The platform.
        let p_d = g.position_jacobian * qd;
        let p_abs = base.absolute(&g.position, &p_d, &p_dd);
        let mut load = g.position_jacobian.transpose() * ((gravity - p_abs) * m.platform_kg)
            + rotational(Matrix3::from_diagonal(&Vector3::from(
                m.platform_inertia_kg_m2,
            )));

        // The payload: a slender rod along the platform's x axis through its centre of mass.
        if payload.mass_kg > 0.0 {
            let r_c = g.rotation * (Vector3::from(m.payload_com_m) + payload.com_offset_m);
            let mut j_c: Matrix3x4<f64> = g.position_jacobian;
            for j in 0..4 {
                let omega_j: Vector3<f64> = omega_jac.column(j).into();
                let mut col = j_c.column_mut(j);
                col += omega_j.cross(&r_c);
            }
            let a_c = p_dd + omega_dot.cross(&r_c) + omega.cross(&omega.cross(&r_c));
            let a_c = base.absolute(&(g.position + r_c), &(j_c * qd), &a_c);
            let i_rod = payload.mass_kg * payload.height_m * payload.height_m / 12.0;
            load += j_c.transpose() * ((gravity - a_c) * payload.mass_kg)
                + rotational(Matrix3::from_diagonal(&Vector3::new(0.0, i_rod, i_rod)));
        }

        // The legs: point masses at d from the U joint, moving with d·ŝ̇.
        if m.leg_kg > 0.0 {
            let d = m.leg_com_from_base_m;
            for leg in 0..LEGS {
                let anchor_jac = g.anchor_jacobian(leg);
                let rho = g.rod_lengths_m[leg];
                let unit = g.rod_units[leg];
                let r = g.anchor_offsets[leg];
                let b_d = anchor_jac * qd;
                let b_dd = p_dd + omega_dot.cross(&r) + omega.cross(&omega.cross(&r));
                let rho_d = unit.dot(&b_d);
                let unit_d = (b_d - unit * rho_d) / rho;
                let rho_dd = (b_d.dot(&b_d) + g.rod_vectors[leg].dot(&b_dd) - rho_d * rho_d) / rho;
                let unit_dd = (b_dd - unit * rho_dd - unit_d * (2.0 * rho_d)) / rho;
                let projector = Matrix3::identity() - unit * unit.transpose();
                let j_leg = projector * anchor_jac * (d / rho);
                let a_leg = base.absolute(
                    &(self.base_anchors[leg] + unit * d),
                    &(unit_d * d),
                    &(unit_dd * d),
                );
                load += j_leg.transpose() * ((gravity - a_leg) * m.leg_kg);
            }
        }
        load
    }
}
