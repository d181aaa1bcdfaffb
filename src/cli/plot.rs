//! SVG figures for `--plot DIR` (`estimate`, `optimize`, `closed-loop`): a small figure
//! description ([`Figure`] of [`Panel`]s holding [`Series`] and ±2σ [`Band`]s) and one
//! renderer on plotters' SVG backend. The commands build figures from the data they already
//! have; nothing here knows about estimators or controllers.
//!
//! Long series are thinned evenly to [`MAX_POINTS`] (markers to [`MAX_MARKERS`]) so that a
//! 10-minute run still gives a figure of a few hundred kB at most; the first and last points
//! are always kept.

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::model::StateIndex;

/// Most points drawn per line; longer series are thinned evenly.
pub const MAX_POINTS: usize = 2000;
/// Most markers drawn per marker series (a marker costs ~10x a polyline vertex in SVG).
pub const MAX_MARKERS: usize = 600;

/// Ground truth or the camera benchmark.
pub const TRUTH: RGBColor = RGBColor(0, 0, 0);
/// Raw ultrasound fixes.
pub const RAW: RGBColor = RGBColor(150, 150, 150);
/// A reference path.
pub const REFERENCE: RGBColor = RGBColor(255, 127, 14);
/// Colours of further series, in order.
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(23, 190, 207),
];

/// The colour of an estimator by name (`ekf`, `sdc`, `ukf`, with or without a suffix).
pub fn estimator_color(name: &str) -> RGBColor {
    match name.split('-').next().unwrap_or(name) {
        "ekf" => PALETTE[0],
        "sdc" => PALETTE[1],
        "ukf" => PALETTE[2],
        _ => PALETTE[3],
    }
}

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// A polyline, 1 px.
    Line,
    /// A polyline, 2 px (truth, reference).
    Thick,
    /// A small filled circle per point (raw fixes).
    Markers,
}

/// One named series of (x, y) points.
#[derive(Debug, Clone)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// Points; non-finite ones are skipped.
    pub points: Vec<(f64, f64)>,
    /// Colour.
    pub color: RGBColor,
    /// Line or markers.
    pub style: Style,
}

impl Series {
    /// A series.
    pub fn new(name: &str, color: RGBColor, style: Style, points: Vec<(f64, f64)>) -> Self {
        Series {
            name: name.to_string(),
            points,
            color,
            style,
        }
    }
}

/// A shaded band (x, low, high), e.g. an estimate ±2σ.
#[derive(Debug, Clone)]
pub struct Band {
    /// Legend entry (empty: none).
    pub name: String,
    /// (x, low, high) per point.
    pub points: Vec<(f64, f64, f64)>,
    /// Colour (drawn at 20 % opacity).
    pub color: RGBColor,
}

/// One chart: axes, series and bands.
#[derive(Debug, Clone, Default)]
pub struct Panel {
    /// Caption above the chart.
    pub title: String,
    /// x-axis label.
    pub x_label: String,
    /// y-axis label.
    pub y_label: String,
    /// Series, drawn in order over the bands.
    pub series: Vec<Series>,
    /// Bands, drawn first.
    pub bands: Vec<Band>,
    /// Same scale on both axes (trajectories).
    pub equal_axes: bool,
}

/// A figure: panels stacked top to bottom.
#[derive(Debug, Clone)]
pub struct Figure {
    /// Width, height in px.
    pub size: (u32, u32),
    /// Panels.
    pub panels: Vec<Panel>,
}

impl Figure {
    /// One panel with room for equal axes (a trajectory).
    pub fn square(p: Panel) -> Self {
        Figure {
            size: (760, 720),
            panels: vec![p],
        }
    }

    /// One wide panel (a quantity against time).
    pub fn wide(p: Panel) -> Self {
        Figure {
            size: (960, 420),
            panels: vec![p],
        }
    }

    /// Two wide panels, one above the other (a quantity and its error).
    pub fn pair(top: Panel, bottom: Panel) -> Self {
        Figure {
            size: (960, 760),
            panels: vec![top, bottom],
        }
    }
}

/// Keeps at most `max` evenly spaced items of `v`, always the first and the last.
pub fn thin<T: Copy>(v: &[T], max: usize) -> Vec<T> {
    if v.len() <= max.max(2) {
        return v.to_vec();
    }
    let step = v.len().div_ceil(max.max(2) - 1);
    let mut out: Vec<T> = v.iter().step_by(step).copied().collect();
    if !(v.len() - 1).is_multiple_of(step) {
        out.extend(v.last());
    }
    out
}

fn finite(p: &(f64, f64)) -> bool {
    p.0.is_finite() && p.1.is_finite()
}

/// (min, max) of `values` widened by 4 % (and to a nonzero span); `None` when empty.
fn range(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if lo > hi {
        return None;
    }
    let pad = if hi > lo {
        0.04 * (hi - lo)
    } else {
        lo.abs().max(1.0) * 0.05
    };
    Some((lo - pad, hi + pad))
}

/// Widens the shorter of the two ranges so that one unit has the same length on both axes
/// of a plotting area `w` × `h` px.
fn equalise(x: (f64, f64), y: (f64, f64), w: f64, h: f64) -> ((f64, f64), (f64, f64)) {
    let (sx, sy) = ((x.1 - x.0) / w, (y.1 - y.0) / h);
    let grow = |r: (f64, f64), span: f64| {
        let c = 0.5 * (r.0 + r.1);
        (c - 0.5 * span, c + 0.5 * span)
    };
    if sx > sy {
        (x, grow(y, sx * h))
    } else {
        (grow(x, sy * w), y)
    }
}

const MARGIN: u32 = 12;
const X_LABEL_AREA: u32 = 42;
const Y_LABEL_AREA: u32 = 72;
const CAPTION: u32 = 28;

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    p: &Panel,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let xs = p
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|q| q.0))
        .chain(p.bands.iter().flat_map(|b| b.points.iter().map(|q| q.0)));
    let ys = p
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|q| q.1))
        .chain(
            p.bands
                .iter()
                .flat_map(|b| b.points.iter().flat_map(|q| [q.1, q.2])),
        );
    let (mut xr, mut yr) = (
        range(xs).unwrap_or((0.0, 1.0)),
        range(ys).unwrap_or((0.0, 1.0)),
    );
    if p.equal_axes {
        let (w, h) = area.dim_in_pixel();
        let pw = f64::from(w.saturating_sub(Y_LABEL_AREA + 2 * MARGIN).max(1));
        let ph = f64::from(h.saturating_sub(X_LABEL_AREA + CAPTION + 2 * MARGIN).max(1));
        (xr, yr) = equalise(xr, yr, pw, ph);
    }
    let e = |e: plotters::drawing::DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 18))
        .margin(MARGIN)
        .x_label_area_size(X_LABEL_AREA)
        .y_label_area_size(Y_LABEL_AREA)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc(p.x_label.as_str())
        .y_desc(p.y_label.as_str())
        .light_line_style(RGBColor(235, 235, 235))
        .draw()
        .map_err(e)?;
    for b in &p.bands {
        let pts = thin(&b.points, MAX_POINTS);
        let outline: Vec<(f64, f64)> = pts
            .iter()
            .map(|q| (q.0, q.2))
            .chain(pts.iter().rev().map(|q| (q.0, q.1)))
            .filter(finite)
            .collect();
        let color = b.color;
        let drawn = chart
            .draw_series(std::iter::once(Polygon::new(
                outline,
                color.mix(0.2).filled(),
            )))
            .map_err(e)?;
        if !b.name.is_empty() {
            drawn.label(&b.name).legend(move |(x, y)| {
                Rectangle::new([(x, y - 5), (x + 20, y + 5)], color.mix(0.2).filled())
            });
        }
    }
    for s in &p.series {
        let color = s.color;
        let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(finite).collect();
        let drawn = match s.style {
            Style::Markers => chart
                .draw_series(
                    thin(&pts, MAX_MARKERS)
                        .into_iter()
                        .map(move |q| Circle::new(q, 2, color.mix(0.7).filled())),
                )
                .map_err(e)?,
            Style::Line | Style::Thick => {
                let width = if s.style == Style::Thick { 2 } else { 1 };
                chart
                    .draw_series(LineSeries::new(
                        thin(&pts, MAX_POINTS),
                        color.stroke_width(width),
                    ))
                    .map_err(e)?
            }
        };
        let marker = s.style == Style::Markers;
        // A dot for markers, a short line otherwise (one element type for both).
        let (r, len) = if marker { (3, 10) } else { (0, 20) };
        drawn.label(&s.name).legend(move |(x, y)| {
            EmptyElement::at((x, y))
                + Circle::new((10, 0), r, color.filled())
                + PathElement::new(
                    vec![(0, 0), (len, 0)],
                    color.stroke_width(u32::from(!marker) * 2),
                )
        });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(e)
}

/// The figure as an SVG document.
pub fn render(fig: &Figure) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, fig.size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let areas = root.split_evenly((fig.panels.len().max(1), 1));
        for (area, panel) in areas.iter().zip(&fig.panels) {
            draw_panel(area, panel)?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// Renders `fig` to `DIR/NAME.svg` (atomically; `DIR` is created) and returns the path.
pub fn write(dir: &Path, name: &str, fig: &Figure) -> Result<PathBuf, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let path = dir.join(format!("{name}.svg"));
    super::write_atomic(&path, &render(fig)?)?;
    Ok(path)
}

/// Heading in degrees, unwrapped along the series and shifted by whole turns so that its
/// first value is within half a turn of `anchor` (rad): so an estimate and the truth that
/// agree modulo 2π are drawn on top of each other.
pub fn unwrapped_deg(phi: impl IntoIterator<Item = f64>, anchor: f64) -> Vec<f64> {
    use std::f64::consts::{PI, TAU};
    let mut out = Vec::new();
    let mut prev: Option<(f64, f64)> = None; // (raw, unwrapped)
    for p in phi {
        let u = match prev {
            None => p - TAU * ((p - anchor) / TAU).round(),
            Some((raw, un)) => un + crate::control::wrap_angle(p - raw),
        };
        prev = Some((p, u));
        out.push(u * 180.0 / PI);
    }
    out
}

// ---- the commands' figures --------------------------------------------------------------

const MM: f64 = 1e3;
const UM: f64 = 1e6;

fn panel(title: &str, x_label: &str, y_label: &str) -> Panel {
    Panel {
        title: title.into(),
        x_label: x_label.into(),
        y_label: y_label.into(),
        ..Panel::default()
    }
}

/// `microswim estimate --plot`: `trajectory` (truth, raw fixes, each estimator), `heading`
/// (φ with its ±2σ band; the error against truth inside ±2σ) and `error` (position error
/// against time), for the estimators in their default configuration (not the `-nocal` runs).
pub fn estimate_figures(
    run: &crate::data::UltrasoundRun,
    series: &[(String, Vec<crate::estimate::Estimate>)],
) -> Vec<(&'static str, Figure)> {
    use crate::control::wrap_angle;
    let truth: std::collections::HashMap<u64, crate::data::Truth> = run
        .frames
        .iter()
        .filter_map(|f| f.truth.map(|tr| (f.t.to_bits(), tr)))
        .collect();
    let shown: Vec<_> = series.iter().filter(|(n, _)| !n.contains('-')).collect();

    let mut traj = panel("trajectory", "x [mm]", "y [mm]");
    traj.equal_axes = true;
    let fixes = run
        .frames
        .iter()
        .filter_map(|f| Some((f.x? * MM, f.y? * MM)))
        .collect();
    traj.series
        .push(Series::new("ultrasound", RAW, Style::Markers, fixes));
    let true_path = run
        .frames
        .iter()
        .filter_map(|f| f.truth.map(|tr| (tr.x * MM, tr.y * MM)))
        .collect();
    traj.series
        .push(Series::new("truth", TRUTH, Style::Thick, true_path));

    let mut phi = panel("heading", "t [s]", "φ [°]");
    let mut phi_err = panel("heading error (±2σ)", "t [s]", "φ̂ − φ [°]");
    let mut pos_err = panel("position error", "t [s]", "|p̂ − p| [µm]");
    let t_true: Vec<_> = run
        .frames
        .iter()
        .filter_map(|f| f.truth.map(|tr| (f.t, tr.phi)))
        .collect();
    let anchor = t_true.first().map_or(0.0, |p| p.1);
    let true_deg = unwrapped_deg(t_true.iter().map(|p| p.1), anchor);
    phi.series.push(Series::new(
        "truth",
        TRUTH,
        Style::Thick,
        t_true.iter().map(|p| p.0).zip(true_deg).collect(),
    ));
    let raw_err = run
        .frames
        .iter()
        .filter_map(|f| {
            let tr = f.truth?;
            Some((f.t, (f.x? - tr.x).hypot(f.y? - tr.y) * UM))
        })
        .collect();
    pos_err
        .series
        .push(Series::new("ultrasound", RAW, Style::Line, raw_err));

    for (name, est) in shown {
        let color = estimator_color(name);
        traj.series.push(Series::new(
            name,
            color,
            Style::Line,
            est.iter()
                .map(|e| (e.state[StateIndex::X] * MM, e.state[StateIndex::Y] * MM))
                .collect(),
        ));
        let first_truth = est
            .iter()
            .find_map(|e| truth.get(&e.t.to_bits()))
            .map_or(anchor, |tr| tr.phi);
        let deg = unwrapped_deg(est.iter().map(|e| e.state[StateIndex::PHI]), first_truth);
        let two_sigma: Vec<f64> = est
            .iter()
            .map(|e| 2.0 * e.std()[StateIndex::PHI].to_degrees())
            .collect();
        phi.bands.push(Band {
            name: format!("{name} ±2σ"),
            points: est
                .iter()
                .zip(&deg)
                .zip(&two_sigma)
                .map(|((e, d), s)| (e.t, d - s, d + s))
                .collect(),
            color,
        });
        phi.series.push(Series::new(
            name,
            color,
            Style::Line,
            est.iter().map(|e| e.t).zip(deg).collect(),
        ));
        phi_err.bands.push(Band {
            name: format!("{name} ±2σ"),
            points: est
                .iter()
                .zip(&two_sigma)
                .map(|(e, s)| (e.t, -s, *s))
                .collect(),
            color,
        });
        let (mut herr, mut perr) = (Vec::new(), Vec::new());
        for e in est {
            if let Some(tr) = truth.get(&e.t.to_bits()) {
                herr.push((
                    e.t,
                    wrap_angle(e.state[StateIndex::PHI] - tr.phi).to_degrees(),
                ));
                perr.push((
                    e.t,
                    (e.state[StateIndex::X] - tr.x).hypot(e.state[StateIndex::Y] - tr.y) * UM,
                ));
            }
        }
        phi_err
            .series
            .push(Series::new(name, color, Style::Line, herr));
        pos_err
            .series
            .push(Series::new(name, color, Style::Line, perr));
    }
    vec![
        ("trajectory", Figure::square(traj)),
        ("heading", Figure::pair(phi, phi_err)),
        ("error", Figure::wide(pos_err)),
    ]
}

/// `microswim closed-loop --plot`: `trajectory` (reference, truth, estimate), `heading`
/// (truth and estimate; the estimate's error), `tracking_error` (truth against the
/// reference, estimate against truth) and `amplitudes` (per tube).
pub fn closed_loop_figures(
    samples: &[crate::sim::closed_loop::LoopSample],
    feedback: &str,
) -> Vec<(&'static str, Figure)> {
    use crate::control::wrap_angle;
    let color = estimator_color(feedback);
    let col = |f: &dyn Fn(&crate::sim::closed_loop::LoopSample) -> (f64, f64)| {
        samples.iter().map(f).collect::<Vec<_>>()
    };
    let mut traj = panel("trajectory", "x [mm]", "y [mm]");
    traj.equal_axes = true;
    traj.series = vec![
        Series::new(
            "reference",
            REFERENCE,
            Style::Thick,
            col(&|s| (s.reference[0] * MM, s.reference[1] * MM)),
        ),
        Series::new(
            "truth",
            TRUTH,
            Style::Line,
            col(&|s| (s.truth[0] * MM, s.truth[2] * MM)),
        ),
        Series::new(
            &format!("estimate ({feedback})"),
            color,
            Style::Line,
            col(&|s| (s.estimate[0] * MM, s.estimate[2] * MM)),
        ),
    ];

    let t: Vec<f64> = samples.iter().map(|s| s.t).collect();
    let anchor = samples.first().map_or(0.0, |s| s.truth[4]);
    let zip = |v: Vec<f64>| t.iter().copied().zip(v).collect::<Vec<_>>();
    let mut phi = panel("heading", "t [s]", "φ [°]");
    phi.series = vec![
        Series::new(
            "truth",
            TRUTH,
            Style::Thick,
            zip(unwrapped_deg(samples.iter().map(|s| s.truth[4]), anchor)),
        ),
        Series::new(
            &format!("estimate ({feedback})"),
            color,
            Style::Line,
            zip(unwrapped_deg(samples.iter().map(|s| s.estimate[4]), anchor)),
        ),
    ];
    let mut phi_err = panel("heading error", "t [s]", "φ̂ − φ [°]");
    phi_err.series = vec![Series::new(
        &format!("estimate ({feedback})"),
        color,
        Style::Line,
        col(&|s| (s.t, wrap_angle(s.estimate[4] - s.truth[4]).to_degrees())),
    )];

    let mut err = panel("tracking error", "t [s]", "error [µm]");
    err.series = vec![
        Series::new(
            "tracking |p − p_ref|",
            TRUTH,
            Style::Thick,
            col(&|s| {
                let e = (s.truth[0] - s.reference[0]).hypot(s.truth[2] - s.reference[1]);
                (s.t, e * UM)
            }),
        ),
        Series::new(
            &format!("estimation |p̂ − p| ({feedback})"),
            color,
            Style::Line,
            col(&|s| {
                let e = (s.estimate[0] - s.truth[0]).hypot(s.estimate[2] - s.truth[2]);
                (s.t, e * UM)
            }),
        ),
    ];

    let mut amp = panel("tube amplitudes", "t [s]", "amplitude [µm]");
    for (i, name) in ["fwd (5300 Hz)", "ccw (8300 Hz)", "cw (8300 Hz)"]
        .iter()
        .enumerate()
    {
        amp.series.push(Series::new(
            name,
            PALETTE[i],
            Style::Line,
            col(&|s| (s.t, s.amplitudes[i] * UM)),
        ));
    }
    vec![
        ("trajectory", Figure::square(traj)),
        ("heading", Figure::pair(phi, phi_err)),
        ("tracking_error", Figure::wide(err)),
        ("amplitudes", Figure::wide(amp)),
    ]
}

/// `microswim optimize --plot`: `objective`, the best J so far against evaluations (one
/// colour per phase of the search), with the baselines' J as horizontal lines.
pub fn optimize_figures(
    trace: &[crate::tuning::Progress],
    report: &crate::tuning::TuningReport,
) -> Vec<(&'static str, Figure)> {
    use crate::tuning::Phase;
    let mut p = panel("objective", "evaluations", "best J so far");
    let mut trace: Vec<_> = trace.iter().filter(|q| q.best_cost.is_finite()).collect();
    trace.sort_by_key(|q| q.evaluations);
    let last = trace.last().map_or(1.0, |q| q.evaluations as f64);
    let b = &report.fit.baselines;
    // Baselines in colours the phases below do not use.
    for (name, cost, color) in [
        ("start", b.start.cost, PALETTE[3]),
        ("uniform", b.uniform.cost, PALETTE[4]),
        ("Table 6", b.table6.cost, PALETTE[5]),
        ("EKF", b.ekf.cost, RAW),
    ] {
        p.series.push(Series::new(
            name,
            color,
            Style::Line,
            vec![(0.0, cost), (last, cost)],
        ));
    }
    let phases = [
        (Phase::Baselines, "baselines"),
        (Phase::Grid, "grid"),
        (Phase::Restarts, "restarts"),
        (Phase::Polish, "polish"),
    ];
    let mut prev: Option<(f64, f64)> = None;
    for (i, (phase, name)) in phases.into_iter().enumerate() {
        let mut pts: Vec<(f64, f64)> = prev.into_iter().collect();
        pts.extend(
            trace
                .iter()
                .filter(|q| q.phase == phase)
                .map(|q| (q.evaluations as f64, q.best_cost)),
        );
        if pts.len() > usize::from(prev.is_some()) {
            prev = pts.last().copied();
            let color = if i == 0 { TRUTH } else { PALETTE[i - 1] };
            p.series.push(Series::new(name, color, Style::Thick, pts));
        }
    }
    vec![("objective", Figure::wide(p))]
}

/// Writes `figures` into `dir` and prints where they went on stderr.
pub fn write_all(dir: &Path, figures: &[(&str, Figure)]) -> Result<(), String> {
    for (name, fig) in figures {
        let path = write(dir, name, fig)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thinning_keeps_the_ends_and_the_bound() {
        let v: Vec<usize> = (0..10_001).collect();
        let t = thin(&v, 100);
        assert!(t.len() <= 101, "{}", t.len());
        assert_eq!((t[0], *t.last().unwrap()), (0, 10_000));
        assert_eq!(thin(&v[..5], 100), v[..5].to_vec());
        let t = thin(&(0..1000).collect::<Vec<_>>(), 10);
        assert_eq!(*t.last().unwrap(), 999);
        assert!(t.len() <= 11);
    }

    #[test]
    fn equal_axes_give_one_scale() {
        let (x, y) = equalise((0.0, 10.0), (0.0, 1.0), 400.0, 200.0);
        assert_eq!(x, (0.0, 10.0));
        assert!((((y.1 - y.0) / 200.0) - 10.0 / 400.0).abs() < 1e-12);
        assert!((y.0 + y.1 - 1.0).abs() < 1e-12, "centred: {y:?}");
    }

    #[test]
    fn headings_unwrap_onto_the_anchor() {
        use std::f64::consts::PI;
        let h = unwrapped_deg([3.0, -3.0, 3.0 + 2.0 * PI], 3.0 - 2.0 * PI);
        assert!((h[0] - (3.0 - 2.0 * PI).to_degrees()).abs() < 1e-9, "{h:?}");
        assert!(h[1] > h[0], "crossing +π continues upwards: {h:?}");
        assert!((h[2] - h[0]).abs() < 1e-9, "{h:?}");
    }

    #[test]
    fn a_figure_renders_every_series_and_band() {
        let pts: Vec<(f64, f64)> = (0..500)
            .map(|i| (f64::from(i), f64::from(i).sin()))
            .collect();
        let fig = Figure {
            size: (640, 480),
            panels: vec![Panel {
                title: "test".into(),
                x_label: "t [s]".into(),
                y_label: "y".into(),
                series: vec![
                    Series::new("line", PALETTE[0], Style::Line, pts.clone()),
                    Series::new("dots", RAW, Style::Markers, pts.clone()),
                    Series::new("empty", TRUTH, Style::Thick, vec![(f64::NAN, 1.0)]),
                ],
                bands: vec![Band {
                    name: "±2σ".into(),
                    points: pts.iter().map(|p| (p.0, p.1 - 0.1, p.1 + 0.1)).collect(),
                    color: PALETTE[0],
                }],
                equal_axes: false,
            }],
        };
        let svg = render(&fig).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("<polyline") && svg.contains("<polygon"));
        assert!(svg.matches("<circle").count() >= 500);
        for label in ["line", "dots", "±2σ", "t [s]"] {
            assert!(svg.contains(label), "{label}");
        }
    }
}
