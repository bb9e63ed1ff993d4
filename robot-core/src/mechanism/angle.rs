//! The angle between two vectors from the sine-like and cosine-like parts the joint angles are
//! computed from: atan2(y, x) for y ≥ 0, to within 2 ulps of libm's correctly rounded `atan2`
//! (a test holds it there), and much cheaper.
//!
//! Each of the eight joint angles of a pose is one of these, every control tick, and libm's
//! `atan2` (correctly rounded, with a slow path) was most of inverse kinematics' time. Here the
//! argument is reduced by octant to a ratio t ∈ [0, 1], then to |v| ≤ tan(π/8) (by
//! atan t = π/4 + atan((t − 1)/(t + 1)) above tan(π/8)), and atan v is fdlibm's polynomial,
//! which holds to under 1 ulp on |v| ≤ 7/16. Only selects and one division, no table and no call,
//! so the eight angles of a pose overlap. Below 45° the result is atan t itself, so the small
//! angles near a joint's neutral keep their full relative precision.

use std::f64::consts::{FRAC_PI_2, FRAC_PI_4, PI};

/// The odd polynomial of fdlibm's `atan` on |v| ≤ 7/16: atan v = v − v·(z·T(z)), z = v², with T's
/// coefficients aT[0..10], written to the digits that give the same doubles (fdlibm 5.3, s_atan.c. Developed at SunPro, a Sun Microsystems, Inc.
/// business. Permission to use, copy, modify, and distribute this software is freely granted,
/// provided that this notice is preserved.)
const FDLIBM_ATAN_T: [f64; 11] = [
    0.333_333_333_333_329_3,
    -0.199_999_999_998_764_83,
    0.142_857_142_725_034_66,
    -0.111_111_104_054_623_56,
    0.090_908_871_334_365_07,
    -0.076_918_762_050_448_3,
    0.066_610_731_373_875_31,
    -0.058_335_701_337_905_735,
    0.049_768_779_946_159_324,
    -0.036_531_572_744_216_916,
    0.016_285_820_115_365_782,
];

/// tan(π/8) = √2 − 1: above it a ratio is reduced once more.
const TAN_PI_8: f64 = 0.414_213_562_373_095;

/// atan v for |v| ≤ tan(π/8), fdlibm's way: the even and odd halves of T evaluated side by side.
#[inline(always)]
fn atan_reduced(v: f64) -> f64 {
    let t = &FDLIBM_ATAN_T;
    let z = v * v;
    let w = z * z;
    let s1 = z * (t[0] + w * (t[2] + w * (t[4] + w * (t[6] + w * (t[8] + w * t[10])))));
    let s2 = w * (t[1] + w * (t[3] + w * (t[5] + w * (t[7] + w * t[9]))));
    v - v * (s1 + s2)
}

/// atan2(y, x) for y ≥ 0 (a norm): the angle in [0, π] of the point (x, y). Not a number in,
/// not a number out; (0, 0) gives 0, like `atan2`.
#[inline(always)]
pub(super) fn angle_of(y: f64, x: f64) -> f64 {
    if usable(y, x) {
        reduced_angle(y, x)
    } else {
        y.atan2(x)
    }
}

/// The angles of N points at once, each exactly as [`angle_of`] gives it, from the squares of the
/// sine-like parts (|s × n|², whose square root is taken here) and the cosine-like parts. The
/// lanes are computed without branches, so that the compiler packs them two to a vector
/// instruction (square roots and divisions included); the rare lane [`reduced_angle`] does not
/// cover is computed again by `atan2` afterwards.
#[inline(always)]
pub(super) fn angles_of_squared<const N: usize>(y_squared: &[f64; N], x: &[f64; N]) -> [f64; N] {
    let mut y = [0.0; N];
    let mut angles = [0.0; N];
    for k in 0..N {
        y[k] = y_squared[k].sqrt();
        angles[k] = reduced_angle(y[k], x[k]);
    }
    for k in 0..N {
        if !usable(y[k], x[k]) {
            angles[k] = y[k].atan2(x[k]);
        }
    }
    angles
}

/// True when [`reduced_angle`] answers for (y, x): the larger of y and |x| is positive (not both
/// zero, which no valid pose has, and not a number).
#[inline(always)]
fn usable(y: f64, x: f64) -> bool {
    let ax = x.abs();
    (if y > ax { y } else { ax }) > 0.0
}

/// atan2(y, x) for y ≥ 0 where [`usable`], branch-free (every choice is a select).
#[inline(always)]
fn reduced_angle(y: f64, x: f64) -> f64 {
    let ax = x.abs();
    // Octant: the smaller of the two over the larger, then 90° minus and 180° minus as needed.
    let steep = y > ax;
    let num = if steep { ax } else { y };
    let den = if steep { y } else { ax };
    let far = num > TAN_PI_8 * den;
    // (num − den)/(num + den) = (t − 1)/(t + 1) with t = num/den, in one division.
    let top = if far { num - den } else { num };
    let bottom = if far { num + den } else { den };
    let v = top / bottom;
    let mut angle = if far { FRAC_PI_4 } else { 0.0 } + atan_reduced(v);
    angle = if steep { FRAC_PI_2 - angle } else { angle };
    if x < 0.0 { PI - angle } else { angle }
}
