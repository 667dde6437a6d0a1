//! The training loss curve (`loss_curve.png` in a run folder): training and validation loss per epoch,
//! and the validation angle error on a second axis panel, read from the run's `metrics.jsonl`.

use std::path::Path;

use plotters::prelude::*;

use crate::error::EvalError;
use crate::plot::register_font;
use crate::predictions::write_atomic;

/// Figure size in pixels.
const SIZE: (u32, u32) = (900, 420);

/// One epoch's numbers as `metrics.jsonl` holds them (other fields are ignored).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
pub struct EpochPoint {
    /// Epoch, 1-based.
    pub epoch: usize,
    /// Mean training loss.
    pub loss: f64,
    /// Validation loss.
    pub val_loss: f64,
    /// Validation mean angle error, degrees (NaN when nothing was matched).
    #[serde(default, deserialize_with = "nan_when_null")]
    pub val_angle_error_deg: f64,
}

fn nan_when_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    let value: Option<f64> = serde::Deserialize::deserialize(d)?;
    Ok(value.unwrap_or(f64::NAN))
}

/// Reads `metrics.jsonl`; a malformed line is an error naming the file and the line.
pub fn read_metrics(path: &Path) -> Result<Vec<EpochPoint>, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|source| EvalError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, line)| {
            serde_json::from_str(line).map_err(|e| EvalError::Plot {
                path: path.to_path_buf(),
                message: format!("line {}: {e}", i + 1),
            })
        })
        .collect()
}

/// Draws the loss curve of `metrics` (a `metrics.jsonl`) into `png` (atomically).
pub fn write_loss_curve(metrics: &Path, png: &Path) -> Result<(), EvalError> {
    let points = read_metrics(metrics)?;
    register_font();
    let mut pixels = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, SIZE).into_drawing_area();
        draw(root, &points).map_err(|message| EvalError::Plot {
            path: png.to_path_buf(),
            message,
        })?;
    }
    let image = image::RgbImage::from_raw(SIZE.0, SIZE.1, pixels).expect("buffer is w * h * 3");
    let mut bytes = Vec::new();
    image
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .map_err(|e| EvalError::Plot {
            path: png.to_path_buf(),
            message: e.to_string(),
        })?;
    write_atomic(png, &bytes)
}

fn draw<B: DrawingBackend>(
    root: DrawingArea<B, plotters::coord::Shift>,
    points: &[EpochPoint],
) -> Result<(), String> {
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let (left, right) = root.split_horizontally(SIZE.0 / 2);
    let last_epoch = points.iter().map(|p| p.epoch).max().unwrap_or(1).max(2) as f64;
    let series = |f: fn(&EpochPoint) -> f64| -> Vec<(f64, f64)> {
        points
            .iter()
            .map(|p| (p.epoch as f64, f(p)))
            .filter(|(_, v)| v.is_finite())
            .collect()
    };
    panel(
        &left,
        "loss",
        last_epoch,
        1e-6,
        &[
            ("train", series(|p| p.loss), BLUE),
            ("validation", series(|p| p.val_loss), RED),
        ],
    )?;
    panel(
        &right,
        "validation angle error (deg)",
        last_epoch,
        1.0,
        &[("", series(|p| p.val_angle_error_deg), GREEN)],
    )?;
    root.present().map_err(|e| e.to_string())
}

/// A curve of a panel: legend label (empty: none), (epoch, value) points, colour.
type LabelledLine<'a> = (&'a str, Vec<(f64, f64)>, RGBColor);

/// One chart: epochs 1..`last_epoch` on x, 0 to 1.05 x the largest value (at least `y_floor`) on y, a
/// line per curve; curves with a non-empty label get a legend entry.
fn panel<B: DrawingBackend>(
    area: &DrawingArea<B, plotters::coord::Shift>,
    caption: &str,
    last_epoch: f64,
    y_floor: f64,
    curves: &[LabelledLine],
) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<B::ErrorType>| e.to_string();
    let y_max = curves
        .iter()
        .flat_map(|(_, points, _)| points.iter().map(|p| p.1))
        .fold(0.0, f64::max)
        .max(y_floor)
        * 1.05;
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(45)
        .build_cartesian_2d(1.0..last_epoch, 0.0..y_max)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("epoch")
        .label_style(("sans-serif", 12))
        .draw()
        .map_err(err)?;
    for (label, points, colour) in curves {
        let drawn = chart
            .draw_series(LineSeries::new(points.clone(), colour.stroke_width(2)))
            .map_err(err)?;
        if !label.is_empty() {
            let colour = *colour;
            drawn
                .label(*label)
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour));
        }
    }
    if curves.iter().any(|(label, _, _)| !label.is_empty()) {
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 12))
            .background_style(WHITE)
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
    fn loss_curve_is_drawn_from_metrics_lines() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let metrics = dir.path().join("metrics.jsonl");
        std::fs::write(
            &metrics,
            "{\"epoch\":1,\"loss\":10.0,\"val_loss\":11.0,\"val_angle_error_deg\":80.0,\"lr\":1e-4}\n\
             {\"epoch\":2,\"loss\":6.0,\"val_loss\":7.0,\"val_angle_error_deg\":null}\n\
             {\"epoch\":3,\"loss\":3.0,\"val_loss\":4.5,\"val_angle_error_deg\":20.0}\n",
        )
        .expect("write");
        let points = read_metrics(&metrics).expect("parses");
        assert_eq!(points.len(), 3);
        assert!(points[1].val_angle_error_deg.is_nan());
        let png = dir.path().join("loss_curve.png");
        write_loss_curve(&metrics, &png).expect("draws");
        let image = image::open(&png).expect("decodes").to_rgb8();
        assert_eq!(image.dimensions(), SIZE);
        for colour in [[0, 0, 255], [255, 0, 0], [0, 255, 0]] {
            assert!(
                image.pixels().any(|p| p.0 == colour),
                "{colour:?} curve drawn"
            );
        }
    }

    #[test]
    fn a_malformed_metrics_line_is_named() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let metrics = dir.path().join("metrics.jsonl");
        std::fs::write(
            &metrics,
            "{\"epoch\":1,\"loss\":1,\"val_loss\":1}\nnot json\n",
        )
        .expect("write");
        let err = read_metrics(&metrics).expect_err("malformed");
        assert!(
            err.to_string().contains("metrics.jsonl") && err.to_string().contains("line 2"),
            "{err}"
        );
    }
}
