//! The back tactile-pressure array: the pressure map type, the model that predicts a map from the
//! carried person's posture, load and accelerations, and the per-stage comfort statistics.
//!
//! The model (docs/COMFORT.md): the share of the person's weight the sling carries presses on the
//! back through the array's area, `F = (preload + (1 − preload)·load)·m·(g + a_n)·share(θ)`, where
//! `share(θ)` falls as the body angle θ rises (more weight on the thigh strap), `a_n` is the sling's
//! acceleration along the back's normal (vertical motion and transport vibration). The force is
//! spread over the taxels by a fixed profile with scapular and sacral bumps, tilted toward the lower
//! rows as the body angle rises above the transport angle. The simulated array adds noise; the
//! planner uses the same model without noise to predict the pressure rate.

use crate::config::{Comfort, MAX_TAXELS, Tactile};
use crate::mechanism::GRAVITY_M_S2;
use crate::units;

/// The share of the back force present as soon as the sling is fitted, before any lift: the
/// seated person leans on the sling's backrest (ours).
pub const FITTED_PRELOAD: f64 = 0.1;

/// One frame of the array, kPa, row-major (`rows` along the spine, `cols` across).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PressureMap {
    /// Rows, along the spine from the shoulders down.
    pub rows: usize,
    /// Columns, across the back.
    pub cols: usize,
    /// Pressures, kPa; only the first `rows × cols` are used.
    pub kpa: [f32; MAX_TAXELS],
}

impl PressureMap {
    /// An all-zero map of this size.
    pub fn zeros(rows: usize, cols: usize) -> Self {
        Self {
            rows,
            cols,
            kpa: [0.0; MAX_TAXELS],
        }
    }

    /// The used taxels.
    pub fn taxels(&self) -> &[f32] {
        &self.kpa[..self.rows * self.cols]
    }

    /// Highest taxel, kPa.
    pub fn peak_kpa(&self) -> f64 {
        self.taxels().iter().fold(0.0f32, |m, &p| m.max(p)) as f64
    }

    /// Mean over all taxels, kPa.
    pub fn mean_kpa(&self) -> f64 {
        let t = self.taxels();
        t.iter().map(|&p| p as f64).sum::<f64>() / t.len().max(1) as f64
    }
}

/// What the array presses against: the carried person's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// Whether the sling is fitted (the person leans on it even before lifting).
    pub fitted: bool,
    /// Share of the person's weight the sling carries, 0–1.
    pub load_fraction: f64,
    /// The person's mass, kg.
    pub mass_kg: f64,
    /// Body angle, rad.
    pub body_angle_rad: f64,
    /// Acceleration of the sling along the back's normal, m/s² (upward positive).
    pub normal_accel_m_s2: f64,
}

/// The tactile model with its base profile precomputed.
#[derive(Debug, Clone)]
pub struct TactileModel {
    params: Tactile,
    transport_body_angle_rad: f64,
    profile: [f32; MAX_TAXELS],
    area_m2: f64,
}

impl TactileModel {
    /// A model for the robot file's `[tactile]` section; the tilt is measured from the transport angle.
    pub fn new(params: &Tactile, transport_body_angle_rad: f64) -> Self {
        let (rows, cols) = (params.rows, params.cols);
        let mut profile = [0.0f32; MAX_TAXELS];
        let mut sum = 0.0;
        for r in 0..rows {
            let y = if rows > 1 {
                r as f64 / (rows - 1) as f64
            } else {
                0.5
            };
            // Scapulae high on the back, sacrum low; both carry more than the lumbar hollow.
            let bumps =
                (-((y - 0.2) / 0.14).powi(2)).exp() + 0.85 * (-((y - 0.85) / 0.12).powi(2)).exp();
            for c in 0..cols {
                let x = if cols > 1 {
                    c as f64 / (cols - 1) as f64
                } else {
                    0.5
                };
                // The spine's channel down the middle carries less than the muscles either side.
                let across = 0.75 + 0.25 * (2.0 * (x - 0.5)).abs().sqrt();
                let v = (1.0 + params.shape_peak * bumps) * across;
                profile[r * cols + c] = v as f32;
                sum += v;
            }
        }
        let mean = sum / (rows * cols) as f64;
        for p in profile.iter_mut().take(rows * cols) {
            *p = (*p as f64 / mean) as f32;
        }
        let pitch_m = params.taxel_pitch_m;
        Self {
            params: params.clone(),
            transport_body_angle_rad,
            profile,
            area_m2: (rows * cols) as f64 * pitch_m * pitch_m,
        }
    }

    /// Rows and columns.
    pub fn size(&self) -> (usize, usize) {
        (self.params.rows, self.params.cols)
    }

    /// The noise-free map for a contact state.
    pub fn predict(&self, contact: &Contact, out: &mut PressureMap) {
        let p = &self.params;
        out.rows = p.rows;
        out.cols = p.cols;
        let n = p.rows * p.cols;
        if !contact.fitted {
            out.kpa[..n].fill(0.0);
            return;
        }
        let carried =
            FITTED_PRELOAD + (1.0 - FITTED_PRELOAD) * contact.load_fraction.clamp(0.0, 1.0);
        let share = (p.back_share_at_zero_angle - p.back_share_per_rad * contact.body_angle_rad)
            .clamp(0.0, 1.0);
        let g_eff = (GRAVITY_M_S2 + contact.normal_accel_m_s2).max(0.0);
        let force_n = carried * contact.mass_kg * g_eff * share;
        let mean_kpa = units::kpa_from_pa(force_n / self.area_m2);
        let tilt = p.tilt_per_rad * (contact.body_angle_rad - self.transport_body_angle_rad);
        for r in 0..p.rows {
            let y = if p.rows > 1 {
                r as f64 / (p.rows - 1) as f64
            } else {
                0.5
            };
            // Rows' weights average to 1, so the tilt moves load without changing the total.
            let row_weight = (1.0 + tilt * (2.0 * y - 1.0)).max(0.0);
            for c in 0..p.cols {
                let i = r * p.cols + c;
                out.kpa[i] = (mean_kpa * row_weight * self.profile[i] as f64) as f32;
            }
        }
    }
}

/// The survey's stages (paper §6.2, Figure 16).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum SurveyStage {
    /// The person leaves the seat.
    Starting,
    /// The person rises and leans back.
    Lifting,
    /// Steady transport.
    Steady,
    /// Leaning forward and settling onto the destination.
    Lowering,
}

impl SurveyStage {
    /// All four, in order.
    pub const ALL: [SurveyStage; 4] = [Self::Starting, Self::Lifting, Self::Steady, Self::Lowering];

    /// The name used in reports and APIs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Starting => "starting",
            Self::Lifting => "lifting",
            Self::Steady => "steady",
            Self::Lowering => "lowering",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// Comfort statistics of one stage (definitions in docs/COMFORT.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageStats {
    /// Highest taxel pressure, kPa.
    pub peak_kpa: f64,
    /// Lowest loaded taxel pressure while carrying, kPa.
    pub min_kpa: f64,
    /// Largest change of one taxel over the stage (its maximum less its minimum), kPa.
    pub max_variation_kpa: f64,
    /// Mean rate of change of the loaded taxels between consecutive sampled maps, kPa/s.
    pub mean_rate_kpa_s: f64,
    /// Maps the statistics were computed from.
    pub maps: usize,
}

/// A map counts as "carrying" for the minimum pressure when its mean is at least this share of
/// the stage's highest map mean (ours): the brief loading and unloading ramps are left out.
pub const CARRYING_SHARE: f64 = 0.75;

/// Interval between the maps the statistics use, s: 10 Hz, the rate maps are stored at.
pub const STATS_INTERVAL_S: f64 = 0.1;

/// Buckets of map means (5 % wide from 0.01 kPa) that remember the lowest loaded taxel seen in a
/// map of that mean, so the "while carrying" minimum needs no list of maps.
const MEAN_BUCKETS: usize = 240;
const MEAN_BUCKET_BASE_KPA: f64 = 0.01;
const MEAN_BUCKET_RATIO: f64 = 1.05;

fn mean_bucket(mean_kpa: f64) -> usize {
    let b = (mean_kpa / MEAN_BUCKET_BASE_KPA).ln() / MEAN_BUCKET_RATIO.ln();
    if b.is_finite() && b > 0.0 {
        (b as usize).min(MEAN_BUCKETS - 1)
    } else {
        0
    }
}

#[derive(Debug, Clone)]
struct StageAccumulator {
    maps: usize,
    peak: f32,
    taxel_max: [f32; MAX_TAXELS],
    taxel_min: [f32; MAX_TAXELS],
    rate_sum: f64,
    rate_pairs: usize,
    best_mean: f64,
    lowest_by_mean: [f32; MEAN_BUCKETS],
}

impl StageAccumulator {
    fn new() -> Self {
        Self {
            maps: 0,
            peak: 0.0,
            taxel_max: [f32::MIN; MAX_TAXELS],
            taxel_min: [f32::MAX; MAX_TAXELS],
            rate_sum: 0.0,
            rate_pairs: 0,
            best_mean: 0.0,
            lowest_by_mean: [f32::INFINITY; MEAN_BUCKETS],
        }
    }
}

/// Accumulates maps into per-stage statistics without allocating: the control loop feeds it.
#[derive(Debug, Clone)]
pub struct ComfortAccumulator {
    loaded_threshold_kpa: f32,
    stages: [StageAccumulator; 4],
    last: Option<(SurveyStage, f64, PressureMap)>,
}

impl ComfortAccumulator {
    /// An empty accumulator.
    pub fn new(comfort: &Comfort) -> Self {
        Self {
            loaded_threshold_kpa: comfort.loaded_threshold_kpa as f32,
            stages: std::array::from_fn(|_| StageAccumulator::new()),
            last: None,
        }
    }

    /// Offers a map taken at `t_s` during `stage`; maps closer than [`STATS_INTERVAL_S`] to the
    /// last one used are skipped. Returns whether the map was used.
    pub fn offer(&mut self, stage: SurveyStage, t_s: f64, map: &PressureMap) -> bool {
        if let Some((_, last_t, _)) = &self.last
            && t_s - last_t < STATS_INTERVAL_S - 1e-9
        {
            return false;
        }
        let threshold = self.loaded_threshold_kpa;
        let acc = &mut self.stages[stage.index()];
        let taxels = map.taxels();
        acc.maps += 1;
        let mut lowest_loaded = f32::INFINITY;
        for (i, &p) in taxels.iter().enumerate() {
            acc.peak = acc.peak.max(p);
            acc.taxel_max[i] = acc.taxel_max[i].max(p);
            acc.taxel_min[i] = acc.taxel_min[i].min(p);
            if p > threshold {
                lowest_loaded = lowest_loaded.min(p);
            }
        }
        if lowest_loaded.is_finite() {
            let mean = map.mean_kpa();
            acc.best_mean = acc.best_mean.max(mean);
            let b = mean_bucket(mean);
            acc.lowest_by_mean[b] = acc.lowest_by_mean[b].min(lowest_loaded);
        }
        if let Some((last_stage, last_t, last_map)) = &self.last
            && *last_stage == stage
        {
            let dt = t_s - last_t;
            let mut sum = 0.0;
            let mut n = 0usize;
            for (a, b) in last_map.taxels().iter().zip(taxels) {
                if *a > threshold || *b > threshold {
                    sum += (b - a).abs() as f64;
                    n += 1;
                }
            }
            if n > 0 && dt > 0.0 {
                acc.rate_sum += sum / n as f64 / dt;
                acc.rate_pairs += 1;
            }
        }
        self.last = Some((stage, t_s, *map));
        true
    }

    /// The statistics of a stage, if it saw any map.
    pub fn stats(&self, stage: SurveyStage) -> Option<StageStats> {
        let acc = &self.stages[stage.index()];
        if acc.maps == 0 {
            return None;
        }
        let n = self.last.map_or(0, |(_, _, m)| m.rows * m.cols);
        let max_variation = (0..n)
            .map(|i| (acc.taxel_max[i] - acc.taxel_min[i]) as f64)
            .fold(0.0, f64::max);
        // "While carrying": maps whose mean is at least CARRYING_SHARE of the stage's highest.
        let first = mean_bucket(acc.best_mean * CARRYING_SHARE);
        let min_kpa = acc.lowest_by_mean[first..]
            .iter()
            .fold(f32::INFINITY, |m, &v| m.min(v)) as f64;
        Some(StageStats {
            peak_kpa: acc.peak as f64,
            min_kpa: if min_kpa.is_finite() { min_kpa } else { 0.0 },
            max_variation_kpa: max_variation,
            mean_rate_kpa_s: if acc.rate_pairs > 0 {
                acc.rate_sum / acc.rate_pairs as f64
            } else {
                0.0
            },
            maps: acc.maps,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RobotParams;

    fn model() -> (TactileModel, RobotParams) {
        let robot = RobotParams::shipped();
        (
            TactileModel::new(&robot.tactile, robot.planner.transport_body_angle_rad),
            robot,
        )
    }

    fn contact(load: f64, mass: f64, angle_deg: f64) -> Contact {
        Contact {
            fitted: true,
            load_fraction: load,
            mass_kg: mass,
            body_angle_rad: angle_deg.to_radians(),
            normal_accel_m_s2: 0.0,
        }
    }

    #[test]
    fn the_map_carries_the_backs_share_of_the_weight() {
        let (m, robot) = model();
        let mut map = PressureMap::zeros(16, 10);
        m.predict(&contact(1.0, 80.0, 17.5), &mut map);
        let t = &robot.tactile;
        let area = 160.0 * (t.taxel_pitch_m).powi(2);
        let share = t.back_share_at_zero_angle - t.back_share_per_rad * 17.5_f64.to_radians();
        let want_kpa = 80.0 * GRAVITY_M_S2 * share / area / 1000.0;
        assert!(
            (map.mean_kpa() - want_kpa).abs() < 1e-3 * want_kpa,
            "{} vs {want_kpa}",
            map.mean_kpa()
        );
        assert!(map.peak_kpa() > map.mean_kpa());
    }

    #[test]
    fn an_unfitted_sling_reads_nothing_and_a_fitted_one_reads_the_preload() {
        let (m, _) = model();
        let mut map = PressureMap::zeros(16, 10);
        m.predict(
            &Contact {
                fitted: false,
                ..contact(1.0, 80.0, 10.0)
            },
            &mut map,
        );
        assert_eq!(map.peak_kpa(), 0.0);
        m.predict(&contact(0.0, 80.0, 10.0), &mut map);
        let pre = map.mean_kpa();
        m.predict(&contact(1.0, 80.0, 10.0), &mut map);
        assert!((pre / map.mean_kpa() - FITTED_PRELOAD).abs() < 1e-6);
    }

    #[test]
    fn upward_acceleration_presses_harder_and_leaning_back_moves_load_down_the_back() {
        let (m, _) = model();
        let mut still = PressureMap::zeros(16, 10);
        let mut rising = PressureMap::zeros(16, 10);
        m.predict(&contact(1.0, 70.0, 17.5), &mut still);
        m.predict(
            &Contact {
                normal_accel_m_s2: 1.0,
                ..contact(1.0, 70.0, 17.5)
            },
            &mut rising,
        );
        assert!(rising.mean_kpa() > still.mean_kpa());
        let mut upright = PressureMap::zeros(16, 10);
        m.predict(&contact(1.0, 70.0, 25.0), &mut upright);
        let lower_half = |map: &PressureMap| {
            map.taxels()[80..].iter().sum::<f32>() / map.taxels().iter().sum::<f32>()
        };
        assert!(lower_half(&upright) > lower_half(&still));
    }

    #[test]
    fn stage_statistics_follow_their_definitions() {
        let (_, robot) = model();
        let mut acc = ComfortAccumulator::new(&robot.comfort);
        let mut map = PressureMap::zeros(2, 2);
        // Taxel 0 ramps 2 → 12 kPa over 1 s; the others hold 5 kPa; sampled at 10 Hz.
        for k in 0..=10 {
            map.kpa[..4].copy_from_slice(&[2.0 + k as f32, 5.0, 5.0, 5.0]);
            assert!(acc.offer(SurveyStage::Lifting, k as f64 * 0.1, &map));
        }
        // A map 50 ms later is skipped.
        assert!(!acc.offer(SurveyStage::Lifting, 1.05, &map));
        let s = acc.stats(SurveyStage::Lifting).unwrap();
        assert_eq!(s.maps, 11);
        assert!((s.peak_kpa - 12.0).abs() < 1e-6);
        assert!((s.max_variation_kpa - 10.0).abs() < 1e-6);
        // 1 kPa per 0.1 s on one of four loaded taxels: 2.5 kPa/s mean.
        assert!(
            (s.mean_rate_kpa_s - 2.5).abs() < 1e-6,
            "{}",
            s.mean_rate_kpa_s
        );
        // The lowest loaded taxel while carrying (map mean at least 3/4 of the highest mean):
        // taxel 0 at 6 kPa or more, from the map mean of 5.25 kPa on.
        assert!((s.min_kpa - 5.0).abs() < 1e-6, "{}", s.min_kpa);
        assert!(acc.stats(SurveyStage::Steady).is_none());
    }
}
