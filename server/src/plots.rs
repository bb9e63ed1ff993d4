//! Server-side SVG plots of the stored records, so a report, the web app or another tool can
//! embed them: a transfer's four rod-force curves over time against the rod rating (the paper's
//! Figure 12), its back-pressure statistics per survey stage (Figure 15), and the comfort answers
//! per stage and level over many transfers (Figure 16). Pure functions: data in, an SVG `String`
//! out, no I/O. Every text is escaped; every axis label carries its unit. Colours use presentation
//! attributes only (no `style` attributes), so a page with a strict Content-Security-Policy can
//! inline them, and every line also differs by its dash pattern, so they read without colour.

use std::fmt::Write as _;

pub use crate::records::LEVELS;
use crate::records::SURVEY_FIELDS;

/// Survey stages, in order (the paper's Figure 15 and 16 stages).
pub const SURVEY_STAGES: [&str; 4] = [
    SURVEY_FIELDS[0],
    SURVEY_FIELDS[1],
    SURVEY_FIELDS[2],
    SURVEY_FIELDS[3],
];

/// The paper's measured peak back pressure over all stages, kPa (section 6.2, Figure 15).
pub const PAPER_PEAK_KPA: f64 = 26.6;
/// The paper's minimum back pressure, kPa (section 6.2).
pub const PAPER_MIN_KPA: f64 = 4.5;
/// The paper's largest pressure variation, kPa (section 6.2).
pub const PAPER_MAX_VARIATION_KPA: f64 = 24.1;
/// The paper's mean rate of pressure change, kPa/s (section 6.2).
pub const PAPER_MEAN_RATE_KPA_S: f64 = 5.2;

/// Most points drawn per force curve; longer series are reduced to each bucket's minimum and
/// maximum, so no peak is lost (ours: 50 Hz telemetry of a 100 s transfer is 5000 samples).
pub const MAX_POINTS_PER_CURVE: usize = 1200;

/// Plot size, px (ours).
const WIDTH: f64 = 800.0;
const HEIGHT: f64 = 420.0;
/// Plot-area margins, px (ours).
const LEFT: f64 = 78.0;
const RIGHT: f64 = 24.0;
const TOP: f64 = 64.0;
const BOTTOM: f64 = 64.0;

/// Text and axes: near-black on white, 17:1.
const INK: &str = "#1a1a1a";
/// Secondary text: 8.5:1 on white.
const MUTED: &str = "#4d4d4d";
const GRID: &str = "#d9d9d9";
/// Limit and reference lines: 7.3:1 on white.
const LIMIT: &str = "#b00020";
/// The four rods, each at least 4.5:1 on white (Okabe–Ito hues, darkened).
const ROD_COLOURS: [&str; 4] = ["#0060a0", "#b34700", "#00704f", "#8b2f74"];
/// Dash patterns of the four rods, so they read without colour.
const ROD_DASHES: [&str; 4] = ["", "9 4", "2 3", "12 4 2 4"];
/// The comfort levels, worst first, each at least 4.5:1 on white.
const LEVEL_COLOURS: [&str; 4] = ["#a50f15", "#8c4a00", "#2166ac", "#1b7837"];
/// The pressure statistics' bars: peak, minimum, largest variation; and the mean rate.
const STAT_COLOURS: [&str; 4] = ["#0060a0", "#00704f", "#b34700", "#8b2f74"];

/// Escapes text for SVG/XML content and attribute values.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c if (c as u32) < 0x20 && c != '\n' && c != '\t' => {}
            c => out.push(c),
        }
    }
    out
}

/// A tick step near `range / target` of the form 1, 2, 2.5 or 5 × 10ⁿ.
pub fn nice_step(range: f64, target: usize) -> f64 {
    if !(range > 0.0) || !range.is_finite() {
        return 1.0;
    }
    let raw = range / target.max(1) as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let norm = raw / magnitude;
    let nice = if norm <= 1.0 {
        1.0
    } else if norm <= 2.0 {
        2.0
    } else if norm <= 2.5 {
        2.5
    } else if norm <= 5.0 {
        5.0
    } else {
        10.0
    };
    nice * magnitude
}

/// An axis covering `lo..hi` with nice ticks: (low end, high end, ticks).
pub fn nice_axis(lo: f64, hi: f64, target: usize) -> (f64, f64, Vec<f64>) {
    let (lo, hi) = if hi > lo { (lo, hi) } else { (lo, lo + 1.0) };
    let step = nice_step(hi - lo, target);
    let start = (lo / step).floor() * step;
    let end = (hi / step).ceil() * step;
    let n = ((end - start) / step).round() as usize;
    let ticks = (0..=n).map(|i| start + i as f64 * step).collect();
    (start, end, ticks)
}

/// A tick label with as many decimals as the step needs.
fn tick_label(v: f64, step: f64) -> String {
    // As many decimals as the step has (0.25 needs two).
    let mut decimals = 0usize;
    while decimals < 6 {
        let scaled = step.abs() * 10f64.powi(decimals as i32);
        if (scaled - scaled.round()).abs() < 1e-6 {
            break;
        }
        decimals += 1;
    }
    let s = format!("{v:.decimals$}");
    if s.trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        s.trim_start_matches('-').to_string()
    } else {
        s
    }
}

/// A number shown on a bar or in a caption: one decimal.
fn value_label(v: f64) -> String {
    format!("{v:.1}")
}

/// How a line is drawn: colour, width (px) and dash pattern (empty: solid).
#[derive(Debug, Clone, Copy)]
struct Pen<'a>(&'a str, f64, &'a str);

/// How a text is set: anchor (`start`, `middle` or `end`), size (px), bold, and colour.
#[derive(Debug, Clone, Copy)]
struct Font(&'static str, f64, bool, &'static str);

/// A stage or group name under a plot's x axis.
const LABEL: Font = Font("middle", 13.0, false, INK);
/// An x axis's title.
const AXIS_TITLE: Font = Font("middle", 14.0, false, INK);
/// A number over a bar of the pressure plot.
const BAR_VALUE: Font = Font("middle", 10.5, false, INK);
/// The paper's figure beside its reference line.
const REFERENCE: Font = Font("end", 12.0, true, LIMIT);

/// An SVG document being written.
struct Svg {
    out: String,
}

impl Svg {
    /// Opens a document with its accessible title and description (`id` prefixes their ids, so
    /// several plots can be inlined in one page).
    fn new(id: &str, title: &str, desc: &str) -> Self {
        let mut out = String::with_capacity(16 * 1024);
        let _ = write!(
            out,
            "<svg xmlns=\"http://www.w3.org/2000/svg\" viewBox=\"0 0 {WIDTH} {HEIGHT}\" width=\"{WIDTH}\" height=\"{HEIGHT}\" role=\"img\" aria-labelledby=\"{id}-title {id}-desc\" font-family=\"system-ui, -apple-system, 'Segoe UI', Roboto, sans-serif\" data-plot=\"{id}\">\n<title id=\"{id}-title\">{}</title>\n<desc id=\"{id}-desc\">{}</desc>\n<rect x=\"0\" y=\"0\" width=\"{WIDTH}\" height=\"{HEIGHT}\" fill=\"#ffffff\"/>\n",
            escape(title),
            escape(desc),
        );
        let mut svg = Self { out };
        svg.text(WIDTH / 2.0, 28.0, Font("middle", 18.0, true, INK), title);
        svg
    }

    fn text(&mut self, x: f64, y: f64, font: Font, s: &str) {
        let Font(anchor, size, bold, fill) = font;
        let weight = if bold { " font-weight=\"bold\"" } else { "" };
        let _ = writeln!(
            self.out,
            "<text x=\"{x:.1}\" y=\"{y:.1}\" text-anchor=\"{anchor}\" font-size=\"{size}\"{weight} fill=\"{fill}\">{}</text>",
            escape(s)
        );
    }

    /// Text turned a quarter anticlockwise about its anchor (a y-axis label).
    fn vertical_text(&mut self, x: f64, y: f64, s: &str) {
        let _ = writeln!(
            self.out,
            "<text x=\"{x:.1}\" y=\"{y:.1}\" text-anchor=\"middle\" font-size=\"14\" fill=\"{INK}\" transform=\"rotate(-90 {x:.1} {y:.1})\">{}</text>",
            escape(s)
        );
    }

    /// A line from (x1, y1) to (x2, y2).
    fn line(&mut self, (x1, y1): (f64, f64), (x2, y2): (f64, f64), pen: Pen<'_>) {
        let Pen(stroke, width, dash) = pen;
        let dash = if dash.is_empty() {
            String::new()
        } else {
            format!(" stroke-dasharray=\"{dash}\"")
        };
        let _ = writeln!(
            self.out,
            "<line x1=\"{x1:.1}\" y1=\"{y1:.1}\" x2=\"{x2:.1}\" y2=\"{y2:.1}\" stroke=\"{stroke}\" stroke-width=\"{width}\"{dash}/>"
        );
    }

    fn rect(&mut self, x: f64, y: f64, w: f64, h: f64, fill: &str, label: &str) {
        let _ = writeln!(
            self.out,
            "<rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{fill}\"><title>{}</title></rect>",
            w.max(0.0),
            h.max(0.0),
            escape(label)
        );
    }

    fn raw(&mut self, s: &str) {
        self.out.push_str(s);
    }

    fn finish(mut self) -> String {
        self.out.push_str("</svg>\n");
        self.out
    }
}

/// A linear scale from data to px.
#[derive(Debug, Clone, Copy)]
struct Scale {
    d0: f64,
    d1: f64,
    p0: f64,
    p1: f64,
}

impl Scale {
    fn at(&self, v: f64) -> f64 {
        self.p0 + (v - self.d0) / (self.d1 - self.d0) * (self.p1 - self.p0)
    }
}

/// Draws a y axis with grid lines and its label, for a plot area `x0..x1`.
fn y_axis(svg: &mut Svg, y: Scale, ticks: &[f64], x0: f64, x1: f64, label: &str) {
    let step = if ticks.len() > 1 {
        ticks[1] - ticks[0]
    } else {
        1.0
    };
    for &t in ticks {
        let py = y.at(t);
        svg.line((x0, py), (x1, py), Pen(GRID, 1.0, ""));
        svg.text(
            x0 - 8.0,
            py + 4.5,
            Font("end", 13.0, false, INK),
            &tick_label(t, step),
        );
    }
    svg.line((x0, y.p0), (x0, y.p1), Pen(INK, 1.5, ""));
    svg.vertical_text(x0 - 56.0, (y.p0 + y.p1) / 2.0, label);
}

/// A message in the middle of an empty plot.
fn empty(svg: &mut Svg, message: &str) {
    svg.text(
        WIDTH / 2.0,
        HEIGHT / 2.0,
        Font("middle", 16.0, false, MUTED),
        message,
    );
}

/// A legend row at the top: (colour, dash, label); `bar` draws swatches, otherwise line samples.
fn legend(svg: &mut Svg, items: &[(&str, &str, String)], bar: bool) {
    let mut x = LEFT;
    let y = 48.0;
    for (colour, dash, label) in items {
        if bar {
            svg.rect(x, y - 10.0, 14.0, 14.0, colour, label);
        } else {
            svg.line((x, y - 3.0), (x + 28.0, y - 3.0), Pen(colour, 3.0, dash));
        }
        let w = if bar { 20.0 } else { 34.0 };
        svg.text(x + w, y + 2.0, Font("start", 13.0, false, INK), label);
        // About 7 px per character at 13 px.
        x += w + 7.2 * label.chars().count() as f64 + 22.0;
    }
}

// --- Figure 12: rod forces over time ------------------------------------------------------------

/// One stored telemetry sample's rod forces. A missing reading is NaN.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForceSample {
    /// Robot time, s.
    pub t_s: f64,
    /// Rods 1–4, N.
    pub forces_n: [f64; 4],
}

/// Where a transfer stage began.
#[derive(Debug, Clone, PartialEq)]
pub struct StageMark {
    /// approach, lift, steady_transport or lower.
    pub name: String,
    /// Robot time, s.
    pub start_s: f64,
}

/// The points of one curve, at most [`MAX_POINTS_PER_CURVE`]: each bucket's minimum and maximum in
/// time order; `None` breaks the curve (a missing reading).
fn reduce(samples: &[ForceSample], rod: usize) -> Vec<Option<(f64, f64)>> {
    let point = |s: &ForceSample| {
        let f = s.forces_n[rod];
        (f.is_finite() && s.t_s.is_finite()).then_some((s.t_s, f))
    };
    if samples.len() <= MAX_POINTS_PER_CURVE {
        return samples.iter().map(point).collect();
    }
    let buckets = MAX_POINTS_PER_CURVE / 2;
    let mut out = Vec::with_capacity(MAX_POINTS_PER_CURVE);
    for b in 0..buckets {
        let from = b * samples.len() / buckets;
        let to = ((b + 1) * samples.len() / buckets).max(from + 1);
        let chunk = &samples[from..to.min(samples.len())];
        let mut lo: Option<(usize, (f64, f64))> = None;
        let mut hi: Option<(usize, (f64, f64))> = None;
        for (i, p) in chunk
            .iter()
            .enumerate()
            .filter_map(|(i, s)| point(s).map(|p| (i, p)))
        {
            if lo.is_none_or(|(_, q)| p.1 < q.1) {
                lo = Some((i, p));
            }
            if hi.is_none_or(|(_, q)| p.1 > q.1) {
                hi = Some((i, p));
            }
        }
        match (lo, hi) {
            (Some(a), Some(b)) if a.0 == b.0 => out.push(Some(a.1)),
            (Some(a), Some(b)) if a.0 < b.0 => out.extend([Some(a.1), Some(b.1)]),
            (Some(a), Some(b)) => out.extend([Some(b.1), Some(a.1)]),
            _ => out.push(None),
        }
    }
    out
}

/// The four rod-force curves of a transfer over time, with the rod rating as a limit line and the
/// stages marked (the paper's Figure 12). Time runs from the first sample.
pub fn rod_forces_svg(
    title: &str,
    samples: &[ForceSample],
    stages: &[StageMark],
    rod_force_max_n: f64,
) -> String {
    let desc = format!(
        "Measured force of rods 1 to 4 in newtons against time in seconds, {} samples, with the rod rating of {} N as a dashed line.",
        samples.len(),
        value_label(rod_force_max_n)
    );
    let mut svg = Svg::new("forces", title, &desc);
    let finite: Vec<&ForceSample> = samples.iter().filter(|s| s.t_s.is_finite()).collect();
    let (Some(first), Some(last)) = (finite.first(), finite.last()) else {
        empty(&mut svg, "No telemetry was stored for this transfer.");
        return svg.finish();
    };
    let t0 = first.t_s;
    let t1 = last.t_s.max(t0 + 1e-3);
    let (fmin, fmax) = samples
        .iter()
        .flat_map(|s| s.forces_n)
        .filter(|f| f.is_finite())
        .fold((0.0f64, rod_force_max_n.max(0.0)), |(a, b), f| {
            (a.min(f), b.max(f))
        });
    let (ylo, yhi, yticks) = nice_axis(fmin, fmax * 1.02, 6);
    let (_, xhi, xticks) = nice_axis(0.0, t1 - t0, 10);
    let x = Scale {
        d0: 0.0,
        d1: xhi,
        p0: LEFT,
        p1: WIDTH - RIGHT,
    };
    let y = Scale {
        d0: ylo,
        d1: yhi,
        p0: HEIGHT - BOTTOM,
        p1: TOP,
    };
    y_axis(&mut svg, y, &yticks, x.p0, x.p1, "Rod force (N)");
    let xstep = xticks.get(1).map_or(1.0, |t| t - xticks[0]);
    for &t in &xticks {
        let px = x.at(t);
        svg.line((px, y.p0), (px, y.p0 + 5.0), Pen(INK, 1.0, ""));
        svg.text(px, y.p0 + 20.0, LABEL, &tick_label(t, xstep));
    }
    svg.line((x.p0, y.p0), (x.p1, y.p0), Pen(INK, 1.5, ""));
    svg.text(
        (x.p0 + x.p1) / 2.0,
        HEIGHT - 14.0,
        AXIS_TITLE,
        "Time since the transfer started (s)",
    );
    // Stage names alternate between two rows, so short stages do not print over each other.
    let marks = stages
        .iter()
        .map(|st| st.start_s - t0)
        .zip(stages)
        .filter(|(rel, _)| (0.0..=xhi).contains(rel));
    for (i, (rel, st)) in marks.enumerate() {
        let px = x.at(rel);
        svg.line((px, y.p0), (px, y.p1), Pen(MUTED, 1.0, "4 4"));
        let row = (i % 2) as f64 * 15.0;
        svg.text(
            px + 4.0,
            y.p1 + 14.0 + row,
            Font("start", 12.0, false, MUTED),
            &st.name.replace('_', " "),
        );
    }
    if rod_force_max_n.is_finite() && rod_force_max_n > 0.0 {
        let py = y.at(rod_force_max_n);
        svg.line((x.p0, py), (x.p1, py), Pen(LIMIT, 2.0, "8 5"));
        // Under the line, clear of the stage names above it.
        svg.text(
            x.p1 - 4.0,
            py + 16.0,
            Font("end", 13.0, true, LIMIT),
            &format!(
                "Rod rating {} N",
                value_label(rod_force_max_n).trim_end_matches(".0")
            ),
        );
    }
    for rod in 0..4 {
        let mut d = String::new();
        let mut pen_down = false;
        for p in reduce(samples, rod) {
            match p {
                Some((t, f)) => {
                    let _ = write!(
                        d,
                        "{}{:.1},{:.1}",
                        if pen_down { " L" } else { " M" },
                        x.at(t - t0),
                        y.at(f)
                    );
                    pen_down = true;
                }
                None => pen_down = false,
            }
        }
        if d.is_empty() {
            continue;
        }
        let dash = if ROD_DASHES[rod].is_empty() {
            String::new()
        } else {
            format!(" stroke-dasharray=\"{}\"", ROD_DASHES[rod])
        };
        svg.raw(&format!(
            "<path data-rod=\"{}\" d=\"{}\" fill=\"none\" stroke=\"{}\" stroke-width=\"2\" stroke-linejoin=\"round\"{dash}><title>Rod {}</title></path>\n",
            rod + 1,
            d.trim_start(),
            ROD_COLOURS[rod],
            rod + 1
        ));
    }
    let items: Vec<(&str, &str, String)> = (0..4)
        .map(|i| (ROD_COLOURS[i], ROD_DASHES[i], format!("Rod {}", i + 1)))
        .chain([(LIMIT, "8 5", "Rod rating".to_string())])
        .collect();
    legend(&mut svg, &items, false);
    svg.finish()
}

// --- Figure 15: pressure statistics per stage ---------------------------------------------------

/// One survey stage's back-pressure statistics.
#[derive(Debug, Clone, PartialEq)]
pub struct StagePressure {
    /// starting, lifting, steady or lowering.
    pub stage: String,
    /// Highest taxel, kPa.
    pub peak_kpa: f64,
    /// Lowest loaded taxel, kPa.
    pub min_kpa: f64,
    /// Largest variation, kPa.
    pub max_variation_kpa: f64,
    /// Mean rate of change, kPa/s.
    pub mean_rate_kpa_s: f64,
}

/// A transfer's back-pressure statistics per survey stage (the paper's Figure 15): peak, minimum
/// and largest variation in kPa, and the mean rate of change in kPa/s on its own axis, with the
/// paper's measured peak and mean rate as reference lines.
pub fn pressure_svg(title: &str, stats: &[StagePressure]) -> String {
    let desc = format!(
        "Back pressure per survey stage: peak, minimum and largest variation in kilopascals, and the mean rate of change in kilopascals per second. The paper measured a peak of {PAPER_PEAK_KPA} kPa, a minimum of {PAPER_MIN_KPA} kPa, a largest variation of {PAPER_MAX_VARIATION_KPA} kPa and a mean rate of {PAPER_MEAN_RATE_KPA_S} kPa/s."
    );
    let mut svg = Svg::new("pressure", title, &desc);
    let by_stage: Vec<Option<&StagePressure>> = SURVEY_STAGES
        .iter()
        .map(|st| stats.iter().find(|s| s.stage == *st))
        .collect();
    if by_stage.iter().all(Option::is_none) {
        empty(
            &mut svg,
            "No pressure statistics were stored for this transfer.",
        );
        return svg.finish();
    }
    let clean = |v: f64| if v.is_finite() { v.max(0.0) } else { 0.0 };
    // Left panel: kPa.
    let kpa_max = by_stage
        .iter()
        .flatten()
        .flat_map(|s| [s.peak_kpa, s.min_kpa, s.max_variation_kpa])
        .map(clean)
        .fold(PAPER_PEAK_KPA, f64::max);
    let (_, khi, kticks) = nice_axis(0.0, kpa_max * 1.05, 6);
    let split = 510.0;
    let left = Scale {
        d0: 0.0,
        d1: khi,
        p0: HEIGHT - BOTTOM,
        p1: TOP,
    };
    y_axis(
        &mut svg,
        left,
        &kticks,
        LEFT,
        split - 40.0,
        "Back pressure (kPa)",
    );
    let group_w = (split - 40.0 - LEFT) / SURVEY_STAGES.len() as f64;
    let bar_w = group_w / 4.5;
    let stat_names = ["Peak", "Minimum", "Largest variation"];
    for (g, (stage, s)) in SURVEY_STAGES.iter().zip(&by_stage).enumerate() {
        let gx = LEFT + g as f64 * group_w;
        svg.text(gx + group_w / 2.0, left.p0 + 20.0, LABEL, stage);
        let Some(s) = s else {
            svg.text(
                gx + group_w / 2.0,
                left.p0 - 12.0,
                Font("middle", 12.0, false, MUTED),
                "no data",
            );
            continue;
        };
        for (i, v) in [s.peak_kpa, s.min_kpa, s.max_variation_kpa]
            .into_iter()
            .enumerate()
        {
            let v = clean(v);
            let bx = gx + bar_w * (0.75 + i as f64);
            let top = left.at(v);
            svg.rect(
                bx,
                top,
                bar_w * 0.9,
                left.p0 - top,
                STAT_COLOURS[i],
                &format!(
                    "{stage}: {} {} kPa",
                    stat_names[i].to_lowercase(),
                    value_label(v)
                ),
            );
            svg.text(bx + bar_w * 0.45, top - 4.0, BAR_VALUE, &value_label(v));
        }
    }
    svg.line((LEFT, left.p0), (split - 40.0, left.p0), Pen(INK, 1.5, ""));
    let py = left.at(PAPER_PEAK_KPA);
    svg.line((LEFT, py), (split - 40.0, py), Pen(LIMIT, 1.5, "8 5"));
    svg.text(
        split - 44.0,
        py - 5.0,
        REFERENCE,
        &format!("Paper peak {PAPER_PEAK_KPA} kPa"),
    );
    // Right panel: kPa/s.
    let rate_max = by_stage
        .iter()
        .flatten()
        .map(|s| clean(s.mean_rate_kpa_s))
        .fold(PAPER_MEAN_RATE_KPA_S, f64::max);
    let (_, rhi, rticks) = nice_axis(0.0, rate_max * 1.05, 6);
    let r0 = split + 52.0;
    let right = Scale {
        d0: 0.0,
        d1: rhi,
        p0: HEIGHT - BOTTOM,
        p1: TOP,
    };
    y_axis(
        &mut svg,
        right,
        &rticks,
        r0,
        WIDTH - RIGHT,
        "Mean rate (kPa/s)",
    );
    let rgroup = (WIDTH - RIGHT - r0) / SURVEY_STAGES.len() as f64;
    for (g, (stage, s)) in SURVEY_STAGES.iter().zip(&by_stage).enumerate() {
        let gx = r0 + g as f64 * rgroup;
        svg.text(
            gx + rgroup / 2.0,
            right.p0 + 20.0,
            Font("middle", 11.0, false, INK),
            stage,
        );
        let Some(s) = s else { continue };
        let v = clean(s.mean_rate_kpa_s);
        let top = right.at(v);
        svg.rect(
            gx + rgroup * 0.2,
            top,
            rgroup * 0.6,
            right.p0 - top,
            STAT_COLOURS[3],
            &format!("{stage}: mean rate {} kPa/s", value_label(v)),
        );
        svg.text(gx + rgroup / 2.0, top - 4.0, BAR_VALUE, &value_label(v));
    }
    svg.line((r0, right.p0), (WIDTH - RIGHT, right.p0), Pen(INK, 1.5, ""));
    let py = right.at(PAPER_MEAN_RATE_KPA_S);
    svg.line((r0, py), (WIDTH - RIGHT, py), Pen(LIMIT, 1.5, "8 5"));
    svg.text(
        WIDTH - RIGHT - 2.0,
        py - 5.0,
        REFERENCE,
        &format!("Paper {PAPER_MEAN_RATE_KPA_S}"),
    );
    svg.text(WIDTH / 2.0, HEIGHT - 14.0, Font("middle", 12.5, false, MUTED), &format!("Paper (section 6.2): peak {PAPER_PEAK_KPA} kPa, minimum {PAPER_MIN_KPA} kPa, largest variation {PAPER_MAX_VARIATION_KPA} kPa, mean rate {PAPER_MEAN_RATE_KPA_S} kPa/s"));
    let items: Vec<(&str, &str, String)> = stat_names
        .iter()
        .enumerate()
        .map(|(i, n)| (STAT_COLOURS[i], "", format!("{n} (kPa)")))
        .chain([(STAT_COLOURS[3], "", "Mean rate (kPa/s)".to_string())])
        .collect();
    legend(&mut svg, &items, true);
    svg.finish()
}

// --- Figure 16: comfort answers per stage and level ---------------------------------------------

/// One survey stage's (or the overall answer's) counts per level, worst first.
#[derive(Debug, Clone, PartialEq)]
pub struct StageComfort {
    /// starting, lifting, steady, lowering or overall.
    pub stage: String,
    /// Answers per level, in [`LEVELS`] order.
    pub counts: [u64; 4],
}

/// The comfort answers over many transfers: per stage (and overall) the number of answers at
/// each level (the paper's Figure 16).
pub fn comfort_svg(title: &str, surveys: u64, stages: &[StageComfort]) -> String {
    let desc = format!(
        "Number of comfort answers per survey stage and level (uncomfortable, acceptable, good, comfortable) over {surveys} surveys."
    );
    let mut svg = Svg::new("comfort", title, &desc);
    if surveys == 0 || stages.is_empty() {
        empty(&mut svg, "No surveys match this filter.");
        return svg.finish();
    }
    let most = stages
        .iter()
        .flat_map(|s| s.counts)
        .max()
        .unwrap_or(0)
        .max(1) as f64;
    let (_, hi, mut ticks) = nice_axis(0.0, most, 5.min(most as usize).max(1));
    ticks.retain(|t| t.fract() == 0.0);
    let y = Scale {
        d0: 0.0,
        d1: hi,
        p0: HEIGHT - BOTTOM,
        p1: TOP,
    };
    y_axis(&mut svg, y, &ticks, LEFT, WIDTH - RIGHT, "Answers (count)");
    let group_w = (WIDTH - RIGHT - LEFT) / stages.len() as f64;
    let bar_w = group_w / 5.0;
    for (g, s) in stages.iter().enumerate() {
        let gx = LEFT + g as f64 * group_w;
        svg.text(gx + group_w / 2.0, y.p0 + 20.0, LABEL, &s.stage);
        for (i, &n) in s.counts.iter().enumerate() {
            let bx = gx + bar_w * (0.5 + i as f64);
            let top = y.at(n as f64);
            svg.rect(
                bx,
                top,
                bar_w * 0.9,
                y.p0 - top,
                LEVEL_COLOURS[i],
                &format!("{}: {n} {}", s.stage, LEVELS[i]),
            );
            svg.text(
                bx + bar_w * 0.45,
                top - 4.0,
                Font("middle", 11.0, false, INK),
                &n.to_string(),
            );
        }
    }
    svg.line((LEFT, y.p0), (WIDTH - RIGHT, y.p0), Pen(INK, 1.5, ""));
    svg.text(
        (LEFT + WIDTH - RIGHT) / 2.0,
        HEIGHT - 14.0,
        AXIS_TITLE,
        "Survey stage",
    );
    let items: Vec<(&str, &str, String)> = LEVELS
        .iter()
        .enumerate()
        .map(|(i, l)| (LEVEL_COLOURS[i], "", (*l).to_string()))
        .collect();
    legend(&mut svg, &items, true);
    svg.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Checks that every element opened is closed in order, and that no raw `<` or `&` sits in
    /// text: enough to catch broken escaping or nesting.
    fn well_formed(svg: &str) {
        let mut stack: Vec<String> = Vec::new();
        let mut rest = svg;
        while let Some(i) = rest.find('<') {
            let text = &rest[..i];
            assert!(
                !text.contains('>')
                    && text.split('&').skip(1).all(|t| t.starts_with("amp;")
                        || t.starts_with("lt;")
                        || t.starts_with("gt;")
                        || t.starts_with("quot;")
                        || t.starts_with("#39;")),
                "bad text {text:?}"
            );
            let end = rest[i..].find('>').expect("a closed tag") + i;
            let tag = &rest[i + 1..end];
            if let Some(name) = tag.strip_prefix('/') {
                assert_eq!(stack.pop().as_deref(), Some(name), "closing {name}");
            } else if !tag.ends_with('/') {
                stack.push(tag.split_whitespace().next().unwrap().to_string());
            }
            rest = &rest[end + 1..];
        }
        assert!(stack.is_empty(), "unclosed {stack:?}");
    }

    fn samples(n: usize, f: impl Fn(usize) -> [f64; 4]) -> Vec<ForceSample> {
        (0..n)
            .map(|i| ForceSample {
                t_s: 100.0 + i as f64 * 0.02,
                forces_n: f(i),
            })
            .collect()
    }

    #[test]
    fn text_is_escaped() {
        assert_eq!(
            escape("a<b & \"c\" 'd'>"),
            "a&lt;b &amp; &quot;c&quot; &#39;d&#39;&gt;"
        );
        let svg = rod_forces_svg("<script>&", &samples(10, |_| [1.0; 4]), &[], 2500.0);
        assert!(svg.contains("&lt;script&gt;&amp;"));
        assert!(!svg.contains("<script"));
        well_formed(&svg);
    }

    #[test]
    fn ticks_are_round_numbers_covering_the_range() {
        assert_eq!(nice_step(2500.0, 5), 500.0);
        assert_eq!(nice_step(9.0, 10), 1.0);
        assert_eq!(nice_step(0.9, 4), 0.25);
        let (lo, hi, ticks) = nice_axis(-3.0, 2550.0, 6);
        assert!(lo <= -3.0 && hi >= 2550.0, "{lo}..{hi}");
        assert_eq!(ticks.first(), Some(&lo));
        assert_eq!(ticks.last(), Some(&hi));
        assert_eq!(tick_label(0.25, 0.25), "0.25");
        assert_eq!(tick_label(1000.0, 500.0), "1000");
        assert_eq!(tick_label(-0.0, 1.0), "0");
    }

    #[test]
    fn the_force_plot_has_four_curves_the_rating_line_and_units() {
        let s = samples(200, |i| {
            let x = i as f64;
            [600.0 + x, 300.0, -2.0, 450.0 - x]
        });
        let stages = vec![
            StageMark {
                name: "approach".into(),
                start_s: 100.0,
            },
            StageMark {
                name: "steady_transport".into(),
                start_s: 102.0,
            },
        ];
        let svg = rod_forces_svg("Rod forces", &s, &stages, 2500.0);
        well_formed(&svg);
        for rod in 1..=4 {
            assert!(svg.contains(&format!("data-rod=\"{rod}\"")), "rod {rod}");
        }
        assert!(svg.contains("Rod force (N)"));
        assert!(svg.contains("Time since the transfer started (s)"));
        assert!(svg.contains("Rod rating 2500 N"));
        assert!(svg.contains("steady transport"));
        // The rating line sits where the axis puts 2500 N: the axis runs to 3000 N here.
        let (lo, hi, _) = nice_axis(-2.0, 2500.0 * 1.02, 6);
        let y = (HEIGHT - BOTTOM) + (2500.0 - lo) / (hi - lo) * (TOP - (HEIGHT - BOTTOM));
        assert!(
            svg.contains(&format!(
                "y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\" stroke=\"{LIMIT}\"",
                WIDTH - RIGHT
            )),
            "{svg}"
        );
    }

    #[test]
    fn long_series_are_reduced_without_losing_a_peak() {
        let s = samples(10_000, |i| {
            if i == 5_123 {
                [2000.0, 1.0, 1.0, 1.0]
            } else {
                [500.0, 1.0, 1.0, 1.0]
            }
        });
        let points = reduce(&s, 0);
        assert!(points.len() <= MAX_POINTS_PER_CURVE, "{}", points.len());
        assert!(points.iter().flatten().any(|p| p.1 == 2000.0));
        let times: Vec<f64> = points.iter().flatten().map(|p| p.0).collect();
        assert!(times.windows(2).all(|w| w[0] < w[1]), "in time order");
    }

    #[test]
    fn a_missing_reading_breaks_the_curve() {
        let s = samples(20, |i| if i == 10 { [f64::NAN; 4] } else { [100.0; 4] });
        let svg = rod_forces_svg("t", &s, &[], 2500.0);
        let path = svg.split("data-rod=\"1\" d=\"").nth(1).unwrap();
        let d = path.split('"').next().unwrap();
        assert_eq!(d.matches('M').count(), 2, "{d}");
        assert!(!svg.contains("NaN"));
    }

    #[test]
    fn empty_records_say_so() {
        let svg = rod_forces_svg("t", &[], &[], 2500.0);
        assert!(svg.contains("No telemetry"));
        well_formed(&svg);
        let svg = pressure_svg("t", &[]);
        assert!(svg.contains("No pressure statistics"));
        well_formed(&svg);
        let svg = comfort_svg("t", 0, &[]);
        assert!(svg.contains("No surveys"));
        well_formed(&svg);
    }

    #[test]
    fn the_pressure_plot_shows_each_stage_and_the_papers_figures() {
        let stats: Vec<StagePressure> = SURVEY_STAGES
            .iter()
            .take(3)
            .enumerate()
            .map(|(i, st)| StagePressure {
                stage: st.to_string(),
                peak_kpa: 19.7 + i as f64,
                min_kpa: 4.3,
                max_variation_kpa: 17.8,
                mean_rate_kpa_s: 1.6,
            })
            .collect();
        let svg = pressure_svg("Pressure", &stats);
        well_formed(&svg);
        assert!(svg.contains("starting: peak 19.7 kPa"));
        assert!(svg.contains("steady: peak 21.7 kPa"));
        assert!(svg.contains("lifting: mean rate 1.6 kPa/s"));
        assert!(svg.contains("no data"), "lowering has none");
        assert!(svg.contains("Back pressure (kPa)") && svg.contains("Mean rate (kPa/s)"));
        assert!(svg.contains("Paper peak 26.6 kPa"));
        assert!(svg.contains("largest variation 24.1 kPa"));
    }

    #[test]
    fn the_comfort_plot_has_a_bar_per_stage_and_level() {
        let stages: Vec<StageComfort> = SURVEY_STAGES
            .iter()
            .chain(&["overall"])
            .map(|st| StageComfort {
                stage: st.to_string(),
                counts: [1, 2, 3, 4],
            })
            .collect();
        let svg = comfort_svg("Comfort", 10, &stages);
        well_formed(&svg);
        assert_eq!(
            svg.matches("<rect").count(),
            1 + 20 + 4,
            "background, bars, legend"
        );
        assert!(svg.contains("lowering: 4 comfortable"));
        assert!(svg.contains("overall: 1 uncomfortable"));
        assert!(svg.contains("Answers (count)"));
        // Counts are whole numbers: no fractional ticks.
        assert!(!svg.contains(">0.5<") && !svg.contains(">1.5<"));
    }
}
