//! The experiments' SVG figures, drawn with plotters: a grid of panels, each with line series
//! (optionally with ± error bars) or point series.

use std::path::Path;

use anyhow::anyhow;
use plotters::prelude::*;

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mark {
    /// Points joined by a line, with an error bar where a point has a spread.
    Line,
    /// Unjoined small points.
    Points,
}

/// One series of a panel.
#[derive(Debug, Clone)]
pub struct Series {
    /// Its legend entry ("" for none).
    pub label: String,
    /// Index into the palette.
    pub color: usize,
    /// Line or points.
    pub mark: Mark,
    /// (x, y, spread): the spread (≥ 0) draws an error bar y ± spread on a line series.
    pub points: Vec<(f64, f64, f64)>,
}

/// One panel.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub x_desc: String,
    pub y_desc: String,
    /// The y range (None: from the data, with a margin).
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

const PALETTE: [RGBColor; 4] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
];

fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// The range of `v` widened by 5 % (a unit around a single value); (0, 1) for none.
fn padded(mut lo: f64, mut hi: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 {
        lo -= 0.5f64.max(lo.abs() * 0.1);
        hi += 0.5f64.max(hi.abs() * 0.1);
    }
    let m = 0.05 * (hi - lo);
    (lo - m, hi + m)
}

/// Draws `panels` on a `rows` × `cols` grid into the SVG file `path` (`title` above them).
pub fn draw(
    path: &Path,
    title: &str,
    rows: usize,
    cols: usize,
    panels: &[Panel],
) -> anyhow::Result<()> {
    let size = (420 * cols as u32, 300 * rows as u32 + 40);
    let root = SVGBackend::new(path, size).into_drawing_area();
    let e = |e: DrawingAreaErrorKind<_>| anyhow!("{}: {e:?}", path.display());
    root.fill(&WHITE).map_err(e)?;
    let root = root
        .titled(title, ("sans-serif", 20))
        .map_err(|err| anyhow!("{}: {err:?}", path.display()))?;
    for (area, panel) in root.split_evenly((rows, cols)).iter().zip(panels) {
        draw_panel(area, panel).map_err(|err| anyhow!("{}: {err}", path.display()))?;
    }
    root.present()
        .map_err(|err| anyhow!("{}: {err:?}", path.display()))?;
    Ok(())
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    p: &Panel,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    let pts = || p.series.iter().flat_map(|s| s.points.iter());
    let (xlo, xhi) = pts().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), q| {
        (a.min(q.0), b.max(q.0))
    });
    let (ylo, yhi) = p.y_range.unwrap_or_else(|| {
        pts().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), q| {
            (a.min(q.1 - q.2), b.max(q.1 + q.2))
        })
    });
    let (xlo, xhi) = padded(xlo, xhi);
    let (ylo, yhi) = if p.y_range.is_some() {
        (ylo, yhi)
    } else {
        padded(ylo, yhi)
    };
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| format!("{}: {e:?}", p.title);
    let mut chart = ChartBuilder::on(area)
        .caption(&p.title, ("sans-serif", 15))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(56)
        .build_cartesian_2d(xlo..xhi, ylo..yhi)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(p.x_desc.as_str())
        .y_desc(p.y_desc.as_str())
        .light_line_style(WHITE)
        .draw()
        .map_err(err)?;
    let mut legend = false;
    for s in &p.series {
        let c = color(s.color);
        let anno = match s.mark {
            Mark::Line => {
                chart
                    .draw_series(s.points.iter().filter(|q| q.2 > 0.0).map(|q| {
                        ErrorBar::new_vertical(q.0, q.1 - q.2, q.1, q.1 + q.2, c.stroke_width(1), 6)
                    }))
                    .map_err(err)?;
                chart
                    .draw_series(
                        s.points
                            .iter()
                            .map(|q| Circle::new((q.0, q.1), 3, c.filled())),
                    )
                    .map_err(err)?;
                chart
                    .draw_series(LineSeries::new(
                        s.points.iter().map(|q| (q.0, q.1)),
                        c.stroke_width(2),
                    ))
                    .map_err(err)?
            }
            Mark::Points => chart
                .draw_series(
                    s.points
                        .iter()
                        .map(|q| Circle::new((q.0, q.1), 2, c.filled())),
                )
                .map_err(err)?,
        };
        if !s.label.is_empty() {
            legend = true;
            anno.label(s.label.as_str()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2))
            });
        }
    }
    if legend {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_figure_is_an_svg_with_its_titles_and_one_path_per_line() {
        let dir = std::env::temp_dir().join(format!("smtgps-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("f.svg");
        let series = |label: &str, color, ys: [f64; 3]| Series {
            label: label.into(),
            color,
            mark: Mark::Line,
            points: ys
                .iter()
                .enumerate()
                .map(|(i, y)| (i as f64 + 1.0, *y, 0.1))
                .collect(),
        };
        let panels = vec![
            Panel {
                title: "near task 1".into(),
                x_desc: "after task".into(),
                y_desc: "success".into(),
                y_range: Some((0.0, 1.0)),
                series: vec![
                    series("SMT-GPS", 0, [0.9, 0.8, 0.85]),
                    series("Policy1", 1, [0.9, 0.5, 0.2]),
                ],
            },
            Panel {
                title: "near task 2".into(),
                x_desc: "after task".into(),
                y_desc: "success".into(),
                y_range: None,
                series: vec![series("", 2, [0.1, 0.1, 0.1])],
            },
        ];
        draw(&path, "Fig. 4", 1, 2, &panels).unwrap();
        let svg = std::fs::read_to_string(&path).unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..40.min(svg.len())]);
        for text in [
            "Fig. 4",
            "near task 1",
            "near task 2",
            "SMT-GPS",
            "Policy1",
            "after task",
        ] {
            assert!(svg.contains(text), "{text} missing");
        }
        // Three lines (the third panel's constant one too) and their legend strokes.
        assert!(
            svg.matches("<polyline").count() >= 3,
            "{}",
            svg.matches("<polyline").count()
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
