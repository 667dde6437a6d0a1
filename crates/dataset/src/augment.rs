//! Training augmentation, following DETR's `datasets/coco.py` train transforms, with the rotation vector and
//! visibility kept right under every geometric step.
//!
//! DETR's recipe: horizontal flip (p 0.5), then either a multi-scale resize (short side drawn from `scales`,
//! long side at most `max_size`) or resize -> random crop -> multi-scale resize. Here, in addition:
//! - a horizontal flip maps the image direction (dx, dy) to (-dx, dy) (x right, y down);
//! - resizes keep the aspect ratio, so directions are unchanged;
//! - a crop clips boxes to the crop and drops those left with no area (DETR's rule); the direction is
//!   unchanged, and visibility (which counts border truncation, as the generator defines it) is multiplied by
//!   the fraction of the amodal box that stays inside the crop — an approximation, since the visible mask
//!   itself is not cropped;
//! - colour jitter (brightness, contrast, saturation), which DETR does not use; cheap and label-preserving.
//!
//! All randomness comes from the caller's RNG, so a seeded run is reproducible.

use crate::image::{ResizeConfig, resize_bilinear, resized_size};
use image::{RgbImage, imageops};
use rand::Rng;

/// One ground-truth object in pixel coordinates of the image it belongs to.
#[derive(Clone, Debug, PartialEq)]
pub struct Target {
    /// Model class index (= COCO category id).
    pub label: usize,
    /// Box (x0, y0, x1, y1), pixels of the current image.
    pub box_xyxy_px: [f32; 4],
    /// Unit long-axis direction, image axes (x right, y down).
    pub rotation: [f32; 2],
    /// Visible fraction in [0, 1].
    pub visibility: f32,
    /// Whether the class has `flip` symmetry (v ~ -v).
    pub flip: bool,
    /// Whether the direction is defined (axis long enough in the image).
    pub angle_defined: bool,
}

/// An image with its targets.
#[derive(Clone, Debug)]
pub struct Sample {
    /// RGB image.
    pub image: RgbImage,
    /// Objects in it.
    pub targets: Vec<Target>,
}

/// Augmentation settings; `Default` is DETR's recipe scaled to the given short side.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AugmentConfig {
    /// Probability of a horizontal flip.
    pub flip_probability: f32,
    /// Candidate short sides of the multi-scale resize, pixels (DETR: 480..=800 step 32).
    pub scales: Vec<u32>,
    /// Longest side after resizing, pixels (DETR: 1333).
    pub max_size: u32,
    /// Probability of the resize-crop-resize branch instead of the plain resize (DETR: 0.5).
    pub crop_probability: f32,
    /// Short sides of the resize before the crop (DETR: 400, 500, 600).
    pub pre_crop_scales: Vec<u32>,
    /// Crop side range, pixels (DETR: 384..=600).
    pub crop_min: u32,
    /// See `crop_min`.
    pub crop_max: u32,
    /// Colour jitter strength: brightness, contrast and saturation factors drawn from [1 - j, 1 + j] (0 = off).
    pub color_jitter: f32,
}

impl AugmentConfig {
    /// DETR's train transforms at DETR's sizes (short side 800).
    pub fn detr() -> Self {
        Self::for_short_side(800, 1333)
    }

    /// DETR's recipe with every size scaled by `short_side / 800` (for the small CPU presets).
    pub fn for_short_side(short_side: u32, max_size: u32) -> Self {
        let scale = |v: u32| ((v as f32) * short_side as f32 / 800.0).round().max(1.0) as u32;
        Self {
            flip_probability: 0.5,
            scales: (480..=800).step_by(32).map(scale).collect(),
            max_size,
            crop_probability: 0.5,
            pre_crop_scales: [400, 500, 600].into_iter().map(scale).collect(),
            crop_min: scale(384),
            crop_max: scale(600),
            color_jitter: 0.2,
        }
    }

    /// No augmentation: a plain resize to `short_side` (validation and inference).
    pub fn none(short_side: u32, max_size: u32) -> Self {
        Self {
            flip_probability: 0.0,
            scales: vec![short_side],
            max_size,
            crop_probability: 0.0,
            pre_crop_scales: vec![short_side],
            crop_min: short_side,
            crop_max: short_side,
            color_jitter: 0.0,
        }
    }
}

/// Applies the whole recipe to one sample.
pub fn augment(sample: Sample, config: &AugmentConfig, rng: &mut impl Rng) -> Sample {
    let mut sample = sample;
    if rng.random::<f32>() < config.flip_probability {
        sample = hflip(sample);
    }
    if rng.random::<f32>() < config.crop_probability {
        let short = pick(&config.pre_crop_scales, rng);
        sample = resize(sample, short, config.max_size);
        let (width, height) = sample.image.dimensions();
        let crop_w = rng
            .random_range(config.crop_min..=config.crop_max.max(config.crop_min))
            .min(width);
        let crop_h = rng
            .random_range(config.crop_min..=config.crop_max.max(config.crop_min))
            .min(height);
        let x0 = rng.random_range(0..=width - crop_w);
        let y0 = rng.random_range(0..=height - crop_h);
        sample = crop(sample, [x0, y0, crop_w, crop_h]);
    }
    let short = pick(&config.scales, rng);
    sample = resize(sample, short, config.max_size);
    if config.color_jitter > 0.0 {
        let j = config.color_jitter;
        let brightness = rng.random_range(1.0 - j..=1.0 + j);
        let contrast = rng.random_range(1.0 - j..=1.0 + j);
        let saturation = rng.random_range(1.0 - j..=1.0 + j);
        color_jitter(&mut sample.image, brightness, contrast, saturation);
    }
    sample
}

fn pick(values: &[u32], rng: &mut impl Rng) -> u32 {
    values[rng.random_range(0..values.len())]
}

/// Mirrors the image left-right: x -> width - x for boxes, (dx, dy) -> (-dx, dy) for directions.
pub fn hflip(sample: Sample) -> Sample {
    let width = sample.image.width() as f32;
    let image = imageops::flip_horizontal(&sample.image);
    let targets = sample
        .targets
        .into_iter()
        .map(|t| {
            let [x0, y0, x1, y1] = t.box_xyxy_px;
            Target {
                box_xyxy_px: [width - x1, y0, width - x0, y1],
                rotation: [-t.rotation[0], t.rotation[1]],
                ..t
            }
        })
        .collect();
    Sample { image, targets }
}

/// Aspect-preserving resize by DETR's rule ([`resized_size`]), Pillow-exact bilinear; boxes scale with the image, directions are unchanged.
pub fn resize(sample: Sample, short_side: u32, max_size: u32) -> Sample {
    let (width, height) = sample.image.dimensions();
    let rule = ResizeConfig {
        short_side: short_side as usize,
        max_long_side: Some(max_size as usize),
    };
    let [new_h, new_w] = resized_size(width as usize, height as usize, &rule);
    if (new_w as u32, new_h as u32) == (width, height) {
        return sample;
    }
    let sx = new_w as f32 / width as f32;
    let sy = new_h as f32 / height as f32;
    let image = resize_bilinear(&sample.image, new_w, new_h);
    let targets = sample
        .targets
        .into_iter()
        .map(|t| {
            let [x0, y0, x1, y1] = t.box_xyxy_px;
            Target {
                box_xyxy_px: [x0 * sx, y0 * sy, x1 * sx, y1 * sy],
                ..t
            }
        })
        .collect();
    Sample { image, targets }
}

/// Crops to `[x, y, width, height]` pixels: boxes are shifted and clipped, objects left with no area are
/// dropped (DETR's rule), visibility is scaled by the kept fraction of the amodal box.
pub fn crop(sample: Sample, region: [u32; 4]) -> Sample {
    let [cx, cy, cw, ch] = region;
    let image = imageops::crop_imm(&sample.image, cx, cy, cw, ch).to_image();
    let (ox, oy, w, h) = (cx as f32, cy as f32, cw as f32, ch as f32);
    let targets = sample
        .targets
        .into_iter()
        .filter_map(|t| {
            let [x0, y0, x1, y1] = t.box_xyxy_px;
            let full_area = (x1 - x0).max(0.0) * (y1 - y0).max(0.0);
            let clipped = [
                (x0 - ox).clamp(0.0, w),
                (y0 - oy).clamp(0.0, h),
                (x1 - ox).clamp(0.0, w),
                (y1 - oy).clamp(0.0, h),
            ];
            let kept_area = (clipped[2] - clipped[0]) * (clipped[3] - clipped[1]);
            if clipped[2] <= clipped[0] || clipped[3] <= clipped[1] {
                return None;
            }
            let kept_fraction = if full_area > 0.0 {
                kept_area / full_area
            } else {
                0.0
            };
            Some(Target {
                box_xyxy_px: clipped,
                visibility: (t.visibility * kept_fraction).clamp(0.0, 1.0),
                ..t
            })
        })
        .collect();
    Sample { image, targets }
}

/// Brightness, contrast (around the mean grey) and saturation (around each pixel's grey) factors, as
/// torchvision's ColorJitter applies them, in that order.
pub fn color_jitter(image: &mut RgbImage, brightness: f32, contrast: f32, saturation: f32) {
    let grey = |p: [f32; 3]| 0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2];
    let pixel_count = (image.width() * image.height()).max(1) as f32;
    let mean_grey: f32 = image
        .pixels()
        .map(|p| grey([p[0] as f32, p[1] as f32, p[2] as f32]) * brightness)
        .sum::<f32>()
        / pixel_count;
    for p in image.pixels_mut() {
        let mut c =
            [p[0] as f32, p[1] as f32, p[2] as f32].map(|v| (v * brightness).clamp(0.0, 255.0));
        c = c.map(|v| ((v - mean_grey) * contrast + mean_grey).clamp(0.0, 255.0));
        let g = grey(c);
        c = c.map(|v| ((v - g) * saturation + g).clamp(0.0, 255.0));
        for k in 0..3 {
            p[k] = c[k].round() as u8;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn sample() -> Sample {
        let mut image = RgbImage::new(64, 48);
        // A bright bar along +x in the upper-left quadrant.
        for x in 4..30 {
            for y in 8..12 {
                image.put_pixel(x, y, image::Rgb([250, 200, 100]));
            }
        }
        let target = Target {
            label: 1,
            box_xyxy_px: [4.0, 8.0, 30.0, 12.0],
            rotation: [0.8, 0.6],
            visibility: 1.0,
            flip: false,
            angle_defined: true,
        };
        Sample {
            image,
            targets: vec![target],
        }
    }

    #[test]
    fn hflip_mirrors_boxes_and_negates_dx() {
        let flipped = hflip(sample());
        let t = &flipped.targets[0];
        assert_eq!(t.box_xyxy_px, [34.0, 8.0, 60.0, 12.0]);
        assert_eq!(t.rotation, [-0.8, 0.6]);
        // The bar's pixels moved with the box.
        assert_eq!(flipped.image.get_pixel(63 - 4, 9)[0], 250);
        assert_eq!(flipped.image.get_pixel(4, 9)[0], 0);
        // Flipping twice is the identity.
        let back = hflip(flipped);
        assert_eq!(back.targets[0], sample().targets[0]);
    }

    #[test]
    fn resize_scales_boxes_and_keeps_direction() {
        let resized = resize(sample(), 96, 1333);
        assert_eq!(resized.image.dimensions(), (128, 96));
        let t = &resized.targets[0];
        assert_eq!(t.box_xyxy_px, [8.0, 16.0, 60.0, 24.0]);
        assert_eq!(t.rotation, [0.8, 0.6]);
    }

    #[test]
    fn crop_clips_boxes_scales_visibility_and_drops_empty() {
        let mut s = sample();
        s.targets.push(Target {
            box_xyxy_px: [50.0, 40.0, 60.0, 46.0],
            ..s.targets[0].clone()
        });
        // Keep x in [17, 49), y in [0, 30): the first box loses half its width, the second falls outside.
        let cropped = crop(s, [17, 0, 32, 30]);
        assert_eq!(cropped.image.dimensions(), (32, 30));
        assert_eq!(cropped.targets.len(), 1);
        let t = &cropped.targets[0];
        assert_eq!(t.box_xyxy_px, [0.0, 8.0, 13.0, 12.0]);
        assert!((t.visibility - 0.5).abs() < 1e-6);
    }

    #[test]
    fn color_jitter_identity_and_brightness() {
        let mut image = sample().image;
        let original = image.clone();
        color_jitter(&mut image, 1.0, 1.0, 1.0);
        assert_eq!(image, original);
        color_jitter(&mut image, 0.5, 1.0, 1.0);
        assert_eq!(image.get_pixel(10, 10).0, [125, 100, 50]);
    }

    #[test]
    fn augment_is_deterministic_and_keeps_directions_unit() {
        let config = AugmentConfig::for_short_side(48, 200);
        let run = |seed| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            (0..8)
                .map(|_| augment(sample(), &config, &mut rng))
                .collect::<Vec<_>>()
        };
        let (a, b) = (run(3), run(3));
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.image, y.image);
            assert_eq!(x.targets, y.targets);
        }
        let mut flipped = 0;
        for s in &a {
            for t in &s.targets {
                let norm = (t.rotation[0].powi(2) + t.rotation[1].powi(2)).sqrt();
                assert!((norm - 1.0).abs() < 1e-6);
                assert!(t.rotation == [0.8, 0.6] || t.rotation == [-0.8, 0.6]);
                flipped += usize::from(t.rotation[0] < 0.0);
                let [x0, y0, x1, y1] = t.box_xyxy_px;
                assert!(
                    x0 >= 0.0
                        && y0 >= 0.0
                        && x1 <= s.image.width() as f32
                        && y1 <= s.image.height() as f32
                );
            }
        }
        assert!(
            flipped > 0,
            "eight draws with p = 0.5 should flip at least once for this seed"
        );
    }
}
