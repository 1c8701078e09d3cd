//! PNG plots for evaluation and flight reports (plotters, bitmap backend, bundled DejaVu Sans).
//!
//! The plotting functions take plain data (no simulator or network types) so they can be
//! tested and reused on their own.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;
use plotters::style::FontStyle;

/// DejaVu Sans, bundled so that plots render text on machines without system fonts
/// (licence in `fonts/DejaVuSans-LICENSE.txt`).
static FONT: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bundled file is a valid TrueType font; a failure here would only lose labels.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// A plotting failure (file could not be written, or the backend failed).
#[derive(Debug, thiserror::Error)]
#[error("plot `{path}`: {message}")]
pub struct PlotError {
    /// The PNG being written.
    pub path: String,
    /// What the backend reported.
    pub message: String,
}

fn err(path: &Path, e: impl std::fmt::Display) -> PlotError {
    PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// One named curve of `(x, y)` points.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// Points in drawing order; non-finite points are skipped (e.g. a crashed evaluation).
    pub points: Vec<(f64, f64)>,
}

fn palette(i: usize) -> RGBColor {
    // Matlab's default line colours, as in the paper's figures.
    const C: [(u8, u8, u8); 7] = [
        (0, 114, 189),
        (217, 83, 25),
        (237, 177, 32),
        (126, 47, 142),
        (119, 172, 48),
        (77, 190, 238),
        (162, 20, 47),
    ];
    let (r, g, b) = C[i % C.len()];
    RGBColor(r, g, b)
}

fn padded_range(lo: f64, hi: f64) -> (f64, f64) {
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    let span = (hi - lo).abs().max(1e-9);
    (lo - 0.05 * span, hi + 0.05 * span)
}

/// A line chart with markers, one curve per series (e.g. lap time vs max TWR, paper Fig. 4).
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
) -> Result<(), PlotError> {
    register_font();
    let finite = || {
        series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|(x, y)| x.is_finite() && y.is_finite())
    };
    let (x0, x1) = finite().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (x, _)| {
        (a.min(*x), b.max(*x))
    });
    let (y0, y1) = finite().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), (_, y)| {
        (a.min(*y), b.max(*y))
    });
    let (x0, x1) = padded_range(x0, x1);
    let (y0, y1) = padded_range(y0, y1);

    let root = BitMapBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(path, e))?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc(y_label)
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| err(path, e))?;
    for (i, s) in series.iter().enumerate() {
        let color = palette(i);
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
            .map_err(|e| err(path, e))?
            .label(s.name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        // Markers only on sparse curves (grids); dense ones (trajectories) are lines.
        if pts.len() <= 60 {
            chart
                .draw_series(pts.into_iter().map(|p| Circle::new(p, 4, color.filled())))
                .map_err(|e| err(path, e))?;
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(|e| err(path, e))?;
    root.present().map_err(|e| err(path, e))?;
    Ok(())
}

/// Grouped horizontal bars: one group per category (y axis, first at the top), one bar per
/// series in each group; `values[s][c]` is series `s` at category `c` (non-finite: no bar).
/// E.g. the crash rate of several policies under each perturbation.
pub fn bar_chart(
    path: &Path,
    title: &str,
    value_label: &str,
    categories: &[String],
    series_names: &[String],
    values: &[Vec<f64>],
) -> Result<(), PlotError> {
    register_font();
    if values.len() != series_names.len() || values.iter().any(|v| v.len() != categories.len()) {
        return Err(err(
            path,
            "bar chart: values do not match the categories and series",
        ));
    }
    let finite = values.iter().flatten().copied().filter(|v| v.is_finite());
    let (lo, hi) = finite.fold((0.0f64, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    let (x0, x1) = padded_range(lo, if hi > lo { hi } else { lo + 1.0 });
    let n = categories.len().max(1);
    let height = (120 + 26 * n * series_names.len().max(1)).clamp(400, 1600) as u32;
    let root = BitMapBackend::new(path, (900, height)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let cats = categories.to_vec();
    // category c sits at y = n - 1 - c, so the first category is at the top
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(170)
        .build_cartesian_2d(x0..x1, -0.5f64..(n as f64 - 0.5))
        .map_err(|e| err(path, e))?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .y_labels(n)
        .y_label_formatter(&|y| {
            let i = y.round();
            if (y - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < cats.len() {
                cats[cats.len() - 1 - i as usize].clone()
            } else {
                String::new()
            }
        })
        .x_desc(value_label)
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(path, e))?;
    let k = series_names.len().max(1) as f64;
    let width = 0.8 / k;
    for (si, (name, vals)) in series_names.iter().zip(values).enumerate() {
        let color = palette(si);
        let bars = vals
            .iter()
            .enumerate()
            .filter(|(_, v)| v.is_finite())
            .map(|(c, v)| {
                let y = (n - 1 - c) as f64 + 0.4 - (si as f64 + 1.0) * width;
                Rectangle::new([(0.0, y), (*v, y + width * 0.9)], color.filled())
            });
        chart
            .draw_series(bars)
            .map_err(|e| err(path, e))?
            .label(name.clone())
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], color.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| err(path, e))?;
    root.present().map_err(|e| err(path, e))?;
    Ok(())
}

/// A gate seen from above: a segment of length `width` through `(x, y)`, perpendicular to
/// the pass direction `yaw` (rad, from world +x, counter-clockwise).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GateGlyph {
    /// Gate centre x, m.
    pub x: f64,
    /// Gate centre y, m.
    pub y: f64,
    /// Pass direction, rad.
    pub yaw: f64,
    /// Opening width, m.
    pub width: f64,
}

/// Map a speed to a blue (slow) .. red (fast) colour.
fn speed_color(v: f64, v_min: f64, v_max: f64) -> RGBColor {
    let t = ((v - v_min) / (v_max - v_min).max(1e-9)).clamp(0.0, 1.0);
    let c = ViridisRGB::get_color(t);
    RGBColor(c.0, c.1, c.2)
}

/// Top view of a track with its gates and a flown path coloured by speed (paper Fig. 6, left).
///
/// `path_xyv` holds `(x, y, speed)` samples in m, m, m/s; a break in the path is a sample with a
/// non-finite speed.
pub fn track_top_view(
    path: &Path,
    title: &str,
    gates: &[GateGlyph],
    path_xyv: &[(f64, f64, f64)],
) -> Result<(), PlotError> {
    register_font();
    let xs = gates
        .iter()
        .map(|g| (g.x, g.y))
        .chain(path_xyv.iter().map(|p| (p.0, p.1)))
        .filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for (x, y) in xs {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    // Equal axis scales: pad the shorter side.
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let half = ((x1 - x0).max(y1 - y0) / 2.0 + 1.5).max(1.0);
    let (x0, x1, y0, y1) = if half.is_finite() {
        (cx - half, cx + half, cy - half, cy + half)
    } else {
        (-10.0, 10.0, -10.0, 10.0)
    };
    let speeds = path_xyv.iter().map(|p| p.2).filter(|v| v.is_finite());
    let v_min = speeds.clone().fold(f64::INFINITY, f64::min);
    let v_max = speeds.fold(f64::NEG_INFINITY, f64::max);

    let root = BitMapBackend::new(path, (820, 760)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(path, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("{title}  (speed {v_min:.1} .. {v_max:.1} m/s, blue -> yellow)"),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| err(path, e))?;
    chart
        .configure_mesh()
        .x_desc("x [m]")
        .y_desc("y [m]")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(path, e))?;
    let segments = path_xyv
        .windows(2)
        .filter(|w| w[0].2.is_finite() && w[1].2.is_finite());
    chart
        .draw_series(segments.map(|w| {
            PathElement::new(
                vec![(w[0].0, w[0].1), (w[1].0, w[1].1)],
                speed_color(w[0].2, v_min, v_max).stroke_width(3),
            )
        }))
        .map_err(|e| err(path, e))?;
    for (i, g) in gates.iter().enumerate() {
        let (s, c) = g.yaw.sin_cos();
        let h = g.width / 2.0;
        // The opening spans the gate's local y axis: (-sin, cos) * h around the centre.
        let a = (g.x - s * h, g.y + c * h);
        let b = (g.x + s * h, g.y - c * h);
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![a, b],
                BLACK.stroke_width(5),
            )))
            .map_err(|e| err(path, e))?;
        let arrow = (g.x + c * 0.8, g.y + s * 0.8);
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(g.x, g.y), arrow],
                RED.stroke_width(2),
            )))
            .map_err(|e| err(path, e))?;
        chart
            .draw_series(std::iter::once(Text::new(
                format!("{}", i + 1),
                (g.x + 0.4, g.y + 0.4),
                ("sans-serif", 18),
            )))
            .map_err(|e| err(path, e))?;
    }
    root.present().map_err(|e| err(path, e))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_png_files_with_finite_and_missing_points() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("lap.png");
        line_chart(
            &p,
            "lap time",
            "TWR",
            "s",
            &[
                Series {
                    name: "a".into(),
                    points: vec![(1.6, 9.0), (3.0, f64::NAN), (4.5, 5.3)],
                },
                Series {
                    name: "b".into(),
                    points: vec![],
                },
            ],
        )
        .unwrap();
        assert!(std::fs::read(&p).unwrap().starts_with(b"\x89PNG"));
        let q = dir.path().join("top.png");
        let gates = [GateGlyph {
            x: 1.0,
            y: 2.0,
            yaw: 0.5,
            width: 1.5,
        }];
        track_top_view(
            &q,
            "t",
            &gates,
            &[(0.0, 0.0, 1.0), (1.0, 1.0, 5.0), (2.0, 0.0, f64::NAN)],
        )
        .unwrap();
        assert!(std::fs::read(&q).unwrap().starts_with(b"\x89PNG"));
    }

    #[test]
    fn bar_chart_writes_a_png_and_rejects_mismatched_data() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bars.png");
        let cats: Vec<String> = ["nominal", "mass +10%", "latency"]
            .map(String::from)
            .to_vec();
        let names = vec!["a".to_string(), "b".to_string()];
        bar_chart(
            &p,
            "t",
            "x",
            &cats,
            &names,
            &[vec![0.0, 7.1, f64::NAN], vec![-1.0, 2.0, 3.0]],
        )
        .unwrap();
        assert!(std::fs::metadata(&p).unwrap().len() > 1000);
        assert!(bar_chart(&p, "t", "x", &cats, &names, &[vec![0.0; 3]]).is_err());
    }

    #[test]
    fn unwritable_path_is_an_error_not_a_panic() {
        let r = line_chart(
            Path::new("/nonexistent-dir/x.png"),
            "t",
            "x",
            "y",
            &[Series {
                name: "a".into(),
                points: vec![(0.0, 1.0), (1.0, 2.0)],
            }],
        );
        assert!(r.is_err());
    }
}
