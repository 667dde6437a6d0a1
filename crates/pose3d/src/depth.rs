//! Depth images: the dataset's uint16 PNG (millimetres = raw value * depth_scale, docs/design.md) held as
//! millimetres in `f32`, with 0 meaning "no measurement" (sensor holes, background beyond range).

use std::path::{Path, PathBuf};

use crate::error::Pose3dError;

/// A z-depth map in millimetres, row-major, `height` rows of `width` pixels; 0 (or any value that is not
/// finite and positive) marks a pixel without a measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct DepthImage {
    width: u32,
    height: u32,
    depth_mm: Vec<f32>,
}

impl DepthImage {
    /// Wraps a row-major millimetre buffer of `width * height` values.
    pub fn from_mm(width: u32, height: u32, depth_mm: Vec<f32>) -> Result<DepthImage, Pose3dError> {
        let expected = width as usize * height as usize;
        if depth_mm.len() != expected || width == 0 || height == 0 {
            return Err(Pose3dError::DepthSize {
                path: PathBuf::from("<memory>"),
                found_width: depth_mm.len() as u32,
                found_height: 1,
                expected_width: width,
                expected_height: height,
            });
        }
        Ok(DepthImage {
            width,
            height,
            depth_mm,
        })
    }

    /// Converts raw sensor units (as stored in the PNG) to millimetres: mm = raw * `depth_scale`.
    pub fn from_raw(
        width: u32,
        height: u32,
        raw: &[u16],
        depth_scale: f64,
    ) -> Result<DepthImage, Pose3dError> {
        let depth_mm = raw
            .iter()
            .map(|&value| (f64::from(value) * depth_scale) as f32)
            .collect();
        DepthImage::from_mm(width, height, depth_mm)
    }

    /// Reads a 16-bit single-channel PNG and scales it by `depth_scale` (mm per raw unit).
    pub fn load_png(path: &Path, depth_scale: f64) -> Result<DepthImage, Pose3dError> {
        let bytes = std::fs::read(path).map_err(|source| Pose3dError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        DepthImage::decode_png(&bytes, depth_scale, path)
    }

    /// [`DepthImage::load_png`] of a PNG already in memory; `source` only names it in errors.
    pub fn decode_png(
        bytes: &[u8],
        depth_scale: f64,
        source: &Path,
    ) -> Result<DepthImage, Pose3dError> {
        let decoded = image::load_from_memory_with_format(bytes, image::ImageFormat::Png).map_err(
            |error| Pose3dError::DepthDecode {
                path: source.to_path_buf(),
                source: error,
            },
        )?;
        let image::DynamicImage::ImageLuma16(buffer) = decoded else {
            return Err(Pose3dError::DepthFormat {
                path: source.to_path_buf(),
                found: format!("{:?}", decoded.color()),
            });
        };
        let (width, height) = buffer.dimensions();
        DepthImage::from_raw(width, height, buffer.as_raw(), depth_scale)
    }

    /// Checks that the image has the camera's size; `path` only names the source in the error.
    pub fn check_size(&self, width: u32, height: u32, path: &Path) -> Result<(), Pose3dError> {
        if self.width != width || self.height != height {
            return Err(Pose3dError::DepthSize {
                path: path.to_path_buf(),
                found_width: self.width,
                found_height: self.height,
                expected_width: width,
                expected_height: height,
            });
        }
        Ok(())
    }

    /// Width, pixels.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height, pixels.
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Depth of pixel `(x, y)` (column, row) in millimetres; `None` outside the image or without a
    /// measurement.
    pub fn depth_mm(&self, x: i64, y: i64) -> Option<f32> {
        if x < 0 || y < 0 || x >= i64::from(self.width) || y >= i64::from(self.height) {
            return None;
        }
        let value = self.depth_mm[y as usize * self.width as usize + x as usize];
        (value.is_finite() && value > 0.0).then_some(value)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_round_trip_scales_and_marks_holes() {
        let dir = tempfile::tempdir().expect("temporary directory");
        let path = dir.path().join("depth.png");
        let raw: Vec<u16> = vec![0, 1000, 4000, 65535, 7, 0];
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(3, 2, raw)
            .expect("buffer size")
            .save(&path)
            .expect("write png");
        let depth = DepthImage::load_png(&path, 0.25).expect("valid depth");
        assert_eq!((depth.width(), depth.height()), (3, 2));
        assert_eq!(depth.depth_mm(0, 0), None);
        assert_eq!(depth.depth_mm(1, 0), Some(250.0));
        assert_eq!(depth.depth_mm(2, 0), Some(1000.0));
        assert_eq!(depth.depth_mm(1, 1), Some(1.75));
        assert_eq!(depth.depth_mm(3, 0), None);
        assert_eq!(depth.depth_mm(0, -1), None);
        assert!(depth.check_size(3, 2, &path).is_ok());
        let message = depth
            .check_size(640, 480, &path)
            .expect_err("wrong size")
            .to_string();
        assert!(
            message.contains("depth.png") && message.contains("640x480"),
            "{message}"
        );
    }

    #[test]
    fn colour_png_is_rejected_with_the_file_name() {
        let dir = tempfile::tempdir().expect("temporary directory");
        let path = dir.path().join("rgb.png");
        image::RgbImage::new(2, 2).save(&path).expect("write png");
        let message = DepthImage::load_png(&path, 1.0)
            .expect_err("rgb")
            .to_string();
        assert!(
            message.contains("rgb.png") && message.contains("16-bit"),
            "{message}"
        );
        let missing = dir.path().join("missing.png");
        let message = DepthImage::load_png(&missing, 1.0)
            .expect_err("missing")
            .to_string();
        assert!(message.contains("missing.png"), "{message}");
    }
}
