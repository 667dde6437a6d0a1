//! Fig. 5 / Fig. 6 with plotters: mean angle error against visibility rank, one curve per report, as
//! PNG and SVG. Text uses DejaVu Sans embedded in the binary (`assets/DejaVuSans.ttf`, Bitstream Vera
//! licence in `assets/DejaVuSans-LICENSE.txt`), registered with plotters' ab_glyph backend, so no system
//! font is needed.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::error::EvalError;
use crate::paper::RankPoint;
use crate::predictions::write_atomic;

/// The embedded font's bytes.
static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
/// The family name the figures ask for.
const FAMILY: &str = "sans-serif";
/// Figure size in pixels (PNG) and user units (SVG).
const SIZE: (u32, u32) = (800, 500);

/// One curve: a label for the legend and its points `(rank, mean angle error deg, count)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Curve {
    /// Legend text (the report's name, e.g. a scenario).
    pub label: String,
    /// The points, rank ascending.
    pub points: Vec<RankPoint>,
}

/// What a figure shows.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// Title above the plot.
    pub title: String,
    /// Label of the x axis (which visibility ranks).
    pub x_label: String,
    /// The curves.
    pub curves: Vec<Curve>,
}

pub(crate) fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT)
            .map_err(|_| ())
            .expect("the embedded DejaVu Sans is a valid TrueType font");
    });
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// Draws the figure on any plotters backend.
fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    figure: &Figure,
) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let max_rank = figure
        .curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.0))
        .max()
        .unwrap_or(1)
        .max(2);
    let max_error = figure
        .curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.1))
        .fold(1.0_f64, f64::max)
        * 1.1;
    let mut chart = ChartBuilder::on(&root)
        .caption(&figure.title, (FAMILY, 22))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(60)
        .build_cartesian_2d(1f64..max_rank as f64, 0f64..max_error)
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_desc(&figure.x_label)
        .y_desc("mean angle error (deg)")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.0}"))
        .label_style((FAMILY, 14))
        .axis_desc_style((FAMILY, 16))
        .draw()
        .map_err(|e| e.to_string())?;
    for (i, curve) in figure.curves.iter().enumerate() {
        let color = COLORS[i % COLORS.len()];
        let points: Vec<(f64, f64)> = curve.points.iter().map(|p| (p.0 as f64, p.1)).collect();
        chart
            .draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))
            .map_err(|e| e.to_string())?
            .label(curve.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        chart
            .draw_series(points.iter().map(|&p| Circle::new(p, 3, color.filled())))
            .map_err(|e| e.to_string())?;
    }
    if !figure.curves.is_empty() {
        chart
            .configure_series_labels()
            .label_font((FAMILY, 14))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .map_err(|e| e.to_string())?;
    }
    root.present().map_err(|e| e.to_string())
}

/// Writes the figure as `<stem>.png` and `<stem>.svg` in `dir` (each through a temporary name).
///
/// # Errors
/// [`EvalError::Plot`] when drawing fails, [`EvalError::Io`] when a file cannot be written.
pub fn write_figure(dir: &Path, stem: &str, figure: &Figure) -> Result<(), EvalError> {
    register_font();
    let png_path = dir.join(format!("{stem}.png"));
    let svg_path = dir.join(format!("{stem}.svg"));
    let plot_error = |path: &Path, message: String| EvalError::Plot {
        path: path.to_path_buf(),
        message,
    };
    let mut pixels = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, SIZE).into_drawing_area();
        draw(root, figure).map_err(|m| plot_error(&png_path, m))?;
    }
    let image =
        image::RgbImage::from_raw(SIZE.0, SIZE.1, pixels).expect("buffer is width * height * 3");
    let mut png = Vec::new();
    image
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .map_err(|e| plot_error(&png_path, e.to_string()))?;
    write_atomic(&png_path, &png)?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        draw(root, figure).map_err(|m| plot_error(&svg_path, m))?;
    }
    write_atomic(&svg_path, svg.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_decode_as_images_with_a_curve_each() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let figure = Figure {
            title: "Fig. 5".into(),
            x_label: "rank by true visibility".into(),
            curves: vec![
                Curve {
                    label: "s1".into(),
                    points: vec![(1, 2.0, 4), (2, 3.0, 4), (3, 9.0, 2)],
                },
                Curve {
                    label: "s5".into(),
                    points: vec![(1, 1.0, 4), (2, 1.5, 4)],
                },
            ],
        };
        write_figure(dir.path(), "fig5", &figure).expect("write");
        let png = image::open(dir.path().join("fig5.png"))
            .expect("decodes")
            .to_rgb8();
        assert_eq!(png.dimensions(), SIZE);
        // both curve colours are drawn
        for color in &COLORS[..2] {
            assert!(
                png.pixels().any(|p| p.0 == [color.0, color.1, color.2]),
                "{color:?}"
            );
        }
        // text was rasterised: dark pixels exist beyond the black axes' few columns
        let dark = png
            .pixels()
            .filter(|p| p.0.iter().all(|&c| c < 100))
            .count();
        assert!(dark > 500, "{dark}");
        let svg = std::fs::read_to_string(dir.path().join("fig5.svg")).expect("svg");
        assert!(svg.starts_with("<svg") && svg.contains("Fig. 5") && svg.contains("s5"));
        assert!(svg.matches("<polyline").count() >= 2);
    }
}
