//! PNG plots with plotters: line series over time and routes in the local plane.
//!
//! Lines are drawn in the order given, so the caller puts the reference it wants readable (the
//! truth) last, on top. The legend has its own column right of the plot, never over the data.

use plotters::prelude::*;

use crate::EvalError;

/// How a line is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    /// A coloured solid line (colours cycle over the series).
    Series,
    /// The reference the others are judged by (truth): black, drawn as given (last = on top).
    Truth,
    /// A level to read the series against (a floor, a bound): grey, dashed.
    Level,
}

/// One named line.
pub struct Line<'a> {
    /// Legend label.
    pub label: &'a str,
    /// (x, y) points.
    pub points: &'a [(f64, f64)],
    /// How it is drawn.
    pub style: Style,
}

impl<'a> Line<'a> {
    /// A coloured series.
    pub fn series(label: &'a str, points: &'a [(f64, f64)]) -> Self {
        Self {
            label,
            points,
            style: Style::Series,
        }
    }
}

const COLORS: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
];
const GREY: RGBColor = RGBColor(110, 110, 110);

/// Width of the legend column [px].
const LEGEND_W: u32 = 260;

fn bounds(lines: &[Line<'_>], equal_aspect: bool) -> (f64, f64, f64, f64) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for l in lines {
        for &(x, y) in l.points {
            if x.is_finite() && y.is_finite() {
                x0 = x0.min(x);
                x1 = x1.max(x);
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
    }
    if x0 > x1 {
        return (0.0, 1.0, 0.0, 1.0);
    }
    if equal_aspect {
        let span = (x1 - x0).max(y1 - y0).max(1e-9);
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        return (
            cx - span * 0.55,
            cx + span * 0.55,
            cy - span * 0.55,
            cy + span * 0.55,
        );
    }
    let pad = ((y1 - y0) * 0.05).max(1e-9);
    (x0, x1.max(x0 + 1e-9), y0 - pad, y1 + pad)
}

/// The colour and width of each line, series colours cycling over the series alone.
fn styles(lines: &[Line<'_>]) -> Vec<(RGBColor, u32)> {
    let mut k = 0;
    lines
        .iter()
        .map(|l| match l.style {
            Style::Truth => (BLACK, 2),
            Style::Level => (GREY, 1),
            Style::Series => {
                k += 1;
                (COLORS[(k - 1) % COLORS.len()], 2)
            }
        })
        .collect()
}

/// Writes a line chart to `path` (PNG). `equal_aspect` for routes (x east, y north).
pub fn line_chart(
    path: &str,
    title: &str,
    x_label: &str,
    y_label: &str,
    lines: &[Line<'_>],
    equal_aspect: bool,
) -> Result<(), EvalError> {
    let err = |e: &dyn std::fmt::Display| EvalError::Plot {
        path: path.to_string(),
        msg: e.to_string(),
    };
    let size = if equal_aspect {
        (900 + LEGEND_W, 900)
    } else {
        (1200 + LEGEND_W, 600)
    };
    let root = BitMapBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let root = root
        .titled(title, ("sans-serif", 22))
        .map_err(|e| err(&e))?;
    let (plot_area, legend_area) = root.split_horizontally(size.0 - LEGEND_W);
    let (x0, x1, y0, y1) = bounds(lines, equal_aspect);
    let mut chart = ChartBuilder::on(&plot_area)
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .draw()
        .map_err(|e| err(&e))?;
    let st = styles(lines);
    for (l, &(c, w)) in lines.iter().zip(&st) {
        let pts = l.points.iter().copied();
        let res = if l.style == Style::Level {
            chart
                .draw_series(DashedLineSeries::new(pts, 8, 6, c.stroke_width(w)))
                .map(|_| ())
        } else {
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(w)))
                .map(|_| ())
        };
        res.map_err(|e| err(&e))?;
    }
    // The legend column: one row per labelled line, in drawing order (an unlabelled line is
    // the second half of a labelled one, e.g. the lower bound of a ± level).
    let labelled = lines.iter().zip(&st).filter(|(l, _)| !l.label.is_empty());
    for (i, (l, &(c, w))) in labelled.enumerate() {
        let y = 40 + 26 * i as i32;
        let seg = vec![(10, y), (40, y)];
        let drawn = if l.style == Style::Level {
            legend_area
                .draw(&PathElement::new(vec![(10, y), (18, y)], c.stroke_width(w)))
                .and_then(|_| {
                    legend_area.draw(&PathElement::new(vec![(24, y), (32, y)], c.stroke_width(w)))
                })
        } else {
            legend_area.draw(&PathElement::new(seg, c.stroke_width(w)))
        };
        drawn.map_err(|e| err(&e))?;
        legend_area
            .draw(&Text::new(
                l.label.to_string(),
                (48, y - 8),
                ("sans-serif", 15).into_font(),
            ))
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Series colours cycle over the series alone; the truth is black and the levels grey
    /// whatever their position, so a figure's colours do not shift with its references.
    #[test]
    fn references_do_not_take_series_colours() {
        let p = [(0.0, 0.0)];
        let lines = [
            Line::series("a", &p),
            Line {
                label: "floor",
                points: &p,
                style: Style::Level,
            },
            Line::series("b", &p),
            Line {
                label: "truth",
                points: &p,
                style: Style::Truth,
            },
        ];
        let s = styles(&lines);
        assert_eq!(s[0].0, COLORS[0]);
        assert_eq!(s[1].0, GREY);
        assert_eq!(s[2].0, COLORS[1]);
        assert_eq!(s[3].0, BLACK);
    }
}
