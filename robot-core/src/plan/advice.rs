//! What would work: when the planner refuses a transfer, it looks for the nearest seat height of
//! one of the two surfaces (within that kind's range in the robot file) at which it can plan the
//! same transfer for the same patient, so a nurse is told "lower the bed to 672 mm", not only
//! which rod would break. The search re-plans the whole transfer at each candidate (the same
//! check as any plan: the advice is only ever a seat height that plans), bisecting on whole
//! millimetres between the refused height and a feasible end of the kind's range.
//!
//! Bisection assumes one boundary between the refused height and the feasible end; if the
//! feasible heights were not one interval the answer is still feasible, only perhaps not the
//! extreme one.

use super::{Axes, PlanError, Planner, Surface, SurfaceKind, TransferRequest};
use crate::units;

/// Which of the two surfaces the advice is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Side {
    /// Where the patient sits now (the request's `source`; `from` in the APIs).
    Source,
    /// Where they go (`destination`; `to`).
    Destination,
}

impl Side {
    /// The name the APIs use for this surface: `from` or `to`.
    pub fn field(self) -> &'static str {
        match self {
            Self::Source => "from",
            Self::Destination => "to",
        }
    }
}

/// Whether the advised seat height is the highest or the lowest the planner can serve.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bound {
    /// The refused seat was too high: this is the highest that plans.
    Highest,
    /// The refused seat was too low: this is the lowest that plans.
    Lowest,
}

impl Bound {
    /// `highest` or `lowest`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Highest => "highest",
            Self::Lowest => "lowest",
        }
    }
}

/// A seat height at which the refused transfer plans.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeatAdvice {
    /// Which surface to change.
    pub side: Side,
    /// Its kind.
    pub kind: SurfaceKind,
    /// The seat height that was refused, mm.
    pub refused_mm: f64,
    /// The seat height that plans, mm (whole millimetres but where the kind's range ends on a
    /// fraction).
    pub seat_mm: f64,
    /// Whether it is the highest or the lowest that plans.
    pub bound: Bound,
}

impl std::fmt::Display for SeatAdvice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let action = match self.side {
            Side::Source => "lifted from",
            Side::Destination => "lowered onto",
        };
        let verb = match self.bound {
            Bound::Highest => "lower",
            Bound::Lowest => "raise",
        };
        write!(
            f,
            "the {} {kind} seat height this patient can be {action} is {seat:.0} mm ({} mm was \
             refused): {verb} the {kind} to {seat:.0} mm",
            self.bound.name(),
            self.refused_mm,
            kind = self.kind.name(),
            seat = self.seat_mm,
        )
    }
}

/// Stop bisecting when the feasible and the refused heights are this close, mm (ours: a seat is
/// set to the millimetre at best).
const RESOLUTION_MM: f64 = 1.0;

impl Planner {
    /// The nearest seat height, of the source or the destination, at which `request` plans from
    /// `start`; `None` when the request plans as it is, or when no seat height of either surface
    /// within its kind's range would make it plan (the refusal is not about a seat height).
    ///
    /// The surface tried first is the one of the stage that was refused (the source for the
    /// approach and the lift, the destination for the lowering, the higher one for the carry,
    /// whose height follows the higher surface).
    pub fn seat_advice(&self, request: &TransferRequest, start: &Axes) -> Option<SeatAdvice> {
        let refused = match self.plan(request, start) {
            Ok(_) => return None,
            Err(PlanError::Infeasible(i)) => i,
            Err(PlanError::InvalidInput { .. }) => return None,
        };
        let sides = match refused.stage {
            super::Stage::Approach | super::Stage::Lift => [Side::Source, Side::Destination],
            super::Stage::Lower => [Side::Destination, Side::Source],
            super::Stage::SteadyTransport => {
                if request.source.seat_height_m() >= request.destination.seat_height_m() {
                    [Side::Source, Side::Destination]
                } else {
                    [Side::Destination, Side::Source]
                }
            }
        };
        sides
            .into_iter()
            .find_map(|side| self.seat_advice_for(request, start, side))
    }

    /// The nearest seat height of one surface at which the request plans.
    fn seat_advice_for(
        &self,
        request: &TransferRequest,
        start: &Axes,
        side: Side,
    ) -> Option<SeatAdvice> {
        let surface = match side {
            Side::Source => request.source,
            Side::Destination => request.destination,
        };
        let kind = surface.kind();
        let range = kind.seat_range(&self.robot);
        // Seat heights are given and advised in whole mm: the range as the file wrote it, the
        // refused height as it was given.
        let (min_mm, max_mm) = (units::file_mm(range.min_m), units::file_mm(range.max_m));
        let refused_mm = units::file_mm(surface.seat_height_m());
        let plans = |mm: f64| -> bool {
            let Ok(seat) = Surface::new(kind, Some(mm), &self.robot, side.field()) else {
                return false;
            };
            let mut r = *request;
            match side {
                Side::Source => r.source = seat,
                Side::Destination => r.destination = seat,
            }
            self.plan(&r, start).is_ok()
        };
        let below = (min_mm < refused_mm && plans(min_mm))
            .then(|| Self::bisect(min_mm, refused_mm, &plans));
        let above = (max_mm > refused_mm && plans(max_mm))
            .then(|| Self::bisect(max_mm, refused_mm, &plans));
        let (seat_mm, bound) = match (below, above) {
            (Some(b), Some(a)) if (a - refused_mm) < (refused_mm - b) => (a, Bound::Lowest),
            (Some(b), _) => (b, Bound::Highest),
            (None, Some(a)) => (a, Bound::Lowest),
            (None, None) => return None,
        };
        Some(SeatAdvice {
            side,
            kind,
            refused_mm,
            seat_mm,
            bound,
        })
    }

    /// Between a seat height that plans and one that does not, the one that plans nearest the
    /// refused one, to `RESOLUTION_MM`, on whole millimetres.
    fn bisect(mut feasible_mm: f64, mut refused_mm: f64, plans: &impl Fn(f64) -> bool) -> f64 {
        while (refused_mm - feasible_mm).abs() > RESOLUTION_MM {
            let mid = ((feasible_mm + refused_mm) / 2.0).round();
            if mid == feasible_mm || mid == refused_mm {
                break;
            }
            if plans(mid) {
                feasible_mm = mid;
            } else {
                refused_mm = mid;
            }
        }
        feasible_mm
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{MechanismParams, RobotParams};
    use crate::plan::Patient;

    fn planner() -> Planner {
        Planner::new(MechanismParams::shipped(), RobotParams::shipped())
    }

    fn request(
        p: &Planner,
        height_mm: f64,
        from: (SurfaceKind, f64),
        to: (SurfaceKind, f64),
    ) -> TransferRequest {
        let robot = p.robot();
        TransferRequest::new(
            Patient::new(height_mm, 70.0, robot).unwrap(),
            Surface::new(from.0, Some(from.1), robot, "from").unwrap(),
            Surface::new(to.0, Some(to.1), robot, "to").unwrap(),
            None,
            robot,
        )
        .unwrap()
    }

    fn with_seat(r: &TransferRequest, p: &Planner, side: Side, mm: f64) -> TransferRequest {
        let mut r = *r;
        let kind = match side {
            Side::Source => r.source.kind(),
            Side::Destination => r.destination.kind(),
        };
        let seat = Surface::new(kind, Some(mm), p.robot(), "seat").unwrap();
        match side {
            Side::Source => r.source = seat,
            Side::Destination => r.destination = seat,
        }
        r
    }

    /// The case: a tall patient from a bed raised to 700 mm is refused; the advice is
    /// the highest bed height that plans, to the millimetre: it plans, one millimetre more not.
    #[test]
    fn a_tall_patient_from_a_high_bed_is_told_the_highest_bed_height_that_plans() {
        let p = planner();
        let start = p.parked();
        let req = request(
            &p,
            1700.0,
            (SurfaceKind::Bed, 700.0),
            (SurfaceKind::Chair, 450.0),
        );
        assert!(p.plan(&req, &start).is_err(), "the case must be refused");
        let advice = p
            .seat_advice(&req, &start)
            .expect("a seat height that plans");
        assert_eq!(advice.side, Side::Source);
        assert_eq!(advice.kind, SurfaceKind::Bed);
        assert_eq!(advice.bound, Bound::Highest);
        assert_eq!(advice.refused_mm, 700.0);
        assert!(advice.seat_mm < 700.0, "{advice:?}");
        let at = with_seat(&req, &p, Side::Source, advice.seat_mm);
        assert!(p.plan(&at, &start).is_ok(), "the advice plans: {advice:?}");
        let above = with_seat(&req, &p, Side::Source, advice.seat_mm + RESOLUTION_MM);
        assert!(
            p.plan(&above, &start).is_err(),
            "not the highest: {advice:?}"
        );
        let text = advice.to_string();
        assert!(
            text.contains(&format!(
                "highest bed seat height this patient can be lifted from is {:.0} mm",
                advice.seat_mm
            )),
            "{text}"
        );
    }

    #[test]
    fn onto_a_high_bed_the_advice_is_about_the_destination() {
        let p = planner();
        let start = p.parked();
        let req = request(
            &p,
            1700.0,
            (SurfaceKind::Chair, 450.0),
            (SurfaceKind::Bed, 700.0),
        );
        assert!(p.plan(&req, &start).is_err(), "the case must be refused");
        let advice = p
            .seat_advice(&req, &start)
            .expect("a seat height that plans");
        assert_eq!(advice.side, Side::Destination);
        assert_eq!(advice.bound, Bound::Highest);
        let at = with_seat(&req, &p, Side::Destination, advice.seat_mm);
        assert!(p.plan(&at, &start).is_ok(), "the advice plans: {advice:?}");
        assert!(advice.to_string().contains("lowered onto"));
    }

    #[test]
    fn a_transfer_that_plans_gets_no_advice() {
        let p = planner();
        let req = request(
            &p,
            1700.0,
            (SurfaceKind::Chair, 450.0),
            (SurfaceKind::Bed, 550.0),
        );
        assert_eq!(p.seat_advice(&req, &p.parked()), None);
    }

    #[test]
    fn a_refusal_no_seat_height_cures_gets_no_advice() {
        // A lift with no travel cannot carry anyone at any seat height.
        let mut robot = RobotParams::shipped();
        robot.lift.travel_m = 0.0;
        let p = Planner::new(MechanismParams::shipped(), robot);
        let req = request(
            &p,
            1700.0,
            (SurfaceKind::Chair, 450.0),
            (SurfaceKind::Bed, 550.0),
        );
        assert!(p.plan(&req, &p.parked()).is_err());
        assert_eq!(p.seat_advice(&req, &p.parked()), None);
    }

    #[test]
    fn a_refusal_says_by_how_much_so_value_and_limit_do_not_read_as_equal() {
        let inf = crate::plan::Infeasible {
            constraint: "rod_max_m".into(),
            subject: "leg 2".into(),
            stage: crate::plan::Stage::Lift,
            segment: "rise and lean back",
            time_s: 3.0,
            value: 0.60002,
            limit: 0.6,
            unit: "m",
        };
        let text = inf.to_string();
        assert!(
            text.contains("leg 2 at 0.6000 m is 0.0200 mm above rod_max_m (0.6000 m)"),
            "{text}"
        );
        let low = crate::plan::Infeasible {
            constraint: "comfort.band_min_deg".into(),
            subject: "body angle".into(),
            value: 8.8,
            limit: 10.0,
            unit: "degrees",
            ..inf
        };
        assert!(low.to_string().contains("is 1.20 degrees below"), "{low}");
    }
}
