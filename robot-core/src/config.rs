//! Parameter files: the mechanism file (`[geometry]`, `[limits]`, `[mass]`) and the robot file (the
//! other axes, the patient range, the comfort band, the workspace requirement).
//!
//! Both are TOML, parsed once into validated types: a missing, unknown or mistyped key is refused by
//! the parser with its name, and every value is then checked against a plausibility range that names
//! the key and the limit. The shipped defaults live in `config/` at the repository root and are
//! embedded here so the binary works from any directory.

use serde::Deserialize;

/// The shipped mechanism file (`config/mechanism.toml`): the design note's defaults.
pub const SHIPPED_MECHANISM_TOML: &str = include_str!("../../config/mechanism.toml");
/// The shipped robot file (`config/robot.toml`).
pub const SHIPPED_ROBOT_TOML: &str = include_str!("../../config/robot.toml");

/// Why a parameter file was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The text is not TOML, or a key is missing, unknown or of the wrong type. The message is the
    /// parser's and names the key and the line.
    #[error("{0}")]
    Parse(String),
    /// A value is outside the range the key accepts.
    #[error("{key} = {value} is out of range: {limit}")]
    OutOfRange {
        /// The key, as `section.key` (with `[i]` for one element of an array).
        key: String,
        /// The value that was given.
        value: f64,
        /// The accepted range, in words, with its unit.
        limit: String,
    },
}

/// Plausibility bounds for parameter values (ours). They catch typos such as millimetres given
/// as metres; they are not design limits, which live in the files themselves.
mod bounds {
    /// Largest radius or height of the spreader's geometry, m.
    pub const GEOMETRY_MAX_M: f64 = 2.0;
    /// Largest skew of legs 2 and 4, degrees (at 90° legs 2 and 4 would meet legs 3 and 1).
    pub const SKEW_MAX_DEG: f64 = 89.0;
    /// Largest sling mount offset, degrees.
    pub const MOUNT_OFFSET_MAX_DEG: f64 = 90.0;
    /// Largest joint angle limit, degrees.
    pub const JOINT_MAX_DEG: f64 = 90.0;
    /// Largest rod force rating, N.
    pub const ROD_FORCE_MAX_N: f64 = 1.0e6;
    /// Largest rod speed, m/s.
    pub const ROD_SPEED_MAX_M_S: f64 = 10.0;
    /// Largest condition-number bound; beyond it a pose is numerically singular anyway.
    pub const CONDITION_MAX: f64 = 1.0e6;
    /// Largest mass of any body, kg.
    pub const MASS_MAX_KG: f64 = 1000.0;
    /// Largest principal inertia, kg·m².
    pub const INERTIA_MAX_KG_M2: f64 = 1000.0;
    /// Largest offset of the payload's centre of mass from the platform centre, m.
    pub const PAYLOAD_COM_MAX_M: f64 = 5.0;
    /// Largest travel of a linear axis or size of the robot, mm.
    pub const LENGTH_MAX_MM: f64 = 10_000.0;
    /// Largest speed of a linear axis, mm/s.
    pub const AXIS_SPEED_MAX_MM_S: f64 = 1000.0;
    /// Largest chassis speed, m/s.
    pub const CHASSIS_SPEED_MAX_M_S: f64 = 5.0;
    /// Largest slewing range, degrees.
    pub const SLEW_RANGE_MAX_DEG: f64 = 360.0;
    /// Largest slewing speed, degrees/s.
    pub const SLEW_SPEED_MAX_DEG_S: f64 = 360.0;
    /// Largest patient height, mm, and weight, kg, the robot file may admit.
    pub const PATIENT_HEIGHT_MAX_MM: f64 = 2500.0;
    pub const PATIENT_WEIGHT_MAX_KG: f64 = 300.0;
    /// Largest workspace grid step, mm.
    pub const GRID_STEP_MAX_MM: f64 = 100.0;
    /// Smallest workspace grid step, mm (finer grids take hours).
    pub const GRID_STEP_MIN_MM: f64 = 1.0;
    /// Largest pressure or pressure rate, kPa (or kPa/s).
    pub const PRESSURE_MAX_KPA: f64 = 1000.0;
    /// Largest acceleration of any axis, m/s².
    pub const ACCEL_MAX_M_S2: f64 = 10.0;
    /// Longest distance the robot plans over, m.
    pub const DISTANCE_MAX_M: f64 = 1000.0;
    /// Control-loop rate range, Hz.
    pub const RATE_MIN_HZ: f64 = 10.0;
    pub const RATE_MAX_HZ: f64 = 20_000.0;
    /// Largest channel capacity.
    pub const QUEUE_MAX: usize = 1 << 20;
    /// Highest SCHED_FIFO priority Linux allows.
    pub const REALTIME_PRIORITY_MAX: f64 = 99.0;
    /// Largest side of the tactile array, taxels.
    pub const TAXEL_SIDE_MAX: usize = 64;
    /// Largest tactile array, taxels (the fixed size of a pressure map).
    pub const MAX_TAXELS: usize = 256;
}

/// The largest tactile array a robot file may configure, taxels.
pub const MAX_TAXELS: usize = bounds::MAX_TAXELS;

/// The control-loop rates a robot file (or a command line) may ask for, Hz.
pub const RATE_RANGE_HZ: (f64, f64) = (bounds::RATE_MIN_HZ, bounds::RATE_MAX_HZ);

/// A value check: `lo <(=) value <(=) hi`, refused with the key and the range in words.
struct Check<'a> {
    key: &'a str,
    value: f64,
}

fn check(key: &str, value: f64) -> Check<'_> {
    Check { key, value }
}

impl Check<'_> {
    fn refuse(&self, limit: String) -> ConfigError {
        ConfigError::OutOfRange {
            key: self.key.to_string(),
            value: self.value,
            limit,
        }
    }

    /// `lo < value <= hi`.
    fn above_up_to(self, lo: f64, hi: f64, unit: &str) -> Result<f64, ConfigError> {
        if self.value > lo && self.value <= hi {
            Ok(self.value)
        } else {
            Err(self.refuse(format!("must be above {lo} and at most {hi} {unit}")))
        }
    }

    /// `lo <= value <= hi`.
    fn within(self, lo: f64, hi: f64, unit: &str) -> Result<f64, ConfigError> {
        if self.value >= lo && self.value <= hi {
            Ok(self.value)
        } else {
            Err(self.refuse(format!("must be from {lo} to {hi} {unit}")))
        }
    }
}

fn parse_toml<T: for<'de> Deserialize<'de>>(text: &str) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string().trim_end().to_string()))
}

// ---------------------------------------------------------------------------------------------
// The mechanism file

/// `[geometry]` as the file gives it (angles in degrees); [`Geometry`] once validated.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct GeometryFile {
    base_radius_m: f64,
    platform_radius_m: f64,
    skew_deg: f64,
    home_height_m: f64,
    sling_mount_offset_deg: f64,
}

/// `[limits]` as the file gives it (the joint limit in degrees); [`Limits`] once validated.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct LimitsFile {
    rod_min_m: f64,
    rod_max_m: f64,
    joint_max_deg: f64,
    rod_force_max_n: f64,
    rod_speed_max_m_s: f64,
    condition_max: f64,
}

/// A mechanism file as written: exactly `[geometry]`, `[limits]` and `[mass]`, in the file's
/// units. Validated in those units (a refusal names the key and its limit as the file has them),
/// then converted once into [`MechanismParams`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct MechanismFile {
    geometry: GeometryFile,
    limits: LimitsFile,
    mass: Mass,
}

/// `[geometry]`: where the legs are anchored.
#[derive(Debug, Clone, PartialEq)]
pub struct Geometry {
    /// Circumradius L of the square of base (U-joint) anchors, m.
    pub base_radius_m: f64,
    /// Radius l of the platform (S- and R-joint) anchors, m.
    pub platform_radius_m: f64,
    /// Skew ψ of legs 2 and 4 from the radial direction, rad (the file's `skew_deg`).
    pub skew_rad: f64,
    /// Platform height at the home pose, m.
    pub home_height_m: f64,
    /// Offset from platform pitch to the carried person's body angle, rad (the file's
    /// `sling_mount_offset_deg`).
    pub sling_mount_offset_rad: f64,
}

/// `[limits]`: what the rods and joints may do.
#[derive(Debug, Clone, PartialEq)]
pub struct Limits {
    /// Shortest rod length, m.
    pub rod_min_m: f64,
    /// Longest rod length, m.
    pub rod_max_m: f64,
    /// Largest angle of any U or S joint from its neutral direction, rad.
    pub joint_max_rad: f64,
    /// The same limit as the file gives it, degrees: what a report of a bent joint names
    /// (`joint_max_deg`), exactly as written (a value taken to radians and back is not always
    /// the file's number). The model compares `joint_max_rad`.
    pub joint_max_deg: f64,
    /// Rod force rating, N (either sign).
    pub rod_force_max_n: f64,
    /// Rod speed rating, m/s.
    pub rod_speed_max_m_s: f64,
    /// Largest Jacobian condition number of the usable workspace.
    pub condition_max: f64,
}

/// `[mass]`: the bodies the rods carry.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Mass {
    /// Platform and sling frame, kg; its centre of mass is the platform centre.
    pub platform_kg: f64,
    /// The platform's principal inertias about its centre in frame o (x, y, z), kg·m².
    pub platform_inertia_kg_m2: [f64; 3],
    /// Each leg, kg.
    pub leg_kg: f64,
    /// Distance of a leg's centre of mass from its U joint, along the leg, m.
    pub leg_com_from_base_m: f64,
    /// The carried person's centre of mass in frame o, m.
    pub payload_com_m: [f64; 3],
}

/// A validated mechanism file, in SI units: lengths in metres, angles in radians.
#[derive(Debug, Clone, PartialEq)]
pub struct MechanismParams {
    /// Anchor geometry.
    pub geometry: Geometry,
    /// Rod and joint limits.
    pub limits: Limits,
    /// Masses and inertias.
    pub mass: Mass,
}

impl MechanismFile {
    fn validate(&self) -> Result<(), ConfigError> {
        use bounds::*;
        let g = &self.geometry;
        check("geometry.base_radius_m", g.base_radius_m).above_up_to(0.0, GEOMETRY_MAX_M, "m")?;
        check("geometry.platform_radius_m", g.platform_radius_m).above_up_to(
            0.0,
            GEOMETRY_MAX_M,
            "m",
        )?;
        check("geometry.skew_deg", g.skew_deg).within(0.0, SKEW_MAX_DEG, "degrees")?;
        check("geometry.home_height_m", g.home_height_m).above_up_to(0.0, GEOMETRY_MAX_M, "m")?;
        check("geometry.sling_mount_offset_deg", g.sling_mount_offset_deg).within(
            -MOUNT_OFFSET_MAX_DEG,
            MOUNT_OFFSET_MAX_DEG,
            "degrees",
        )?;

        let l = &self.limits;
        check("limits.rod_min_m", l.rod_min_m).above_up_to(0.0, GEOMETRY_MAX_M, "m")?;
        let rod_max = check("limits.rod_max_m", l.rod_max_m);
        if !(l.rod_max_m > l.rod_min_m) {
            return Err(rod_max.refuse(format!(
                "must be above limits.rod_min_m ({} m)",
                l.rod_min_m
            )));
        }
        rod_max.above_up_to(0.0, GEOMETRY_MAX_M, "m")?;
        check("limits.joint_max_deg", l.joint_max_deg).above_up_to(
            0.0,
            JOINT_MAX_DEG,
            "degrees",
        )?;
        check("limits.rod_force_max_n", l.rod_force_max_n).above_up_to(
            0.0,
            ROD_FORCE_MAX_N,
            "N",
        )?;
        check("limits.rod_speed_max_m_s", l.rod_speed_max_m_s).above_up_to(
            0.0,
            ROD_SPEED_MAX_M_S,
            "m/s",
        )?;
        check("limits.condition_max", l.condition_max).within(1.0, CONDITION_MAX, "")?;

        let m = &self.mass;
        check("mass.platform_kg", m.platform_kg).within(0.0, MASS_MAX_KG, "kg")?;
        for (i, &v) in m.platform_inertia_kg_m2.iter().enumerate() {
            check(&format!("mass.platform_inertia_kg_m2[{i}]"), v).within(
                0.0,
                INERTIA_MAX_KG_M2,
                "kg·m²",
            )?;
        }
        check("mass.leg_kg", m.leg_kg).within(0.0, MASS_MAX_KG, "kg")?;
        check("mass.leg_com_from_base_m", m.leg_com_from_base_m).within(0.0, l.rod_max_m, "m")?;
        for (i, &v) in m.payload_com_m.iter().enumerate() {
            check(&format!("mass.payload_com_m[{i}]"), v).within(
                -PAYLOAD_COM_MAX_M,
                PAYLOAD_COM_MAX_M,
                "m",
            )?;
        }
        Ok(())
    }

    /// The validated file in SI units: its degrees converted to radians, here and only here.
    fn into_params(self) -> MechanismParams {
        let (g, l) = (self.geometry, self.limits);
        MechanismParams {
            geometry: Geometry {
                base_radius_m: g.base_radius_m,
                platform_radius_m: g.platform_radius_m,
                skew_rad: crate::units::rad_from_deg(g.skew_deg),
                home_height_m: g.home_height_m,
                sling_mount_offset_rad: crate::units::rad_from_deg(g.sling_mount_offset_deg),
            },
            limits: Limits {
                rod_min_m: l.rod_min_m,
                rod_max_m: l.rod_max_m,
                joint_max_rad: crate::units::rad_from_deg(l.joint_max_deg),
                joint_max_deg: l.joint_max_deg,
                rod_force_max_n: l.rod_force_max_n,
                rod_speed_max_m_s: l.rod_speed_max_m_s,
                condition_max: l.condition_max,
            },
            mass: self.mass,
        }
    }
}

impl MechanismParams {
    /// Parses and validates a mechanism file's text.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let file: MechanismFile = parse_toml(text)?;
        file.validate()?;
        let params = file.into_params();
        params.validate_home()?;
        Ok(params)
    }

    /// The shipped defaults (`config/mechanism.toml`).
    pub fn shipped() -> Self {
        // The shipped file is part of the build and covered by a test, so this cannot fail at run time.
        Self::from_toml(SHIPPED_MECHANISM_TOML).expect("the shipped config/mechanism.toml is valid")
    }

    /// The home pose defines each joint's neutral direction, so its rods must be within stroke.
    fn validate_home(&self) -> Result<(), ConfigError> {
        let g = &self.geometry;
        let l = &self.limits;
        for (leg, length_m) in crate::mechanism::home_rod_lengths_m(g).iter().enumerate() {
            if *length_m < l.rod_min_m || *length_m > l.rod_max_m {
                return Err(check("geometry.home_height_m", g.home_height_m).refuse(format!(
                    "it puts rod {} at {:.4} m, outside limits.rod_min_m..limits.rod_max_m ({}..{} m)",
                    leg + 1,
                    length_m,
                    l.rod_min_m,
                    l.rod_max_m
                )));
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// The robot file, as written: millimetres, degrees and milliseconds, validated in those units so
// that a refusal names the file's key and its limit in the file's unit. [`RobotParams`] below is
// what the rest of robot-core reads, converted once to metres, radians and seconds.

/// A linear axis: travel from 0 and a speed rating.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearAxisFile {
    /// Travel from 0, mm.
    pub travel_mm: f64,
    /// Speed rating, mm/s.
    pub speed_max_mm_s: f64,
}

/// `[slewing]`: the rotary axis under the spreader.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlewingFile {
    /// Range either side of straight ahead, degrees.
    pub range_deg: f64,
    /// Speed rating, degrees/s.
    pub speed_max_deg_s: f64,
}

/// `[chassis]`: the mobile base.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Chassis {
    /// Speed limit while transporting, m/s.
    pub transport_speed_max_m_s: f64,
    /// Speed limit close to people, m/s.
    pub near_people_speed_max_m_s: f64,
}

/// `[envelope]`: the robot's outer dimensions.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvelopeFile {
    /// Length, mm.
    pub length_mm: f64,
    /// Width, mm.
    pub width_mm: f64,
    /// Height, mm.
    pub height_mm: f64,
}

/// `[patient]`: the patients the robot may carry.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatientRangeFile {
    /// Shortest patient, mm.
    pub height_min_mm: f64,
    /// Tallest patient, mm.
    pub height_max_mm: f64,
    /// Lightest patient, kg.
    pub weight_min_kg: f64,
    /// Heaviest patient, kg.
    pub weight_max_kg: f64,
}

/// `[comfort]`: the body-angle band in which a carried person is comfortable.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ComfortFile {
    /// Lower edge of the band, degrees.
    pub body_angle_min_deg: f64,
    /// Upper edge of the band, degrees.
    pub body_angle_max_deg: f64,
    /// Whether the planner's comfort governor stretches timing to keep the pressure rate down.
    pub governor: bool,
    /// The governor's limit on the predicted back-pressure rate of change, kPa/s.
    pub pressure_rate_max_kpa_s: f64,
    /// A taxel above this pressure carries load, kPa.
    pub loaded_threshold_kpa: f64,
}

/// `[workspace]`: what the workspace analysis checks.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WorkspaceSpecFile {
    /// Required horizontal trajectory range of a carried person, mm.
    pub required_horizontal_mm: f64,
    /// Required vertical trajectory range, mm.
    pub required_vertical_mm: f64,
    /// Spacing at which the comfort band's body angles are checked, degrees.
    pub body_angle_step_deg: f64,
    /// Default grid step, mm.
    pub default_step_mm: f64,
    /// The paper's inscribed task-workspace cylinder, for comparison: diameter, mm.
    pub paper_cylinder_diameter_mm: f64,
    /// And height, mm.
    pub paper_cylinder_height_mm: f64,
}

/// `[hardware]`: which backend drives the robot.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HardwareSection {
    /// The backend: `simulated` is the only one built so far.
    pub backend: Backend,
}

/// The hardware backend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
#[non_exhaustive]
pub enum Backend {
    /// The simulated robot.
    Simulated,
}

/// `[rods]`: the spreader rods' acceleration (stroke, rating and speed are in the mechanism file).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rods {
    /// Acceleration limit, m/s².
    pub accel_max_m_s2: f64,
}

/// `[axes]`: the other axes' accelerations.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxesFile {
    /// Linear slide, mm/s².
    pub slide_accel_max_mm_s2: f64,
    /// Lifting device, mm/s².
    pub lift_accel_max_mm_s2: f64,
    /// SlewingFile device, degrees/s².
    pub slewing_accel_max_deg_s2: f64,
    /// Chassis, planned motion, m/s².
    pub chassis_accel_max_m_s2: f64,
    /// Chassis, controlled stop on a fault, m/s².
    pub chassis_stop_decel_m_s2: f64,
}

/// `[mount]`: where the spreader sits on the robot.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MountFile {
    /// Height of the spreader's base frame above the floor with the lift at 0, mm.
    pub base_height_mm: f64,
}

/// One kind of surface's seat heights.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SeatRangeFile {
    /// Seat height when none is given, mm.
    pub default_mm: f64,
    /// Lowest accepted seat height, mm.
    pub min_mm: f64,
    /// Highest accepted seat height, mm.
    pub max_mm: f64,
}

/// `[surfaces]`: seat heights by kind of surface.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurfacesFile {
    /// A chair.
    pub chair: SeatRangeFile,
    /// A wheelchair.
    pub wheelchair: SeatRangeFile,
    /// A bed.
    pub bed: SeatRangeFile,
    /// A sofa.
    pub sofa: SeatRangeFile,
    /// A commode.
    pub commode: SeatRangeFile,
}

/// `[planner]`: the shape of a transfer.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerFile {
    /// Where the robot starts from the seated person, m.
    pub approach_distance_m: f64,
    /// Transport distance when none is given, m.
    pub default_distance_m: f64,
    /// Longest transport distance accepted, m.
    pub distance_max_m: f64,
    /// Slide extension that puts the sling under the seated person, mm.
    pub reach_slide_mm: f64,
    /// Slide position while carrying, mm.
    pub carry_slide_mm: f64,
    /// Rise that takes the person off the seat, mm.
    pub seat_clearance_mm: f64,
    /// Further rise while leaning back, mm.
    pub rise_mm: f64,
    /// Body angle at the seat, degrees.
    pub pickup_body_angle_deg: f64,
    /// Body angle held in steady transport, degrees.
    pub transport_body_angle_deg: f64,
    /// Platform height above the seat at sling contact, per unit of patient height.
    pub sling_height_per_patient_height: f64,
    /// Rise over which the weight moves from the seat to the sling, mm.
    pub load_engage_mm: f64,
    /// Share of every speed and acceleration rating a plan may use.
    pub speed_fraction: f64,
    /// Share used by a recovery lowering.
    pub recovery_speed_fraction: f64,
    /// Spacing of the plan's limit check, ms.
    pub check_step_ms: f64,
    /// Pause and resume ramp time, s.
    pub pause_ramp_s: f64,
}

/// `[control]`: the control loop.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlFile {
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Command channel capacity.
    pub command_queue: usize,
    /// Telemetry channel capacity.
    pub telemetry_queue: usize,
    /// Real-time mode: busy-wait before each deadline, µs.
    pub spin_us: f64,
    /// Real-time mode: the loop thread's SCHED_FIFO priority (1–99), or 0 for normal scheduling.
    pub realtime_priority: u8,
    /// Heartbeat timeout while anything moves, ms.
    pub heartbeat_timeout_ms: f64,
}

/// `[faults]`: fault detection thresholds.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FaultsFile {
    /// Stall detection window, ms.
    pub stall_window_ms: f64,
    /// Speed above which a rod counts as commanded to move, mm/s.
    pub stall_min_speed_mm_s: f64,
    /// Share of its commanded travel a rod must follow over the window.
    pub stall_follow_ratio: f64,
    /// Time beyond the force rating that makes an overload, ms.
    pub overload_debounce_ms: f64,
    /// Longest gap in valid encoder readings, ms.
    pub encoder_timeout_ms: f64,
    /// Longest gap between tactile frames, ms.
    pub pressure_timeout_ms: f64,
    /// Longest loss of vision tracking while vision is needed, ms.
    pub vision_timeout_ms: f64,
    /// Obstacle distance that stops the moving chassis, m.
    pub obstacle_stop_distance_m: f64,
    /// Speed below which every axis is at rest, mm/s.
    pub rest_speed_mm_s: f64,
}

/// `[tactile]`: the back tactile-pressure array and its model.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TactileFile {
    /// Taxel rows, along the spine.
    pub rows: usize,
    /// Taxel columns, across the back.
    pub cols: usize,
    /// Frame rate, Hz.
    pub frame_rate_hz: f64,
    /// Taxel spacing, mm.
    pub taxel_pitch_mm: f64,
    /// Share of the carried weight on the back at body angle 0.
    pub back_share_at_zero_deg: f64,
    /// Decrease of that share per degree of body angle.
    pub back_share_per_deg: f64,
    /// Height of the scapular and sacral bumps over the base profile.
    pub shape_peak: f64,
    /// Load shift toward the lower rows per degree from the transport angle.
    pub tilt_per_deg: f64,
    /// Taxel noise, kPa.
    pub noise_kpa: f64,
}

/// `[load_check]`: how far the load the rods measure may be from the entered weight.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoadCheck {
    /// Largest accepted |measured − entered| / entered once the person is off the seat.
    pub margin_fraction: f64,
}

/// `[duty]`: the spreader rods' intermittent duty rating.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DutyFile {
    /// The rod's rated duty cycle at full load (on-time share of a cycle).
    pub rated_fraction: f64,
    /// On-time a rod may build up before it must rest, s.
    pub on_time_max_s: f64,
    /// Rest that clears a full on-time budget, s.
    pub off_time_s: f64,
    /// A rod counts as on while it is commanded faster than this, mm/s.
    pub on_speed_mm_s: f64,
}

/// A robot file as written, in its own units (mm, degrees, ms); [`RobotFile::from_toml`] validates
/// it, and [`RobotParams`] is the same file in SI.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotFile {
    /// The linear slide (horizontal).
    pub slide: LinearAxisFile,
    /// The lifting device (vertical).
    pub lift: LinearAxisFile,
    /// The slewing device.
    pub slewing: SlewingFile,
    /// The mobile chassis.
    pub chassis: Chassis,
    /// Outer dimensions.
    pub envelope: EnvelopeFile,
    /// Supported patients.
    pub patient: PatientRangeFile,
    /// Comfortable body-angle band.
    pub comfort: ComfortFile,
    /// Workspace requirement.
    pub workspace: WorkspaceSpecFile,
    /// Backend choice.
    pub hardware: HardwareSection,
    /// Rod acceleration.
    pub rods: Rods,
    /// Other axes' accelerations.
    pub axes: AxesFile,
    /// Spreader mount.
    pub mount: MountFile,
    /// Seat heights by kind.
    pub surfaces: SurfacesFile,
    /// Transfer shape.
    pub planner: PlannerFile,
    /// Control loop.
    pub control: ControlFile,
    /// Fault detection.
    pub faults: FaultsFile,
    /// Tactile array.
    pub tactile: TactileFile,
    /// Simulated backend (converted to SI as it is read: see [`Simulation`]).
    pub simulation: Simulation,
    /// Measured load against the entered weight.
    pub load_check: LoadCheck,
    /// The rods' duty cycle.
    pub duty: DutyFile,
}

impl RobotFile {
    /// Parses and validates a robot file's text, in the file's units.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let file: RobotFile = parse_toml(text)?;
        file.validate()?;
        Ok(file)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        use bounds::*;
        for (name, axis) in [("slide", &self.slide), ("lift", &self.lift)] {
            check(&format!("{name}.travel_mm"), axis.travel_mm).above_up_to(
                0.0,
                LENGTH_MAX_MM,
                "mm",
            )?;
            check(&format!("{name}.speed_max_mm_s"), axis.speed_max_mm_s).above_up_to(
                0.0,
                AXIS_SPEED_MAX_MM_S,
                "mm/s",
            )?;
        }
        check("slewing.range_deg", self.slewing.range_deg).within(
            0.0,
            SLEW_RANGE_MAX_DEG,
            "degrees",
        )?;
        check("slewing.speed_max_deg_s", self.slewing.speed_max_deg_s).above_up_to(
            0.0,
            SLEW_SPEED_MAX_DEG_S,
            "degrees/s",
        )?;
        let c = &self.chassis;
        check("chassis.transport_speed_max_m_s", c.transport_speed_max_m_s).above_up_to(
            0.0,
            CHASSIS_SPEED_MAX_M_S,
            "m/s",
        )?;
        check(
            "chassis.near_people_speed_max_m_s",
            c.near_people_speed_max_m_s,
        )
        .above_up_to(
            0.0,
            c.transport_speed_max_m_s,
            "m/s (chassis.transport_speed_max_m_s)",
        )?;
        let e = &self.envelope;
        check("envelope.length_mm", e.length_mm).above_up_to(0.0, LENGTH_MAX_MM, "mm")?;
        check("envelope.width_mm", e.width_mm).above_up_to(0.0, LENGTH_MAX_MM, "mm")?;
        check("envelope.height_mm", e.height_mm).above_up_to(0.0, LENGTH_MAX_MM, "mm")?;
        let p = &self.patient;
        check("patient.height_min_mm", p.height_min_mm).above_up_to(
            0.0,
            PATIENT_HEIGHT_MAX_MM,
            "mm",
        )?;
        check("patient.height_max_mm", p.height_max_mm).within(
            p.height_min_mm,
            PATIENT_HEIGHT_MAX_MM,
            "mm (from patient.height_min_mm)",
        )?;
        check("patient.weight_min_kg", p.weight_min_kg).above_up_to(
            0.0,
            PATIENT_WEIGHT_MAX_KG,
            "kg",
        )?;
        check("patient.weight_max_kg", p.weight_max_kg).within(
            p.weight_min_kg,
            PATIENT_WEIGHT_MAX_KG,
            "kg (from patient.weight_min_kg)",
        )?;
        let co = &self.comfort;
        check("comfort.body_angle_min_deg", co.body_angle_min_deg)
            .within(-90.0, 90.0, "degrees")?;
        check("comfort.body_angle_max_deg", co.body_angle_max_deg).within(
            co.body_angle_min_deg,
            90.0,
            "degrees (from comfort.body_angle_min_deg)",
        )?;
        let w = &self.workspace;
        check("workspace.required_horizontal_mm", w.required_horizontal_mm).above_up_to(
            0.0,
            LENGTH_MAX_MM,
            "mm",
        )?;
        check("workspace.required_vertical_mm", w.required_vertical_mm).above_up_to(
            0.0,
            LENGTH_MAX_MM,
            "mm",
        )?;
        check("workspace.body_angle_step_deg", w.body_angle_step_deg)
            .above_up_to(0.0, 90.0, "degrees")?;
        check("workspace.default_step_mm", w.default_step_mm).within(
            GRID_STEP_MIN_MM,
            GRID_STEP_MAX_MM,
            "mm",
        )?;
        check(
            "workspace.paper_cylinder_diameter_mm",
            w.paper_cylinder_diameter_mm,
        )
        .above_up_to(0.0, LENGTH_MAX_MM, "mm")?;
        check(
            "workspace.paper_cylinder_height_mm",
            w.paper_cylinder_height_mm,
        )
        .above_up_to(0.0, LENGTH_MAX_MM, "mm")?;
        self.validate_engine()
    }

    fn validate_engine(&self) -> Result<(), ConfigError> {
        use bounds::*;
        let co = &self.comfort;
        check(
            "comfort.pressure_rate_max_kpa_s",
            co.pressure_rate_max_kpa_s,
        )
        .above_up_to(0.0, PRESSURE_MAX_KPA, "kPa/s")?;
        check("comfort.loaded_threshold_kpa", co.loaded_threshold_kpa).within(
            0.0,
            PRESSURE_MAX_KPA,
            "kPa",
        )?;
        check("rods.accel_max_m_s2", self.rods.accel_max_m_s2).above_up_to(
            0.0,
            ACCEL_MAX_M_S2,
            "m/s²",
        )?;
        let a = &self.axes;
        check("axes.slide_accel_max_mm_s2", a.slide_accel_max_mm_s2).above_up_to(
            0.0,
            ACCEL_MAX_M_S2 * 1000.0,
            "mm/s²",
        )?;
        check("axes.lift_accel_max_mm_s2", a.lift_accel_max_mm_s2).above_up_to(
            0.0,
            ACCEL_MAX_M_S2 * 1000.0,
            "mm/s²",
        )?;
        check("axes.slewing_accel_max_deg_s2", a.slewing_accel_max_deg_s2).above_up_to(
            0.0,
            SLEW_SPEED_MAX_DEG_S * 10.0,
            "degrees/s²",
        )?;
        check("axes.chassis_accel_max_m_s2", a.chassis_accel_max_m_s2).above_up_to(
            0.0,
            ACCEL_MAX_M_S2,
            "m/s²",
        )?;
        check("axes.chassis_stop_decel_m_s2", a.chassis_stop_decel_m_s2).above_up_to(
            0.0,
            ACCEL_MAX_M_S2,
            "m/s²",
        )?;
        check("mount.base_height_mm", self.mount.base_height_mm).within(
            0.0,
            LENGTH_MAX_MM,
            "mm",
        )?;
        let su = &self.surfaces;
        for (name, r) in [
            ("chair", &su.chair),
            ("wheelchair", &su.wheelchair),
            ("bed", &su.bed),
            ("sofa", &su.sofa),
            ("commode", &su.commode),
        ] {
            check(&format!("surfaces.{name}.min_mm"), r.min_mm).above_up_to(
                0.0,
                LENGTH_MAX_MM,
                "mm",
            )?;
            check(&format!("surfaces.{name}.max_mm"), r.max_mm).within(
                r.min_mm,
                LENGTH_MAX_MM,
                &format!("mm (from surfaces.{name}.min_mm)"),
            )?;
            check(&format!("surfaces.{name}.default_mm"), r.default_mm).within(
                r.min_mm,
                r.max_mm,
                &format!("mm (surfaces.{name}.min_mm..max_mm)"),
            )?;
        }
        let pl = &self.planner;
        check("planner.approach_distance_m", pl.approach_distance_m).within(
            0.0,
            DISTANCE_MAX_M,
            "m",
        )?;
        check("planner.distance_max_m", pl.distance_max_m).above_up_to(0.0, DISTANCE_MAX_M, "m")?;
        check("planner.default_distance_m", pl.default_distance_m).within(
            0.0,
            pl.distance_max_m,
            "m (planner.distance_max_m)",
        )?;
        check("planner.reach_slide_mm", pl.reach_slide_mm).within(
            0.0,
            self.slide.travel_mm,
            "mm (slide.travel_mm)",
        )?;
        check("planner.carry_slide_mm", pl.carry_slide_mm).within(
            0.0,
            self.slide.travel_mm,
            "mm (slide.travel_mm)",
        )?;
        check("planner.seat_clearance_mm", pl.seat_clearance_mm).above_up_to(
            0.0,
            self.lift.travel_mm,
            "mm (lift.travel_mm)",
        )?;
        check("planner.rise_mm", pl.rise_mm).within(
            0.0,
            self.lift.travel_mm,
            "mm (lift.travel_mm)",
        )?;
        check("planner.pickup_body_angle_deg", pl.pickup_body_angle_deg)
            .within(-90.0, 90.0, "degrees")?;
        check(
            "planner.transport_body_angle_deg",
            pl.transport_body_angle_deg,
        )
        .within(
            co.body_angle_min_deg,
            co.body_angle_max_deg,
            "degrees (the comfort band)",
        )?;
        check(
            "planner.sling_height_per_patient_height",
            pl.sling_height_per_patient_height,
        )
        .within(0.0, 1.0, "")?;
        check("planner.load_engage_mm", pl.load_engage_mm).above_up_to(
            0.0,
            pl.seat_clearance_mm,
            "mm (planner.seat_clearance_mm)",
        )?;
        check("planner.speed_fraction", pl.speed_fraction).above_up_to(0.0, 1.0, "")?;
        check(
            "planner.recovery_speed_fraction",
            pl.recovery_speed_fraction,
        )
        .above_up_to(0.0, pl.speed_fraction, "(planner.speed_fraction)")?;
        check("planner.check_step_ms", pl.check_step_ms).within(0.1, 100.0, "ms")?;
        check("planner.pause_ramp_s", pl.pause_ramp_s).within(0.0, 10.0, "s")?;
        let ct = &self.control;
        check("control.rate_hz", ct.rate_hz).within(RATE_MIN_HZ, RATE_MAX_HZ, "Hz")?;
        check("control.command_queue", ct.command_queue as f64).within(
            1.0,
            QUEUE_MAX as f64,
            "",
        )?;
        check("control.telemetry_queue", ct.telemetry_queue as f64).within(
            1.0,
            QUEUE_MAX as f64,
            "",
        )?;
        check("control.spin_us", ct.spin_us).within(0.0, 1.0e6 / ct.rate_hz, "µs (one period)")?;
        check("control.realtime_priority", f64::from(ct.realtime_priority)).within(
            0.0,
            REALTIME_PRIORITY_MAX,
            "(SCHED_FIFO priority; 0 for normal scheduling)",
        )?;
        check("control.heartbeat_timeout_ms", ct.heartbeat_timeout_ms)
            .above_up_to(0.0, 60_000.0, "ms")?;
        let f = &self.faults;
        for (key, v) in [
            ("faults.stall_window_ms", f.stall_window_ms),
            ("faults.overload_debounce_ms", f.overload_debounce_ms),
            ("faults.encoder_timeout_ms", f.encoder_timeout_ms),
            ("faults.pressure_timeout_ms", f.pressure_timeout_ms),
            ("faults.vision_timeout_ms", f.vision_timeout_ms),
        ] {
            check(key, v).within(0.0, 1000.0, "ms")?;
        }
        check("faults.stall_min_speed_mm_s", f.stall_min_speed_mm_s)
            .above_up_to(0.0, 1000.0, "mm/s")?;
        check("faults.stall_follow_ratio", f.stall_follow_ratio).above_up_to(0.0, 1.0, "")?;
        check(
            "faults.obstacle_stop_distance_m",
            f.obstacle_stop_distance_m,
        )
        .above_up_to(0.0, DISTANCE_MAX_M, "m")?;
        check("faults.rest_speed_mm_s", f.rest_speed_mm_s).above_up_to(0.0, 100.0, "mm/s")?;
        let t = &self.tactile;
        check("tactile.rows", t.rows as f64).within(1.0, TAXEL_SIDE_MAX as f64, "")?;
        check("tactile.cols", t.cols as f64).within(1.0, TAXEL_SIDE_MAX as f64, "")?;
        if t.rows * t.cols > MAX_TAXELS {
            return Err(check("tactile.cols", t.cols as f64)
                .refuse(format!("rows × cols must be at most {MAX_TAXELS}")));
        }
        check("tactile.frame_rate_hz", t.frame_rate_hz).within(
            1.0,
            ct.rate_hz,
            "Hz (control.rate_hz)",
        )?;
        check("tactile.taxel_pitch_mm", t.taxel_pitch_mm).above_up_to(0.0, 100.0, "mm")?;
        check("tactile.back_share_at_zero_deg", t.back_share_at_zero_deg).within(0.0, 1.0, "")?;
        check("tactile.back_share_per_deg", t.back_share_per_deg).within(
            0.0,
            0.02,
            "per degree",
        )?;
        check("tactile.shape_peak", t.shape_peak).within(0.0, 10.0, "")?;
        check("tactile.tilt_per_deg", t.tilt_per_deg).within(0.0, 0.1, "per degree")?;
        check("tactile.noise_kpa", t.noise_kpa).within(0.0, 10.0, "kPa")?;
        let sm = &self.simulation;
        // The two noise figures were converted as they were read; they are checked as the file
        // wrote them.
        check(
            "simulation.rod_position_noise_mm",
            file_mm(sm.rod_position_noise_m),
        )
        .within(0.0, 10.0, "mm")?;
        check("simulation.rod_force_noise_n", sm.rod_force_noise_n).within(0.0, 1000.0, "N")?;
        check(
            "simulation.axis_position_noise_mm",
            file_mm(sm.axis_position_noise),
        )
        .within(0.0, 10.0, "mm")?;
        check("simulation.overload_extra_n", sm.overload_extra_n).within(0.0, 1.0e5, "N")?;
        check("simulation.obstacle_distance_m", sm.obstacle_distance_m).within(
            0.0,
            DISTANCE_MAX_M,
            "m",
        )?;
        check("simulation.clear_distance_m", sm.clear_distance_m).within(
            0.0,
            DISTANCE_MAX_M,
            "m",
        )?;
        check(
            "simulation.transport_vibration_m_s2",
            sm.transport_vibration_m_s2,
        )
        .within(0.0, ACCEL_MAX_M_S2, "m/s²")?;
        check("simulation.vibration_hz", sm.vibration_hz).within(0.0, 100.0, "Hz")?;
        check("simulation.sling_confirm_delay_s", sm.sling_confirm_delay_s)
            .within(0.0, 600.0, "s")?;
        check(
            "load_check.margin_fraction",
            self.load_check.margin_fraction,
        )
        .above_up_to(0.0, 1.0, "(a share of the entered weight)")?;
        let d = &self.duty;
        check("duty.rated_fraction", d.rated_fraction).above_up_to(0.0, 1.0, "(a share)")?;
        check("duty.on_time_max_s", d.on_time_max_s).above_up_to(0.0, 86_400.0, "s")?;
        check("duty.off_time_s", d.off_time_s).above_up_to(0.0, 86_400.0, "s")?;
        check("duty.on_speed_mm_s", d.on_speed_mm_s).above_up_to(0.0, 1000.0, "mm/s")?;
        // The budget's own duty cycle (on over on plus off) must stay within the rod's rating.
        check(
            "duty.on_time_max_s",
            d.on_time_max_s / (d.on_time_max_s + d.off_time_s),
        )
        .within(
            0.0,
            d.rated_fraction,
            "as a share of on_time_max_s + off_time_s (duty.rated_fraction)",
        )?;
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// The robot file in SI: what robot-core reads. Built only from a validated [`RobotFile`], so every
// value here passed the file's checks; the conversions below are the only ones robot-core makes
// from the file's units (the rest go through [`crate::units`] at an input or report edge).

use crate::units::{file_mm, m_from_mm, rad_from_deg, s_from_ms};

/// A length the file gives in mm, read as metres (the `[simulation]` noise figures).
fn m_from_file_mm<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    f64::deserialize(d).map(m_from_mm)
}

/// A linear axis: travel from 0 and a speed rating.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearAxis {
    /// Travel from 0, m (`travel_mm`).
    pub travel_m: f64,
    /// Speed rating, m/s (`speed_max_mm_s`).
    pub speed_max_m_s: f64,
}

/// `[slewing]`: the rotary axis under the spreader.
#[derive(Debug, Clone, PartialEq)]
pub struct Slewing {
    /// Range either side of straight ahead, rad (`range_deg`).
    pub range_rad: f64,
    /// Speed rating, rad/s (`speed_max_deg_s`).
    pub speed_max_rad_s: f64,
}

/// `[envelope]`: the robot's outer dimensions.
#[derive(Debug, Clone, PartialEq)]
pub struct Envelope {
    /// Length, m.
    pub length_m: f64,
    /// Width, m.
    pub width_m: f64,
    /// Height, m.
    pub height_m: f64,
}

/// `[patient]`: the patients the robot may carry.
#[derive(Debug, Clone, PartialEq)]
pub struct PatientRange {
    /// Shortest patient, m.
    pub height_min_m: f64,
    /// Tallest patient, m.
    pub height_max_m: f64,
    /// Lightest patient, kg.
    pub weight_min_kg: f64,
    /// Heaviest patient, kg.
    pub weight_max_kg: f64,
}

/// `[comfort]`: the body-angle band in which a carried person is comfortable.
#[derive(Debug, Clone, PartialEq)]
pub struct Comfort {
    /// Lower edge of the band, rad.
    pub body_angle_min_rad: f64,
    /// Upper edge of the band, rad.
    pub body_angle_max_rad: f64,
    /// Whether the planner's comfort governor stretches timing to keep the pressure rate down.
    pub governor: bool,
    /// The governor's limit on the predicted back-pressure rate of change, kPa/s.
    pub pressure_rate_max_kpa_s: f64,
    /// A taxel above this pressure carries load, kPa.
    pub loaded_threshold_kpa: f64,
}

/// `[workspace]`: what the workspace analysis checks.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkspaceSpec {
    /// Required horizontal trajectory range of a carried person, m.
    pub required_horizontal_m: f64,
    /// Required vertical trajectory range, m.
    pub required_vertical_m: f64,
    /// Spacing at which the comfort band's body angles are checked, rad.
    pub body_angle_step_rad: f64,
    /// Default grid step, m.
    pub default_step_m: f64,
    /// The paper's inscribed task-workspace cylinder, for comparison: diameter, m.
    pub paper_cylinder_diameter_m: f64,
    /// And height, m.
    pub paper_cylinder_height_m: f64,
}

/// `[axes]`: the other axes' accelerations.
#[derive(Debug, Clone, PartialEq)]
pub struct Axes {
    /// Linear slide, m/s².
    pub slide_accel_max_m_s2: f64,
    /// Lifting device, m/s².
    pub lift_accel_max_m_s2: f64,
    /// Slewing device, rad/s².
    pub slewing_accel_max_rad_s2: f64,
    /// Chassis, planned motion, m/s².
    pub chassis_accel_max_m_s2: f64,
    /// Chassis, controlled stop on a fault, m/s².
    pub chassis_stop_decel_m_s2: f64,
}

/// `[mount]`: where the spreader sits on the robot.
#[derive(Debug, Clone, PartialEq)]
pub struct Mount {
    /// Height of the spreader's base frame above the floor with the lift at 0, m.
    pub base_height_m: f64,
}

/// One kind of surface's seat heights.
#[derive(Debug, Clone, PartialEq)]
pub struct SeatRange {
    /// Seat height when none is given, m.
    pub default_m: f64,
    /// Lowest accepted seat height, m.
    pub min_m: f64,
    /// Highest accepted seat height, m.
    pub max_m: f64,
}

/// `[surfaces]`: seat heights by kind of surface.
#[derive(Debug, Clone, PartialEq)]
pub struct Surfaces {
    /// A chair.
    pub chair: SeatRange,
    /// A wheelchair.
    pub wheelchair: SeatRange,
    /// A bed.
    pub bed: SeatRange,
    /// A sofa.
    pub sofa: SeatRange,
    /// A commode.
    pub commode: SeatRange,
}

/// `[planner]`: the shape of a transfer.
#[derive(Debug, Clone, PartialEq)]
pub struct Planner {
    /// Where the robot starts from the seated person, m.
    pub approach_distance_m: f64,
    /// Transport distance when none is given, m.
    pub default_distance_m: f64,
    /// Longest transport distance accepted, m.
    pub distance_max_m: f64,
    /// Slide extension that puts the sling under the seated person, m.
    pub reach_slide_m: f64,
    /// Slide position while carrying, m.
    pub carry_slide_m: f64,
    /// Rise that takes the person off the seat, m.
    pub seat_clearance_m: f64,
    /// Further rise while leaning back, m.
    pub rise_m: f64,
    /// Body angle at the seat, rad.
    pub pickup_body_angle_rad: f64,
    /// Body angle held in steady transport, rad.
    pub transport_body_angle_rad: f64,
    /// Platform height above the seat at sling contact, per unit of patient height.
    pub sling_height_per_patient_height: f64,
    /// Rise over which the weight moves from the seat to the sling, m.
    pub load_engage_m: f64,
    /// Share of every speed and acceleration rating a plan may use.
    pub speed_fraction: f64,
    /// Share used by a recovery lowering.
    pub recovery_speed_fraction: f64,
    /// Spacing of the plan's limit check, s.
    pub check_step_s: f64,
    /// Pause and resume ramp time, s.
    pub pause_ramp_s: f64,
}

/// `[control]`: the control loop.
#[derive(Debug, Clone, PartialEq)]
pub struct Control {
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Command channel capacity.
    pub command_queue: usize,
    /// Telemetry channel capacity.
    pub telemetry_queue: usize,
    /// Real-time mode: busy-wait before each deadline, µs (the loop runner's own unit; robot-core
    /// does no arithmetic on it).
    pub spin_us: f64,
    /// Real-time mode: the loop thread's SCHED_FIFO priority (1–99), or 0 for normal scheduling.
    pub realtime_priority: u8,
    /// Heartbeat timeout while anything moves, s.
    pub heartbeat_timeout_s: f64,
}

/// `[faults]`: fault detection thresholds.
#[derive(Debug, Clone, PartialEq)]
pub struct Faults {
    /// Stall detection window, s.
    pub stall_window_s: f64,
    /// Speed above which a rod counts as commanded to move, m/s.
    pub stall_min_speed_m_s: f64,
    /// Share of its commanded travel a rod must follow over the window.
    pub stall_follow_ratio: f64,
    /// Time beyond the force rating that makes an overload, s.
    pub overload_debounce_s: f64,
    /// Longest gap in valid encoder readings, s.
    pub encoder_timeout_s: f64,
    /// Longest gap between tactile frames, s.
    pub pressure_timeout_s: f64,
    /// Longest loss of vision tracking while vision is needed, s.
    pub vision_timeout_s: f64,
    /// Obstacle distance that stops the moving chassis, m.
    pub obstacle_stop_distance_m: f64,
    /// Speed below which every axis is at rest, m/s.
    pub rest_speed_m_s: f64,
}

/// `[tactile]`: the back tactile-pressure array and its model.
#[derive(Debug, Clone, PartialEq)]
pub struct Tactile {
    /// Taxel rows, along the spine.
    pub rows: usize,
    /// Taxel columns, across the back.
    pub cols: usize,
    /// Frame rate, Hz.
    pub frame_rate_hz: f64,
    /// Taxel spacing, m.
    pub taxel_pitch_m: f64,
    /// Share of the carried weight on the back at body angle 0 (`back_share_at_zero_deg`).
    pub back_share_at_zero_angle: f64,
    /// Decrease of that share per radian of body angle (`back_share_per_deg`, per radian).
    pub back_share_per_rad: f64,
    /// Height of the scapular and sacral bumps over the base profile.
    pub shape_peak: f64,
    /// Load shift toward the lower rows per radian from the transport angle (`tilt_per_deg`).
    pub tilt_per_rad: f64,
    /// Taxel noise, kPa.
    pub noise_kpa: f64,
}

/// `[simulation]`: the simulated backend. The file's section and the SI parameters are this one
/// struct: every key but two is in SI in the file already, and those two (`*_noise_mm`) are
/// converted as they are read, under their file keys, so that an unknown, missing or mistyped
/// key is refused by its name as in every other section (serde's `flatten`, which could share
/// the SI fields between a file struct and this one, cannot refuse unknown keys).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Simulation {
    /// Rod encoder noise, m (`rod_position_noise_mm`, in mm).
    #[serde(rename = "rod_position_noise_mm", deserialize_with = "m_from_file_mm")]
    pub rod_position_noise_m: f64,
    /// Rod force sensor noise, N.
    pub rod_force_noise_n: f64,
    /// Other axes' encoder noise: m for the linear axes and the chassis, and the same number in
    /// rad for slewing (`axis_position_noise_mm`: mm, or mrad for slewing).
    #[serde(rename = "axis_position_noise_mm", deserialize_with = "m_from_file_mm")]
    pub axis_position_noise: f64,
    /// Extra measured force of an overload fault, N.
    pub overload_extra_n: f64,
    /// Obstacle distance of an obstacle fault, m.
    pub obstacle_distance_m: f64,
    /// Range reading with nothing ahead, m.
    pub clear_distance_m: f64,
    /// Vertical vibration amplitude while the chassis moves, m/s².
    pub transport_vibration_m_s2: f64,
    /// Vibration frequency, Hz.
    pub vibration_hz: f64,
    /// The simulated nurse confirms the sling this long after the robot asks, s.
    pub sling_confirm_delay_s: f64,
}

/// `[duty]`: the spreader rods' intermittent duty rating.
#[derive(Debug, Clone, PartialEq)]
pub struct Duty {
    /// The rod's rated duty cycle at full load (on-time share of a cycle).
    pub rated_fraction: f64,
    /// On-time a rod may build up before it must rest, s.
    pub on_time_max_s: f64,
    /// Rest that clears a full on-time budget, s.
    pub off_time_s: f64,
    /// A rod counts as on while it is commanded faster than this, m/s.
    pub on_speed_m_s: f64,
}

/// A validated robot file in SI (metres, radians, seconds): what robot-core reads. Each field's
/// doc says which file key it comes from where the name differs; refusals name the file's keys.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotParams {
    /// The linear slide (horizontal).
    pub slide: LinearAxis,
    /// The lifting device (vertical).
    pub lift: LinearAxis,
    /// The slewing device.
    pub slewing: Slewing,
    /// The mobile chassis.
    pub chassis: Chassis,
    /// Outer dimensions.
    pub envelope: Envelope,
    /// Supported patients.
    pub patient: PatientRange,
    /// Comfortable body-angle band.
    pub comfort: Comfort,
    /// Workspace requirement.
    pub workspace: WorkspaceSpec,
    /// Backend choice.
    pub hardware: HardwareSection,
    /// Rod acceleration.
    pub rods: Rods,
    /// Other axes' accelerations.
    pub axes: Axes,
    /// Spreader mount.
    pub mount: Mount,
    /// Seat heights by kind.
    pub surfaces: Surfaces,
    /// Transfer shape.
    pub planner: Planner,
    /// Control loop.
    pub control: Control,
    /// Fault detection.
    pub faults: Faults,
    /// Tactile array.
    pub tactile: Tactile,
    /// Simulated backend.
    pub simulation: Simulation,
    /// Measured load against the entered weight.
    pub load_check: LoadCheck,
    /// The rods' duty cycle.
    pub duty: Duty,
}

impl RobotParams {
    /// Parses and validates a robot file's text (in the file's units), then converts it to SI.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        RobotFile::from_toml(text).map(|file| Self::from(&file))
    }

    /// The shipped defaults (`config/robot.toml`).
    pub fn shipped() -> Self {
        // The shipped file is part of the build and covered by a test, so this cannot fail at run time.
        Self::from_toml(SHIPPED_ROBOT_TOML).expect("the shipped config/robot.toml is valid")
    }

    /// The grid steps the workspace analysis accepts, mm (the unit its callers take a step in).
    pub fn grid_step_range_mm() -> (f64, f64) {
        (bounds::GRID_STEP_MIN_MM, bounds::GRID_STEP_MAX_MM)
    }
}

impl From<&LinearAxisFile> for LinearAxis {
    fn from(f: &LinearAxisFile) -> Self {
        Self {
            travel_m: m_from_mm(f.travel_mm),
            speed_max_m_s: m_from_mm(f.speed_max_mm_s),
        }
    }
}

impl From<&SeatRangeFile> for SeatRange {
    fn from(f: &SeatRangeFile) -> Self {
        Self {
            default_m: m_from_mm(f.default_mm),
            min_m: m_from_mm(f.min_mm),
            max_m: m_from_mm(f.max_mm),
        }
    }
}

/// The one conversion of a validated robot file into SI.
impl From<&RobotFile> for RobotParams {
    fn from(f: &RobotFile) -> Self {
        let (co, w, a, su, pl, ct, fa, t, sm, d) = (
            &f.comfort,
            &f.workspace,
            &f.axes,
            &f.surfaces,
            &f.planner,
            &f.control,
            &f.faults,
            &f.tactile,
            &f.simulation,
            &f.duty,
        );
        Self {
            slide: LinearAxis::from(&f.slide),
            lift: LinearAxis::from(&f.lift),
            slewing: Slewing {
                range_rad: rad_from_deg(f.slewing.range_deg),
                speed_max_rad_s: rad_from_deg(f.slewing.speed_max_deg_s),
            },
            chassis: f.chassis.clone(),
            envelope: Envelope {
                length_m: m_from_mm(f.envelope.length_mm),
                width_m: m_from_mm(f.envelope.width_mm),
                height_m: m_from_mm(f.envelope.height_mm),
            },
            patient: PatientRange {
                height_min_m: m_from_mm(f.patient.height_min_mm),
                height_max_m: m_from_mm(f.patient.height_max_mm),
                weight_min_kg: f.patient.weight_min_kg,
                weight_max_kg: f.patient.weight_max_kg,
            },
            comfort: Comfort {
                body_angle_min_rad: rad_from_deg(co.body_angle_min_deg),
                body_angle_max_rad: rad_from_deg(co.body_angle_max_deg),
                governor: co.governor,
                pressure_rate_max_kpa_s: co.pressure_rate_max_kpa_s,
                loaded_threshold_kpa: co.loaded_threshold_kpa,
            },
            workspace: WorkspaceSpec {
                required_horizontal_m: m_from_mm(w.required_horizontal_mm),
                required_vertical_m: m_from_mm(w.required_vertical_mm),
                body_angle_step_rad: rad_from_deg(w.body_angle_step_deg),
                default_step_m: m_from_mm(w.default_step_mm),
                paper_cylinder_diameter_m: m_from_mm(w.paper_cylinder_diameter_mm),
                paper_cylinder_height_m: m_from_mm(w.paper_cylinder_height_mm),
            },
            hardware: f.hardware.clone(),
            rods: f.rods.clone(),
            axes: Axes {
                slide_accel_max_m_s2: m_from_mm(a.slide_accel_max_mm_s2),
                lift_accel_max_m_s2: m_from_mm(a.lift_accel_max_mm_s2),
                slewing_accel_max_rad_s2: rad_from_deg(a.slewing_accel_max_deg_s2),
                chassis_accel_max_m_s2: a.chassis_accel_max_m_s2,
                chassis_stop_decel_m_s2: a.chassis_stop_decel_m_s2,
            },
            mount: Mount {
                base_height_m: m_from_mm(f.mount.base_height_mm),
            },
            surfaces: Surfaces {
                chair: SeatRange::from(&su.chair),
                wheelchair: SeatRange::from(&su.wheelchair),
                bed: SeatRange::from(&su.bed),
                sofa: SeatRange::from(&su.sofa),
                commode: SeatRange::from(&su.commode),
            },
            planner: Planner {
                approach_distance_m: pl.approach_distance_m,
                default_distance_m: pl.default_distance_m,
                distance_max_m: pl.distance_max_m,
                reach_slide_m: m_from_mm(pl.reach_slide_mm),
                carry_slide_m: m_from_mm(pl.carry_slide_mm),
                seat_clearance_m: m_from_mm(pl.seat_clearance_mm),
                rise_m: m_from_mm(pl.rise_mm),
                pickup_body_angle_rad: rad_from_deg(pl.pickup_body_angle_deg),
                transport_body_angle_rad: rad_from_deg(pl.transport_body_angle_deg),
                sling_height_per_patient_height: pl.sling_height_per_patient_height,
                load_engage_m: m_from_mm(pl.load_engage_mm),
                speed_fraction: pl.speed_fraction,
                recovery_speed_fraction: pl.recovery_speed_fraction,
                check_step_s: s_from_ms(pl.check_step_ms),
                pause_ramp_s: pl.pause_ramp_s,
            },
            control: Control {
                rate_hz: ct.rate_hz,
                command_queue: ct.command_queue,
                telemetry_queue: ct.telemetry_queue,
                spin_us: ct.spin_us,
                realtime_priority: ct.realtime_priority,
                heartbeat_timeout_s: s_from_ms(ct.heartbeat_timeout_ms),
            },
            faults: Faults {
                stall_window_s: s_from_ms(fa.stall_window_ms),
                stall_min_speed_m_s: m_from_mm(fa.stall_min_speed_mm_s),
                stall_follow_ratio: fa.stall_follow_ratio,
                overload_debounce_s: s_from_ms(fa.overload_debounce_ms),
                encoder_timeout_s: s_from_ms(fa.encoder_timeout_ms),
                pressure_timeout_s: s_from_ms(fa.pressure_timeout_ms),
                vision_timeout_s: s_from_ms(fa.vision_timeout_ms),
                obstacle_stop_distance_m: fa.obstacle_stop_distance_m,
                rest_speed_m_s: m_from_mm(fa.rest_speed_mm_s),
            },
            tactile: Tactile {
                rows: t.rows,
                cols: t.cols,
                frame_rate_hz: t.frame_rate_hz,
                taxel_pitch_m: m_from_mm(t.taxel_pitch_mm),
                back_share_at_zero_angle: t.back_share_at_zero_deg,
                // A share per degree is that share times (180/π) per radian.
                back_share_per_rad: t.back_share_per_deg / rad_from_deg(1.0),
                shape_peak: t.shape_peak,
                tilt_per_rad: t.tilt_per_deg / rad_from_deg(1.0),
                noise_kpa: t.noise_kpa,
            },
            simulation: sm.clone(),
            load_check: f.load_check.clone(),
            duty: Duty {
                rated_fraction: d.rated_fraction,
                on_time_max_s: d.on_time_max_s,
                off_time_s: d.off_time_s,
                on_speed_m_s: m_from_mm(d.on_speed_mm_s),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_files_are_valid_and_hold_the_design_defaults() {
        let m = MechanismParams::from_toml(SHIPPED_MECHANISM_TOML).unwrap();
        assert_eq!(m.geometry.base_radius_m, 0.35);
        assert_eq!(m.geometry.skew_rad, 45.0_f64.to_radians());
        assert_eq!(m.limits.rod_min_m, 0.32);
        assert_eq!(m.limits.rod_max_m, 0.6);
        assert_eq!(m.limits.rod_force_max_n, 2500.0);
        assert_eq!(m.mass.payload_com_m, [0.05, 0.0, 0.18]);
        let f = RobotFile::from_toml(SHIPPED_ROBOT_TOML).unwrap();
        assert_eq!(f.slide.travel_mm, 450.0);
        assert_eq!(f.lift.travel_mm, 400.0);
        assert_eq!(f.workspace.required_horizontal_mm, 640.0);
        // The same file in SI.
        let r = RobotParams::from_toml(SHIPPED_ROBOT_TOML).unwrap();
        assert_eq!(r, RobotParams::from(&f));
        assert_eq!(r.slide.travel_m, 0.45);
        assert_eq!(r.lift.travel_m, 0.4);
        assert_eq!(r.workspace.required_horizontal_m, 0.64);
        assert_eq!(r.slewing.range_rad, f.slewing.range_deg.to_radians());
        assert_eq!(
            r.control.heartbeat_timeout_s,
            f.control.heartbeat_timeout_ms / 1000.0
        );
    }

    #[test]
    fn a_robot_file_is_refused_in_its_own_units() {
        let text = SHIPPED_ROBOT_TOML.replace("rise_mm = ", "rise_mm = 1e6 # ");
        let err = RobotParams::from_toml(&text).unwrap_err();
        assert_eq!(
            err,
            ConfigError::OutOfRange {
                key: "planner.rise_mm".into(),
                value: 1e6,
                limit: "must be from 0 to 400 mm (lift.travel_mm)".into()
            }
        );
    }

    #[test]
    fn a_missing_key_is_refused_by_name() {
        let text = SHIPPED_MECHANISM_TOML.replace("skew_deg = 45.0", "");
        let err = MechanismParams::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("skew_deg"), "{err}");
    }

    #[test]
    fn an_extra_key_is_refused_by_name() {
        let text = SHIPPED_MECHANISM_TOML.replace("[limits]", "[limits]\nrod_colour = 3.0");
        let err = MechanismParams::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("rod_colour"), "{err}");
    }

    #[test]
    fn an_extra_section_is_refused_by_name() {
        let text = format!("{SHIPPED_MECHANISM_TOML}\n[slide]\ntravel_mm = 450.0\n");
        let err = MechanismParams::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("slide"), "{err}");
    }

    #[test]
    fn an_out_of_range_value_is_refused_with_key_and_limit() {
        let text = SHIPPED_MECHANISM_TOML.replace("rod_max_m = 0.600", "rod_max_m = 0.300");
        let err = MechanismParams::from_toml(&text).unwrap_err();
        assert_eq!(
            err,
            ConfigError::OutOfRange {
                key: "limits.rod_max_m".into(),
                value: 0.3,
                limit: "must be above limits.rod_min_m (0.32 m)".into()
            }
        );
        let text = SHIPPED_MECHANISM_TOML.replace("platform_kg = 15.0", "platform_kg = -1.0");
        let err = MechanismParams::from_toml(&text).unwrap_err().to_string();
        assert!(
            err.contains("mass.platform_kg") && err.contains("0 to 1000 kg"),
            "{err}"
        );
    }

    #[test]
    fn nan_is_refused() {
        let text = SHIPPED_MECHANISM_TOML.replace("leg_kg = 3.5", "leg_kg = nan");
        let err = MechanismParams::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("mass.leg_kg"), "{err}");
    }

    #[test]
    fn an_array_element_out_of_range_is_named_with_its_index() {
        let text = SHIPPED_MECHANISM_TOML.replace("[0.5, 0.7, 1.0]", "[0.5, -0.7, 1.0]");
        let err = MechanismParams::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("mass.platform_inertia_kg_m2[1]"), "{err}");
    }

    #[test]
    fn a_home_pose_outside_the_stroke_is_refused() {
        let text = SHIPPED_MECHANISM_TOML.replace("home_height_m = 0.46", "home_height_m = 0.70");
        let err = MechanismParams::from_toml(&text).unwrap_err().to_string();
        assert!(
            err.contains("geometry.home_height_m") && err.contains("rod"),
            "{err}"
        );
    }

    #[test]
    fn an_unknown_backend_is_refused_with_the_ones_there_are() {
        let text = SHIPPED_ROBOT_TOML.replace("backend = \"simulated\"", "backend = \"ros\"");
        let err = RobotParams::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("ros") && err.contains("simulated"), "{err}");
    }

    #[test]
    fn the_simulation_section_is_read_into_si_and_refused_by_its_file_keys() {
        // One struct serves the file's section and the SI parameters: the noise figures are read
        // from mm, and an unknown, missing or out-of-range key is still refused by its name.
        let r = RobotParams::from_toml(SHIPPED_ROBOT_TOML).unwrap();
        assert_eq!(r.simulation.rod_position_noise_m, m_from_mm(0.005));
        assert_eq!(r.simulation.axis_position_noise, m_from_mm(0.01));
        let text = SHIPPED_ROBOT_TOML.replace("[simulation]", "[simulation]\nnoise_colour = 1.0");
        let err = RobotParams::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("noise_colour"), "{err}");
        let text = SHIPPED_ROBOT_TOML.replace("rod_position_noise_mm = 0.005", "");
        let err = RobotParams::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("rod_position_noise_mm"), "{err}");
        let text = SHIPPED_ROBOT_TOML.replace(
            "rod_position_noise_mm = 0.005",
            "rod_position_noise_m = 0.005",
        );
        let err = RobotParams::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("rod_position_noise_m"), "{err}");
        let text = SHIPPED_ROBOT_TOML.replace(
            "axis_position_noise_mm = 0.01",
            "axis_position_noise_mm = 12.5",
        );
        assert_eq!(
            RobotParams::from_toml(&text).unwrap_err(),
            ConfigError::OutOfRange {
                key: "simulation.axis_position_noise_mm".into(),
                value: 12.5,
                limit: "must be from 0 to 10 mm".into()
            }
        );
    }

    #[test]
    fn the_robot_file_refuses_an_inverted_patient_range() {
        let text = SHIPPED_ROBOT_TOML.replace("weight_max_kg = 90.0", "weight_max_kg = 40.0");
        let err = RobotParams::from_toml(&text).unwrap_err().to_string();
        assert!(err.contains("patient.weight_max_kg"), "{err}");
    }
}
