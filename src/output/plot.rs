//! Figures: one flight's trajectory (like the paper's Figs. 17-18), many Monte Carlo
//! trajectories on one map, and training curves from a run's `metrics.csv`.
//!
//! Maps are in local NED metres with east on x and north on y at equal scale, so circles
//! look round and distances can be read off either axis. Plotters clamps out-of-range points
//! onto the frame instead of clipping, so every line and polygon is clipped here first
//! (Liang-Barsky for segments, Sutherland-Hodgman for filled circles). Text is rendered by
//! plotters' pure-Rust `ab_glyph` backend with DejaVu Sans compiled into the binary
//! (`assets/DejaVuSans.ttf`, licence beside it): no fontconfig or system fonts needed.
//! The drawing functions are generic over the plotters backend; the public entry points
//! render PNGs through the bitmap backend.

use std::fs;
use std::io;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use skydrop_sitl::sensor::Threat;

/// DejaVu Sans, embedded so that rendering text needs nothing from the system.
static FONT_TTF: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
/// The family name every text style here (and plotters' defaults) asks for.
const FAMILY: &str = "sans-serif";

const THREAT: RGBColor = RGBColor(200, 30, 30);
const INFLUENCE: RGBColor = RGBColor(235, 120, 120);
const SENSOR: RGBColor = RGBColor(150, 150, 150);
const GUIDANCE: RGBColor = RGBColor(31, 119, 180);
const AIMING: RGBColor = RGBColor(44, 160, 44);
const PAYLOAD: RGBColor = RGBColor(255, 127, 14);
const TARGET: RGBColor = RGBColor(20, 20, 20);
const SUCCESS: RGBColor = RGBColor(44, 160, 44);
const FAILURE: RGBColor = RGBColor(214, 39, 40);
const QF2: RGBColor = RGBColor(148, 103, 189);

/// Vertices used to draw a circle.
const CIRCLE_SEGMENTS: usize = 180;

/// Why a figure could not be produced.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The bundled font was rejected by the text renderer (a corrupt build, not user input).
    #[error("the bundled font could not be registered with plotters")]
    Font,
    /// Plotters failed to draw or to encode/write the PNG.
    #[error("drawing {path}: {message}")]
    Draw {
        /// The figure being drawn.
        path: PathBuf,
        /// Plotters' error, as text (its error type is generic over the backend).
        message: String,
    },
    /// Reading an input file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: io::Error,
    },
    /// `metrics.csv` is malformed.
    #[error("{path}:{line}: {reason}")]
    Metrics {
        /// The file concerned.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong with it.
        reason: String,
    },
}

/// Registers the bundled font with plotters once per process.
fn ensure_font() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT_TTF).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(PlotError::Font)
    }
}

/// One sample of the UAV's track.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackPoint {
    /// Metres north of the origin.
    pub n: f64,
    /// Metres east of the origin.
    pub e: f64,
    /// Flown by the aiming policy (drawn green) rather than guidance (blue).
    pub aiming: bool,
}

/// Everything drawn in a single-flight trajectory figure. Points are `[north, east]` metres,
/// as in `Scenario`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TrajectoryPlot {
    /// Figure title (e.g. preset, seed and outcome).
    pub title: String,
    /// Extra lines shown beside the map (outcome, impact error, ...), so the PNG stands alone.
    pub info: Vec<String>,
    /// No-fly zones, drawn as filled red circles.
    pub threats: Vec<Threat>,
    /// Margin around each threat drawn dashed (radius + influence_m): where the threat starts
    /// to weigh on the policy. 0 hides it.
    pub influence_m: f64,
    /// Sensor range d_sensor, drawn around the start: what the UAV could see when it began.
    pub d_sensor_m: f64,
    /// Where the policy took control.
    pub start: [f64; 2],
    /// Drop target.
    pub target: [f64; 2],
    /// Adjustment-area radius R_tgt (guidance hands over to aiming inside it).
    pub r_tgt_m: f64,
    /// Release tolerance R_fine around the target.
    pub r_fine_m: f64,
    /// The UAV's track, in time order.
    pub track: Vec<TrackPoint>,
    /// Where the payload was released (None if it was not).
    pub release: Option<[f64; 2]>,
    /// Ground projection of the payload's fall, release to impact.
    pub payload_path: Vec<[f64; 2]>,
    /// Where the payload hit the ground (reported or predicted).
    pub impact: Option<[f64; 2]>,
}

/// One episode of a Monte Carlo figure. Points are `[north, east]` metres.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MonteCarloEpisode {
    /// The episode's no-fly zones (drawn faintly: many episodes overlap).
    pub threats: Vec<Threat>,
    /// The episode's target.
    pub target: [f64; 2],
    /// The episode's R_tgt, drawn dashed around the target.
    pub r_tgt_m: f64,
    /// The UAV's track.
    pub track: Vec<[f64; 2]>,
    /// Whether the episode succeeded: picks the track colour.
    pub success: bool,
    /// Payload impact point, if any.
    pub impact: Option<[f64; 2]>,
}

/// A Monte Carlo figure: many episodes on one map.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MonteCarloPlot {
    /// Figure title.
    pub title: String,
    /// The episodes, drawn in order (later on top).
    pub episodes: Vec<MonteCarloEpisode>,
}

// ---------------------------------------------------------------------------------------------
// Geometry: bounds, equal aspect, clipping. Plot coordinates are (x, y) = (east, north).

/// Axis-aligned box in plot coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Bounds {
    /// West edge (min east), m.
    x0: f64,
    /// East edge (max east), m.
    x1: f64,
    /// South edge (min north), m.
    y0: f64,
    /// North edge (max north), m.
    y1: f64,
}

impl Bounds {
    fn empty() -> Self {
        Self {
            x0: f64::INFINITY,
            x1: f64::NEG_INFINITY,
            y0: f64::INFINITY,
            y1: f64::NEG_INFINITY,
        }
    }

    fn add(&mut self, (x, y): (f64, f64)) {
        if x.is_finite() && y.is_finite() {
            self.x0 = self.x0.min(x);
            self.x1 = self.x1.max(x);
            self.y0 = self.y0.min(y);
            self.y1 = self.y1.max(y);
        }
    }

    fn add_circle(&mut self, c: (f64, f64), r: f64) {
        let r = if r.is_finite() { r.max(0.0) } else { 0.0 };
        self.add((c.0 - r, c.1 - r));
        self.add((c.0 + r, c.1 + r));
    }

    fn contains(&self, (x, y): (f64, f64)) -> bool {
        x >= self.x0 && x <= self.x1 && y >= self.y0 && y <= self.y1
    }

    /// Ranges covering the box plus a 5 % margin with equal metres per pixel on both axes
    /// for a `w` x `h` pixel plotting area.
    fn equal_aspect(&self, w: u32, h: u32) -> (Range<f64>, Range<f64>) {
        let (mut b, w, h) = (*self, f64::from(w.max(1)), f64::from(h.max(1)));
        if !(b.x0 <= b.x1 && b.y0 <= b.y1) {
            b = Bounds {
                x0: -1.0,
                x1: 1.0,
                y0: -1.0,
                y1: 1.0,
            };
        }
        let span = ((b.x1 - b.x0) / w)
            .max((b.y1 - b.y0) / h)
            .max(10.0 / w.min(h));
        let m_per_px = span * 1.1;
        let (cx, cy) = ((b.x0 + b.x1) / 2.0, (b.y0 + b.y1) / 2.0);
        let (hx, hy) = (m_per_px * w / 2.0, m_per_px * h / 2.0);
        (cx - hx..cx + hx, cy - hy..cy + hy)
    }
}

fn ne(p: [f64; 2]) -> (f64, f64) {
    (p[1], p[0])
}

fn circle(c: (f64, f64), r: f64) -> Vec<(f64, f64)> {
    (0..=CIRCLE_SEGMENTS)
        .map(|i| {
            let a = std::f64::consts::TAU * i as f64 / CIRCLE_SEGMENTS as f64;
            (c.0 + r * a.cos(), c.1 + r * a.sin())
        })
        .collect()
}

/// Liang-Barsky: the part of segment a-b inside `r`, if any.
fn clip_segment(a: (f64, f64), b: (f64, f64), r: &Bounds) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0 - r.x0),
        (dx, r.x1 - a.0),
        (-dy, a.1 - r.y0),
        (dy, r.y1 - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
            if t0 > t1 {
                return None;
            }
        }
    }
    Some((
        (a.0 + t0 * dx, a.1 + t0 * dy),
        (a.0 + t1 * dx, a.1 + t1 * dy),
    ))
}

/// Splits a polyline into the runs that lie inside `r`.
fn clip_polyline(points: &[(f64, f64)], r: &Bounds) -> Vec<Vec<(f64, f64)>> {
    let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut cur: Vec<(f64, f64)> = Vec::new();
    if points.len() == 1 && r.contains(points[0]) {
        return vec![points.to_vec()];
    }
    for w in points.windows(2) {
        match clip_segment(w[0], w[1], r) {
            Some((p, q)) => {
                if cur.last() != Some(&p) {
                    if cur.len() > 1 {
                        runs.push(std::mem::take(&mut cur));
                    }
                    cur.clear();
                    cur.push(p);
                }
                cur.push(q);
            }
            None => {
                if cur.len() > 1 {
                    runs.push(std::mem::take(&mut cur));
                }
                cur.clear();
            }
        }
    }
    if cur.len() > 1 {
        runs.push(cur);
    }
    runs
}

/// Sutherland-Hodgman: a convex-or-not polygon clipped to `r` (empty when outside).
fn clip_polygon(points: &[(f64, f64)], r: &Bounds) -> Vec<(f64, f64)> {
    type Inside = fn(&Bounds, (f64, f64)) -> bool;
    type Cross = fn(&Bounds, (f64, f64), (f64, f64)) -> (f64, f64);
    fn at_x(a: (f64, f64), b: (f64, f64), x: f64) -> (f64, f64) {
        (x, a.1 + (b.1 - a.1) * (x - a.0) / (b.0 - a.0))
    }
    fn at_y(a: (f64, f64), b: (f64, f64), y: f64) -> (f64, f64) {
        (a.0 + (b.0 - a.0) * (y - a.1) / (b.1 - a.1), y)
    }
    let edges: [(Inside, Cross); 4] = [
        (|r, p| p.0 >= r.x0, |r, a, b| at_x(a, b, r.x0)),
        (|r, p| p.0 <= r.x1, |r, a, b| at_x(a, b, r.x1)),
        (|r, p| p.1 >= r.y0, |r, a, b| at_y(a, b, r.y0)),
        (|r, p| p.1 <= r.y1, |r, a, b| at_y(a, b, r.y1)),
    ];
    let mut out = points.to_vec();
    for (inside, cross) in edges {
        let input = std::mem::take(&mut out);
        let Some(&last) = input.last() else {
            return out;
        };
        let mut prev = last;
        for &p in &input {
            match (inside(r, p), inside(r, prev)) {
                (true, true) => out.push(p),
                (true, false) => {
                    out.push(cross(r, prev, p));
                    out.push(p);
                }
                (false, true) => out.push(cross(r, prev, p)),
                (false, false) => {}
            }
            prev = p;
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Drawing.

type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;
type DrawResult<T, DB> = Result<T, DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// The chart's visible box in plot coordinates.
fn view<DB: DrawingBackend>(chart: &Chart<'_, DB>) -> Bounds {
    let (x, y) = (chart.x_range(), chart.y_range());
    Bounds {
        x0: x.start,
        x1: x.end,
        y0: y.start,
        y1: y.end,
    }
}

fn legend_line(color: RGBColor, width: u32) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(width))
}

fn legend_box(color: RGBAColor) -> impl Fn((i32, i32)) -> Rectangle<(i32, i32)> {
    move |(x, y)| Rectangle::new([(x, y - 6), (x + 22, y + 6)], color.filled())
}

/// Draws `lines` (already in plot coordinates), clipped, solid or dashed, with an optional
/// legend entry (only when something was drawn).
fn draw_lines<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    lines: &[Vec<(f64, f64)>],
    style: ShapeStyle,
    dashed: bool,
    label: Option<&str>,
) -> DrawResult<(), DB> {
    let v = view(chart);
    let runs: Vec<Vec<(f64, f64)>> = lines.iter().flat_map(|l| clip_polyline(l, &v)).collect();
    if runs.is_empty() {
        return Ok(());
    }
    let anno = if dashed {
        chart.draw_series(
            runs.into_iter()
                .map(|r| DashedPathElement::new(r, 9, 6, style)),
        )?
    } else {
        chart.draw_series(runs.into_iter().map(|r| PathElement::new(r, style)))?
    };
    if let Some(label) = label {
        let color = style.color;
        let width = style.stroke_width;
        anno.label(label).legend(move |(x, y)| {
            PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(width))
        });
    }
    Ok(())
}

/// Filled circles, clipped to the view.
fn draw_discs<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    discs: &[((f64, f64), f64)],
    fill: RGBAColor,
    label: Option<&str>,
) -> DrawResult<(), DB> {
    let v = view(chart);
    let polys: Vec<Vec<(f64, f64)>> = discs
        .iter()
        .map(|&(c, r)| clip_polygon(&circle(c, r), &v))
        .filter(|p| p.len() >= 3)
        .collect();
    if polys.is_empty() {
        return Ok(());
    }
    let anno = chart.draw_series(polys.into_iter().map(|p| Polygon::new(p, fill.filled())))?;
    if let Some(label) = label {
        // Faint fills (Monte Carlo) still get a legend swatch one can see.
        let swatch = RGBAColor(fill.0, fill.1, fill.2, fill.3.max(0.4));
        anno.label(label).legend(legend_box(swatch));
    }
    Ok(())
}

/// The layers of a single-flight map; legend entries only when `legend` is set.
fn draw_flight_layers<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    p: &TrajectoryPlot,
    legend: bool,
) -> DrawResult<(), DB> {
    let l = |s: &'static str| legend.then_some(s);
    let start = ne(p.start);
    let target = ne(p.target);
    if p.d_sensor_m > 0.0 {
        draw_discs(chart, &[(start, p.d_sensor_m)], SENSOR.mix(0.08), None)?;
        draw_lines(
            chart,
            &[circle(start, p.d_sensor_m)],
            SENSOR.stroke_width(1),
            false,
            l("sensor range at start"),
        )?;
    }
    let centres: Vec<((f64, f64), f64)> =
        p.threats.iter().map(|t| ((t.e, t.n), t.radius_m)).collect();
    if p.influence_m > 0.0 {
        let rings: Vec<_> = centres
            .iter()
            .map(|&(c, r)| circle(c, r + p.influence_m))
            .collect();
        draw_lines(
            chart,
            &rings,
            INFLUENCE.stroke_width(1),
            true,
            l("threat influence"),
        )?;
    }
    draw_discs(chart, &centres, THREAT.mix(0.55), l("no-fly zone"))?;
    let outlines: Vec<_> = centres.iter().map(|&(c, r)| circle(c, r)).collect();
    draw_lines(chart, &outlines, THREAT.stroke_width(1), false, None)?;

    if p.r_tgt_m > 0.0 {
        draw_lines(
            chart,
            &[circle(target, p.r_tgt_m)],
            TARGET.mix(0.7).stroke_width(1),
            true,
            l("R_tgt (adjustment area)"),
        )?;
    }
    if p.r_fine_m > 0.0 {
        draw_lines(
            chart,
            &[circle(target, p.r_fine_m)],
            TARGET.stroke_width(2),
            false,
            l("R_fine"),
        )?;
    }

    // The track, split into guidance and aiming runs; each run starts at the previous run's
    // last point so the line is continuous.
    let mut guidance: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut aiming: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut prev: Option<(TrackPoint, bool)> = None;
    for tp in &p.track {
        let xy = (tp.e, tp.n);
        let runs = if tp.aiming {
            &mut aiming
        } else {
            &mut guidance
        };
        match prev {
            Some((_, was_aiming)) if was_aiming == tp.aiming => {
                if let Some(run) = runs.last_mut() {
                    run.push(xy);
                }
            }
            Some((last, _)) => runs.push(vec![(last.e, last.n), xy]),
            None => runs.push(vec![xy]),
        }
        prev = Some((*tp, tp.aiming));
    }
    draw_lines(
        chart,
        &guidance,
        GUIDANCE.stroke_width(2),
        false,
        l("track: guidance"),
    )?;
    draw_lines(
        chart,
        &aiming,
        AIMING.stroke_width(2),
        false,
        l("track: aiming"),
    )?;
    let payload: Vec<(f64, f64)> = p.payload_path.iter().map(|&q| ne(q)).collect();
    draw_lines(
        chart,
        &[payload],
        PAYLOAD.stroke_width(2),
        true,
        l("payload (ground track)"),
    )?;

    let v = view(chart);
    let anno = chart.draw_series(
        std::iter::once(start)
            .filter(|q| v.contains(*q))
            .map(|q| Circle::new(q, 6, GUIDANCE.filled())),
    )?;
    if legend {
        anno.label("start")
            .legend(|(x, y)| Circle::new((x + 11, y), 6, GUIDANCE.filled()));
    }
    let anno = chart.draw_series(
        std::iter::once(target)
            .filter(|q| v.contains(*q))
            .map(|q| Cross::new(q, 9, TARGET.stroke_width(3))),
    )?;
    if legend {
        anno.label("target")
            .legend(|(x, y)| Cross::new((x + 11, y), 6, TARGET.stroke_width(3)));
    }
    if let Some(r) = p.release.map(ne).filter(|q| v.contains(*q)) {
        let anno = chart.draw_series(std::iter::once(TriangleMarker::new(r, 9, BLACK.filled())))?;
        if legend {
            anno.label("release")
                .legend(|(x, y)| TriangleMarker::new((x + 11, y), 7, BLACK.filled()));
        }
    }
    if let Some(i) = p.impact.map(ne).filter(|q| v.contains(*q)) {
        chart.draw_series([
            Circle::new(i, 7, PAYLOAD.filled()),
            Circle::new(i, 7, BLACK.stroke_width(1)),
        ])?;
        if legend {
            // A separate empty series carries the legend entry for the two-part marker.
            chart
                .draw_series(std::iter::empty::<Circle<(f64, f64), i32>>())?
                .label("impact")
                .legend(|(x, y)| Circle::new((x + 11, y), 6, PAYLOAD.filled()));
        }
    }
    Ok(())
}

fn axis_fmt(v: &f64) -> String {
    format!("{v:.0}")
}

/// Builds a map chart with equal aspect over `bounds` on `area`.
fn map_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    bounds: &Bounds,
    label_px: (u32, u32),
    font_px: u32,
) -> DrawResult<Chart<'a, DB>, DB> {
    let builder = |ranges: (Range<f64>, Range<f64>)| {
        ChartBuilder::on(area)
            .margin(14)
            .x_label_area_size(label_px.0)
            .y_label_area_size(label_px.1)
            .build_cartesian_2d(ranges.0, ranges.1)
    };
    // A first build (which draws nothing) only to learn the plotting area's size in pixels.
    let (w, h) = builder((0.0..1.0, 0.0..1.0))?
        .plotting_area()
        .dim_in_pixel();
    let mut chart = builder(bounds.equal_aspect(w, h))?;
    chart
        .configure_mesh()
        .x_desc("east (m)")
        .y_desc("north (m)")
        .x_label_formatter(&axis_fmt)
        .y_label_formatter(&axis_fmt)
        .label_style((FAMILY, font_px))
        .axis_desc_style((FAMILY, font_px + 2))
        .light_line_style(RGBColor(245, 245, 245))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()?;
    Ok(chart)
}

fn draw_legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut Chart<'a, DB>,
    pos: SeriesLabelPosition,
) -> DrawResult<(), DB> {
    chart
        .configure_series_labels()
        .position(pos)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(120, 120, 120))
        .label_font((FAMILY, 15))
        .draw()
}

fn draw_trajectory<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    p: &TrajectoryPlot,
) -> DrawResult<(), DB> {
    root.fill(&WHITE)?;
    let body = root.margin(6, 0, 0, 0).titled(&p.title, (FAMILY, 26))?;
    let (map_area, side) = body.split_horizontally(1000);

    let mut all = Bounds::empty();
    all.add_circle(ne(p.start), p.d_sensor_m);
    all.add_circle(ne(p.target), p.r_tgt_m);
    for t in &p.threats {
        all.add_circle((t.e, t.n), t.radius_m + p.influence_m.max(0.0));
    }
    for tp in &p.track {
        all.add((tp.e, tp.n));
    }
    for q in p
        .payload_path
        .iter()
        .chain(p.release.iter())
        .chain(p.impact.iter())
    {
        all.add(ne(*q));
    }
    let mut chart = map_chart(&map_area, &all, (50, 80), 15)?;
    draw_flight_layers(&mut chart, p, true)?;
    draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)?;

    // Side panel: a zoom on the adjustment area (the aiming phase is invisible at map scale)
    // and the info lines.
    let (zoom_area, info_area) = side.split_vertically(440);
    let zoom_area = zoom_area.titled("around the target", (FAMILY, 17))?;
    let mut near = Bounds::empty();
    near.add_circle(ne(p.target), p.r_tgt_m.max(p.r_fine_m * 4.0).max(1.0));
    for tp in p.track.iter().filter(|tp| tp.aiming) {
        near.add((tp.e, tp.n));
    }
    for q in p
        .payload_path
        .iter()
        .chain(p.release.iter())
        .chain(p.impact.iter())
    {
        near.add(ne(*q));
    }
    let mut zoom = map_chart(&zoom_area, &near, (40, 62), 12)?;
    draw_flight_layers(&mut zoom, p, false)?;

    let info = info_area.margin(10, 10, 24, 10);
    for (i, line) in p.info.iter().enumerate() {
        let y = i32::try_from(i).unwrap_or(i32::MAX).saturating_mul(24);
        info.draw(&Text::new(line.as_str(), (0, y), (FAMILY, 17)))?;
    }
    Ok(())
}

fn draw_monte_carlo<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    p: &MonteCarloPlot,
) -> DrawResult<(), DB> {
    root.fill(&WHITE)?;
    let body = root.margin(6, 0, 0, 0).titled(&p.title, (FAMILY, 26))?;
    let mut all = Bounds::empty();
    for ep in &p.episodes {
        all.add_circle(ne(ep.target), ep.r_tgt_m);
        for t in &ep.threats {
            all.add_circle((t.e, t.n), t.radius_m);
        }
        for q in ep.track.iter().chain(ep.impact.iter()) {
            all.add(ne(*q));
        }
    }
    let mut chart = map_chart(&body, &all, (50, 80), 15)?;
    // Faint fills accumulate where many episodes put a threat.
    let alpha = (0.5 / (p.episodes.len().max(1) as f64).sqrt()).clamp(0.04, 0.5);
    let discs: Vec<((f64, f64), f64)> = p
        .episodes
        .iter()
        .flat_map(|ep| ep.threats.iter().map(|t| ((t.e, t.n), t.radius_m)))
        .collect();
    draw_discs(&mut chart, &discs, THREAT.mix(alpha), Some("no-fly zones"))?;
    let rings: Vec<_> = p
        .episodes
        .iter()
        .filter(|ep| ep.r_tgt_m > 0.0)
        .map(|ep| circle(ne(ep.target), ep.r_tgt_m))
        .collect();
    draw_lines(
        &mut chart,
        &rings,
        TARGET.mix(0.4).stroke_width(1),
        true,
        Some("R_tgt"),
    )?;
    let n_ok = p.episodes.iter().filter(|e| e.success).count();
    let n_fail = p.episodes.len() - n_ok;
    let track_alpha = (3.0 / (p.episodes.len().max(1) as f64).sqrt()).clamp(0.25, 0.9);
    // Failures last, on top: they are the ones to look at.
    for (success, color, label) in [
        (true, SUCCESS, format!("success ({n_ok})")),
        (false, FAILURE, format!("failure ({n_fail})")),
    ] {
        let tracks: Vec<Vec<(f64, f64)>> = p
            .episodes
            .iter()
            .filter(|ep| ep.success == success)
            .map(|ep| ep.track.iter().map(|&q| ne(q)).collect())
            .collect();
        let style = color.mix(track_alpha).stroke_width(1);
        let v = view(&chart);
        let runs: Vec<_> = tracks.iter().flat_map(|t| clip_polyline(t, &v)).collect();
        chart
            .draw_series(runs.into_iter().map(|r| PathElement::new(r, style)))?
            .label(label)
            .legend(legend_line(color, 2));
    }
    let v = view(&chart);
    let targets: Vec<(f64, f64)> = p
        .episodes
        .iter()
        .map(|ep| ne(ep.target))
        .filter(|q| v.contains(*q))
        .collect();
    chart
        .draw_series(
            targets
                .into_iter()
                .map(|q| Cross::new(q, 5, TARGET.stroke_width(2))),
        )?
        .label("targets")
        .legend(|(x, y)| Cross::new((x + 11, y), 5, TARGET.stroke_width(2)));
    let impacts: Vec<(f64, f64)> = p
        .episodes
        .iter()
        .filter_map(|ep| ep.impact.map(ne))
        .filter(|q| v.contains(*q))
        .collect();
    if !impacts.is_empty() {
        chart
            .draw_series(
                impacts
                    .into_iter()
                    .map(|q| Circle::new(q, 3, PAYLOAD.filled())),
            )?
            .label("impacts")
            .legend(|(x, y)| Circle::new((x + 11, y), 3, PAYLOAD.filled()));
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)
}

/// One row of `metrics.csv`, as far as the training-curve figure needs it (read by the `csv`
/// crate through serde by column name; other columns are ignored, a missing or empty
/// optional cell is None).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Deserialize)]
pub struct MetricsRow {
    /// Episodes finished so far (the x axis).
    pub episode: f64,
    /// Success rate over the last 100 episodes.
    #[serde(rename = "charts/success_rate_100", default)]
    pub success_rate_100: Option<f64>,
    /// Actor loss (empty before learning starts and between delayed actor updates).
    #[serde(rename = "losses/actor_loss", default)]
    pub actor_loss: Option<f64>,
    /// First critic's loss.
    #[serde(rename = "losses/qf1_loss", default)]
    pub qf1_loss: Option<f64>,
    /// Second critic's loss.
    #[serde(rename = "losses/qf2_loss", default)]
    pub qf2_loss: Option<f64>,
}

/// Reads the columns of `metrics.csv` the training curves use, by header name; empty cells
/// (and missing optional columns) are None. An unreadable row is an error naming its line.
pub fn read_metrics_csv(path: &Path) -> Result<Vec<MetricsRow>, PlotError> {
    let file = fs::File::open(path).map_err(|source| PlotError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let bad = |line: u64, reason: String| PlotError::Metrics {
        path: path.to_path_buf(),
        line: line as usize,
        reason,
    };
    let mut r = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(file);
    let headers = r.headers().map_err(|e| bad(1, e.to_string()))?.clone();
    if headers.is_empty() {
        return Err(bad(1, "empty file: no header".into()));
    }
    if !headers.iter().any(|h| h == "episode") {
        return Err(bad(1, "no `episode` column".into()));
    }
    let mut rows = Vec::new();
    for rec in r.deserialize::<MetricsRow>() {
        match rec {
            Ok(row) => rows.push(row),
            Err(e) => {
                let line = e.position().map_or(0, |p| p.line());
                return Err(bad(line, e.to_string()));
            }
        }
    }
    Ok(rows)
}

/// One curve of a panel.
struct Curve {
    /// Legend text (shown when a panel has several curves; empty: no legend entry).
    label: String,
    /// Line colour.
    color: RGBColor,
    /// (episode, value), finite values only.
    points: Vec<(f64, f64)>,
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    y_desc: &str,
    curves: &[Curve],
    x_range: Range<f64>,
    y_fixed: Option<Range<f64>>,
) -> DrawResult<(), DB> {
    let mut b = Bounds::empty();
    for c in curves {
        for &q in &c.points {
            b.add(q);
        }
    }
    let has_data = b.x0 <= b.x1;
    let pad = |lo: f64, hi: f64| {
        if hi > lo {
            let m = (hi - lo) * 0.05;
            lo - m..hi + m
        } else {
            lo - 1.0..hi + 1.0
        }
    };
    let yr = match y_fixed {
        Some(r) => r,
        None if has_data => pad(b.y0, b.y1),
        None => 0.0..1.0,
    };
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FAMILY, 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(80)
        .build_cartesian_2d(x_range, yr)?;
    chart
        .configure_mesh()
        .x_desc("episode")
        .y_desc(y_desc)
        .x_label_formatter(&axis_fmt)
        .label_style((FAMILY, 13))
        .axis_desc_style((FAMILY, 15))
        .light_line_style(RGBColor(245, 245, 245))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()?;
    if !has_data {
        let (w, h) = chart.plotting_area().dim_in_pixel();
        let centre = (
            i32::try_from(w / 2).unwrap_or(0),
            i32::try_from(h / 2).unwrap_or(0),
        );
        let style = TextStyle::from((FAMILY, 18).into_font())
            .color(&SENSOR)
            .pos(Pos::new(HPos::Center, VPos::Center));
        chart
            .plotting_area()
            .strip_coord_spec()
            .draw(&Text::new("no data yet", centre, style))?;
        return Ok(());
    }
    for c in curves.iter().filter(|c| !c.points.is_empty()) {
        let style = c.color.stroke_width(1);
        let series = chart.draw_series(LineSeries::new(c.points.iter().copied(), style))?;
        if !c.label.is_empty() {
            series
                .label(c.label.as_str())
                .legend(legend_line(c.color, 2));
        }
        // A line needs two points; early in a run mark each value so it is visible.
        if c.points.len() < 60 {
            chart.draw_series(
                c.points
                    .iter()
                    .map(|&q| Circle::new(q, 3, c.color.filled())),
            )?;
        }
    }
    if curves.iter().filter(|c| !c.label.is_empty()).count() > 1 {
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    }
    Ok(())
}

fn draw_training<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    rows: &[MetricsRow],
) -> DrawResult<(), DB> {
    let pts = |f: fn(&MetricsRow) -> Option<f64>| -> Vec<(f64, f64)> {
        rows.iter()
            .filter_map(|r| f(r).filter(|v| v.is_finite()).map(|v| (r.episode, v)))
            .collect()
    };
    let actor = [Curve {
        label: "actor".into(),
        color: GUIDANCE,
        points: pts(|r| r.actor_loss),
    }];
    let critic = [
        Curve {
            label: "qf1".into(),
            color: PAYLOAD,
            points: pts(|r| r.qf1_loss),
        },
        Curve {
            label: "qf2".into(),
            color: QF2,
            points: pts(|r| r.qf2_loss),
        },
    ];
    let success = [Curve {
        label: "success rate".into(),
        color: SUCCESS,
        points: pts(|r| r.success_rate_100),
    }];
    let x = episode_axis(rows.iter().map(|r| r.episode));
    draw_curve_panels(
        root,
        title,
        [&actor, &critic, &success],
        ("critic loss", "MSE"),
        x,
    )
}

/// One episode axis for all panels, at least 10 wide so the tick labels are whole numbers.
fn episode_axis(episodes: impl Iterator<Item = f64>) -> Range<f64> {
    let (lo, hi) = episodes
        .filter(|e| e.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), e| {
            (lo.min(e), hi.max(e))
        });
    let (lo, hi) = if lo <= hi { (lo, hi) } else { (0.0, 10.0) };
    let hi = hi.max(lo + 10.0);
    let m = (hi - lo) * 0.02;
    lo - m..hi + m
}

/// The three panels of a training figure under `title`: actor loss, critic loss (its title
/// and axis given), success rate over the last 100 episodes.
fn draw_curve_panels<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    [actor, critic, success]: [&[Curve]; 3],
    (critic_title, critic_desc): (&str, &str),
    x: Range<f64>,
) -> DrawResult<(), DB> {
    root.fill(&WHITE)?;
    let body = root.margin(6, 0, 0, 0).titled(title, (FAMILY, 24))?;
    let panels = body.split_evenly((3, 1));
    draw_panel(
        &panels[0],
        "actor loss",
        "losses/actor_loss",
        actor,
        x.clone(),
        None,
    )?;
    draw_panel(
        &panels[1],
        critic_title,
        critic_desc,
        critic,
        x.clone(),
        None,
    )?;
    draw_panel(
        &panels[2],
        "success rate, last 100 episodes",
        "charts/success_rate_100",
        success,
        x,
        Some(-0.02..1.02),
    )
}

fn draw_error(path: &Path, e: impl std::fmt::Display) -> PlotError {
    PlotError::Draw {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Draws one flight (map on the left, zoom on the target and `info` on the right) into a
/// 1400 x 1000 PNG at `path`.
pub fn plot_trajectory(path: &Path, p: &TrajectoryPlot) -> Result<(), PlotError> {
    ensure_font()?;
    let root = BitMapBackend::new(path, (1400, 1000)).into_drawing_area();
    draw_trajectory(&root, p)
        .and_then(|()| root.present())
        .map_err(|e| draw_error(path, e))
}

/// Draws one flight as [`plot_trajectory`] does into a `width` x `height` RGB buffer (row-major,
/// 3 bytes per pixel): Gymnasium's `rgb_array` render.
pub fn render_trajectory_rgb(
    p: &TrajectoryPlot,
    width: u32,
    height: u32,
) -> Result<Vec<u8>, PlotError> {
    ensure_font()?;
    let mut buf = vec![0u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        draw_trajectory(&root, p)
            .and_then(|()| root.present())
            .map_err(|e| draw_error(Path::new("<rgb_array>"), e))?;
    }
    Ok(buf)
}

/// Draws many episodes on one 1000 x 1000 map at `path`: tracks thin, green for success and
/// red for failure; threats faint so overlaps show where they concentrate.
pub fn plot_monte_carlo(path: &Path, p: &MonteCarloPlot) -> Result<(), PlotError> {
    ensure_font()?;
    let root = BitMapBackend::new(path, (1000, 1000)).into_drawing_area();
    draw_monte_carlo(&root, p)
        .and_then(|()| root.present())
        .map_err(|e| draw_error(path, e))
}

/// Draws actor loss, critic losses (qf1, qf2) and the 100-episode success rate against the
/// episode from a run's `metrics.csv` into a 1000 x 1100 PNG at `path`.
pub fn plot_training_curves(path: &Path, metrics_csv: &Path) -> Result<(), PlotError> {
    let rows = read_metrics_csv(metrics_csv)?;
    let run = metrics_csv
        .parent()
        .and_then(Path::file_name)
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let title = if run.is_empty() {
        "training".to_owned()
    } else {
        format!("training: {run}")
    };
    ensure_font()?;
    let root = BitMapBackend::new(path, (1000, 1100)).into_drawing_area();
    draw_training(&root, &title, &rows)
        .and_then(|()| root.present())
        .map_err(|e| draw_error(path, e))
}

/// Colours of the groups of a comparison, in order.
const PALETTE: [RGBColor; 8] = [
    GUIDANCE,
    PAYLOAD,
    AIMING,
    FAILURE,
    QF2,
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// One run of a comparison: its group (runs of one group share a colour and one legend
/// entry, e.g. the seeds of one configuration) and its `metrics.csv` rows.
#[derive(Debug, Clone)]
pub struct ComparedRun {
    /// Legend text of the run's group.
    pub group: String,
    /// The run's metrics.
    pub rows: Vec<MetricsRow>,
}

/// Draws the training curves of several runs (actor loss, critic 1 loss, success rate over
/// the last 100 episodes) into one 1000 x 1100 PNG at `path`.
pub fn plot_training_comparison(
    path: &Path,
    title: &str,
    runs: &[ComparedRun],
) -> Result<(), PlotError> {
    ensure_font()?;
    let root = BitMapBackend::new(path, (1000, 1100)).into_drawing_area();
    draw_comparison(&root, title, runs)
        .and_then(|()| root.present())
        .map_err(|e| draw_error(path, e))
}

fn draw_comparison<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    runs: &[ComparedRun],
) -> DrawResult<(), DB> {
    let mut groups: Vec<&str> = Vec::new();
    let mut curves: [Vec<Curve>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    let fields: [fn(&MetricsRow) -> Option<f64>; 3] =
        [|r| r.actor_loss, |r| r.qf1_loss, |r| r.success_rate_100];
    for run in runs {
        let (gi, first) = match groups.iter().position(|g| *g == run.group) {
            Some(i) => (i, false),
            None => {
                groups.push(&run.group);
                (groups.len() - 1, true)
            }
        };
        for (k, f) in fields.iter().enumerate() {
            curves[k].push(Curve {
                label: if first {
                    run.group.clone()
                } else {
                    String::new()
                },
                color: PALETTE[gi % PALETTE.len()],
                points: run
                    .rows
                    .iter()
                    .filter_map(|r| f(r).filter(|v| v.is_finite()).map(|v| (r.episode, v)))
                    .collect(),
            });
        }
    }
    let x = episode_axis(
        runs.iter()
            .flat_map(|r| r.rows.iter().map(|row| row.episode)),
    );
    let [actor, critic, success] = &curves;
    draw_curve_panels(
        root,
        title,
        [actor, critic, success],
        ("critic loss (Q1)", "losses/qf1_loss"),
        x,
    )
}

/// Success as a colour: red at 0.5 and below, yellow at 0.9, green at 1.
fn success_colour(s: f64) -> RGBColor {
    let t = ((s - 0.5) / 0.5).clamp(0.0, 1.0);
    let lerp = |a: RGBColor, b: RGBColor, u: f64| {
        let m = |x: u8, y: u8| (x as f64 + (y as f64 - x as f64) * u).round() as u8;
        RGBColor(m(a.0, b.0), m(a.1, b.1), m(a.2, b.2))
    };
    let yellow = RGBColor(250, 200, 40);
    if t < 0.8 {
        lerp(RGBColor(214, 60, 50), yellow, t / 0.8)
    } else {
        lerp(yellow, RGBColor(60, 170, 60), (t - 0.8) / 0.2)
    }
}

/// Draws an envelope (`skydrop envelope`'s rows) into a PNG at `path`: one panel per policy,
/// a square per cell (columns the wind, rows gust / latency / eta_turn), coloured by the
/// success rate and labelled with it and the CEP50 of the real impacts (their median
/// distance from the target, `real_impact_median_m`).
pub fn plot_envelope(
    path: &Path,
    title: &str,
    rows: &[crate::envelope::EnvelopeRow],
) -> Result<(), PlotError> {
    ensure_font()?;
    let mut policies: Vec<&str> = Vec::new();
    let mut winds: Vec<String> = Vec::new();
    let mut rests: Vec<String> = Vec::new();
    for r in rows {
        let c = r.cell();
        if !policies.contains(&r.policy.as_str()) {
            policies.push(&r.policy);
        }
        if !winds.contains(&c.wind_label()) {
            winds.push(c.wind_label());
        }
        if !rests.contains(&c.rest_label()) {
            rests.push(c.rest_label());
        }
    }
    let (label_w, cell_w, cell_h, head_h, title_h) = (190i32, 92i32, 40i32, 52i32, 50i32);
    let panel_h = head_h + cell_h * rests.len() as i32 + 16;
    let w = (label_w + cell_w * winds.len().max(1) as i32 + 20) as u32;
    let h = (title_h + panel_h * policies.len().max(1) as i32) as u32;
    let root = BitMapBackend::new(path, (w.max(400), h.max(200))).into_drawing_area();
    let draw = || -> DrawResult<(), BitMapBackend<'_>> {
        root.fill(&WHITE)?;
        let put = |s: &str, at: (i32, i32), size: i32, colour: RGBColor, pos: Pos| {
            let style = TextStyle::from((FAMILY, size).into_font())
                .color(&colour)
                .pos(pos);
            root.draw(&Text::new(s.to_string(), at, style))
        };
        let left = Pos::new(HPos::Left, VPos::Center);
        let centre = Pos::new(HPos::Center, VPos::Center);
        put(
            &format!("{title}: success rate (colour, top) and CEP50 of the real impacts (bottom) per cell"),
            (12, title_h / 2),
            18,
            TARGET,
            left,
        )?;
        for (pi, p) in policies.iter().enumerate() {
            let y0 = title_h + panel_h * pi as i32;
            put(p, (12, y0 + 14), 17, TARGET, left)?;
            for (wi, wl) in winds.iter().enumerate() {
                let x = label_w + cell_w * wi as i32 + cell_w / 2;
                put(wl, (x, y0 + head_h - 12), 12, SENSOR, centre)?;
            }
            for (ri, rl) in rests.iter().enumerate() {
                let y = y0 + head_h + cell_h * ri as i32;
                put(rl, (12, y + cell_h / 2), 12, SENSOR, left)?;
                for (wi, wl) in winds.iter().enumerate() {
                    let Some(r) = rows.iter().find(|r| {
                        r.policy == *p
                            && r.cell().wind_label() == *wl
                            && r.cell().rest_label() == *rl
                    }) else {
                        continue;
                    };
                    let x = label_w + cell_w * wi as i32;
                    root.draw(&Rectangle::new(
                        [(x + 1, y + 1), (x + cell_w - 1, y + cell_h - 1)],
                        success_colour(r.success_rate).filled(),
                    ))?;
                    put(
                        &format!("{:.3}", r.success_rate),
                        (x + cell_w / 2, y + cell_h / 2 - 8),
                        13,
                        TARGET,
                        centre,
                    )?;
                    let imp = r
                        .real_impact_median_m
                        .map_or("-".to_string(), |m| format!("CEP50 {m:.1} m"));
                    put(
                        &imp,
                        (x + cell_w / 2, y + cell_h / 2 + 9),
                        12,
                        TARGET,
                        centre,
                    )?;
                }
            }
        }
        Ok(())
    };
    draw()
        .and_then(|()| root.present())
        .map_err(|e| draw_error(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];

    /// Checks the PNG signature and IHDR size; returns the file length.
    fn assert_png(path: &Path, w: u32, h: u32) -> usize {
        let bytes = fs::read(path).expect("png written");
        assert_eq!(bytes[..8], PNG_SIGNATURE);
        assert_eq!(&bytes[12..16], b"IHDR");
        let be =
            |i: usize| u32::from_be_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
        assert_eq!((be(16), be(20)), (w, h));
        assert!(
            bytes.len() > 20_000,
            "suspiciously small PNG: {} bytes",
            bytes.len()
        );
        bytes.len()
    }

    /// Where scratch PNGs go: a temp dir, or `SKYDROP_PLOT_DIR` to keep them for a look.
    fn out_dir() -> (Option<tempfile::TempDir>, PathBuf) {
        match std::env::var_os("SKYDROP_PLOT_DIR") {
            Some(d) => {
                let d = PathBuf::from(d);
                fs::create_dir_all(&d).expect("plot dir");
                (None, d)
            }
            None => {
                let t = tempfile::tempdir().expect("tempdir");
                let p = t.path().to_path_buf();
                (Some(t), p)
            }
        }
    }

    /// A small-preset-like flight: start 3.5 km south-west of the target, two threats across
    /// the way, a guidance leg curving round them, an aiming leg and a release.
    fn synthetic_flight() -> TrajectoryPlot {
        let target = [0.0, 0.0];
        let mut track = Vec::new();
        let (mut n, mut e, mut psi) = (-2500.0f64, -2500.0f64, 0.3f64);
        for i in 0..700 {
            let los = (target[1] - e).atan2(target[0] - n);
            let d = ((target[0] - n).powi(2) + (target[1] - e).powi(2)).sqrt();
            let aiming = d < 300.0;
            let bias = if i < 180 { 0.012 } else { 0.0 };
            let err = (los - psi + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            psi += (err * 0.05).clamp(-0.04, 0.04) + bias;
            n += 11.0 * psi.cos();
            e += 11.0 * psi.sin();
            track.push(TrackPoint { n, e, aiming });
            if d < 80.0 {
                break;
            }
        }
        let last = *track.last().expect("track");
        let release = [last.n, last.e];
        let payload_path: Vec<[f64; 2]> = (0..=20)
            .map(|k| {
                let f = f64::from(k) / 20.0;
                [
                    release[0] + f * (3.0 - release[0]),
                    release[1] + f * (-2.0 - release[1]),
                ]
            })
            .collect();
        TrajectoryPlot {
            title: "small preset, seed 7000042: success".into(),
            info: vec![
                "outcome: success".into(),
                "impact error 3.6 m (vehicle)".into(),
                "flight time 254.0 s".into(),
            ],
            threats: vec![
                Threat {
                    n: -1500.0,
                    e: -1200.0,
                    radius_m: 250.0,
                },
                Threat {
                    n: -700.0,
                    e: -900.0,
                    radius_m: 150.0,
                },
                Threat {
                    n: -1900.0,
                    e: 200.0,
                    radius_m: 300.0,
                },
            ],
            influence_m: 200.0,
            d_sensor_m: 1500.0,
            start: [-2500.0, -2500.0],
            target,
            r_tgt_m: 240.0,
            r_fine_m: 10.0,
            track,
            release: Some(release),
            payload_path,
            impact: Some([3.0, -2.0]),
        }
    }

    #[test]
    fn plot_trajectory_writes_png() {
        let (_keep, dir) = out_dir();
        let path = dir.join("trajectory.png");
        plot_trajectory(&path, &synthetic_flight()).expect("plot");
        assert_png(&path, 1400, 1000);
    }

    #[test]
    fn plot_trajectory_of_an_empty_flight_still_renders() {
        let (_keep, dir) = out_dir();
        let path = dir.join("empty.png");
        let p = TrajectoryPlot {
            title: "nothing flown".into(),
            ..Default::default()
        };
        plot_trajectory(&path, &p).expect("plot");
        let bytes = fs::read(&path).expect("png");
        assert_eq!(bytes[..8], PNG_SIGNATURE);
    }

    #[test]
    fn plot_monte_carlo_writes_png() {
        let (_keep, dir) = out_dir();
        let base = synthetic_flight();
        let episodes = (0..40)
            .map(|i| {
                let k = f64::from(i);
                let (dn, de) = ((k * 0.7).sin() * 300.0, (k * 1.3).cos() * 300.0);
                MonteCarloEpisode {
                    threats: base
                        .threats
                        .iter()
                        .map(|t| Threat {
                            n: t.n + dn,
                            e: t.e + de,
                            radius_m: t.radius_m,
                        })
                        .collect(),
                    target: [dn * 0.2, de * 0.2],
                    r_tgt_m: base.r_tgt_m,
                    track: base
                        .track
                        .iter()
                        .map(|q| [q.n + dn * (1.0 - q.n / -2500.0).abs(), q.e + de * 0.3])
                        .collect(),
                    success: i % 5 != 0,
                    impact: (i % 5 != 0).then_some([dn * 0.2 + 4.0, de * 0.2]),
                }
            })
            .collect();
        let path = dir.join("monte_carlo.png");
        let p = MonteCarloPlot {
            title: "40 episodes, small preset".into(),
            episodes,
        };
        plot_monte_carlo(&path, &p).expect("plot");
        assert_png(&path, 1000, 1000);
    }

    #[test]
    fn plot_training_curves_with_empty_loss_cells() {
        let (_keep, dir) = out_dir();
        let csv = dir.join("metrics.csv");
        let mut text = String::from(
            "global_step,episode,charts/episodic_return,charts/episodic_length,\
             charts/success_rate_100,charts/SPS,losses/qf1_loss,losses/qf2_loss,\
             losses/actor_loss,losses/qf1_values,wall_s\n",
        );
        for ep in 1..=300u32 {
            let x = f64::from(ep);
            let step = ep * 250;
            let sr = (x / 300.0).powi(2);
            if ep <= 20 {
                // Before learning starts: loss cells empty.
                text += &format!("{step},{ep},-1.0,250,0,900,,,,,{}\n", x * 0.3);
            } else {
                let q = 2.0 * (-x / 80.0).exp() + 0.05;
                let a = if ep % 3 == 0 {
                    format!("{}", -0.5 - x / 300.0)
                } else {
                    String::new()
                };
                text += &format!(
                    "{step},{ep},{},{},{sr},850,{q},{},{a},{},{}\n",
                    2.0 * sr - 1.0,
                    250,
                    q * 1.1,
                    0.5 + x / 300.0,
                    x * 0.3
                );
            }
        }
        fs::write(&csv, text).expect("csv");
        let rows = read_metrics_csv(&csv).expect("parse");
        assert_eq!(rows.len(), 300);
        assert_eq!(rows[0].qf1_loss, None);
        assert_eq!(rows[0].actor_loss, None);
        assert!(rows[29].actor_loss.is_some());
        let path = dir.join("training.png");
        plot_training_curves(&path, &csv).expect("plot");
        assert_png(&path, 1000, 1100);
    }

    #[test]
    fn plot_training_curves_before_any_learning() {
        let (_keep, dir) = out_dir();
        let csv = dir.join("metrics_early.csv");
        fs::write(
            &csv,
            "global_step,episode,charts/episodic_return,charts/episodic_length,\
             charts/success_rate_100,charts/SPS,losses/qf1_loss,losses/qf2_loss,\
             losses/actor_loss,losses/qf1_values,wall_s\n\
             250,1,-1.0,250,0,900,,,,,0.3\n",
        )
        .expect("csv");
        let path = dir.join("training_early.png");
        plot_training_curves(&path, &csv).expect("plot");
        let bytes = fs::read(&path).expect("png");
        assert_eq!(bytes[..8], PNG_SIGNATURE);
    }

    #[test]
    fn metrics_csv_errors_name_the_line() {
        let (_keep, dir) = out_dir();
        let csv = dir.join("bad_metrics.csv");
        fs::write(
            &csv,
            "global_step,episode,losses/actor_loss\n1,1,0.5\n2,2,abc\n",
        )
        .expect("csv");
        match read_metrics_csv(&csv) {
            Err(PlotError::Metrics { line, .. }) => assert_eq!(line, 3),
            other => panic!("expected a Metrics error, got {other:?}"),
        }
        assert!(matches!(
            read_metrics_csv(&dir.join("missing.csv")),
            Err(PlotError::Io { .. })
        ));
    }

    #[test]
    fn clipping_helpers() {
        let r = Bounds {
            x0: 0.0,
            x1: 10.0,
            y0: 0.0,
            y1: 10.0,
        };
        // A segment crossing the box is cut at its edges.
        let (a, b) = clip_segment((-5.0, 5.0), (15.0, 5.0), &r).expect("crosses");
        assert_eq!((a, b), ((0.0, 5.0), (10.0, 5.0)));
        assert!(clip_segment((-5.0, -5.0), (-1.0, 20.0), &r).is_none());
        // A polyline that leaves and re-enters gives two runs.
        let runs = clip_polyline(&[(1.0, 1.0), (5.0, 20.0), (9.0, 1.0)], &r);
        assert_eq!(runs.len(), 2);
        // A circle centred on a corner keeps a quarter: area about pi r^2 / 4.
        let poly = clip_polygon(&circle((0.0, 0.0), 5.0), &r);
        let area = poly
            .iter()
            .zip(poly.iter().cycle().skip(1))
            .map(|(p, q)| p.0 * q.1 - q.0 * p.1)
            .sum::<f64>()
            .abs()
            / 2.0;
        assert!(
            (area - std::f64::consts::PI * 25.0 / 4.0).abs() < 0.05,
            "{area}"
        );
        assert!(clip_polygon(&circle((50.0, 50.0), 5.0), &r).is_empty());
    }

    #[test]
    fn equal_aspect_keeps_metres_per_pixel_equal() {
        let b = Bounds {
            x0: 0.0,
            x1: 1000.0,
            y0: 0.0,
            y1: 200.0,
        };
        let (x, y) = b.equal_aspect(800, 400);
        let (sx, sy) = ((x.end - x.start) / 800.0, (y.end - y.start) / 400.0);
        assert!((sx - sy).abs() < 1e-9);
        assert!(x.start < 0.0 && x.end > 1000.0 && y.start < 0.0 && y.end > 200.0);
    }
}
