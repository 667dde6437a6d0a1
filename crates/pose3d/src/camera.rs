//! Pinhole camera of the dataset (`camera.json`, docs/design.md): intrinsics in pixels plus the depth scale, and
//! the two maps stage 2 needs, pixel -> viewing ray and (pixel, depth) -> 3-D point.
//!
//! Frames and units: the OpenCV camera frame (x right, y down, z forward), millimetres for points built
//! from depth. Pixel convention, the generator's (crates/synth render/mod.rs): OpenCV pixel coordinates,
//! pixel `(i, j)` (column, row) centred on `(u, v) = (i, j)`, a camera-frame point `(X, Y, Z)` projecting
//! to `u = fx X / Z + cx`, `v = fy Y / Z + cy`. COCO boxes count whole pixels (`[x, y, w, h]` spans
//! columns `x..x+w-1`, so `u` from `x - 0.5` to `x + w - 0.5`): [`box_centre_px`] converts.

use std::path::{Path, PathBuf};

use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::Pose3dError;

/// Offset from a COCO box coordinate (pixel edges) to the camera's pixel coordinates (pixel centres).
pub const BOX_TO_PIXEL_OFFSET: f64 = -0.5;

/// Centre `(u, v)` of a COCO box `[x, y, w, h]` in the camera's pixel coordinates.
pub fn box_centre_px(bbox_xywh: &[f64; 4]) -> (f64, f64) {
    let [x, y, w, h] = *bbox_xywh;
    (
        x + 0.5 * w + BOX_TO_PIXEL_OFFSET,
        y + 0.5 * h + BOX_TO_PIXEL_OFFSET,
    )
}

/// Intrinsics and depth scale, exactly the fields of `camera.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels (continuous coordinates).
    pub cx: f64,
    /// Principal point y, pixels (continuous coordinates).
    pub cy: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Millimetres per raw depth unit: depth_mm = raw u16 value * depth_scale.
    pub depth_scale: f64,
}

impl Camera {
    /// Reads and validates `camera.json` (extra fields are ignored).
    pub fn load_json(path: &Path) -> Result<Camera, Pose3dError> {
        let text = std::fs::read_to_string(path).map_err(|source| Pose3dError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let camera: Camera =
            serde_json::from_str(&text).map_err(|source| Pose3dError::CameraJson {
                path: path.to_path_buf(),
                source,
            })?;
        camera.validate(path)?;
        Ok(camera)
    }

    /// Checks that every value is usable; `path` only names the source in the error.
    pub fn validate(&self, path: &Path) -> Result<(), Pose3dError> {
        let invalid = |problem: String| Pose3dError::InvalidCamera {
            path: PathBuf::from(path),
            problem,
        };
        for (name, value) in [
            ("fx", self.fx),
            ("fy", self.fy),
            ("depth_scale", self.depth_scale),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(invalid(format!(
                    "{name} must be a positive number, found {value}"
                )));
            }
        }
        for (name, value) in [("cx", self.cx), ("cy", self.cy)] {
            if !value.is_finite() {
                return Err(invalid(format!("{name} must be finite, found {value}")));
            }
        }
        if self.width == 0 || self.height == 0 {
            return Err(invalid(format!(
                "image size must be positive, found {}x{}",
                self.width, self.height
            )));
        }
        Ok(())
    }

    /// Viewing ray through the continuous image point `(u, v)`, camera frame, scaled so that z = 1
    /// (a point at depth Z along it is `Z * ray`).
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// 3-D point, camera frame, millimetres, seen at the continuous image point `(u, v)` with z-depth
    /// `depth_mm` (depth is distance along the optical axis, not along the ray).
    pub fn back_project_mm(&self, u: f64, v: f64, depth_mm: f64) -> Vector3<f64> {
        self.ray(u, v) * depth_mm
    }

    /// Continuous image point of a camera-frame point (any unit); `None` behind or on the camera plane.
    pub fn project(&self, point: &Vector3<f64>) -> Option<Vector2<f64>> {
        if point.z <= 0.0 {
            return None;
        }
        Some(Vector2::new(
            self.fx * point.x / point.z + self.cx,
            self.fy * point.y / point.z + self.cy,
        ))
    }

    /// Whether the image point `(u, v)` lies on the image (pixels span `[i - 0.5, i + 0.5)`).
    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= -0.5
            && v >= -0.5
            && u < f64::from(self.width) - 0.5
            && v < f64::from(self.height) - 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> Camera {
        Camera {
            fx: 600.0,
            fy: 610.0,
            cx: 320.0,
            cy: 240.0,
            width: 640,
            height: 480,
            depth_scale: 0.1,
        }
    }

    #[test]
    fn back_projection_inverts_projection() {
        let camera = camera();
        let point = camera.back_project_mm(100.25, 400.5, 812.0);
        assert!((point.z - 812.0).abs() < 1e-12);
        let pixel = camera
            .project(&point)
            .expect("point is in front of the camera");
        assert!((pixel.x - 100.25).abs() < 1e-9 && (pixel.y - 400.5).abs() < 1e-9);
        assert!(camera.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn box_centre_is_the_centre_pixel() {
        // Columns 10..=13 and rows 20..=20: centre between pixels 11 and 12, on row 20.
        assert_eq!(box_centre_px(&[10.0, 20.0, 4.0, 1.0]), (11.5, 20.0));
        let camera = camera();
        assert!(camera.contains(-0.5, 479.4) && !camera.contains(639.5, 0.0));
    }

    #[test]
    fn principal_point_ray_is_the_optical_axis() {
        let ray = camera().ray(320.0, 240.0);
        assert_eq!(ray, Vector3::new(0.0, 0.0, 1.0));
    }

    #[test]
    fn load_rejects_bad_values_and_names_the_file() {
        let dir = tempfile::tempdir().expect("temporary directory");
        let path = dir.path().join("camera.json");
        std::fs::write(
            &path,
            r#"{"fx": -1, "fy": 600, "cx": 320, "cy": 240, "width": 640, "height": 480, "depth_scale": 1}"#,
        )
        .expect("write camera");
        let message = Camera::load_json(&path)
            .expect_err("negative fx")
            .to_string();
        assert!(
            message.contains("camera.json") && message.contains("fx"),
            "{message}"
        );

        std::fs::write(&path, r#"{"fx": 600}"#).expect("write camera");
        let message = Camera::load_json(&path)
            .expect_err("missing fields")
            .to_string();
        assert!(
            message.contains("camera.json") && message.contains("fy"),
            "{message}"
        );

        std::fs::write(
            &path,
            r#"{"fx": 600, "fy": 600, "cx": 320, "cy": 240, "width": 640, "height": 480, "depth_scale": 0.25, "extra": 1}"#,
        )
        .expect("write camera");
        let camera = Camera::load_json(&path).expect("valid camera");
        assert_eq!(camera.depth_scale, 0.25);
    }
}
