//! PNG line plots over plain time series (plotters, bitmap backend).
//!
//! Text is drawn with the bundled DejaVu Sans (`assets/DejaVuSans.ttf`, licence beside
//! it) through ab_glyph, so plots need no system fonts or fontconfig. Every function
//! here takes plain `(x, y)` series: `strata run` plots its Monitor's series, `strata
//! experiment` its sweep tables, and any other tool can do the same.

use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

/// Default image size (pixels).
pub const SIZE: (u32, u32) = (1200, 700);

/// Colours of successive lines (Tableau 10).
const COLOURS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// One line of a chart.
#[derive(Debug, Clone, Default)]
pub struct Line {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    /// Dashed (targets, limits).
    pub dashed: bool,
    /// Draw a marker at every point (sweeps with few points).
    pub markers: bool,
}

impl Line {
    pub fn new(label: &str, points: Vec<(f64, f64)>) -> Line {
        Line { label: label.into(), points, ..Line::default() }
    }

    /// A dashed line (a target or a limit).
    pub fn dashed(label: &str, points: Vec<(f64, f64)>) -> Line {
        Line { dashed: true, ..Line::new(label, points) }
    }

    /// A line with markers.
    pub fn markers(label: &str, points: Vec<(f64, f64)>) -> Line {
        Line { markers: true, ..Line::new(label, points) }
    }
}

/// One panel: title, axis labels and lines.
#[derive(Debug, Clone, Default)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub lines: Vec<Line>,
    /// Logarithmic x axis (stiffness sweeps).
    pub log_x: bool,
}

impl Chart {
    pub fn new(title: &str, x_label: &str, y_label: &str, lines: Vec<Line>) -> Chart {
        Chart { title: title.into(), x_label: x_label.into(), y_label: y_label.into(), lines, log_x: false }
    }
}

/// A horizontal line at `y` over `[x0, x1]`.
pub fn hline(label: &str, y: f64, x0: f64, x1: f64) -> Line {
    Line::dashed(label, vec![(x0, y), (x1, y)])
}

/// At most `n` points, evenly picked (keeps first and last).
pub fn thin(points: &[(f64, f64)], n: usize) -> Vec<(f64, f64)> {
    if points.len() <= n || n < 2 {
        return points.to_vec();
    }
    (0..n).map(|i| points[i * (points.len() - 1) / (n - 1)]).collect()
}

fn range(values: impl Iterator<Item = f64>, log: bool) -> Option<(f64, f64)> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite() && (!log || *v > 0.0)) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return None;
    }
    if log {
        return Some(if hi > lo { (lo / 1.1, hi * 1.1) } else { (lo / 2.0, hi * 2.0) });
    }
    let pad = if hi > lo { 0.05 * (hi - lo) } else { lo.abs().max(1.0) * 0.1 };
    Some((lo - pad, hi + pad))
}

/// Makes the bundled font plotters' "sans-serif" (once per process), for every picture the
/// launcher draws.
pub(crate) fn register_font() {
    REGISTER.call_once(|| {
        // The font is ours and valid; a failure would show as missing text, not a crash.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Writes `charts` stacked vertically into one PNG of `size` pixels. A chart without
/// finite points is drawn as an empty frame that says so.
pub fn write_png(path: &Path, charts: &[Chart], size: (u32, u32)) -> Result<(), String> {
    register_font();
    let e = |x: &dyn std::fmt::Display| format!("{}: {x}", path.display());
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let panels = root.split_evenly((charts.len().max(1), 1));
    for (chart, area) in charts.iter().zip(panels.iter()) {
        draw(chart, area).map_err(|x| e(&x))?;
    }
    root.present().map_err(|x| e(&x))?;
    Ok(())
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

fn draw(chart: &Chart, area: &Area) -> Result<(), Box<dyn std::error::Error>> {
    let all = || chart.lines.iter().flat_map(|l| l.points.iter());
    let xr = range(all().map(|p| p.0), chart.log_x);
    let yr = range(all().map(|p| p.1), false);
    let (Some((x0, x1)), Some((y0, y1))) = (xr, yr) else {
        area.titled(&format!("{} (no data)", chart.title), ("sans-serif", 20))?;
        return Ok(());
    };
    // Enough decimals for the tick spacing (error norms are often a few mm).
    let decimals = ((-((y1 - y0) / 10.0).log10()).ceil().max(0.0) as usize).min(8);
    let y_fmt = move |v: &f64| format!("{v:.decimals$}");
    let mut builder = ChartBuilder::on(area);
    builder
        .caption(&chart.title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(70);
    if chart.log_x {
        let mut c = builder.build_cartesian_2d((x0..x1).log_scale(), y0..y1)?;
        // Label only 1, 2 and 5 × 10^k: log ticks are dense.
        let x_fmt = |v: &f64| {
            let m = v / 10f64.powf(v.log10().floor());
            if [1.0, 2.0, 5.0].iter().any(|d| (m - d).abs() < 1e-6) {
                format!("{v}")
            } else {
                String::new()
            }
        };
        c.configure_mesh()
            .x_desc(&chart.x_label)
            .y_desc(&chart.y_label)
            .x_label_formatter(&x_fmt)
            .y_label_formatter(&y_fmt)
            .label_style(("sans-serif", 14))
            .draw()?;
        series(&mut c, chart)?;
    } else {
        let mut c = builder.build_cartesian_2d(x0..x1, y0..y1)?;
        c.configure_mesh()
            .x_desc(&chart.x_label)
            .y_desc(&chart.y_label)
            .y_label_formatter(&y_fmt)
            .label_style(("sans-serif", 14))
            .draw()?;
        series(&mut c, chart)?;
    }
    Ok(())
}

fn series<'a, X>(
    c: &mut ChartContext<'a, BitMapBackend<'a>, Cartesian2d<X, plotters::coord::types::RangedCoordf64>>,
    chart: &Chart,
) -> Result<(), Box<dyn std::error::Error>>
where
    X: Ranged<ValueType = f64>,
{
    for (i, l) in chart.lines.iter().enumerate() {
        let colour = COLOURS[i % COLOURS.len()];
        let pts: Vec<(f64, f64)> = thin(&l.points, 4000).into_iter().filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
        let style = ShapeStyle::from(&colour).stroke_width(2);
        let anno = if l.dashed { c.draw_series(DashedLineSeries::new(pts.clone(), 8, 6, style))? } else { c.draw_series(LineSeries::new(pts.clone(), style))? };
        if !l.label.is_empty() {
            anno.label(l.label.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2)));
        }
        if l.markers {
            c.draw_series(pts.iter().map(|p| Circle::new(*p, 4, colour.filled())))?;
        }
    }
    if chart.lines.iter().any(|l| !l.label.is_empty()) {
        c.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_png_with_text_and_lines() {
        let dir = std::env::temp_dir().join(format!("strata-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("t.png");
        let sine: Vec<(f64, f64)> = (0..500).map(|i| (i as f64 * 0.01, (i as f64 * 0.05).sin())).collect();
        let charts = [
            Chart::new("sine", "t (s)", "y", vec![Line::new("sin", sine), hline("target", 0.5, 0.0, 5.0)]),
            Chart { log_x: true, ..Chart::new("sweep", "K (Nm/rad)", "e", vec![Line::markers("e", vec![(100.0, 3.0), (1600.0, 1.0)])]) },
            Chart::new("empty", "x", "y", vec![]),
        ];
        write_png(&p, &charts, (800, 900)).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        // IHDR: width and height, big-endian.
        assert_eq!(u32::from_be_bytes(bytes[16..20].try_into().unwrap()), 800);
        assert_eq!(u32::from_be_bytes(bytes[20..24].try_into().unwrap()), 900);
        assert!(bytes.len() > 10_000, "suspiciously small: {} bytes", bytes.len());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
