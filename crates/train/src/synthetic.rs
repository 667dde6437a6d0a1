//! A fixed synthetic training batch for benchmarks and backend comparisons: deterministic pseudo-random
//! pixels and a row of objects of known class, box, direction and visibility per image. It measures
//! speed and agreement, not learning.

use detr_pose_dataset::batch::ImageBatch;
use detr_pose_dataset::image::NormalizedImage;
use detr_pose_model::loss::criterion::ImageTargets;

/// One image per `(height, width)` in `sizes` (different sizes give a padded batch), each with
/// `objects` targets: classes alternating 1 and 2 (class 2 flip-symmetric), boxes of 0.1 x 0.2 spread
/// along the middle row, directions turning once round the circle, visibility rising from 0.5.
pub fn synthetic_batch(
    sizes: &[(usize, usize)],
    objects: usize,
) -> (ImageBatch, Vec<ImageTargets>) {
    let images: Vec<NormalizedImage> = sizes
        .iter()
        .enumerate()
        .map(|(b, &(height, width))| NormalizedImage {
            pixels: (0..3 * height * width)
                .map(|i| (((i * 7919 + b * 104729) % 1000) as f32 / 500.0) - 1.0)
                .collect(),
            height,
            width,
        })
        .collect();
    let targets = (0..sizes.len())
        .map(|b| {
            let mut t = ImageTargets::default();
            for k in 0..objects {
                let f = (k + b) as f32 / objects as f32;
                t.labels.push(1 + k % 2);
                t.boxes.extend([0.1 + 0.8 * f, 0.5, 0.1, 0.2]);
                let angle = f * std::f32::consts::TAU;
                t.rotation.extend([angle.cos(), angle.sin()]);
                t.visibility.push(0.5 + 0.5 * f);
                t.flip.push(k % 2 == 1);
            }
            t
        })
        .collect();
    let batch = ImageBatch::from_images(&images).expect("synthetic images have 3 channels");
    (batch, targets)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pads_to_the_largest_image_and_keeps_the_targets_valid() {
        let (batch, targets) = synthetic_batch(&[(32, 48), (24, 48)], 4);
        assert_eq!(batch.pixel_dims(), [2, 3, 32, 48]);
        assert_eq!(targets.len(), 2);
        for t in &targets {
            assert_eq!(t.labels.len(), 4);
            assert!(t.boxes.iter().all(|v| (0.0..=1.0).contains(v)));
            for v in t.rotation.chunks(2) {
                assert!((v[0].hypot(v[1]) - 1.0).abs() < 1e-5);
            }
        }
    }
}
