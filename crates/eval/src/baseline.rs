//! The classical baseline: each ground-truth box with a direction from PCA of the image edges inside it
//! (the moment / principal-axis method of the related work the paper cites).
//!
//! Per object: the RGB image is turned to luma (0-255), the 3x3 Sobel gradient magnitude is computed at
//! every pixel of the box (clipped to the image, its one-pixel border skipped), pixels whose magnitude is
//! at least [`PcaSettings::edge_fraction`] of the box's largest magnitude and at least
//! [`PcaSettings::min_magnitude`] are edge points, and the principal eigenvector of their covariance of
//! pixel coordinates, weighted by magnitude, is the direction. PCA gives an axis, not an arrow: the vector
//! is returned with dx >= 0 (dy > 0 when dx = 0), so a bottle's sign is right about half the time, as for
//! any method that sees no neck. With fewer than 2 edge points or an isotropic spread the box's long side
//! is used. The boxes and the classes are the ground truth (score 1, no `probs`, no `visibility`), so
//! only the angle metrics measure the method.

use detr_pose_dataset::coco::Dataset;
use image::GrayImage;

use crate::error::EvalError;
use crate::predictions::Detection;

/// Parameters of the PCA baseline.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PcaSettings {
    /// Edge points have a gradient magnitude of at least this fraction of the box's maximum (default 0.2).
    pub edge_fraction: f64,
    /// And at least this absolute Sobel magnitude on 0-255 luma (default 20), so flat boxes give no edges.
    pub min_magnitude: f64,
}

impl Default for PcaSettings {
    fn default() -> Self {
        Self {
            edge_fraction: 0.2,
            min_magnitude: 20.0,
        }
    }
}

/// Direction `[dx, dy]` (unit, image axes, dx >= 0) of the edges inside `bbox` `[x, y, w, h]` pixels.
pub fn pca_direction(gray: &GrayImage, bbox: [f64; 4], settings: &PcaSettings) -> [f64; 2] {
    let (width, height) = gray.dimensions();
    let long_side = if bbox[2] >= bbox[3] {
        [1.0, 0.0]
    } else {
        [0.0, 1.0]
    };
    let x0 = (bbox[0].floor().max(1.0)) as u32;
    let y0 = (bbox[1].floor().max(1.0)) as u32;
    let x1 = ((bbox[0] + bbox[2]).ceil() as u32).min(width.saturating_sub(1));
    let y1 = ((bbox[1] + bbox[3]).ceil() as u32).min(height.saturating_sub(1));
    let luma = |x: u32, y: u32| f64::from(gray.get_pixel(x, y).0[0]);
    let mut points = Vec::new();
    for y in y0..y1 {
        for x in x0..x1 {
            // Sobel: gx = [-1 0 1; -2 0 2; -1 0 1], gy its transpose.
            let gx = luma(x + 1, y - 1) + 2.0 * luma(x + 1, y) + luma(x + 1, y + 1)
                - luma(x - 1, y - 1)
                - 2.0 * luma(x - 1, y)
                - luma(x - 1, y + 1);
            let gy = luma(x - 1, y + 1) + 2.0 * luma(x, y + 1) + luma(x + 1, y + 1)
                - luma(x - 1, y - 1)
                - 2.0 * luma(x, y - 1)
                - luma(x + 1, y - 1);
            points.push((f64::from(x), f64::from(y), gx.hypot(gy)));
        }
    }
    let max = points.iter().map(|p| p.2).fold(0.0, f64::max);
    let threshold = (settings.edge_fraction * max).max(settings.min_magnitude);
    let edges: Vec<&(f64, f64, f64)> = points
        .iter()
        .filter(|p| p.2 >= threshold && p.2 > 0.0)
        .collect();
    if edges.len() < 2 {
        return long_side;
    }
    let total: f64 = edges.iter().map(|p| p.2).sum();
    let mx = edges.iter().map(|p| p.0 * p.2).sum::<f64>() / total;
    let my = edges.iter().map(|p| p.1 * p.2).sum::<f64>() / total;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for &&(x, y, w) in &edges {
        sxx += w * (x - mx) * (x - mx);
        sxy += w * (x - mx) * (y - my);
        syy += w * (y - my) * (y - my);
    }
    // Principal axis of [[sxx, sxy], [sxy, syy]]: angle = atan2(2 sxy, sxx - syy) / 2.
    if sxy.abs() < 1e-12 * (sxx + syy) && (sxx - syy).abs() < 1e-12 * (sxx + syy) {
        return long_side;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let (s, c) = angle.sin_cos();
    canonical([c, s])
}

/// The sign convention of PCA axes: dx >= 0, and dy > 0 when dx = 0.
fn canonical(v: [f64; 2]) -> [f64; 2] {
    if v[0] < 0.0 || (v[0] == 0.0 && v[1] < 0.0) {
        [-v[0], -v[1]]
    } else {
        v
    }
}

/// Runs the baseline over every annotated object of the dataset; `progress(done, total)` after each image.
///
/// # Errors
/// [`EvalError::Image`] naming an image that cannot be decoded.
pub fn pca_baseline(
    dataset: &Dataset,
    settings: &PcaSettings,
    mut progress: impl FnMut(usize, usize),
) -> Result<Vec<Detection>, EvalError> {
    let total = dataset.images().len();
    let mut detections = Vec::with_capacity(dataset.file.annotations.len());
    for (done, image) in dataset.images().iter().enumerate() {
        let objects = dataset.annotations_of(image.id);
        if !objects.is_empty() {
            let path = dataset.image_path(image);
            let gray = image::open(&path)
                .map_err(|e| EvalError::Image {
                    path: path.clone(),
                    message: e.to_string(),
                })?
                .to_luma8();
            for object in objects {
                detections.push(Detection {
                    image_id: image.id,
                    category_id: object.category_id,
                    bbox: object.bbox,
                    score: 1.0,
                    rotation: Some(pca_direction(&gray, object.bbox, settings)),
                    visibility: None,
                    polarity: None,
                    probs: None,
                    query: None,
                });
            }
        }
        progress(done + 1, total);
    }
    Ok(detections)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 200x160 image with a bright rectangle 90 x 24 px centred at (100, 80), long axis at `deg`
    /// (image axes, y down), on a dark background with a gentle gradient; returns it and its bbox.
    fn rectangle(deg: f64) -> (GrayImage, [f64; 4]) {
        let (s, c) = deg.to_radians().sin_cos();
        let (half_long, half_short) = (45.0, 12.0);
        let img = GrayImage::from_fn(200, 160, |x, y| {
            let (dx, dy) = (f64::from(x) - 100.0, f64::from(y) - 80.0);
            let along = dx * c + dy * s;
            let across = -dx * s + dy * c;
            let inside = along.abs() <= half_long && across.abs() <= half_short;
            image::Luma([if inside { 200 } else { 30 + (x / 20) as u8 }])
        });
        let ex = half_long * c.abs() + half_short * s.abs();
        let ey = half_long * s.abs() + half_short * c.abs();
        (
            img,
            [
                100.0 - ex - 3.0,
                80.0 - ey - 3.0,
                2.0 * ex + 6.0,
                2.0 * ey + 6.0,
            ],
        )
    }

    fn axis_error_deg(v: [f64; 2], deg: f64) -> f64 {
        let (s, c) = deg.to_radians().sin_cos();
        let cos = (v[0] * c + v[1] * s).abs().min(1.0);
        cos.acos().to_degrees()
    }

    #[test]
    fn recovers_the_axis_of_an_elongated_object_within_3_degrees() {
        for deg in [0.0, 17.0, 30.0, 60.0, 90.0, 125.0, 160.0] {
            let (img, bbox) = rectangle(deg);
            let v = pca_direction(&img, bbox, &PcaSettings::default());
            assert!((v[0].hypot(v[1]) - 1.0).abs() < 1e-9);
            assert!(v[0] >= 0.0);
            let err = axis_error_deg(v, deg);
            assert!(err < 3.0, "{deg} deg: {v:?} is {err} deg off");
        }
    }

    #[test]
    fn flat_box_falls_back_to_its_long_side() {
        let img = GrayImage::from_pixel(50, 50, image::Luma([90]));
        assert_eq!(
            pca_direction(&img, [5.0, 5.0, 10.0, 30.0], &PcaSettings::default()),
            [0.0, 1.0]
        );
        assert_eq!(
            pca_direction(&img, [5.0, 5.0, 30.0, 10.0], &PcaSettings::default()),
            [1.0, 0.0]
        );
    }
}
