//! The geometry of one pose, computed once and shared by inverse kinematics, the Jacobian,
//! forward kinematics and the dynamics: rotation, platform centre, anchor offsets, rod vectors,
//! and the partial derivatives of all of them with respect to q = (x, z, β, γ).
//!
//! Everything here runs every control tick, several times, so the products with the constant
//! zeros and ones of R = Rz(γ)·Ry(β), ∂p/∂q and Ω are written out rather than left to general
//! matrix products.

use super::{LEGS, Pose};
use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector3};

/// The geometry of one pose.
#[derive(Debug, Clone)]
pub(super) struct PoseGeometry {
    /// R = Rz(γ)·Ry(β).
    pub rotation: Matrix3<f64>,
    /// Platform centre p = (x, (x − L)·tan γ, z).
    pub position: Vector3<f64>,
    /// ∂p/∂q.
    pub position_jacobian: Matrix3x4<f64>,
    /// Ω with ω = Ω·q̇: columns 0, 0, Rz(γ)·e_y, e_z.
    pub angular_jacobian: Matrix3x4<f64>,
    /// rᵢ = R·bᵢ, the platform anchors relative to the centre, in the base frame.
    pub anchor_offsets: [Vector3<f64>; LEGS],
    /// sᵢ = Bᵢ − Aᵢ.
    pub rod_vectors: [Vector3<f64>; LEGS],
    /// ρᵢ = |sᵢ|.
    pub rod_lengths_m: [f64; LEGS],
    /// ŝᵢ = sᵢ/ρᵢ.
    pub rod_units: [Vector3<f64>; LEGS],
    /// tan γ and x − L, kept for the second derivatives of p.
    pub tan_yaw: f64,
    pub x_minus_l: f64,
}

impl PoseGeometry {
    #[inline(always)]
    pub fn new(
        pose: &Pose,
        base_radius_m: f64,
        base_anchors: &[Vector3<f64>; LEGS],
        platform_anchors: &[Vector3<f64>; LEGS],
    ) -> Self {
        let (sb, cb) = pose.pitch_rad().sin_cos();
        let (sg, cg) = pose.yaw_rad().sin_cos();
        // Rz(γ)·Ry(β), multiplied out.
        #[rustfmt::skip]
        let rotation = Matrix3::new(
            cg * cb, -sg, cg * sb,
            sg * cb,  cg, sg * sb,
            -sb,     0.0, cb,
        );
        let tan_yaw = sg / cg;
        let x_minus_l = pose.x_m() - base_radius_m;
        let position = Vector3::new(pose.x_m(), x_minus_l * tan_yaw, pose.z_m());
        let sec2 = 1.0 / (cg * cg);
        #[rustfmt::skip]
        let position_jacobian = Matrix3x4::new(
            1.0,     0.0, 0.0, 0.0,
            tan_yaw, 0.0, 0.0, x_minus_l * sec2,
            0.0,     1.0, 0.0, 0.0,
        );
        #[rustfmt::skip]
        let angular_jacobian = Matrix3x4::new(
            0.0, 0.0, -sg, 0.0,
            0.0, 0.0,  cg, 0.0,
            0.0, 0.0, 0.0, 1.0,
        );
        let anchor_offsets = platform_anchors.map(|b| rotation * b);
        let rod_vectors: [Vector3<f64>; LEGS] =
            std::array::from_fn(|i| position + anchor_offsets[i] - base_anchors[i]);
        let rod_lengths_m = rod_vectors.map(|s| s.norm());
        let rod_units = std::array::from_fn(|i| rod_vectors[i] / rod_lengths_m[i]);
        Self {
            rotation,
            position,
            position_jacobian,
            angular_jacobian,
            anchor_offsets,
            rod_vectors,
            rod_lengths_m,
            rod_units,
            tan_yaw,
            x_minus_l,
        }
    }

    /// ∂Bᵢ/∂q = ∂p/∂q + ∂(R·bᵢ)/∂q, where ∂(R·bᵢ)/∂qⱼ = Ωⱼ × rᵢ.
    pub fn anchor_jacobian(&self, leg: usize) -> Matrix3x4<f64> {
        let r = self.anchor_offsets[leg];
        let mut m = self.position_jacobian;
        for j in 0..4 {
            let omega_j: Vector3<f64> = self.angular_jacobian.column(j).into();
            let d = omega_j.cross(&r);
            let mut col = m.column_mut(j);
            col += d;
        }
        m
    }

    /// J = ∂ρ/∂q, row i = ŝᵢᵀ·∂Bᵢ/∂q.
    ///
    /// Written out: ŝᵀ·(Ωⱼ × r) = Ωⱼ·(r × ŝ), and only Ω's last two columns and ∂p/∂q's four
    /// non-zero entries are not zero, so a row is one cross product and a few products:
    /// [ŝx + ŝy·tan γ, ŝz, (r × ŝ)·(−sin γ, cos γ, 0), ŝy·(x − L)·sec²γ + (r × ŝ)z].
    #[inline]
    pub fn jacobian(&self) -> Matrix4<f64> {
        let pj = &self.position_jacobian;
        let (minus_sin_yaw, cos_yaw) =
            (self.angular_jacobian[(0, 2)], self.angular_jacobian[(1, 2)]);
        let mut j = Matrix4::zeros();
        for leg in 0..LEGS {
            let u = &self.rod_units[leg];
            let m = self.anchor_offsets[leg].cross(u);
            j[(leg, 0)] = u.x + u.y * pj[(1, 0)];
            j[(leg, 1)] = u.z;
            j[(leg, 2)] = minus_sin_yaw * m.x + cos_yaw * m.y;
            j[(leg, 3)] = u.y * pj[(1, 3)] + m.z;
        }
        j
    }
}
