//! Line plots to PNG: one or more charts stacked vertically, each with named curves
//! (solid or dashed), drawn with `plotters` into an RGB buffer and encoded with `image`.
//!
//! The evaluations use it for the paper's figures (estimated pose against ground truth,
//! point deviation per frame and per point); `facetrack track` can reuse it for pose and
//! animation curves: build a [`Figure`] of [`Chart`]s of [`Curve`]s and call
//! [`write_png`].
//!
//! **Text.** Titles, axis labels, tick labels and legends need a TrueType font. The first
//! of `FACETRACK_FONT` (a `.ttf` path) and [`FONT_PATHS`] that exists is loaded once
//! (`tools/setup` installs Debian's fonts-dejavu-core, which provides the first one). With
//! no font found, the plot is still written, without any text, and
//! [`PlotInfo::text`] is false so that the caller can say so.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use thiserror::Error;

/// TrueType fonts tried in order after `FACETRACK_FONT` (Debian's fonts-dejavu-core
/// first).
pub const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

/// Font family name the loaded font is registered under.
const FAMILY: &str = "sans-serif";

/// Errors writing a plot.
#[derive(Debug, Error)]
pub enum PlotError {
    /// The figure cannot be drawn as asked.
    #[error("plot {path}: {message}")]
    Invalid {
        /// The output file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// Drawing failed.
    #[error("plot {path}: drawing failed: {message}")]
    Draw {
        /// The output file.
        path: PathBuf,
        /// The backend's message.
        message: String,
    },
    /// The PNG could not be written.
    #[error("plot {path}: cannot write the PNG: {message}")]
    Write {
        /// The output file.
        path: PathBuf,
        /// Why.
        message: String,
    },
}

/// One curve: points `(x, y)` in drawing order. Non-finite points are skipped (the line
/// is broken there).
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    /// Legend label.
    pub name: String,
    /// The points.
    pub points: Vec<(f64, f64)>,
    /// Dashed line (the paper draws estimates dashed, ground truth solid).
    pub dashed: bool,
    /// Colour index into a fixed palette (curves with the same index share a colour).
    pub colour: usize,
}

impl Curve {
    /// A solid curve.
    pub fn solid(name: impl Into<String>, points: Vec<(f64, f64)>, colour: usize) -> Self {
        Self {
            name: name.into(),
            points,
            dashed: false,
            colour,
        }
    }

    /// A dashed curve.
    pub fn dashed(name: impl Into<String>, points: Vec<(f64, f64)>, colour: usize) -> Self {
        Self {
            dashed: true,
            ..Self::solid(name, points, colour)
        }
    }
}

/// One chart (a panel of a figure).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Chart {
    /// Title above the chart.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis.
    pub y_label: String,
    /// The curves.
    pub curves: Vec<Curve>,
}

/// A figure: charts stacked top to bottom, sharing the image.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// The charts.
    pub charts: Vec<Chart>,
}

/// What [`write_png`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct PlotInfo {
    /// The file written.
    pub path: PathBuf,
    /// Whether text was drawn (false: no font found, see the module doc).
    pub text: bool,
}

/// Colour `i` of the palette.
fn palette(i: usize) -> RGBColor {
    const P: [RGBColor; 6] = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
        RGBColor(90, 90, 90),
    ];
    P[i % P.len()]
}

/// The font, loaded and registered once: `Some(path)` when found.
fn font() -> Option<&'static Path> {
    static FONT: OnceLock<Option<PathBuf>> = OnceLock::new();
    FONT.get_or_init(|| {
        let env = std::env::var_os("FACETRACK_FONT").map(PathBuf::from);
        let candidates = env.into_iter().chain(FONT_PATHS.iter().map(PathBuf::from));
        for p in candidates {
            let Ok(bytes) = std::fs::read(&p) else {
                continue;
            };
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font(FAMILY, FontStyle::Normal, bytes).is_ok() {
                return Some(p);
            }
        }
        None
    })
    .as_deref()
}

/// The path of the font used for text, if one was found (loads it on first call).
pub fn font_path() -> Option<PathBuf> {
    font().map(Path::to_path_buf)
}

/// Writes `fig` to `path` as a PNG of `fig.width × fig.height`, with text if a font is
/// found (see the module doc).
pub fn write_png(path: &Path, fig: &Figure) -> Result<PlotInfo, PlotError> {
    write_png_with(path, fig, font().is_some())
}

/// As [`write_png`], drawing text only if `text` (and a font is registered).
pub fn write_png_with(path: &Path, fig: &Figure, text: bool) -> Result<PlotInfo, PlotError> {
    let invalid = |message: String| PlotError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    if fig.charts.is_empty() {
        return Err(invalid("the figure has no charts".into()));
    }
    let min_h = 60 * fig.charts.len() as u32;
    if fig.width < 100 || fig.height < min_h || fig.width > 8192 || fig.height > 8192 {
        return Err(invalid(format!(
            "size {}x{}: width must be 100..=8192 and height {min_h}..=8192 for {} charts",
            fig.width,
            fig.height,
            fig.charts.len()
        )));
    }
    let text = text && font().is_some();
    let mut buf = vec![255u8; fig.width as usize * fig.height as usize * 3];
    {
        let root =
            BitMapBackend::with_buffer(&mut buf, (fig.width, fig.height)).into_drawing_area();
        let draw_err = |e: &dyn std::fmt::Display| PlotError::Draw {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        root.fill(&WHITE).map_err(|e| draw_err(&e))?;
        let areas = root.split_evenly((fig.charts.len(), 1));
        for (area, chart) in areas.iter().zip(&fig.charts) {
            draw_chart(area, chart, text).map_err(|e| draw_err(&e))?;
        }
        root.present().map_err(|e| draw_err(&e))?;
    }
    // Through a partial file renamed when complete: a plot under its name is whole.
    let partial = crate::io::partial_path(path);
    image::save_buffer_with_format(
        &partial,
        &buf,
        fig.width,
        fig.height,
        image::ExtendedColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .and_then(|()| std::fs::rename(&partial, path).map_err(image::ImageError::IoError))
    .map_err(|e| PlotError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(PlotInfo {
        path: path.to_path_buf(),
        text,
    })
}

/// Data range of the chart's finite points, padded; a unit range when empty or flat.
fn ranges(chart: &Chart) -> ((f64, f64), (f64, f64)) {
    let mut x = (f64::INFINITY, f64::NEG_INFINITY);
    let mut y = x;
    for p in chart.curves.iter().flat_map(|c| &c.points) {
        if p.0.is_finite() && p.1.is_finite() {
            x = (x.0.min(p.0), x.1.max(p.0));
            y = (y.0.min(p.1), y.1.max(p.1));
        }
    }
    let fix = |r: (f64, f64), pad: f64| {
        if !(r.0.is_finite() && r.1.is_finite()) {
            (0.0, 1.0)
        } else if r.1 - r.0 < 1e-9 {
            (r.0 - 0.5, r.1 + 0.5)
        } else {
            let m = (r.1 - r.0) * pad;
            (r.0 - m, r.1 + m)
        }
    };
    (fix(x, 0.0), fix(y, 0.08))
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;
type DrawResult =
    Result<(), DrawingAreaErrorKind<<BitMapBackend<'static> as DrawingBackend>::ErrorType>>;

fn draw_chart(area: &Area<'_>, chart: &Chart, text: bool) -> DrawResult {
    let ((x0, x1), (y0, y1)) = ranges(chart);
    let mut builder = ChartBuilder::on(area);
    builder.margin(8);
    if text {
        builder
            .caption(&chart.title, (FAMILY, 16))
            .x_label_area_size(34)
            .y_label_area_size(52);
    } else {
        builder.x_label_area_size(6).y_label_area_size(6);
    }
    let mut ctx = builder.build_cartesian_2d(x0..x1, y0..y1)?;
    {
        let mut mesh = ctx.configure_mesh();
        mesh.light_line_style(RGBColor(235, 235, 235));
        if text {
            mesh.x_desc(&chart.x_label)
                .y_desc(&chart.y_label)
                .label_style((FAMILY, 12));
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw()?;
    }
    for c in &chart.curves {
        let colour = palette(c.colour);
        let style = colour.stroke_width(2);
        // Finite runs as separate polylines.
        let mut runs: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
        for &p in &c.points {
            if p.0.is_finite() && p.1.is_finite() {
                if let Some(r) = runs.last_mut() {
                    r.push(p);
                }
            } else if runs.last().is_some_and(|r| !r.is_empty()) {
                runs.push(Vec::new());
            }
        }
        let mut first = true;
        for run in runs.into_iter().filter(|r| !r.is_empty()) {
            let series = if c.dashed {
                ctx.draw_series(DashedLineSeries::new(run, 6, 4, style))?
            } else {
                ctx.draw_series(LineSeries::new(run, style))?
            };
            if text && first {
                let name = c.name.clone();
                series.label(name).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
                });
            }
            first = false;
        }
    }
    if text && chart.curves.iter().any(|c| !c.points.is_empty()) {
        ctx.configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(RGBColor(180, 180, 180))
            .label_font((FAMILY, 12))
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figure() -> Figure {
        let xs: Vec<f64> = (0..50).map(f64::from).collect();
        Figure {
            width: 400,
            height: 300,
            charts: vec![
                Chart {
                    title: "sines".into(),
                    x_label: "frame".into(),
                    y_label: "deg".into(),
                    curves: vec![
                        Curve::solid(
                            "truth",
                            xs.iter().map(|&x| (x, (x / 8.0).sin())).collect(),
                            0,
                        ),
                        Curve::dashed(
                            "estimate",
                            xs.iter()
                                .map(|&x| {
                                    (
                                        x,
                                        if x == 20.0 {
                                            f64::NAN
                                        } else {
                                            (x / 8.0).sin() + 0.1
                                        },
                                    )
                                })
                                .collect(),
                            0,
                        ),
                    ],
                },
                Chart::default(),
            ],
        }
    }

    #[test]
    fn writes_a_png_of_the_asked_size() {
        let dir = std::env::temp_dir().join(format!("facetrack-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for text in [true, false] {
            let p = dir.join(format!("fig-{text}.png"));
            let info = write_png_with(&p, &figure(), text).unwrap();
            assert_eq!(info.text, text && font_path().is_some());
            let img = image::open(&p).unwrap().to_rgb8();
            assert_eq!(img.dimensions(), (400, 300));
            // Something was drawn: not all white. The estimate's colour (palette 0) is there.
            assert!(img.pixels().any(|px| px.0 == [31, 119, 180]));
        }
    }

    #[test]
    fn bad_figures_are_errors() {
        let p = Path::new("/nonexistent-dir/x.png");
        let mut f = figure();
        f.width = 10;
        let e = write_png(p, &f).unwrap_err();
        assert!(e.to_string().contains("size 10x300"), "{e}");
        f.charts.clear();
        assert!(write_png(p, &f)
            .unwrap_err()
            .to_string()
            .contains("no charts"));
        let e = write_png(p, &figure()).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("plot /nonexistent-dir/x.png: cannot write"),
            "{e}"
        );
    }
}
