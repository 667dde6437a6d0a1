//! Image loading, aspect-preserving resize and ImageNet normalisation, as DETR's inference transforms
//! (`datasets/transforms.py`: `RandomResize([800], max_size=1333)`, `ToTensor`, `Normalize`).
//!
//! DETR applies its transforms to PIL images, so torchvision's `F.resize` there is Pillow's
//! `Image.resize(.., BILINEAR)`: a triangle filter whose support widens with the scale factor when
//! shrinking (antialiasing, what torchvision's `antialias=True` default reproduces on tensors), computed
//! in 8-bit fixed point (22 fractional bits), horizontal pass first, rounded to `u8` after each pass.
//! [`resize_bilinear`] implements exactly that, so its output bytes equal Pillow's (checked against a
//! Pillow-made fixture in the tests). PNG decoding is lossless and so identical to PIL's; JPEG is
//! decoded by `zune-jpeg`, which may differ from PIL's libjpeg by a level or two per pixel. Sizes follow DETR's `get_size_with_aspect_ratio`
//! ([`resized_size`]). Normalisation is `ToTensor` then `Normalize` in `f32`, channel-major (CHW).

use std::path::Path;

pub use ::image::RgbImage;

use crate::error::DatasetError;

/// ImageNet channel means (R, G, B) of pixel values scaled to [0, 1], as torchvision's and DETR's.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (R, G, B) of pixel values scaled to [0, 1].
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Fractional bits of Pillow's 8-bit resampling coefficients (`PRECISION_BITS = 32 - 8 - 2`).
const PRECISION_BITS: u32 = 22;

/// The resize rule: short side `short_side`, long side at most `max_long_side` (DETR: 800 / 1333).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ResizeConfig {
    /// Target length in pixels of the image's shorter side.
    pub short_side: usize,
    /// Upper bound in pixels on the longer side; `None` leaves it unbounded.
    pub max_long_side: Option<usize>,
}

impl Default for ResizeConfig {
    /// DETR's evaluation size: short side 800, long side at most 1333.
    fn default() -> Self {
        Self {
            short_side: 800,
            max_long_side: Some(1333),
        }
    }
}

impl ResizeConfig {
    /// Checks that both sides are positive.
    pub fn validate(&self) -> Result<(), DatasetError> {
        if self.short_side == 0 {
            return Err(DatasetError::InvalidConfig {
                what: "resize short side",
                problem: "must be at least 1 pixel".into(),
            });
        }
        if self.max_long_side == Some(0) {
            return Err(DatasetError::InvalidConfig {
                what: "resize long side",
                problem: "must be at least 1 pixel".into(),
            });
        }
        Ok(())
    }
}

/// One image ready for the network: `pixels` `[3, height, width]` channel-major (R, G, B planes), each
/// value `(v / 255 - mean) / std` with ImageNet's mean and std.
#[derive(Debug, Clone, PartialEq)]
pub struct NormalizedImage {
    /// `[3, height, width]` normalised values, row-major within each channel plane.
    pub pixels: Vec<f32>,
    /// Height in pixels.
    pub height: usize,
    /// Width in pixels.
    pub width: usize,
}

/// An image prepared for inference, with the size of the file it came from (to scale boxes back).
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedImage {
    /// The resized (or not) and normalised image fed to the network.
    pub image: NormalizedImage,
    /// `(height, width)` in pixels of the original image as read from the file.
    pub original_size: [usize; 2],
}

/// Reads a PNG or JPEG file as 8-bit RGB (alpha dropped, greyscale expanded, 16-bit scaled to 8-bit),
/// as PIL's `Image.open(path).convert("RGB")` does for DETR.
///
/// Errors: [`DatasetError::Io`] if the file cannot be read, [`DatasetError::Decode`] if it is not a
/// decodable image, [`DatasetError::EmptyImage`] if it has no pixels. Each names `path`.
pub fn load_rgb(path: &Path) -> Result<RgbImage, DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode_rgb(&bytes, path)
}

/// The `(height, width)` DETR resizes a `width` x `height` image to: short side `short_side`, unless the
/// long side would then exceed `max_long_side`, in which case the short side shrinks to
/// `round(max_long_side * short / long)` (Python's round, half to even); the long side is then
/// `int(short_side * long / short)` (truncated). An image whose short side already has the target
/// length keeps its size. This is `get_size_with_aspect_ratio` of DETR's `datasets/transforms.py`.
pub fn resized_size(width: usize, height: usize, config: &ResizeConfig) -> [usize; 2] {
    let mut size = config.short_side;
    if let Some(max_size) = config.max_long_side {
        let min_original = width.min(height) as f64;
        let max_original = width.max(height) as f64;
        if max_original / min_original * size as f64 > max_size as f64 {
            size = (max_size as f64 * min_original / max_original).round_ties_even() as usize;
        }
    }
    if (width <= height && width == size) || (height <= width && height == size) {
        return [height, width];
    }
    if width < height {
        let new_height = (size * height) as f64 / width as f64;
        [new_height as usize, size]
    } else {
        let new_width = (size * width) as f64 / height as f64;
        [size, new_width as usize]
    }
}

/// Pillow's bilinear (triangle) filter, support 1.
fn triangle(x: f64) -> f64 {
    let x = x.abs();
    if x < 1.0 { 1.0 - x } else { 0.0 }
}

/// Per output pixel along one axis: the first input index and the fixed-point weights of the input
/// pixels from there (Pillow's `precompute_coeffs` then `normalize_coeffs_8bpc`).
fn resample_coefficients(in_size: usize, out_size: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = in_size as f64 / out_size as f64;
    // Shrinking widens the filter by the scale factor: this is the antialiasing.
    let filter_scale = scale.max(1.0);
    let support = filter_scale;
    let one = f64::from(1u32 << PRECISION_BITS);
    (0..out_size)
        .map(|out| {
            let center = (out as f64 + 0.5) * scale;
            // C's (int) cast truncates towards zero; both bounds are clamped to the input.
            let first = ((center - support + 0.5) as i64).max(0) as usize;
            let end = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let weights: Vec<f64> = (first..end)
                .map(|x| triangle((x as f64 - center + 0.5) / filter_scale))
                .collect();
            let total: f64 = weights.iter().sum();
            let fixed = weights
                .iter()
                .map(|w| {
                    let normalized = if total != 0.0 { w / total } else { *w };
                    // Weights are never negative for the triangle filter: round half up.
                    (0.5 + normalized * one) as i32
                })
                .collect();
            (first, fixed)
        })
        .collect()
}

/// Rounds a fixed-point accumulator to a byte, clamping as Pillow's `clip8`.
fn clip8(accumulator: i64) -> u8 {
    (accumulator >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes to `width` x `height` exactly as Pillow's `Image.resize((width, height), Image.BILINEAR)` on
/// an RGB image: antialiased when shrinking, horizontal pass then vertical, 8-bit between passes. A
/// pass whose axis keeps its length is skipped, as in Pillow. Panics if a target side is 0.
pub fn resize_bilinear(image: &RgbImage, width: usize, height: usize) -> RgbImage {
    assert!(width > 0 && height > 0, "resize target must have pixels");
    let (in_width, in_height) = (image.width() as usize, image.height() as usize);
    let half = 1i64 << (PRECISION_BITS - 1);
    let mut current = image.clone();
    if width != in_width {
        let coefficients = resample_coefficients(in_width, width);
        let source = current.as_raw();
        let mut out = vec![0u8; width * in_height * 3];
        for y in 0..in_height {
            let row = &source[y * in_width * 3..(y + 1) * in_width * 3];
            for (x, (first, weights)) in coefficients.iter().enumerate() {
                for channel in 0..3 {
                    let mut accumulator = half;
                    for (k, weight) in weights.iter().enumerate() {
                        let value = row[(first + k) * 3 + channel];
                        accumulator += i64::from(value) * i64::from(*weight);
                    }
                    out[(y * width + x) * 3 + channel] = clip8(accumulator);
                }
            }
        }
        current = RgbImage::from_raw(width as u32, in_height as u32, out)
            .expect("buffer length is width * height * 3 by construction");
    }
    if height != in_height {
        let coefficients = resample_coefficients(in_height, height);
        let source = current.as_raw();
        let mut out = vec![0u8; width * height * 3];
        for (y, (first, weights)) in coefficients.iter().enumerate() {
            for x in 0..width * 3 {
                let mut accumulator = half;
                for (k, weight) in weights.iter().enumerate() {
                    let value = source[(first + k) * width * 3 + x];
                    accumulator += i64::from(value) * i64::from(*weight);
                }
                out[y * width * 3 + x] = clip8(accumulator);
            }
        }
        current = RgbImage::from_raw(width as u32, height as u32, out)
            .expect("buffer length is width * height * 3 by construction");
    }
    current
}

/// Resizes by DETR's rule ([`resized_size`]) with [`resize_bilinear`].
pub fn resize_keep_aspect(image: &RgbImage, config: &ResizeConfig) -> RgbImage {
    let [height, width] = resized_size(image.width() as usize, image.height() as usize, config);
    resize_bilinear(image, width, height)
}

/// `ToTensor` then `Normalize(IMAGENET_MEAN, IMAGENET_STD)`: `[3, height, width]` values
/// `(v / 255 - mean) / std`, computed in `f32` in that order as torchvision does.
pub fn normalize_imagenet(image: &RgbImage) -> NormalizedImage {
    let (width, height) = (image.width() as usize, image.height() as usize);
    let plane = width * height;
    let mut pixels = vec![0f32; 3 * plane];
    for (index, pixel) in image.pixels().enumerate() {
        for channel in 0..3 {
            let unit = f32::from(pixel.0[channel]) / 255.0;
            pixels[channel * plane + index] =
                (unit - IMAGENET_MEAN[channel]) / IMAGENET_STD[channel];
        }
    }
    NormalizedImage {
        pixels,
        height,
        width,
    }
}

/// Reads `path` ([`load_rgb`]), resizes it by `resize` (none: its own size) and normalises it.
pub fn prepare_image(
    path: &Path,
    resize: Option<&ResizeConfig>,
) -> Result<PreparedImage, DatasetError> {
    if let Some(config) = resize {
        config.validate()?;
    }
    let rgb = load_rgb(path)?;
    let original_size = [rgb.height() as usize, rgb.width() as usize];
    Ok(PreparedImage {
        image: prepare_rgb(&rgb, resize)?,
        original_size,
    })
}

/// Resizes a decoded image by `resize` (none: its own size) and normalises it: the network's input.
/// A resize rule that cannot give an image with pixels is an error, not a panic.
pub fn prepare_rgb(
    rgb: &RgbImage,
    resize: Option<&ResizeConfig>,
) -> Result<NormalizedImage, DatasetError> {
    Ok(match resize {
        Some(config) => {
            config.validate()?;
            let (width, height) = (rgb.width() as usize, rgb.height() as usize);
            let [to_height, to_width] = resized_size(width, height, config);
            if to_height == 0 || to_width == 0 {
                return Err(DatasetError::InvalidConfig {
                    what: "image size",
                    problem: format!(
                        "{width}x{height} resizes to {to_width}x{to_height}: too thin for the network"
                    ),
                });
            }
            normalize_imagenet(&resize_bilinear(rgb, to_width, to_height))
        }
        None => normalize_imagenet(rgb),
    })
}

/// Whether JPEG `bytes` close their last scan with an end-of-image marker (`FF D9` after the last
/// start-of-scan `FF DA`; neither pair occurs inside entropy-coded data, where `FF` is stuffed). A
/// JPEG cut short decodes without an error, its missing rows grey: this tells the two apart.
pub fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let last = |marker: u8| bytes.windows(2).rposition(|w| w == [0xFF, marker]);
    matches!((last(0xDA), last(0xD9)), (Some(scan), Some(end)) if end > scan)
}

/// Decodes PNG or JPEG `bytes` as [`load_rgb`] does; `path` only names them in errors. A JPEG
/// without its end-of-image marker (cut short) is an error.
pub fn decode_rgb(bytes: &[u8], path: &Path) -> Result<RgbImage, DatasetError> {
    let decode_error = |problem: String| DatasetError::Decode {
        path: path.to_path_buf(),
        problem,
    };
    if ::image::guess_format(bytes).ok() == Some(::image::ImageFormat::Jpeg)
        && !jpeg_is_complete(bytes)
    {
        return Err(decode_error(
            "truncated JPEG: no end-of-image marker after the last scan".into(),
        ));
    }
    let decoded = ::image::load_from_memory(bytes).map_err(|err| decode_error(err.to_string()))?;
    let rgb = decoded.to_rgb8();
    if rgb.width() == 0 || rgb.height() == 0 {
        return Err(DatasetError::EmptyImage {
            path: path.to_path_buf(),
            width: rgb.width() as usize,
            height: rgb.height() as usize,
        });
    }
    Ok(rgb)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn detr() -> ResizeConfig {
        ResizeConfig::default()
    }

    #[test]
    fn resized_size_follows_detr_rule() {
        // 640x480: 800 / 480 * 640 = 1066.67 <= 1333, so short side 800, long int(800 * 640 / 480).
        assert_eq!(resized_size(640, 480, &detr()), [800, 1066]);
        // Portrait: the width is the short side.
        assert_eq!(resized_size(480, 640, &detr()), [1066, 800]);
        // Very wide: 1333 * 400 / 1600 = 333.25 -> short side 333, long int(333 * 1600 / 400) = 1332.
        assert_eq!(resized_size(1600, 400, &detr()), [333, 1332]);
        // The short side already equals the target: unchanged, even when the long side is odd.
        assert_eq!(resized_size(1001, 800, &detr()), [800, 1001]);
        // Unbounded long side.
        let unbounded = ResizeConfig {
            short_side: 800,
            max_long_side: None,
        };
        assert_eq!(resized_size(1600, 400, &unbounded), [800, 3200]);
    }

    #[test]
    fn resized_size_rounds_half_to_even_like_python() {
        // 2x4 into short 20: long 40 > 25, so short = round(25 * 2 / 4) = round(12.5) = 12 (ties to
        // even, as Python's round), long int(12 * 4 / 2) = 24.
        let config = ResizeConfig {
            short_side: 20,
            max_long_side: Some(25),
        };
        assert_eq!(resized_size(2, 4, &config), [24, 12]);
        // round(27 * 2 / 4) = round(13.5) = 14 (even).
        let config = ResizeConfig {
            short_side: 20,
            max_long_side: Some(27),
        };
        assert_eq!(resized_size(2, 4, &config), [28, 14]);
    }

    #[test]
    fn zero_sides_are_rejected() {
        let config = ResizeConfig {
            short_side: 0,
            max_long_side: Some(5),
        };
        assert!(matches!(
            config.validate(),
            Err(DatasetError::InvalidConfig { .. })
        ));
    }

    #[test]
    fn normalisation_of_a_known_pixel() {
        let image = RgbImage::from_raw(2, 1, vec![255, 0, 124, 0, 0, 0]).unwrap();
        let normalized = normalize_imagenet(&image);
        assert_eq!((normalized.height, normalized.width), (1, 2));
        // Channel-major: R plane (2 values), G plane, B plane.
        let expected_r = (1.0 - 0.485) / 0.229;
        let expected_g = (0.0 - 0.456) / 0.224;
        let expected_b = (124.0 / 255.0 - 0.406) / 0.225;
        assert!((normalized.pixels[0] - expected_r).abs() < 1e-6);
        assert!((normalized.pixels[2] - expected_g).abs() < 1e-6);
        assert!((normalized.pixels[4] - expected_b).abs() < 1e-6);
        assert!((normalized.pixels[1] - (-0.485 / 0.229)).abs() < 1e-6);
    }

    #[test]
    fn resize_of_a_constant_image_stays_constant() {
        let image = RgbImage::from_pixel(37, 23, ::image::Rgb([10, 200, 77]));
        for (w, h) in [(11, 7), (80, 50), (37, 5)] {
            let out = resize_bilinear(&image, w, h);
            assert_eq!((out.width(), out.height()), (w as u32, h as u32));
            assert!(out.pixels().all(|p| p.0 == [10, 200, 77]));
        }
    }

    #[test]
    fn halving_averages_pixel_pairs() {
        // Shrinking 4 -> 2 widens the triangle to support 2 (input pixels), scale 2.
        let image = RgbImage::from_fn(4, 1, |x, _| ::image::Rgb([(x * 60) as u8, 0, 0]));
        let out = resize_bilinear(&image, 2, 1);
        // Output 0: centre 1.0, inputs 0..3 at distances 0.5, 0.5, 1.5 (/2): weights .75 .75 .25.
        let first: f64 = (0.75 * 0.0 + 0.75 * 60.0 + 0.25 * 120.0) / 1.75;
        // Output 1: centre 3.0, inputs 1..4 at distances 1.5, 0.5, 0.5 (/2): weights .25 .75 .75.
        let second: f64 = (0.25 * 60.0 + 0.75 * 120.0 + 0.75 * 180.0) / 1.75;
        assert_eq!(out.get_pixel(0, 0).0[0], first.round() as u8);
        assert_eq!(out.get_pixel(1, 0).0[0], second.round() as u8);
    }

    /// The fixture's synthetic input: (x * 37 + y * 91 + c * 53 + x * y * 7) % 256.
    fn fixture_source(width: u32, height: u32) -> RgbImage {
        RgbImage::from_fn(width, height, |x, y| {
            let value = |c: u32| ((x * 37 + y * 91 + c * 53 + x * y * 7) % 256) as u8;
            ::image::Rgb([value(0), value(1), value(2)])
        })
    }

    #[test]
    fn resize_matches_pillow_bilinear_byte_for_byte() {
        // tests/data/pillow_resize.json: made by tests/data/make_pillow_resize.py with Pillow 11.3.0.
        let text = include_str!("../tests/data/pillow_resize.json");
        let fixture: serde_json::Value = serde_json::from_str(text).unwrap();
        let cases = fixture["cases"].as_array().unwrap();
        assert!(cases.len() >= 5);
        for case in cases {
            let size = |key: &str, i: usize| case[key][i].as_u64().unwrap() as u32;
            let source = fixture_source(size("input", 0), size("input", 1));
            let (width, height) = (size("output", 0), size("output", 1));
            let hex = case["rgb_hex"].as_str().unwrap();
            let expected: Vec<u8> = (0..hex.len() / 2)
                .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).unwrap())
                .collect();
            let out = resize_bilinear(&source, width as usize, height as usize);
            assert_eq!(
                out.as_raw(),
                &expected,
                "{:?} -> {width}x{height}",
                case["input"]
            );
        }
    }

    #[test]
    fn load_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.png");
        let err = load_rgb(&missing).unwrap_err();
        assert!(matches!(err, DatasetError::Io { .. }));
        assert!(err.to_string().contains("missing.png"));
        let corrupt = dir.path().join("corrupt.png");
        std::fs::write(&corrupt, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let err = load_rgb(&corrupt).unwrap_err();
        assert!(matches!(err, DatasetError::Decode { .. }));
        assert!(err.to_string().contains("corrupt.png"));
    }

    #[test]
    fn jpeg_files_load_as_rgb() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flat.jpg");
        RgbImage::from_pixel(24, 16, ::image::Rgb([200, 100, 50]))
            .save(&path)
            .unwrap();
        let rgb = load_rgb(&path).unwrap();
        assert_eq!(rgb.dimensions(), (24, 16));
        // Lossy, but a flat colour survives within a few levels.
        for pixel in rgb.pixels() {
            for (got, want) in pixel.0.iter().zip([200u8, 100, 50]) {
                assert!(got.abs_diff(want) <= 4, "{:?}", pixel.0);
            }
        }
    }

    #[test]
    fn prepare_reads_resizes_and_keeps_original_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ramp.png");
        RgbImage::from_fn(64, 48, |x, y| ::image::Rgb([x as u8, y as u8, 0]))
            .save(&path)
            .unwrap();
        let config = ResizeConfig {
            short_side: 24,
            max_long_side: Some(100),
        };
        let prepared = prepare_image(&path, Some(&config)).unwrap();
        assert_eq!(prepared.original_size, [48, 64]);
        assert_eq!((prepared.image.height, prepared.image.width), (24, 32));
        assert_eq!(prepared.image.pixels.len(), 3 * 24 * 32);
        let unresized = prepare_image(&path, None).unwrap();
        assert_eq!((unresized.image.height, unresized.image.width), (48, 64));
    }

    #[test]
    fn a_jpeg_cut_short_is_an_error_naming_the_file() {
        let image = RgbImage::from_fn(40, 30, |x, y| ::image::Rgb([x as u8 * 6, y as u8 * 8, 90]));
        let mut jpeg = Vec::new();
        image
            .write_to(
                &mut std::io::Cursor::new(&mut jpeg),
                ::image::ImageFormat::Jpeg,
            )
            .unwrap();
        assert!(jpeg_is_complete(&jpeg));
        let path = Path::new("cut.jpg");
        assert!(decode_rgb(&jpeg, path).is_ok());
        for cut in [jpeg.len() - 2, jpeg.len() / 2, 200] {
            assert!(!jpeg_is_complete(&jpeg[..cut]), "cut at {cut}");
            let error = decode_rgb(&jpeg[..cut], path).unwrap_err().to_string();
            assert!(
                error.contains("cut.jpg") && error.contains("truncated JPEG"),
                "{error}"
            );
        }
    }

    #[test]
    fn an_image_too_thin_for_the_resize_is_an_error_not_a_panic() {
        let strip = RgbImage::new(4000, 1);
        let config = ResizeConfig {
            short_side: 320,
            max_long_side: Some(427),
        };
        let error = prepare_rgb(&strip, Some(&config)).unwrap_err().to_string();
        assert!(error.contains("4000x1"), "{error}");
    }
}
