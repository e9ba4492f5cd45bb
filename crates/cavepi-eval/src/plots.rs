//! PNG plots of a mission.

use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
static REGISTER: Once = Once::new();

pub(crate) fn register_font() {
    REGISTER.call_once(|| {
        // the font is embedded: a failure here is a build defect, not a user error
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// A plotting failure (I/O or drawing).
#[derive(Debug, thiserror::Error)]
#[error("plot {file}: {message}")]
pub struct PlotError {
    /// The output file.
    pub file: String,
    /// What went wrong.
    pub message: String,
}

fn perr<E: std::fmt::Display>(file: &Path) -> impl Fn(E) -> PlotError + '_ {
    move |e| PlotError { file: file.display().to_string(), message: e.to_string() }
}

/// Draws the legend and writes the file: the common end of every plot.
fn finish<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    mut chart: ChartContext<'a, DB, CT>,
    root: DrawingArea<DB, plotters::coord::Shift>,
    file: &Path,
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .draw()
        .map_err(perr(file))?;
    root.present().map_err(perr(file))
}

/// One named series of (x, y) points.
pub struct Series<'a> {
    /// Legend label.
    pub label: &'a str,
    /// The points.
    pub points: &'a [(f64, f64)],
    /// RGB colour.
    pub color: (u8, u8, u8),
}

/// The axis range of `points`: their finite span padded by 5 % each side (a unit span around
/// a constant, (0, 1) for none).
pub fn axis_range(points: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in points {
        if p.is_finite() {
            lo = lo.min(p);
            hi = hi.max(p);
        }
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        return (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// A time-series plot with one or more series; `shade` marks x-intervals (e.g. line lost).
pub fn time_series(
    file: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    shade: &[(f64, f64)],
) -> Result<(), PlotError> {
    register_font();
    let root = BitMapBackend::new(file, (1000, 500)).into_drawing_area();
    root.fill(&WHITE).map_err(perr(file))?;
    let (x0, x1) = axis_range(series.iter().flat_map(|s| s.points.iter().map(|p| p.0)));
    let (y0, y1) = axis_range(series.iter().flat_map(|s| s.points.iter().map(|p| p.1)));
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(perr(file))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(perr(file))?;
    for &(a, b) in shade {
        chart
            .draw_series(std::iter::once(Rectangle::new([(a, y0), (b, y1)], RGBColor(255, 215, 215).filled())))
            .map_err(perr(file))?;
    }
    for s in series {
        let c = RGBColor(s.color.0, s.color.1, s.color.2);
        chart
            .draw_series(LineSeries::new(s.points.iter().copied(), c.stroke_width(2)))
            .map_err(perr(file))?
            .label(s.label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    finish(chart, root, file)
}

/// A wall segment in the top view: ((north, east), (north, east)), m.
pub type WallSegment = ((f64, f64), (f64, f64));

/// What the top-view plot shows, in (north, east) metres.
pub struct TopView<'a> {
    /// Title.
    pub title: &'a str,
    /// The caveline (closed lines should repeat their first point at the end).
    pub line: &'a [(f64, f64)],
    /// Wall segments.
    pub walls: &'a [WallSegment],
    /// The vehicle's path (the down camera's optical centre).
    pub path: &'a [(f64, f64)],
    /// Where the mission started.
    pub start: (f64, f64),
    /// Where the line was lost.
    pub lost: &'a [(f64, f64)],
}

/// A top view with east to the right and north up, equal scales.
pub fn top_view(file: &Path, v: &TopView) -> Result<(), PlotError> {
    register_font();
    let all_e = v.line.iter().chain(v.path).map(|p| p.1).chain(v.walls.iter().flat_map(|w| [w.0 .1, w.1 .1]));
    let all_n = v.line.iter().chain(v.path).map(|p| p.0).chain(v.walls.iter().flat_map(|w| [w.0 .0, w.1 .0]));
    let (e0, e1) = axis_range(all_e);
    let (n0, n1) = axis_range(all_n);
    // equal scale: pad the shorter side
    let (w_m, h_m) = (e1 - e0, n1 - n0);
    let side = w_m.max(h_m);
    let (ec, nc) = (0.5 * (e0 + e1), 0.5 * (n0 + n1));
    let (e0, e1, n0, n1) = (ec - side / 2.0, ec + side / 2.0, nc - side / 2.0, nc + side / 2.0);
    let root = BitMapBackend::new(file, (800, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(perr(file))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(v.title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(e0..e1, n0..n1)
        .map_err(perr(file))?;
    chart
        .configure_mesh()
        .x_desc("east [m]")
        .y_desc("north [m]")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(perr(file))?;
    for w in v.walls {
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(w.0 .1, w.0 .0), (w.1 .1, w.1 .0)],
                BLACK.stroke_width(3),
            )))
            .map_err(perr(file))?;
    }
    let red = RGBColor(210, 30, 30);
    chart
        .draw_series(LineSeries::new(v.line.iter().map(|p| (p.1, p.0)), red.stroke_width(3)))
        .map_err(perr(file))?
        .label("caveline")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], red.stroke_width(3)));
    let blue = RGBColor(30, 80, 200);
    chart
        .draw_series(LineSeries::new(v.path.iter().map(|p| (p.1, p.0)), blue.stroke_width(1)))
        .map_err(perr(file))?
        .label("path (down camera)")
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], blue.stroke_width(2)));
    let green = RGBColor(20, 150, 40);
    chart
        .draw_series(std::iter::once(Circle::new((v.start.1, v.start.0), 7, green.filled())))
        .map_err(perr(file))?
        .label("start")
        .legend(move |(x, y)| Circle::new((x + 10, y), 5, green.filled()));
    let orange = RGBColor(240, 140, 0);
    chart
        .draw_series(v.lost.iter().map(|p| Cross::new((p.1, p.0), 7, orange.stroke_width(3))))
        .map_err(perr(file))?
        .label("line lost")
        .legend(move |(x, y)| Cross::new((x + 10, y), 5, orange.stroke_width(2)));
    finish(chart, root, file)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_pngs() {
        let dir = std::env::temp_dir().join(format!("cavepi-eval-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let pts: Vec<(f64, f64)> = (0..100).map(|i| (i as f64 * 0.1, (i as f64 * 0.1).sin())).collect();
        let f = dir.join("ts.png");
        time_series(&f, "t", "t [s]", "y", &[Series { label: "sin", points: &pts, color: (0, 0, 200) }], &[(1.0, 2.0)])
            .unwrap();
        assert!(std::fs::metadata(&f).unwrap().len() > 1000);
        let f2 = dir.join("top.png");
        let line = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 0.0)];
        top_view(
            &f2,
            &TopView {
                title: "x",
                line: &line,
                walls: &[((0.0, 0.0), (2.0, 0.0))],
                path: &pts,
                start: (0.0, 0.0),
                lost: &[(0.5, 0.5)],
            },
        )
        .unwrap();
        let bytes = std::fs::read(&f2).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        std::fs::remove_dir_all(&dir).ok();
    }
}
