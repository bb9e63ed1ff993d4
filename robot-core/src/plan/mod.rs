//! The transfer planner: from a patient and two surfaces it builds the whole transfer before
//! anything moves, as smooth segments over the robot's axes, and checks every sample against every
//! limit (with rod forces from inverse dynamics). An infeasible plan is refused with the
//! constraint, the time and the value.
//!
//! The robot's axes are the chassis (along the transfer line), the slewing device, the linear
//! slide, the lifting device and the spreader's four freedoms (x, z, pitch, yaw). The slide and
//! the lift make the gross motion; the spreader sets the posture. Each segment moves every axis
//! along a minimum-jerk quintic in a common normalised time, so velocity and acceleration are
//! continuous and rod forces change without jumps (paper §5.2). A segment's duration is the
//! shortest that keeps every axis inside its speed and acceleration limits (times
//! `planner.speed_fraction`); the comfort governor then stretches it while the predicted
//! back-pressure rate is above `comfort.pressure_rate_max_kpa_s`.

mod advice;
mod check;
mod motion;

pub use advice::{Bound, SeatAdvice, Side};
pub use check::Infeasible;
pub(crate) use motion::pose_velocity;
pub use motion::{Motion, Segment, Setpoint};

use crate::config::{MechanismParams, RobotParams, SeatRange};
use crate::hardware::file::Latency;
use crate::mechanism::{Mechanism, Payload};
use crate::tactile::{SurveyStage, TactileModel};
use crate::units;

/// Number of planned axes.
pub const AXES: usize = 8;
/// Chassis position along the transfer line, m.
pub const CHASSIS: usize = 0;
/// Slewing angle, rad.
pub const SLEW: usize = 1;
/// Linear slide extension, m.
pub const SLIDE: usize = 2;
/// Lifting device height, m.
pub const LIFT: usize = 3;
/// Spreader platform x, m.
pub const X: usize = 4;
/// Spreader platform z, m.
pub const Z: usize = 5;
/// Spreader pitch, rad.
pub const PITCH: usize = 6;
/// Spreader yaw, rad.
pub const YAW: usize = 7;
/// Axis names, for messages.
pub const AXIS_NAMES: [&str; AXES] = [
    "chassis", "slewing", "slide", "lift", "x", "z", "pitch", "yaw",
];

/// Positions of every axis (metres and radians).
pub type Axes = [f64; AXES];

/// The robot's four positioned axes, driven by their own motors (the spreader's four are the
/// rods' pose): the chassis along the transfer line, the slewing device, the linear slide and
/// the lifting device.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RobotAxes {
    /// Chassis position along the transfer line, m.
    pub chassis_m: f64,
    /// Slewing angle, rad.
    pub slew_rad: f64,
    /// Linear slide extension, m.
    pub slide_m: f64,
    /// Lifting device height, m.
    pub lift_m: f64,
}

impl RobotAxes {
    /// The positioned axes of a full set.
    pub fn of(axes: &Axes) -> Self {
        Self {
            chassis_m: axes[CHASSIS],
            slew_rad: axes[SLEW],
            slide_m: axes[SLIDE],
            lift_m: axes[LIFT],
        }
    }

    /// Writes them into a full set, leaving the spreader's axes as they are.
    pub fn set_in(&self, axes: &mut Axes) {
        axes[CHASSIS] = self.chassis_m;
        axes[SLEW] = self.slew_rad;
        axes[SLIDE] = self.slide_m;
        axes[LIFT] = self.lift_m;
    }

    /// In the order chassis, slewing, slide, lift (the planner's axis order).
    pub fn to_array(self) -> [f64; 4] {
        [self.chassis_m, self.slew_rad, self.slide_m, self.lift_m]
    }

    /// From chassis, slewing, slide, lift (the planner's axis order).
    pub const fn from_array([chassis_m, slew_rad, slide_m, lift_m]: [f64; 4]) -> Self {
        Self {
            chassis_m,
            slew_rad,
            slide_m,
            lift_m,
        }
    }
}

/// The speeds of the four positioned axes ([`RobotAxes`]).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RobotAxisSpeeds {
    /// Chassis speed along the transfer line, m/s.
    pub chassis_m_s: f64,
    /// Slewing rate, rad/s.
    pub slew_rad_s: f64,
    /// Linear slide speed, m/s.
    pub slide_m_s: f64,
    /// Lifting device speed, m/s.
    pub lift_m_s: f64,
}

impl RobotAxisSpeeds {
    /// From chassis, slewing, slide, lift (the planner's axis order).
    pub const fn from_array([chassis_m_s, slew_rad_s, slide_m_s, lift_m_s]: [f64; 4]) -> Self {
        Self {
            chassis_m_s,
            slew_rad_s,
            slide_m_s,
            lift_m_s,
        }
    }

    /// In the order chassis, slewing, slide, lift.
    pub fn to_array(self) -> [f64; 4] {
        [
            self.chassis_m_s,
            self.slew_rad_s,
            self.slide_m_s,
            self.lift_m_s,
        ]
    }
}

/// The paper's ten test subjects (its Table 3): height, mm, and weight, kg.
pub const PAPER_SUBJECTS: [(f64, f64); 10] = [
    (1550.0, 60.0),
    (1670.0, 70.0),
    (1710.0, 73.0),
    (1750.0, 78.0),
    (1800.0, 85.0),
    (1850.0, 80.0),
    (1700.0, 56.0),
    (1650.0, 55.0),
    (1780.0, 78.0),
    (1790.0, 80.0),
];

/// Why a transfer could not be planned.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PlanError {
    /// An input is outside what the robot supports.
    #[error("{field} = {value} is out of range: {limit}")]
    InvalidInput {
        /// The input's name, as the CLI and APIs spell it.
        field: String,
        /// The value given.
        value: f64,
        /// The accepted range, in words, with its unit.
        limit: String,
    },
    /// A planned sample breaks a limit.
    #[error("{0}")]
    Infeasible(Infeasible),
}

/// The four stages of a transfer (paper §2.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Stage {
    /// Drive to the seated person and put the sling in reach.
    Approach,
    /// The person leaves the seat, rises and leans back into the band.
    Lift,
    /// Carry with the body angle held in the band.
    SteadyTransport,
    /// Lean forward and settle onto the destination.
    Lower,
}

impl Stage {
    /// All four, in order.
    pub const ALL: [Stage; 4] = [
        Self::Approach,
        Self::Lift,
        Self::SteadyTransport,
        Self::Lower,
    ];

    /// The name used in reports and APIs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Approach => "approach",
            Self::Lift => "lift",
            Self::SteadyTransport => "steady_transport",
            Self::Lower => "lower",
        }
    }
}

/// Kinds of surface a person is transferred from or to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SurfaceKind {
    /// A chair.
    Chair,
    /// A wheelchair.
    Wheelchair,
    /// A bed.
    Bed,
    /// A sofa.
    Sofa,
    /// A commode.
    Commode,
}

impl SurfaceKind {
    /// All kinds.
    pub const ALL: [SurfaceKind; 5] = [
        Self::Chair,
        Self::Wheelchair,
        Self::Bed,
        Self::Sofa,
        Self::Commode,
    ];

    /// The kind's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Chair => "chair",
            Self::Wheelchair => "wheelchair",
            Self::Bed => "bed",
            Self::Sofa => "sofa",
            Self::Commode => "commode",
        }
    }

    /// Parses a kind's name.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The kind's seat heights in the robot file.
    pub fn seat_range(self, robot: &RobotParams) -> &SeatRange {
        let s = &robot.surfaces;
        match self {
            Self::Chair => &s.chair,
            Self::Wheelchair => &s.wheelchair,
            Self::Bed => &s.bed,
            Self::Sofa => &s.sofa,
            Self::Commode => &s.commode,
        }
    }
}

/// A surface: its kind and seat height.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Surface {
    kind: SurfaceKind,
    seat_height_m: f64,
}

impl Surface {
    /// A surface of this kind at this seat height (the kind's default without one), refused
    /// outside the kind's range. `field` names the input in the error.
    pub fn new(
        kind: SurfaceKind,
        seat_height_mm: Option<f64>,
        robot: &RobotParams,
        field: &str,
    ) -> Result<Self, PlanError> {
        let range = kind.seat_range(robot);
        // The input is in mm, so it is compared with the range as the file wrote it.
        let (min_mm, max_mm) = (units::file_mm(range.min_m), units::file_mm(range.max_m));
        let Some(mm) = seat_height_mm else {
            return Ok(Self {
                kind,
                seat_height_m: range.default_m,
            });
        };
        if !(mm >= min_mm && mm <= max_mm) {
            return Err(PlanError::InvalidInput {
                field: field.to_string(),
                value: mm,
                limit: format!("a {} seat must be {min_mm}–{max_mm} mm high", kind.name()),
            });
        }
        Ok(Self {
            kind,
            seat_height_m: units::m_from_mm(mm),
        })
    }

    /// The kind.
    pub fn kind(&self) -> SurfaceKind {
        self.kind
    }
    /// Seat height, m.
    pub fn seat_height_m(&self) -> f64 {
        self.seat_height_m
    }
}

/// A patient the robot may carry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Patient {
    height_m: f64,
    mass_kg: f64,
}

impl Patient {
    /// A patient of this height and weight, refused outside the robot file's range.
    pub fn new(height_mm: f64, weight_kg: f64, robot: &RobotParams) -> Result<Self, PlanError> {
        let p = &robot.patient;
        // The input is in mm, so it is compared with the range as the file wrote it.
        let (min_mm, max_mm) = (
            units::file_mm(p.height_min_m),
            units::file_mm(p.height_max_m),
        );
        if !(height_mm >= min_mm && height_mm <= max_mm) {
            return Err(PlanError::InvalidInput {
                field: "height_mm".into(),
                value: height_mm,
                limit: format!("must be {min_mm}–{max_mm} mm"),
            });
        }
        if !(weight_kg >= p.weight_min_kg && weight_kg <= p.weight_max_kg) {
            return Err(PlanError::InvalidInput {
                field: "weight_kg".into(),
                value: weight_kg,
                limit: format!("must be {}–{} kg", p.weight_min_kg, p.weight_max_kg),
            });
        }
        Ok(Self {
            height_m: units::m_from_mm(height_mm),
            mass_kg: weight_kg,
        })
    }

    /// Height, m.
    pub fn height_m(&self) -> f64 {
        self.height_m
    }
    /// Mass, kg.
    pub fn mass_kg(&self) -> f64 {
        self.mass_kg
    }
    /// The payload the sling carries.
    pub fn payload(&self) -> Payload {
        Payload::new(self.mass_kg, self.height_m).unwrap_or_else(|_| Payload::none())
    }
}

/// What to plan: who, from where, to where, how far.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransferRequest {
    /// The patient.
    pub patient: Patient,
    /// Where they sit now.
    pub source: Surface,
    /// Where they go.
    pub destination: Surface,
    /// Distance between the two, m.
    pub distance_m: f64,
}

impl TransferRequest {
    /// A request, with the distance checked against the robot file (the default without one).
    pub fn new(
        patient: Patient,
        source: Surface,
        destination: Surface,
        distance_m: Option<f64>,
        robot: &RobotParams,
    ) -> Result<Self, PlanError> {
        let d = distance_m.unwrap_or(robot.planner.default_distance_m);
        if !(d >= 0.0 && d <= robot.planner.distance_max_m) {
            return Err(PlanError::InvalidInput {
                field: "distance_m".into(),
                value: d,
                limit: format!("must be 0–{} m", robot.planner.distance_max_m),
            });
        }
        Ok(Self {
            patient,
            source,
            destination,
            distance_m: d,
        })
    }
}

/// A whole transfer: the approach (before the nurse confirms the sling) and the transfer itself.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// What was planned.
    pub request: TransferRequest,
    /// Drive up and reach under the person; ends awaiting the sling.
    pub approach: Motion,
    /// Lift, steady transport and lower.
    pub transfer: Motion,
    /// Where the source seat is along the transfer line, m (sling horizontal position).
    pub source_position_m: f64,
    /// Where the destination seat is, m.
    pub destination_position_m: f64,
    /// How long each spreader rod runs over the whole plan, s (for its duty budget).
    pub rod_on_time_s: [f64; crate::mechanism::LEGS],
}

impl Plan {
    /// Total planned motion time, s (not counting the wait for the sling).
    pub fn duration_s(&self) -> f64 {
        self.approach.duration_s() + self.transfer.duration_s()
    }
}

/// The planner: the robot's parameters and models.
#[derive(Debug, Clone)]
pub struct Planner {
    mechanism: Mechanism,
    robot: RobotParams,
    tactile: TactileModel,
    /// How late commands reach the drives (devices on a bus): added to every stop distance.
    latency: Latency,
}

/// Largest number of duration stretches for one segment before giving up (ours).
const MAX_RETIMES: usize = 12;
/// Shortest segment, s (ours): a segment that moves nothing is dropped, one that moves a little
/// still takes this long.
const MIN_SEGMENT_S: f64 = 0.5;

impl Planner {
    /// A planner for these parameters.
    pub fn new(mechanism: MechanismParams, robot: RobotParams) -> Self {
        let tactile = TactileModel::new(&robot.tactile, robot.planner.transport_body_angle_rad);
        Self {
            mechanism: Mechanism::new(mechanism),
            robot,
            tactile,
            latency: Latency::NONE,
        }
    }

    /// This planner for a robot whose commands reach its drives `latency` late (devices on a bus,
    /// `HardwareFile::latency`): every planned sample must leave each axis room to stop within its
    /// stroke or travel, [`Planner::stop_distance_m`] ahead of it. [`Latency::NONE`] (the
    /// simulated robot) checks nothing more: a plan within its acceleration limits can always
    /// stop where it would have.
    pub fn with_latency(mut self, latency: Latency) -> Self {
        self.latency = latency;
        self
    }

    /// The command latency this planner allows for.
    pub fn latency(&self) -> Latency {
        self.latency
    }

    /// How far an axis moving at `speed` goes after the robot decides to stop it: on at that
    /// speed until the command reaches its drive (`latency.command_s`), then braking at
    /// `decel_max` (its rated acceleration, the drives' quick-stop deceleration). In the axis's
    /// unit (m, or rad for the slewing device), always ≥ 0.
    pub fn stop_distance_m(&self, speed: f64, decel_max: f64) -> f64 {
        let v = speed.abs();
        let braking = if decel_max > 0.0 {
            v * v / (2.0 * decel_max)
        } else {
            0.0
        };
        v * self.latency.command_s + braking
    }

    /// The mechanism model.
    pub fn mechanism(&self) -> &Mechanism {
        &self.mechanism
    }
    /// The robot parameters.
    pub fn robot(&self) -> &RobotParams {
        &self.robot
    }

    /// Where the robot parks: spreader at home, slide at the carry position, lift at 0.
    pub fn parked(&self) -> Axes {
        let home = self.mechanism.home();
        let mut a = [0.0; AXES];
        a[SLIDE] = self.robot.planner.carry_slide_m;
        a[Z] = home.z_m();
        a
    }

    /// Height of the platform centre above the floor, m.
    pub fn platform_height_m(&self, a: &Axes) -> f64 {
        self.robot.mount.base_height_m + a[LIFT] + a[Z]
    }

    /// Horizontal position of the platform centre along the transfer line, m.
    pub fn sling_position_m(&self, a: &Axes) -> f64 {
        a[CHASSIS] + a[SLIDE] + a[X]
    }

    /// Platform height at which the sling meets a seated patient on a surface, m.
    pub fn contact_height_m(&self, surface: &Surface, patient: &Patient) -> f64 {
        surface.seat_height_m
            + self.robot.planner.sling_height_per_patient_height * patient.height_m
    }

    /// Share of the person's weight on the sling when the platform is `height_m` high over a
    /// surface whose contact height is `contact_m`.
    pub fn load_fraction(&self, height_m: f64, contact_m: f64) -> f64 {
        ((height_m - contact_m) / (self.robot.planner.load_engage_m)).clamp(0.0, 1.0)
    }

    /// Pitch that gives a body angle, rad.
    fn pitch_for(&self, body_angle_rad: f64) -> f64 {
        self.mechanism.pitch_for_body_angle_rad(body_angle_rad)
    }

    /// Splits a platform height into lift and spreader z: the spreader stays at its home height
    /// and the lift takes the rest, within its travel.
    fn set_height(&self, a: &mut Axes, height_m: f64) {
        let base = self.robot.mount.base_height_m;
        let z_home = self.mechanism.home().z_m();
        let travel = self.robot.lift.travel_m;
        a[LIFT] = (height_m - base - z_home).clamp(0.0, travel);
        a[Z] = height_m - base - a[LIFT];
    }

    /// Plans a whole transfer from the robot's current axes.
    pub fn plan(&self, request: &TransferRequest, start: &Axes) -> Result<Plan, PlanError> {
        // A measured start carries encoder noise; keep it inside the axes' travel.
        let start = &self.within_travel(start);
        let p = &self.robot.planner;
        let patient = request.patient;
        let contact_src = self.contact_height_m(&request.source, &patient);
        let contact_dst = self.contact_height_m(&request.destination, &patient);
        let pickup_pitch = self.pitch_for(p.pickup_body_angle_rad);
        let transport_pitch = self.pitch_for(p.transport_body_angle_rad);

        // Approach: drive up with the sling at the seat's contact height, then reach under.
        let mut drive = *start;
        drive[CHASSIS] = start[CHASSIS] + p.approach_distance_m;
        drive[SLEW] = 0.0;
        drive[SLIDE] = p.carry_slide_m;
        drive[X] = 0.0;
        drive[YAW] = 0.0;
        drive[PITCH] = pickup_pitch;
        self.set_height(&mut drive, contact_src);
        let mut reach = drive;
        reach[SLIDE] = p.reach_slide_m;
        let source_position_m = self.sling_position_m(&reach);
        let destination_position_m = source_position_m + request.distance_m;

        // Lift: off the seat, then up and back into the band, drawing the person in.
        let mut off_seat = reach;
        self.set_height(&mut off_seat, contact_src + p.seat_clearance_m);
        let carry_height = contact_src.max(contact_dst) + p.seat_clearance_m + p.rise_m;
        let mut carried = off_seat;
        self.set_height(&mut carried, carry_height);
        carried[SLIDE] = p.carry_slide_m;
        carried[PITCH] = transport_pitch;

        // Steady transport.
        let mut arrived = carried;
        arrived[CHASSIS] = carried[CHASSIS] + request.distance_m;

        // Lower: reach over the destination leaning forward, then settle onto it.
        let mut over_seat = arrived;
        over_seat[SLIDE] = p.reach_slide_m;
        over_seat[PITCH] = pickup_pitch;
        self.set_height(&mut over_seat, contact_dst + p.seat_clearance_m);
        let mut settled = over_seat;
        self.set_height(&mut settled, contact_dst);

        let fraction = p.speed_fraction;
        let source = Some((source_position_m, contact_src));
        let destination = Some((destination_position_m, contact_dst));
        let approach = self.motion(
            &[
                SegmentSpec::new(Stage::Approach, None, "drive to the person", drive, None),
                SegmentSpec::new(Stage::Approach, None, "reach under the person", reach, None),
            ],
            start,
            &patient,
            fraction,
        )?;
        let transfer = self.motion(
            &[
                SegmentSpec::new(
                    Stage::Lift,
                    Some(SurveyStage::Starting),
                    "leave the seat",
                    off_seat,
                    source,
                ),
                SegmentSpec::new(
                    Stage::Lift,
                    Some(SurveyStage::Lifting),
                    "rise and lean back",
                    carried,
                    source,
                ),
                SegmentSpec::new(
                    Stage::SteadyTransport,
                    Some(SurveyStage::Steady),
                    "carry",
                    arrived,
                    None,
                ),
                SegmentSpec::new(
                    Stage::Lower,
                    Some(SurveyStage::Lowering),
                    "lean forward over the destination",
                    over_seat,
                    destination,
                ),
                SegmentSpec::new(
                    Stage::Lower,
                    Some(SurveyStage::Lowering),
                    "settle onto the destination",
                    settled,
                    destination,
                ),
            ],
            &reach,
            &patient,
            fraction,
        )?;
        let on_approach = self.rod_on_time_s(&approach);
        let on_transfer = self.rod_on_time_s(&transfer);
        Ok(Plan {
            request: *request,
            approach,
            transfer,
            source_position_m,
            destination_position_m,
            rod_on_time_s: std::array::from_fn(|i| on_approach[i] + on_transfer[i]),
        })
    }

    /// A planned lowering from a stopped pose onto a surface in reach ahead of the chassis: lean
    /// forward, reach, settle. Used to abort a lift (back onto the source), to lower after an abort
    /// in transport, and for recovery (with `speed_fraction` = `planner.recovery_speed_fraction`).
    pub fn lowering(
        &self,
        from: &Axes,
        surface: &Surface,
        patient: &Patient,
        stage: Stage,
        speed_fraction: f64,
    ) -> Result<Motion, PlanError> {
        let p = &self.robot.planner;
        let contact = self.contact_height_m(surface, patient);
        // A measured start carries encoder noise; keep it inside the axes' travel.
        let from = &self.within_travel(from);
        let mut over = *from;
        over[SLIDE] = p.reach_slide_m;
        over[X] = 0.0;
        over[YAW] = 0.0;
        over[PITCH] = self.pitch_for(p.pickup_body_angle_rad);
        self.set_height(&mut over, contact + p.seat_clearance_m);
        let mut settled = over;
        self.set_height(&mut settled, contact);
        let place = Some((self.sling_position_m(&over), contact));
        self.motion(
            &[
                SegmentSpec::new(
                    stage,
                    Some(SurveyStage::Lowering),
                    "lean forward over the surface",
                    over,
                    place,
                ),
                SegmentSpec::new(
                    stage,
                    Some(SurveyStage::Lowering),
                    "settle onto the surface",
                    settled,
                    place,
                ),
            ],
            from,
            patient,
            speed_fraction,
        )
    }

    /// How long each rod of the spreader runs along a motion, s: the time its planned speed is
    /// above `duty.on_speed_mm_s`, sampled at `planner.check_step_ms`.
    pub fn rod_on_time_s(&self, planned: &Motion) -> [f64; crate::mechanism::LEGS] {
        let on_speed = self.robot.duty.on_speed_m_s;
        let step = self.robot.planner.check_step_s;
        let mut on = [0.0; crate::mechanism::LEGS];
        for s in planned.segments() {
            let n = (s.duration_s / step).ceil().max(1.0) as usize;
            let dt = s.duration_s / n as f64;
            for k in 0..n {
                // Midpoints: each sample stands for one step of the segment.
                let sp = s.sample((k as f64 + 0.5) * dt);
                let Some(pose) = motion::pose(&sp.pos) else {
                    continue;
                };
                let v = self
                    .mechanism
                    .rod_speeds_m_s(&pose, &motion::pose_velocity(&sp.vel));
                for (t, speed) in on.iter_mut().zip(v) {
                    if speed.abs() > on_speed {
                        *t += dt;
                    }
                }
            }
        }
        on
    }

    /// The axes with the slide, lift and slewing inside their travel.
    fn within_travel(&self, a: &Axes) -> Axes {
        let r = &self.robot;
        let mut a = *a;
        a[SLIDE] = a[SLIDE].clamp(0.0, r.slide.travel_m);
        a[LIFT] = a[LIFT].clamp(0.0, r.lift.travel_m);
        let slew = r.slewing.range_rad;
        a[SLEW] = a[SLEW].clamp(-slew, slew);
        a
    }

    /// Builds and checks a motion through the given targets.
    fn motion(
        &self,
        specs: &[SegmentSpec],
        start: &Axes,
        patient: &Patient,
        speed_fraction: f64,
    ) -> Result<Motion, PlanError> {
        let mut segments = Vec::with_capacity(specs.len());
        let mut from = *start;
        let mut t0 = 0.0;
        for spec in specs {
            if spec.to.iter().zip(&from).all(|(a, b)| (a - b).abs() < 1e-9) {
                continue;
            }
            let carried = spec.stage != Stage::Approach;
            let mut segment = Segment {
                stage: spec.stage,
                survey: spec.survey,
                label: spec.label,
                from,
                to: spec.to,
                t0_s: t0,
                duration_s: self.shortest_duration(&from, &spec.to, spec.stage, speed_fraction),
                carried,
                surface: spec.surface,
                governor_stretch: 1.0,
            };
            self.retime_for_rods(&mut segment, patient, speed_fraction)?;
            if carried && self.robot.comfort.governor {
                self.govern(&mut segment, patient)?;
            }
            self.check(&segment, patient)?;
            t0 += segment.duration_s;
            from = spec.to;
            segments.push(segment);
        }
        Ok(Motion::new(segments))
    }

    /// The chassis speed limit in a stage: near people until the person is carried.
    fn chassis_speed_max(&self, stage: Stage) -> f64 {
        let c = &self.robot.chassis;
        if stage == Stage::SteadyTransport {
            c.transport_speed_max_m_s
        } else {
            c.near_people_speed_max_m_s
        }
    }

    /// Limits of each axis that is not a spreader freedom: (speed, acceleration), SI units.
    fn axis_limits(&self, stage: Stage) -> [(usize, f64, f64); 4] {
        let r = &self.robot;
        [
            (
                CHASSIS,
                self.chassis_speed_max(stage),
                r.axes.chassis_accel_max_m_s2,
            ),
            (
                SLEW,
                r.slewing.speed_max_rad_s,
                r.axes.slewing_accel_max_rad_s2,
            ),
            (SLIDE, r.slide.speed_max_m_s, r.axes.slide_accel_max_m_s2),
            (LIFT, r.lift.speed_max_m_s, r.axes.lift_accel_max_m_s2),
        ]
    }

    /// The quintic's shortest duration for a move of `delta` under speed `v` and acceleration `a`.
    fn quintic_time(delta: f64, v: f64, a: f64) -> f64 {
        let d = delta.abs();
        (motion::QUINTIC_PEAK_SPEED * d / v).max((motion::QUINTIC_PEAK_ACCEL * d / a).sqrt())
    }

    fn shortest_duration(&self, from: &Axes, to: &Axes, stage: Stage, fraction: f64) -> f64 {
        let mut t = MIN_SEGMENT_S;
        for (axis, v, a) in self.axis_limits(stage) {
            t = t.max(Self::quintic_time(
                to[axis] - from[axis],
                fraction * v,
                fraction * a,
            ));
        }
        // Rods: from the end poses' rod lengths; `retime_for_rods` refines along the path.
        if let (Some(p0), Some(p1)) = (motion::pose(from), motion::pose(to)) {
            let r0 = self.mechanism.rod_lengths_m(&p0);
            let r1 = self.mechanism.rod_lengths_m(&p1);
            let l = &self.mechanism.params().limits;
            let accel = self.robot.rods.accel_max_m_s2;
            for i in 0..4 {
                t = t.max(Self::quintic_time(
                    r1[i] - r0[i],
                    fraction * l.rod_speed_max_m_s,
                    fraction * accel,
                ));
            }
        }
        t
    }

    /// Stretches a segment until its rods stay within the speed and acceleration fraction
    /// everywhere along it (rod lengths are not linear in the pose).
    fn retime_for_rods(
        &self,
        s: &mut Segment,
        patient: &Patient,
        fraction: f64,
    ) -> Result<(), PlanError> {
        let l = &self.mechanism.params().limits;
        let accel_max = self.robot.rods.accel_max_m_s2;
        for _ in 0..MAX_RETIMES {
            let (speed, accel) = self.rod_peaks(s);
            let ratio = (speed / (fraction * l.rod_speed_max_m_s))
                .max((accel / (fraction * accel_max)).sqrt());
            if ratio <= 1.0 {
                return Ok(());
            }
            s.duration_s *= ratio * 1.01;
        }
        // Still too fast: the full check names the limit and the time.
        self.check(s, patient)
    }

    /// Peak rod speed and acceleration along a segment, from samples at the check step.
    fn rod_peaks(&self, s: &Segment) -> (f64, f64) {
        let step = self.robot.planner.check_step_s;
        let n = (s.duration_s / step).ceil().max(1.0) as usize;
        let (mut speed, mut accel) = (0.0f64, 0.0f64);
        let mut last: Option<[f64; 4]> = None;
        for k in 0..=n {
            let sp = s.sample((k as f64 * s.duration_s / n as f64).min(s.duration_s));
            let Some(pose) = motion::pose(&sp.pos) else {
                continue;
            };
            let v = self
                .mechanism
                .rod_speeds_m_s(&pose, &motion::pose_velocity(&sp.vel));
            for i in 0..4 {
                speed = speed.max(v[i].abs());
                if let Some(prev) = last {
                    accel = accel.max(((v[i] - prev[i]) / (s.duration_s / n as f64)).abs());
                }
            }
            last = Some(v);
        }
        (speed, accel)
    }

    /// The comfort governor: stretches a carried segment while the predicted back-pressure rate of
    /// change is above the limit.
    fn govern(&self, s: &mut Segment, patient: &Patient) -> Result<(), PlanError> {
        let limit = self.robot.comfort.pressure_rate_max_kpa_s;
        for _ in 0..MAX_RETIMES {
            let rate = check::predicted_pressure_rate(self, &self.tactile, s, patient);
            if rate <= limit {
                return Ok(());
            }
            let stretch = (rate / limit) * 1.02;
            s.duration_s *= stretch;
            s.governor_stretch *= stretch;
        }
        Ok(())
    }
}

/// A segment to plan: where to go and in which stage.
struct SegmentSpec {
    stage: Stage,
    survey: Option<SurveyStage>,
    label: &'static str,
    to: Axes,
    /// The surface under the sling (its position and contact height), if the load depends on it.
    surface: Option<(f64, f64)>,
}

impl SegmentSpec {
    fn new(
        stage: Stage,
        survey: Option<SurveyStage>,
        label: &'static str,
        to: Axes,
        surface: Option<(f64, f64)>,
    ) -> Self {
        Self {
            stage,
            survey,
            label,
            to,
            surface,
        }
    }
}

#[cfg(test)]
mod tests;
