//! The simulated world's own truth about the person in the sling: who they really are (not quite
//! who the nurse entered) and how their weight passes from the seat to the sling. Nothing here
//! calls the planner: the world has its own person and its own load model, so a plan can be wrong
//! about it and the robot has to find out from what it measures.
//!
//! - [`PersonDraw`]: the person's deviation from the record, drawn from a seed within
//!   [`WEIGHT_VARIATION_FRACTION`], [`CONTACT_VARIATION_M`] and [`COM_VARIATION_M`].
//! - [`Sling`]: the sling as a strap of stiffness [`SLING_STIFFNESS_N_PER_M`] that takes up the
//!   weight once the platform rises past the height where the fitted strap goes taut; the seat
//!   carries the rest, down to nothing.

use crate::rng::Rng;

/// The true weight lies within this share of the entered weight (issue 15: "weight within ±10%":
/// a ward's estimate of a patient's weight).
pub const WEIGHT_VARIATION_FRACTION: f64 = 0.10;
/// The true sling contact height lies within this of the anthropometric estimate, m (issue 15:
/// "sling contact height within ±30 mm").
pub const CONTACT_VARIATION_M: f64 = 0.030;
/// The person's centre of mass lies within this of the model's `mass.payload_com_m`, per axis of
/// the platform frame (x along the body, y across, z up), m (ours: a person sits off-centre in
/// the sling by a few centimetres, less across it).
pub const COM_VARIATION_M: [f64; 3] = [0.030, 0.010, 0.020];
/// The sling's stiffness once taut, N/m (ours: a polyester sling stretches 15–30 mm under a
/// 50–100 kg person; the planner's `load_engage_mm` is its own, rounder, assumption).
pub const SLING_STIFFNESS_N_PER_M: f64 = 35_000.0;
/// How far from the person's contact height the nurse can still fit the sling, m (ours: the
/// straps' adjustment): within it she fits them snug at the height the robot offers.
pub const FITTING_REACH_M: f64 = 0.05;
/// Stream the person is drawn from, mixed into the world's seed so that the draws do not change
/// the sensor noise (ours).
const PERSON_STREAM: u64 = 0x5EED_0FBE_0D1E_5000;

/// How the person in the sling differs from the record the nurse entered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PersonDraw {
    /// True weight over entered weight.
    pub weight_factor: f64,
    /// True sling contact height minus the estimate from the seat and the entered height, m.
    pub contact_offset_m: f64,
    /// Centre of mass offset from the model's, platform frame, m.
    pub com_offset_m: [f64; 3],
}

impl PersonDraw {
    /// Exactly the person the nurse entered.
    pub fn as_entered() -> Self {
        Self {
            weight_factor: 1.0,
            contact_offset_m: 0.0,
            com_offset_m: [0.0; 3],
        }
    }

    /// A person drawn for a world seed: each deviation uniform within its bound.
    pub fn for_seed(seed: u64) -> Self {
        let mut rng = Rng::new(seed ^ PERSON_STREAM);
        let mut within = |bound: f64| bound * (2.0 * rng.uniform() - 1.0);
        Self {
            weight_factor: 1.0 + within(WEIGHT_VARIATION_FRACTION),
            contact_offset_m: within(CONTACT_VARIATION_M),
            com_offset_m: [
                within(COM_VARIATION_M[0]),
                within(COM_VARIATION_M[1]),
                within(COM_VARIATION_M[2]),
            ],
        }
    }

    /// This person with a different true weight (for tests and scripted rehearsals of a wrong
    /// entry).
    pub fn with_weight_factor(self, weight_factor: f64) -> Self {
        Self {
            weight_factor,
            ..self
        }
    }
}

/// The sling: where its strap goes taut, and what it carries above that.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sling {
    /// Platform height above the seat the person sits on at which the strap is taut, m: fixed by
    /// the person and the fitting, so it carries over from surface to surface.
    taut_above_seat_m: f64,
}

impl Sling {
    /// Fits the sling with the platform at `platform_m` to a person whose contact height (the
    /// platform height at which the strap just meets them) is `contact_m`, seated at `seat_m`;
    /// `None` when the platform is out of the straps' reach of the person. The nurse fits the
    /// straps snug: with the platform above the person's contact height they are shortened to
    /// meet them there, below it they stay slack until the platform rises to the contact height.
    pub fn fit(platform_m: f64, contact_m: f64, seat_m: f64) -> Option<Self> {
        ((platform_m - contact_m).abs() <= FITTING_REACH_M).then(|| Self {
            taut_above_seat_m: platform_m.max(contact_m) - seat_m,
        })
    }

    /// Share of a person of `weight_n` carried by the sling with the platform at `platform_m`
    /// over a seat at `seat_m`: the strap's tension k·stretch, up to the whole weight.
    pub fn load_fraction(&self, platform_m: f64, seat_m: f64, weight_n: f64) -> f64 {
        if weight_n <= 0.0 {
            return 0.0;
        }
        let stretch_m = platform_m - (seat_m + self.taut_above_seat_m);
        (SLING_STIFFNESS_N_PER_M * stretch_m / weight_n).clamp(0.0, 1.0)
    }
}

/// The world's estimate of where the sling meets a person seated at `seat_m`, m: the seat plus
/// the anthropometric share of the person's height (the same share the nurse's record implies),
/// plus this person's own deviation.
pub fn contact_height_m(
    seat_m: f64,
    height_m: f64,
    sling_height_per_height: f64,
    offset_m: f64,
) -> f64 {
    seat_m + sling_height_per_height * height_m + offset_m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_stay_within_their_bounds_and_follow_the_seed() {
        let mut seen_heavier = false;
        let mut seen_lighter = false;
        for seed in 0..500 {
            let d = PersonDraw::for_seed(seed);
            assert!(
                (d.weight_factor - 1.0).abs() <= WEIGHT_VARIATION_FRACTION,
                "{d:?}"
            );
            assert!(d.contact_offset_m.abs() <= CONTACT_VARIATION_M, "{d:?}");
            for (offset, bound) in d.com_offset_m.iter().zip(COM_VARIATION_M) {
                assert!(offset.abs() <= bound, "{d:?}");
            }
            seen_heavier |= d.weight_factor > 1.05;
            seen_lighter |= d.weight_factor < 0.95;
        }
        assert!(seen_heavier && seen_lighter, "the draws do not spread");
        assert_eq!(PersonDraw::for_seed(7), PersonDraw::for_seed(7));
        assert_ne!(PersonDraw::for_seed(7), PersonDraw::for_seed(8));
    }

    #[test]
    fn the_sling_takes_the_weight_by_its_stretch_and_the_seat_the_rest() {
        let weight_n = 70.0 * 9.81;
        // Fitted with the platform exactly at the person's contact height.
        let sling = Sling::fit(0.70, 0.70, 0.45).unwrap();
        assert_eq!(sling.load_fraction(0.70, 0.45, weight_n), 0.0);
        let half = 0.70 + 0.5 * weight_n / SLING_STIFFNESS_N_PER_M;
        assert!((sling.load_fraction(half, 0.45, weight_n) - 0.5).abs() < 1e-12);
        assert_eq!(sling.load_fraction(0.80, 0.45, weight_n), 1.0);
        // Carried over a lower seat, the person sits when the strap is slack over it.
        assert_eq!(sling.load_fraction(0.679, 0.43, weight_n), 0.0);
        // A heavier person stretches it further for the same share.
        let heavy = sling.load_fraction(half, 0.45, 2.0 * weight_n);
        assert!((heavy - 0.25).abs() < 1e-12);
    }

    #[test]
    fn the_nurse_fits_snug_within_reach_and_not_beyond() {
        // Platform above the person's contact height: strapped snug at the platform.
        let above = Sling::fit(0.72, 0.70, 0.45).unwrap();
        assert_eq!(above.load_fraction(0.72, 0.45, 700.0), 0.0);
        assert!(above.load_fraction(0.73, 0.45, 700.0) > 0.0);
        // Below it: slack until the platform reaches the contact height.
        let below = Sling::fit(0.68, 0.70, 0.45).unwrap();
        assert_eq!(below.load_fraction(0.699, 0.45, 700.0), 0.0);
        assert!(below.load_fraction(0.71, 0.45, 700.0) > 0.0);
        assert!(Sling::fit(0.70 + FITTING_REACH_M + 0.001, 0.70, 0.45).is_none());
    }
}
