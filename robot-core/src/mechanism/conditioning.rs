//! The Jacobian's 2-norm condition number, which `analyse` reports and the workspace test bounds,
//! and the singularity guard of statics and inverse dynamics.
//!
//! κ₂(J) = σmax/σmin. nalgebra's SVD (bidiagonalisation and implicit QR, written for any size)
//! gives it at about 3 µs on the project's machine under load. For a 4×4 J the squared singular
//! values are the eigenvalues of the symmetric JᵀJ, and a cyclic Jacobi solve of a 4×4 symmetric
//! matrix is a few sweeps of six plane rotations, about 40% of the SVD's time (the per_tick
//! bench keeps the SVD beside it). It is written by hand on a plain 4×4 array; nalgebra's
//! `symmetric_eigenvalues` (a general tridiagonal QR) was not tried.
//!
//! Forming JᵀJ squares the condition number, and so the rounding's effect on the smallest
//! eigenvalue: its relative error is of order ε·κ², and that of κ half of it. So the eigenvalue
//! route is used only where it answers to well below a millionth: κ ≤ [`EIGEN_CONDITION_MAX`]
//! (ε·κ² ≈ 2e-10 there), which covers every pose of the usable workspace (`limits.condition_max`
//! is at most 1e6 and 20 in the shipped file; the workspace's worst is about 14). Anything else
//! (a badly conditioned or singular pose) gets the SVD as before, so decisions near
//! [`SINGULAR_CONDITION`] are the SVD's.
//!
//! The solve's cost is its chain of dependent square roots and divisions, one chain per plane
//! rotation, so it is kept short three ways. [`WarmStart`]: the model's own calls turn J by a
//! fixed orthogonal basis Q first, the eigenvectors of JᵀJ at the home pose, which leaves the
//! singular values as they are (JQ·(JQ)ᵀ = J·Jᵀ) and makes (JQ)ᵀ(JQ) nearly diagonal over the
//! workspace, so that one or two sweeps fewer are needed. A rotation whose angle is below the
//! rounding of 1 skips its square roots (the exact formula would give cos φ = 1 there too). And
//! the sweeps stop on a quadratic bound: an off-diagonal row r next to a diagonal entry separated
//! by a gap η from the rest of the spectrum moves that eigenvalue by at most r²/η (Li and Li,
//! 2005), which is met a sweep before Weyl's ‖E‖ bound.

use super::{MechanismError, SINGULAR_CONDITION};
use nalgebra::Matrix4;

/// Largest condition number the eigenvalues of JᵀJ are trusted for (ours): there the squared
/// condition number costs ε·κ² ≈ 2e-10 of relative precision; above it the SVD decides.
const EIGEN_CONDITION_MAX: f64 = 1.0e3;

/// Jacobi sweeps allowed before the eigenvalue route gives way to the SVD (ours; a 4×4 needs 3–5).
const JACOBI_MAX_SWEEPS: usize = 10;

/// The sweeps stop when the off-diagonal part E of the rotated matrix has ‖E‖_F at most this share
/// of its smallest diagonal entry (ours). By Weyl's theorem every eigenvalue is then within ‖E‖₂ ≤
/// ‖E‖_F of a diagonal entry, so λmin is known to this relative precision, and κ to half of it.
const JACOBI_TOLERANCE: f64 = 1.0e-13;

/// Jacobi rotations whose (2·a_pq / (a_qq − a_pp))² is below this are taken as tan φ = a_pq /
/// (a_qq − a_pp), cos φ = 1 (ours: a quarter of f64's epsilon). There √(d² + e²) rounds to |d|
/// and the exact formula gives the same rotation, without its two square roots.
pub(super) const SMALL_ROTATION: f64 = f64::EPSILON / 4.0;

/// Below this Frobenius condition number, as a share of [`SINGULAR_CONDITION`], the
/// singularity guard accepts without an SVD (ours). κ_F ≥ κ₂ holds exactly; the factor 2 absorbs
/// the rounding of the explicit inverse, whose relative error is of order κ·ε ≈ 1e-8 here.
const FAST_ACCEPT_SHARE: f64 = 0.5;

/// The 2-norm condition number σmax/σmin (infinite when σmin is 0).
pub fn condition_number(j: &Matrix4<f64>) -> f64 {
    eigen_or_svd(j, condition_number_by_eigenvalues(j))
}

fn eigen_or_svd(j: &Matrix4<f64>, by_eigenvalues: Option<f64>) -> f64 {
    match by_eigenvalues {
        Some(kappa) if kappa <= EIGEN_CONDITION_MAX => kappa,
        _ => svd_condition_number(j),
    }
}

/// The condition number with the eigenvalue solve started from a fixed orthogonal basis Q in
/// which JᵀJ is nearly diagonal over the workspace: J·Q has J's singular values, and its
/// (J·Q)ᵀ(J·Q) = Qᵀ(JᵀJ)Q needs fewer sweeps. The answer is [`condition_number`]'s to the
/// solve's precision (a test holds them together); only the cost differs.
#[derive(Debug, Clone)]
pub(super) struct WarmStart {
    basis: Matrix4<f64>,
}

impl WarmStart {
    /// The basis of JᵀJ's eigenvectors at a reference pose (the home pose), or none (the
    /// identity) when that solve gives nothing finite.
    pub fn new(reference: &Matrix4<f64>) -> Self {
        let eigen = (reference.transpose() * reference).symmetric_eigen();
        let basis = if eigen.eigenvectors.iter().all(|v| v.is_finite()) {
            eigen.eigenvectors
        } else {
            Matrix4::identity()
        };
        Self { basis }
    }

    /// σmax/σmin of `j` (infinite when σmin is 0).
    #[inline]
    pub fn condition_number(&self, j: &Matrix4<f64>) -> f64 {
        eigen_or_svd(j, condition_number_by_eigenvalues(&self.turned(j)))
    }

    /// J·Q, whose singular values are J's.
    #[inline(always)]
    pub fn turned(&self, j: &Matrix4<f64>) -> Matrix4<f64> {
        j * self.basis
    }
}

/// σmax/σmin from nalgebra's SVD: exact to the SVD's backward error at any conditioning.
pub(super) fn svd_condition_number(j: &Matrix4<f64>) -> f64 {
    let sv = j.singular_values();
    let max = sv.max();
    let min = sv.min();
    if min > 0.0 { max / min } else { f64::INFINITY }
}

/// √(λmax/λmin) of JᵀJ by cyclic Jacobi rotations, or None when the solve does not settle or the
/// smallest eigenvalue is not positive (then J is singular or nearly so, and the SVD must say).
pub(super) fn condition_number_by_eigenvalues(j: &Matrix4<f64>) -> Option<f64> {
    jacobi(j).0
}

/// [`condition_number_by_eigenvalues`] and the number of rounds of rotations it took.
#[inline(always)]
pub(super) fn jacobi(j: &Matrix4<f64>) -> (Option<f64>, usize) {
    // JᵀJ; entry (r, c) and (c, r) are the same sum in the same order, so it is exactly symmetric.
    let mut a: [[f64; 4]; 4] =
        std::array::from_fn(|r| std::array::from_fn(|c| j.column(r).dot(&j.column(c))));
    // A sweep is three rounds of two disjoint planes. A rotation in (p, q) leaves a_rr, a_ss and
    // a_rs of the other plane (r, s) as they are, so both rotations of a round are worked out
    // from the matrix before it, side by side, and then applied; the two commute. The matrix is
    // checked before every round, not every sweep: the check runs beside the next round's
    // rotations, and the solve often settles within a sweep.
    const PLANES: [((usize, usize), (usize, usize)); 3] =
        [((0, 1), (2, 3)), ((0, 2), (1, 3)), ((0, 3), (1, 2))];
    for rounds in 0..3 * JACOBI_MAX_SWEEPS {
        if let Some(settled) = settled(&a) {
            return (settled, rounds);
        }
        let (first, second) = PLANES[rounds % 3];
        round(&mut a, first, second);
    }
    (None, 3 * JACOBI_MAX_SWEEPS)
}

/// Whether the rotated matrix `a` = D + E (D its diagonal) has settled: Some(Some(κ)) when its
/// extreme diagonal entries are its extreme eigenvalues to [`JACOBI_TOLERANCE`], Some(None)
/// when it is not positive definite as computed (singular or nearly so) or not finite, None
/// while it needs more sweeps.
///
/// An eigenvalue is within ‖E‖₂ ≤ ‖E‖_F of its diagonal entry (Weyl), and, when that entry
/// d_i lies a gap η from the spectrum of the rest of the matrix, within r_i²/η, where r_i is
/// the norm of row i's off-diagonal part (Li and Li, Linear Algebra Appl. 395, 2005). The rest
/// of the matrix has its eigenvalues within ‖E‖_F of its own diagonal entries, so
/// η ≥ min_{j≠i} |d_j − d_i| − ‖E‖_F. The smaller of the two bounds is used for λmin and λmax.
#[inline(always)]
fn settled(a: &[[f64; 4]; 4]) -> Option<Option<f64>> {
    let (mut lo, mut hi) = (0, 0);
    for i in 1..4 {
        if a[i][i] < a[lo][lo] {
            lo = i;
        }
        if a[i][i] > a[hi][hi] {
            hi = i;
        }
    }
    let (min, max) = (a[lo][lo], a[hi][hi]);
    // r_i² for every row, and ‖E‖_F² = Σ_i r_i².
    let rows: [f64; 4] = std::array::from_fn(|i| {
        let mut sum = 0.0;
        for (j, value) in a[i].iter().enumerate() {
            if j != i {
                sum += value * value;
            }
        }
        sum
    });
    let off_squared = rows[0] + rows[1] + rows[2] + rows[3];
    if !(min > 0.0 && max.is_finite() && off_squared.is_finite()) {
        return Some(None);
    }
    // The distance from d_i to the nearest other diagonal entry.
    let spacing = |i: usize| -> f64 {
        let mut nearest = f64::INFINITY;
        for j in 0..4 {
            if j != i {
                nearest = nearest.min((a[j][j] - a[i][i]).abs());
            }
        }
        nearest
    };
    let (spacing_lo, spacing_hi) = (spacing(lo), spacing(hi));
    // First without the square root (most checks fail, and the rotations beside them need the
    // divider): Weyl's bound ‖E‖_F ≤ τ·d_i as squares, and the quadratic one with η at its
    // largest, r_i² ≤ τ·d_i·spacing.
    let weyl_lo = off_squared <= (JACOBI_TOLERANCE * min) * (JACOBI_TOLERANCE * min);
    let weyl_hi = off_squared <= (JACOBI_TOLERANCE * max) * (JACOBI_TOLERANCE * max);
    if (!weyl_lo && rows[lo] > JACOBI_TOLERANCE * min * spacing_lo)
        || (!weyl_hi && rows[hi] > JACOBI_TOLERANCE * max * spacing_hi)
    {
        return None;
    }
    let off = off_squared.sqrt();
    // r_i²/η ≤ τ·d_i with η = spacing − ‖E‖_F > 0, multiplied out.
    let quadratic = |i: usize, d: f64, spacing: f64| -> bool {
        let gap = spacing - off;
        gap > 0.0 && rows[i] <= JACOBI_TOLERANCE * d * gap
    };
    ((weyl_lo || quadratic(lo, min, spacing_lo)) && (weyl_hi || quadratic(hi, max, spacing_hi)))
        .then(|| Some((max / min).sqrt()))
}

/// The Jacobi rotations in two disjoint planes (p, q) and (r, s).
#[inline(always)]
fn round(a: &mut [[f64; 4]; 4], first: (usize, usize), second: (usize, usize)) {
    let one = rotation(a, first.0, first.1);
    let two = rotation(a, second.0, second.1);
    apply(a, first, second, one);
    apply(a, second, first, two);
}

/// The Jacobi rotation in the plane (p, q) that zeroes a[p][q], as (tan φ, cos φ, sin φ); None
/// when a[p][q] is already zero.
#[inline(always)]
fn rotation(a: &[[f64; 4]; 4], p: usize, q: usize) -> Option<(f64, f64, f64)> {
    let apq = a[p][q];
    if apq == 0.0 {
        return None;
    }
    let d = a[q][q] - a[p][p];
    let e = 2.0 * apq;
    let (t, c) = if e * e < SMALL_ROTATION * (d * d) {
        // φ ≈ e/(2d), below the rounding of 1 in cos φ: the exact formula's r rounds to |d|,
        // and it gives this t and c = 1 too.
        (apq / d, 1.0)
    } else {
        exact_rotation(d, e)
    };
    Some((t, c, t * c))
}

/// tan φ and cos φ of the rotation with cot 2φ = d/e, d = a_qq − a_pp, e = 2·a_pq, the smaller
/// root (|φ| ≤ π/4): t = sign(d)·e/(|d| + √(d² + e²)), and cos φ from
/// cos²φ = (1 + cos 2φ)/2 = (|d| + r)/(2r), so that the two divisions run side by side.
#[inline(always)]
pub(super) fn exact_rotation(d: f64, e: f64) -> (f64, f64) {
    let r = (d * d + e * e).sqrt();
    let denominator = d.abs() + r;
    let t = if d < 0.0 { -e } else { e } / denominator;
    let c = (denominator / (2.0 * r)).sqrt();
    (t, c)
}

/// Applies a rotation from [`rotation`] in the plane (p, q), whose other indices are `others`:
/// a ← Gᵀ·a·G.
#[inline(always)]
fn apply(
    a: &mut [[f64; 4]; 4],
    (p, q): (usize, usize),
    others: (usize, usize),
    rotation: Option<(f64, f64, f64)>,
) {
    let Some((t, c, s)) = rotation else {
        return;
    };
    let apq = a[p][q];
    a[p][p] -= t * apq;
    a[q][q] += t * apq;
    a[p][q] = 0.0;
    a[q][p] = 0.0;
    for k in [others.0, others.1] {
        let (akp, akq) = (a[k][p], a[k][q]);
        let new_p = c * akp - s * akq;
        let new_q = s * akp + c * akq;
        a[k][p] = new_p;
        a[p][k] = new_p;
        a[k][q] = new_q;
        a[q][k] = new_q;
    }
}

/// The singularity guard of statics and inverse dynamics: refuses exactly the poses whose
/// 2-norm condition number κ₂ exceeds [`SINGULAR_CONDITION`], without paying for an SVD at the
/// poses the robot actually uses.
///
/// Why it is sound: for any invertible n×n matrix ‖A‖₂ ≤ ‖A‖_F ≤ √n·‖A‖₂, so
/// κ₂(J) ≤ κ_F(J) = ‖J‖_F·‖J⁻¹‖_F ≤ n·κ₂(J). A κ_F at or below half the bound therefore proves
/// κ₂ is below it and the pose is accepted with a 4×4 inverse and two Frobenius norms (tens of
/// nanoseconds). Anything else (κ_F above that, or J not invertible) is decided by the SVD
/// condition number as before, which the refusal also reports. The decision is the SVD guard's
/// in every case; only the cost differs. A J that is not finite is refused as singular (infinite
/// condition number) without an SVD, which would not terminate on it.
pub(crate) fn singularity_guard(j: &Matrix4<f64>) -> Result<(), MechanismError> {
    if !j.iter().all(|v| v.is_finite()) {
        return Err(MechanismError::Singular {
            condition_number: f64::INFINITY,
        });
    }
    if let Some(inverse) = j.try_inverse() {
        let frobenius_condition = j.norm() * inverse.norm();
        if frobenius_condition <= SINGULAR_CONDITION * FAST_ACCEPT_SHARE {
            return Ok(());
        }
    }
    // κ_F > 5e7 means κ₂ > 1.25e7, far beyond the eigenvalue route's range: straight to the SVD.
    let condition_number = svd_condition_number(j);
    if condition_number <= SINGULAR_CONDITION {
        Ok(())
    } else {
        Err(MechanismError::Singular { condition_number })
    }
}
