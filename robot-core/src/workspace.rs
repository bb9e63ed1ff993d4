//! Workspace analysis (paper §4.3): the sagittal (x, z) region at each pitch of the comfort band,
//! the platform centre's (x, y, z) position workspace with its volume and largest inscribed upright
//! cylinder, and whether the system (spreader + linear slide + lifting device) covers the paper's
//! minimum trajectory range at every body angle of the band.
//!
//! A grid point is reachable when inverse kinematics is within every kinematic limit (rod stroke,
//! joint angles, condition number). Each point stands for a cell of one grid step around it, so
//! areas and volumes are counts of cells and the cylinder's edges lie half a step beyond the cells
//! it covers. The grid box is the smallest that provably holds the workspace: no platform centre
//! can be farther than `rod_max_m + platform_radius_m` from any base anchor.
//!
//! The work is split over threads; no clock is read and nothing is printed. A progress callback
//! reports grid points evaluated so a caller can draw a bar.

use crate::config::RobotParams;
use crate::mechanism::{Mechanism, Payload, Pose};
use crate::units;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

/// Why a workspace analysis was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum WorkspaceError {
    /// The grid step is outside the accepted range.
    #[error("step_mm = {step_mm} is out of range: must be from {min_mm} to {max_mm} mm")]
    InvalidStep {
        /// The step asked for, mm.
        step_mm: f64,
        /// Smallest accepted step, mm.
        min_mm: f64,
        /// Largest accepted step, mm.
        max_mm: f64,
    },
}

/// An axis-aligned extent, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extent {
    /// Lower edge, m.
    pub min_m: f64,
    /// Upper edge, m.
    pub max_m: f64,
}

impl Extent {
    /// max − min, m.
    pub fn span_m(&self) -> f64 {
        self.max_m - self.min_m
    }
}

/// The reachable sagittal (x, z) region at one pitch (yaw 0, so y = 0).
#[derive(Debug, Clone, PartialEq)]
pub struct SagittalRegion {
    /// Platform pitch, rad.
    pub pitch_rad: f64,
    /// The carried person's body angle at that pitch, rad.
    pub body_angle_rad: f64,
    /// Reachable grid points.
    pub points: usize,
    /// Reachable area, m².
    pub area_m2: f64,
    /// Horizontal extent of the region (cell edges), if any point is reachable.
    pub x: Option<Extent>,
    /// Vertical extent of the region (cell edges).
    pub z: Option<Extent>,
    /// Largest condition number over the region.
    pub condition_max: f64,
    /// Largest holding-force magnitude over the region for the heaviest supported patient, N.
    pub holding_force_max_n: f64,
}

/// The largest upright cylinder inside the position workspace.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cylinder {
    /// Axis position, m.
    pub centre_x_m: f64,
    /// Axis position, m.
    pub centre_y_m: f64,
    /// Bottom and top, m.
    pub z: Extent,
    /// Diameter, m.
    pub diameter_m: f64,
}

impl Cylinder {
    /// Height, m.
    pub fn height_m(&self) -> f64 {
        self.z.span_m()
    }
    /// Volume, m³.
    pub fn volume_m3(&self) -> f64 {
        std::f64::consts::PI * (self.diameter_m / 2.0).powi(2) * self.height_m()
    }
}

/// The platform centre's (x, y, z) position workspace at pitch 0, yaw free (the yaw that puts
/// the centre at y follows from the UPR constraint, γ = atan(y / (x − L))).
#[derive(Debug, Clone, PartialEq)]
pub struct PositionWorkspace {
    /// Reachable grid points.
    pub points: usize,
    /// Reachable volume, m³.
    pub volume_m3: f64,
    /// Extents, if any point is reachable.
    pub x: Option<Extent>,
    /// Extents.
    pub y: Option<Extent>,
    /// Extents.
    pub z: Option<Extent>,
    /// The largest inscribed upright cylinder by volume, if any.
    pub cylinder: Option<Cylinder>,
}

/// Whether the required trajectory range fits at one body angle.
#[derive(Debug, Clone, PartialEq)]
pub struct AngleCoverage {
    /// Body angle, rad.
    pub body_angle_rad: f64,
    /// The pitch that gives it, rad.
    pub pitch_rad: f64,
    /// The range fits inside the spreader's own sagittal region.
    pub spreader_alone: bool,
    /// The range fits inside the spreader's region swept by the slide and the lift.
    pub system: bool,
    /// Horizontal and vertical extents of the system's region, m.
    pub system_x: Option<Extent>,
    /// Vertical extent of the system's region, m.
    pub system_z: Option<Extent>,
}

/// The system workspace check against the paper's minimum trajectory range.
#[derive(Debug, Clone, PartialEq)]
pub struct SystemCoverage {
    /// Required horizontal range, m.
    pub required_horizontal_m: f64,
    /// Required vertical range, m.
    pub required_vertical_m: f64,
    /// Linear slide travel, m.
    pub slide_travel_m: f64,
    /// Lifting device travel, m.
    pub lift_travel_m: f64,
    /// One entry per body angle of the band.
    pub angles: Vec<AngleCoverage>,
}

impl SystemCoverage {
    /// The system covers the range at every body angle of the band.
    pub fn covers_all(&self) -> bool {
        self.angles.iter().all(|a| a.system)
    }
    /// The spreader alone covers the range at every body angle of the band.
    pub fn spreader_alone_covers_all(&self) -> bool {
        self.angles.iter().all(|a| a.spreader_alone)
    }
}

/// The whole workspace report.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkspaceReport {
    /// Grid step, m.
    pub step_m: f64,
    /// The sagittal region at each body angle of the comfort band.
    pub sagittal: Vec<SagittalRegion>,
    /// The position workspace.
    pub position: PositionWorkspace,
    /// The system check.
    pub system: SystemCoverage,
}

/// A boolean image on a grid, row-major: `width` columns (x), `height` rows (y or z).
#[derive(Debug, Clone, PartialEq)]
struct Mask {
    width: usize,
    height: usize,
    cells: Vec<bool>,
}

impl Mask {
    fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            cells: vec![false; width * height],
        }
    }
    fn get(&self, col: usize, row: usize) -> bool {
        self.cells[row * self.width + col]
    }
    fn set(&mut self, col: usize, row: usize, v: bool) {
        self.cells[row * self.width + col] = v;
    }
    fn count(&self) -> usize {
        self.cells.iter().filter(|&&c| c).count()
    }
    /// First and last column and row holding a true cell.
    fn bounds(&self) -> Option<((usize, usize), (usize, usize))> {
        let mut cols: Option<(usize, usize)> = None;
        let mut rows: Option<(usize, usize)> = None;
        for row in 0..self.height {
            for col in 0..self.width {
                if self.get(col, row) {
                    cols = Some(cols.map_or((col, col), |(a, b)| (a.min(col), b.max(col))));
                    rows = Some(rows.map_or((row, row), |(a, b)| (a.min(row), b.max(row))));
                }
            }
        }
        cols.zip(rows)
    }

    /// Summed-area table with a zero first row and column.
    fn prefix_sums(&self) -> Vec<u32> {
        let w = self.width + 1;
        let mut s = vec![0u32; w * (self.height + 1)];
        for row in 0..self.height {
            for col in 0..self.width {
                s[(row + 1) * w + col + 1] =
                    u32::from(self.get(col, row)) + s[row * w + col + 1] + s[(row + 1) * w + col]
                        - s[row * w + col];
            }
        }
        s
    }

    /// Cells true in the box of `cols` × `rows` cells whose top-right corner is (col, row).
    fn box_sum(
        sums: &[u32],
        width: usize,
        col: usize,
        row: usize,
        cols: usize,
        rows: usize,
    ) -> u32 {
        let w = width + 1;
        let (c1, r1) = (col + 1, row + 1);
        let (c0, r0) = (c1 - cols, r1 - rows);
        sums[r1 * w + c1] + sums[r0 * w + c0] - sums[r0 * w + c1] - sums[r1 * w + c0]
    }

    /// The mask swept by a shift of 0..=`dx` columns and 0..=`dy` rows (a Minkowski sum with a
    /// rectangle), on a grid grown by the shift.
    fn swept(&self, dx: usize, dy: usize) -> Mask {
        let mut grown = Mask::new(self.width + dx, self.height + dy);
        for row in 0..self.height {
            for col in 0..self.width {
                grown.set(col, row, self.get(col, row));
            }
        }
        let sums = grown.prefix_sums();
        let mut out = Mask::new(grown.width, grown.height);
        for row in 0..grown.height {
            for col in 0..grown.width {
                let cols = (dx + 1).min(col + 1);
                let rows = (dy + 1).min(row + 1);
                out.set(
                    col,
                    row,
                    Mask::box_sum(&sums, grown.width, col, row, cols, rows) > 0,
                );
            }
        }
        out
    }

    /// Whether a box of `cols` × `rows` cells fits entirely inside the mask.
    fn fits_box(&self, cols: usize, rows: usize) -> bool {
        if cols > self.width || rows > self.height {
            return false;
        }
        let sums = self.prefix_sums();
        let full = (cols * rows) as u32;
        (rows - 1..self.height).any(|row| {
            (cols - 1..self.width)
                .any(|col| Mask::box_sum(&sums, self.width, col, row, cols, rows) == full)
        })
    }

    /// The cell farthest from any false cell (cells outside the grid count as false), with its
    /// squared distance in cells. Exact Euclidean distance transform (Felzenszwalb–Huttenlocher).
    fn deepest_cell(&self) -> Option<(usize, usize, f64)> {
        let (w, h) = (self.width, self.height);
        // Padded by one false cell on every side.
        let (pw, ph) = (w + 2, h + 2);
        let inf = 1e20;
        let mut f = vec![0.0; pw * ph];
        for row in 0..h {
            for col in 0..w {
                if self.get(col, row) {
                    f[(row + 1) * pw + col + 1] = inf;
                }
            }
        }
        let mut column = vec![0.0; ph.max(pw)];
        let mut out = vec![0.0; ph.max(pw)];
        let mut scratch = Edt::new(ph.max(pw));
        for col in 0..pw {
            for row in 0..ph {
                column[row] = f[row * pw + col];
            }
            scratch.transform(&column[..ph], &mut out[..ph]);
            for row in 0..ph {
                f[row * pw + col] = out[row];
            }
        }
        let mut best: Option<(usize, usize, f64)> = None;
        for row in 0..ph {
            scratch.transform(&f[row * pw..(row + 1) * pw], &mut out[..pw]);
            for (col, &d) in out[..pw].iter().enumerate() {
                if d > 0.0 && best.is_none_or(|(_, _, b)| d > b) {
                    best = Some((col - 1, row - 1, d));
                }
            }
        }
        best
    }
}

/// Scratch space for the 1-D squared distance transform of a sampled function.
struct Edt {
    v: Vec<usize>,
    z: Vec<f64>,
}

impl Edt {
    fn new(n: usize) -> Self {
        Self {
            v: vec![0; n],
            z: vec![0.0; n + 1],
        }
    }

    /// out[q] = min_p (f[p] + (q − p)²), the lower envelope of parabolas.
    fn transform(&mut self, f: &[f64], out: &mut [f64]) {
        let n = f.len();
        let (v, z) = (&mut self.v, &mut self.z);
        let mut k = 0;
        v[0] = 0;
        z[0] = f64::NEG_INFINITY;
        z[1] = f64::INFINITY;
        for q in 1..n {
            loop {
                let p = v[k];
                let s =
                    ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * (q - p) as f64);
                if s <= z[k] && k > 0 {
                    k -= 1;
                } else {
                    k += 1;
                    v[k] = q;
                    z[k] = s;
                    z[k + 1] = f64::INFINITY;
                    break;
                }
            }
        }
        let mut k = 0;
        for (q, o) in out.iter_mut().enumerate().take(n) {
            while z[k + 1] < q as f64 {
                k += 1;
            }
            let d = q as f64 - v[k] as f64;
            *o = d * d + f[v[k]];
        }
    }
}

/// Grid coordinates: index i ↦ (i − offset)·step.
#[derive(Debug, Clone, Copy)]
struct Axis {
    len: usize,
    offset: isize,
    step: f64,
}

impl Axis {
    /// −half..=half, symmetric about 0.
    fn symmetric(half_m: f64, step: f64) -> Self {
        let n = if half_m > 0.0 {
            (half_m / step).floor() as isize
        } else {
            0
        };
        Self {
            len: (2 * n + 1) as usize,
            offset: n,
            step,
        }
    }
    /// step..=top.
    fn positive(top_m: f64, step: f64) -> Self {
        let n = (top_m / step).floor().max(0.0) as usize;
        Self {
            len: n,
            offset: -1,
            step,
        }
    }
    fn at(&self, i: usize) -> f64 {
        (i as isize - self.offset) as f64 * self.step
    }
    /// Cell-edge extent of indices lo..=hi.
    fn extent(&self, lo: usize, hi: usize) -> Extent {
        Extent {
            min_m: self.at(lo) - self.step / 2.0,
            max_m: self.at(hi) + self.step / 2.0,
        }
    }
}

/// Runs `task(i)` for i in 0..n over `threads` threads and returns the results in order.
fn parallel_map<T: Send>(n: usize, threads: usize, task: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<T>>> = Mutex::new((0..n).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..threads.clamp(1, n.max(1)) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    let r = task(i);
                    // A poisoned lock means another worker panicked; the scope re-raises that.
                    if let Ok(mut all) = results.lock() {
                        all[i] = Some(r);
                    }
                }
            });
        }
    });
    results
        .into_inner()
        .unwrap_or_else(|e| e.into_inner())
        .into_iter()
        .map(|r| r.expect("every task ran"))
        .collect()
}

/// The body angles of the comfort band, rad, from min to max at the configured spacing (both
/// edges included).
pub fn band_body_angles_rad(robot: &RobotParams) -> Vec<f64> {
    let c = &robot.comfort;
    // Spaced in the file's degrees, so that the angles are the round numbers the file's band
    // and step name (10°, 11°, … 25°), which reports print in degrees.
    let min_deg = units::file_deg(c.body_angle_min_rad);
    let max_deg = units::file_deg(c.body_angle_max_rad);
    let step_deg = units::file_deg(robot.workspace.body_angle_step_rad);
    let n = ((max_deg - min_deg) / step_deg + 1e-9).floor() as usize;
    let mut angles: Vec<f64> = (0..=n)
        .map(|k| units::rad_from_deg(min_deg + k as f64 * step_deg))
        .collect();
    let top = c.body_angle_max_rad;
    if angles.last().is_some_and(|&a| (a - top).abs() > 1e-12) {
        angles.push(top);
    }
    angles
}

/// The sagittal (x, z) map at one body angle on the grid `xs` × `zs`, with its region's figures.
fn sagittal(
    mechanism: &Mechanism,
    heaviest: &Payload,
    xs: Axis,
    zs: Axis,
    body_angle_rad: f64,
    row_done: &dyn Fn(usize),
) -> (Mask, SagittalRegion) {
    let step_m = xs.step;
    let pitch_rad = mechanism.pitch_for_body_angle_rad(body_angle_rad);
    let mut mask = Mask::new(xs.len, zs.len);
    let mut condition_max: f64 = 0.0;
    let mut holding_force_max_n: f64 = 0.0;
    for k in 0..zs.len {
        for i in 0..xs.len {
            let Ok(pose) = Pose::new(xs.at(i), zs.at(k), pitch_rad, 0.0) else {
                continue;
            };
            if mechanism.is_reachable(&pose) {
                mask.set(i, k, true);
                condition_max = condition_max.max(mechanism.analyse(&pose).condition_number);
                if let Ok(f) = mechanism.static_forces(&pose, heaviest) {
                    holding_force_max_n = f.iter().fold(holding_force_max_n, |m, v| m.max(v.abs()));
                }
            }
        }
        row_done(xs.len);
    }
    let points = mask.count();
    let bounds = mask.bounds();
    let region = SagittalRegion {
        pitch_rad,
        body_angle_rad,
        points,
        area_m2: points as f64 * step_m * step_m,
        x: bounds.map(|((c0, c1), _)| xs.extent(c0, c1)),
        z: bounds.map(|(_, (r0, r1))| zs.extent(r0, r1)),
        condition_max,
        holding_force_max_n,
    };
    (mask, region)
}

/// The grid's x (also y) and z axes at `step_m`, refusing a step outside the accepted range.
fn grid(mechanism: &Mechanism, step_m: f64) -> Result<(Axis, Axis), WorkspaceError> {
    let (min_mm, max_mm) = RobotParams::grid_step_range_mm();
    let step_mm = units::mm_from_m(step_m);
    if !(step_mm >= min_mm - 1e-9 && step_mm <= max_mm + 1e-9) {
        return Err(WorkspaceError::InvalidStep {
            step_mm,
            min_mm,
            max_mm,
        });
    }
    let p = mechanism.params();
    let reach_m = p.limits.rod_max_m + p.geometry.platform_radius_m;
    let half_m = reach_m - p.geometry.base_radius_m;
    Ok((
        Axis::symmetric(half_m, step_m),
        Axis::positive(reach_m, step_m),
    ))
}

/// The heaviest patient the robot file accepts, whose holding forces the regions report.
fn heaviest(robot: &RobotParams) -> Payload {
    Payload::new(robot.patient.weight_max_kg, robot.patient.height_max_m)
        .unwrap_or_else(|_| Payload::none())
}

/// The sagittal regions at these body angles on a grid of `step_m`, on the calling thread: the
/// part of [`analyse_workspace`] that maps the comfort band, on its own (the benches time it).
pub fn sagittal_regions(
    mechanism: &Mechanism,
    robot: &RobotParams,
    body_angles_rad: &[f64],
    step_m: f64,
) -> Result<Vec<SagittalRegion>, WorkspaceError> {
    let (xs, zs) = grid(mechanism, step_m)?;
    let heaviest = heaviest(robot);
    Ok(body_angles_rad
        .iter()
        .map(|&a| sagittal(mechanism, &heaviest, xs, zs, a, &|_| {}).1)
        .collect())
}

/// Runs the whole analysis on a grid of `step_m`, on `threads` threads. `progress(done, total)`
/// is called from the worker threads as grid points are evaluated.
pub fn analyse_workspace(
    mechanism: &Mechanism,
    robot: &RobotParams,
    step_m: f64,
    threads: usize,
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<WorkspaceReport, WorkspaceError> {
    let (xs, zs) = grid(mechanism, step_m)?;
    let ys = xs;
    let p = mechanism.params();

    let angles = band_body_angles_rad(robot);
    let total = (angles.len() * xs.len * zs.len + xs.len * ys.len * zs.len) as u64;
    let done = AtomicU64::new(0);
    let tick = |n: usize| {
        let d = done.fetch_add(n as u64, Ordering::Relaxed) + n as u64;
        progress(d, total);
    };

    let heaviest = heaviest(robot);
    let sagittal_masks: Vec<(Mask, SagittalRegion)> = parallel_map(angles.len(), threads, |a| {
        sagittal(mechanism, &heaviest, xs, zs, angles[a], &tick)
    });

    let base_radius_m = p.geometry.base_radius_m;
    let layers: Vec<Mask> = parallel_map(zs.len, threads, |k| {
        let mut mask = Mask::new(xs.len, ys.len);
        for j in 0..ys.len {
            for i in 0..xs.len {
                let (x, y) = (xs.at(i), ys.at(j));
                let yaw = if y == 0.0 {
                    0.0
                } else if x == base_radius_m {
                    continue; // y ≠ 0 is unreachable directly above anchor 1
                } else {
                    (y / (x - base_radius_m)).atan()
                };
                if let Ok(pose) = Pose::new(x, zs.at(k), 0.0, yaw) {
                    mask.set(i, j, mechanism.is_reachable(&pose));
                }
            }
        }
        tick(xs.len * ys.len);
        mask
    });
    let position = position_workspace(&layers, xs, ys, zs, threads);

    let slide_m = robot.slide.travel_m;
    let lift_m = robot.lift.travel_m;
    let required_horizontal_m = robot.workspace.required_horizontal_m;
    let required_vertical_m = robot.workspace.required_vertical_m;
    // A range of r metres needs ceil(r/step) + 1 grid points, i.e. that many cells.
    let cells = |r: f64| (r / step_m - 1e-9).ceil() as usize + 1;
    let (need_cols, need_rows) = (cells(required_horizontal_m), cells(required_vertical_m));
    let (slide_cells, lift_cells) = (
        (slide_m / step_m + 1e-9).floor() as usize,
        (lift_m / step_m + 1e-9).floor() as usize,
    );
    let angles_cov = sagittal_masks
        .iter()
        .map(|(mask, region)| {
            let swept = mask.swept(slide_cells, lift_cells);
            let sx = Axis {
                len: swept.width,
                ..xs
            };
            let sz = Axis {
                len: swept.height,
                ..zs
            };
            let bounds = swept.bounds();
            AngleCoverage {
                body_angle_rad: region.body_angle_rad,
                pitch_rad: region.pitch_rad,
                spreader_alone: mask.fits_box(need_cols, need_rows),
                system: swept.fits_box(need_cols, need_rows),
                system_x: bounds.map(|((c0, c1), _)| sx.extent(c0, c1)),
                system_z: bounds.map(|(_, (r0, r1))| sz.extent(r0, r1)),
            }
        })
        .collect();

    Ok(WorkspaceReport {
        step_m,
        sagittal: sagittal_masks.into_iter().map(|(_, r)| r).collect(),
        position,
        system: SystemCoverage {
            required_horizontal_m,
            required_vertical_m,
            slide_travel_m: slide_m,
            lift_travel_m: lift_m,
            angles: angles_cov,
        },
    })
}

fn position_workspace(
    layers: &[Mask],
    xs: Axis,
    ys: Axis,
    zs: Axis,
    threads: usize,
) -> PositionWorkspace {
    let step = xs.step;
    let points: usize = layers.iter().map(Mask::count).sum();
    let mut x: Option<(usize, usize)> = None;
    let mut y: Option<(usize, usize)> = None;
    let mut z: Option<(usize, usize)> = None;
    for (k, layer) in layers.iter().enumerate() {
        if let Some(((c0, c1), (r0, r1))) = layer.bounds() {
            x = Some(x.map_or((c0, c1), |(a, b)| (a.min(c0), b.max(c1))));
            y = Some(y.map_or((r0, r1), |(a, b)| (a.min(r0), b.max(r1))));
            z = Some(z.map_or((k, k), |(a, b)| (a.min(k), b.max(k))));
        }
    }
    // For each bottom layer, grow the cylinder upward while the layers' intersection still holds
    // a disc; keep the largest volume.
    let best: Vec<Option<Cylinder>> = parallel_map(layers.len(), threads, |k0| {
        let mut common = layers[k0].clone();
        let mut best: Option<Cylinder> = None;
        for (k1, layer) in layers.iter().enumerate().skip(k0) {
            for (c, l) in common.cells.iter_mut().zip(&layer.cells) {
                *c &= *l;
            }
            let Some((col, row, d2)) = common.deepest_cell() else {
                break;
            };
            let radius_m = d2.sqrt() * step - step / 2.0;
            if radius_m <= 0.0 {
                break;
            }
            let candidate = Cylinder {
                centre_x_m: xs.at(col),
                centre_y_m: ys.at(row),
                z: zs.extent(k0, k1),
                diameter_m: 2.0 * radius_m,
            };
            if best.is_none_or(|b| candidate.volume_m3() > b.volume_m3()) {
                best = Some(candidate);
            }
        }
        best
    });
    let cylinder = best
        .into_iter()
        .flatten()
        .fold(None, |acc: Option<Cylinder>, c| match acc {
            Some(a) if a.volume_m3() >= c.volume_m3() => Some(a),
            _ => Some(c),
        });
    PositionWorkspace {
        points,
        volume_m3: points as f64 * step * step * step,
        x: x.map(|(a, b)| xs.extent(a, b)),
        y: y.map(|(a, b)| ys.extent(a, b)),
        z: z.map(|(a, b)| zs.extent(a, b)),
        cylinder,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::MechanismParams;

    fn mask_from(rows: &[&str]) -> Mask {
        let mut m = Mask::new(rows[0].len(), rows.len());
        for (r, line) in rows.iter().enumerate() {
            for (c, ch) in line.chars().enumerate() {
                m.set(c, r, ch == '#');
            }
        }
        m
    }

    #[test]
    fn the_deepest_cell_of_a_square_is_its_centre() {
        let m = mask_from(&["#####", "#####", "#####", "#####", "#####"]);
        let (c, r, d2) = m.deepest_cell().unwrap();
        assert_eq!((c, r), (2, 2));
        assert_eq!(d2, 9.0); // three cells to the padding outside the grid
    }

    #[test]
    fn a_hole_pushes_the_deepest_cell_away() {
        let m = mask_from(&["#######", "#######", "###.###", "#######", "#######"]);
        let (c, r, d2) = m.deepest_cell().unwrap();
        assert!(d2 <= 4.0 + 1e-9, "{c},{r},{d2}");
        assert!(m.deepest_cell().is_some());
        assert!(Mask::new(3, 3).deepest_cell().is_none());
    }

    #[test]
    fn sweeping_a_dot_makes_a_rectangle() {
        let m = mask_from(&["#.", ".."]);
        let s = m.swept(2, 1);
        assert_eq!((s.width, s.height), (4, 3));
        assert_eq!(s.count(), 6);
        assert!(s.fits_box(3, 2));
        assert!(!s.fits_box(4, 2));
        assert!(!m.fits_box(1, 2));
    }

    #[test]
    fn a_box_fits_only_where_every_cell_is_set() {
        let m = mask_from(&["####.", "##.##", "#####"]);
        assert!(m.fits_box(2, 3));
        assert!(!m.fits_box(3, 3));
        assert!(m.fits_box(5, 1));
        assert!(!m.fits_box(5, 2));
    }

    #[test]
    fn the_band_includes_both_edges() {
        let robot = RobotParams::shipped();
        let angles = band_body_angles_rad(&robot);
        assert_eq!(angles.len(), 16);
        assert!((angles[0].to_degrees() - 10.0).abs() < 1e-9);
        assert!((angles[15].to_degrees() - 25.0).abs() < 1e-9);
    }

    #[test]
    fn a_step_outside_the_range_is_refused() {
        let m = Mechanism::new(MechanismParams::shipped());
        let err =
            analyse_workspace(&m, &RobotParams::shipped(), 0.0001, 1, &|_, _| {}).unwrap_err();
        assert!(err.to_string().contains("step_mm"), "{err}");
    }

    #[test]
    fn the_default_workspace_needs_the_slide_and_lift_and_has_them() {
        let m = Mechanism::new(MechanismParams::shipped());
        let robot = RobotParams::shipped();
        let calls = AtomicU64::new(0);
        let report = analyse_workspace(&m, &robot, 0.02, 2, &|done, total| {
            assert!(done <= total);
            calls.fetch_add(1, Ordering::Relaxed);
        })
        .unwrap();
        assert!(calls.load(Ordering::Relaxed) > 0);
        assert_eq!(report.sagittal.len(), 16);
        for region in &report.sagittal {
            assert!(region.points > 0);
            // Every reachable point holds the heaviest patient within the rod rating.
            assert!(region.holding_force_max_n < m.params().limits.rod_force_max_n);
        }
        assert!(report.system.covers_all(), "{:?}", report.system);
        assert!(!report.system.spreader_alone_covers_all());
        let cyl = report.position.cylinder.unwrap();
        assert!(cyl.diameter_m > 0.0 && cyl.height_m() > 0.0);
        assert!(report.position.volume_m3 > cyl.volume_m3());
    }

    #[test]
    fn every_cell_of_the_reported_cylinder_is_reachable() {
        let m = Mechanism::new(MechanismParams::shipped());
        let report = analyse_workspace(&m, &RobotParams::shipped(), 0.02, 2, &|_, _| {}).unwrap();
        let c = report.position.cylinder.unwrap();
        let r = c.diameter_m / 2.0;
        let l = m.params().geometry.base_radius_m;
        let step = 0.02;
        let mut z = c.z.min_m + step / 2.0;
        while z < c.z.max_m {
            for k in 0..16 {
                let a = k as f64 * std::f64::consts::TAU / 16.0;
                let (x, y) = (
                    c.centre_x_m + 0.9 * r * a.cos(),
                    c.centre_y_m + 0.9 * r * a.sin(),
                );
                // Snap to the grid the analysis used.
                let (x, y) = ((x / step).round() * step, (y / step).round() * step);
                let yaw = (y / (x - l)).atan();
                let pose = Pose::new(x, z, 0.0, yaw).unwrap();
                assert!(m.is_reachable(&pose), "({x}, {y}, {z}) in {c:?}");
            }
            z += step;
        }
    }
}
