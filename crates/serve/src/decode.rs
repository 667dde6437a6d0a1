//! Request bodies to pixels, refusing what would cost more than the limits before paying for it: the
//! format is sniffed from the bytes (PNG or JPEG, whatever the content type claims), the size is read
//! from the header and checked against the pixel limit, and the decoder runs under an allocation
//! limit. Decoding is the same as `detr_pose_dataset::image::load_rgb`'s (a JPEG cut short is refused
//! by both), so a request gets the pixels `predict` gets from the same file.

use std::io::Cursor;
use std::path::Path;

use detr_pose_dataset::image::{RgbImage, jpeg_is_complete};
use detr_pose_pose3d::{Camera, DepthImage};
use image::{ImageFormat, ImageReader, Limits};

use crate::error::ApiError;

/// Bytes per pixel the decoder may allocate beyond the image itself (16-bit RGBA and scratch).
const ALLOC_BYTES_PER_PIXEL: u64 = 16;

/// The image format of `bytes`, PNG or JPEG; anything else is 415.
fn sniff(bytes: &[u8], part: &str) -> Result<ImageFormat, ApiError> {
    if bytes.is_empty() {
        return Err(ApiError::bad_request(
            "empty_image",
            format!("{part}: the body is empty"),
        ));
    }
    match image::guess_format(bytes) {
        Ok(format @ (ImageFormat::Png | ImageFormat::Jpeg)) => Ok(format),
        Ok(other) => Err(ApiError::unsupported(format!(
            "{part}: a {other:?} image; send PNG or JPEG"
        ))),
        Err(_) => Err(ApiError::unsupported(format!(
            "{part}: not a PNG or JPEG image"
        ))),
    }
}

/// A reader of `bytes` as `format` under the limits of an image of at most `max_pixels`.
fn reader(bytes: &[u8], format: ImageFormat, max_pixels: u64) -> ImageReader<Cursor<&[u8]>> {
    let mut reader = ImageReader::with_format(Cursor::new(bytes), format);
    let mut limits = Limits::default();
    limits.max_alloc = Some(max_pixels.saturating_mul(ALLOC_BYTES_PER_PIXEL));
    reader.limits(limits);
    reader
}

/// Reads the header's size and refuses an empty image or one above `max_pixels`.
fn checked_size(
    bytes: &[u8],
    format: ImageFormat,
    max_pixels: u64,
    part: &str,
) -> Result<(u32, u32), ApiError> {
    let (width, height) = reader(bytes, format, max_pixels)
        .into_dimensions()
        .map_err(|e| ApiError::bad_request("bad_image", format!("{part}: {e}")))?;
    if width == 0 || height == 0 {
        return Err(ApiError::bad_request(
            "bad_image",
            format!("{part}: the image is {width}x{height}"),
        ));
    }
    let pixels = u64::from(width) * u64::from(height);
    if pixels > max_pixels {
        return Err(ApiError::too_large(format!(
            "{part}: {width}x{height} is {pixels} pixels, above the limit of {max_pixels}"
        )));
    }
    Ok((width, height))
}

/// Decodes an RGB image (alpha dropped, grey expanded, 16-bit scaled to 8-bit) from a PNG or JPEG
/// body of at most `max_pixels`; `part` names it in errors.
pub fn decode_rgb(bytes: &[u8], max_pixels: u64, part: &str) -> Result<RgbImage, ApiError> {
    let format = sniff(bytes, part)?;
    checked_size(bytes, format, max_pixels, part)?;
    if format == ImageFormat::Jpeg && !jpeg_is_complete(bytes) {
        return Err(ApiError::bad_request(
            "bad_image",
            format!("{part}: truncated JPEG: no end-of-image marker after the last scan"),
        ));
    }
    let image = reader(bytes, format, max_pixels)
        .decode()
        .map_err(|e| ApiError::bad_request("bad_image", format!("{part}: {e}")))?;
    Ok(image.to_rgb8())
}

/// Decodes a 16-bit single-channel depth PNG as millimetres (raw value x the camera's
/// `depth_scale`); `part` names it in errors.
pub fn decode_depth(
    bytes: &[u8],
    camera: &Camera,
    max_pixels: u64,
    part: &str,
) -> Result<DepthImage, ApiError> {
    if sniff(bytes, part)? != ImageFormat::Png {
        return Err(ApiError::unsupported(format!(
            "{part}: depth must be a 16-bit PNG, found JPEG"
        )));
    }
    checked_size(bytes, ImageFormat::Png, max_pixels, part)?;
    DepthImage::decode_png(bytes, camera.depth_scale, Path::new(part))
        .map_err(|e| ApiError::bad_request("bad_depth", e.to_string()))
}

/// Reads and checks a camera JSON (`{fx, fy, cx, cy, width, height, depth_scale}`).
pub fn decode_camera(bytes: &[u8], part: &str) -> Result<Camera, ApiError> {
    let camera: Camera = serde_json::from_slice(bytes)
        .map_err(|e| ApiError::bad_request("bad_camera", format!("{part}: {e}")))?;
    camera
        .validate(Path::new(part))
        .map_err(|e| ApiError::bad_request("bad_camera", e.to_string()))?;
    Ok(camera)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(width: u32, height: u32) -> Vec<u8> {
        let image = RgbImage::from_fn(width, height, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut bytes = Vec::new();
        image
            .write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
            .unwrap();
        bytes
    }

    #[test]
    fn decodes_what_load_rgb_reads() {
        let bytes = png(13, 9);
        let dir =
            std::env::temp_dir().join(format!("detr-pose-serve-decode-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.png");
        std::fs::write(&path, &bytes).unwrap();
        let from_file = detr_pose_dataset::image::load_rgb(&path).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(decode_rgb(&bytes, 1000, "image").unwrap(), from_file);
    }

    #[test]
    fn refuses_by_header_before_decoding() {
        let bytes = png(100, 50);
        let error = decode_rgb(&bytes, 4999, "image").unwrap_err();
        assert_eq!(error.status, axum::http::StatusCode::PAYLOAD_TOO_LARGE);
        assert!(error.detail.contains("100x50"), "{}", error.detail);
        assert!(decode_rgb(&bytes, 5000, "image").is_ok());
    }

    #[test]
    fn names_truncated_and_foreign_bodies() {
        let bytes = png(20, 20);
        let truncated = decode_rgb(&bytes[..bytes.len() / 2], 1000, "image").unwrap_err();
        assert_eq!(truncated.status, axum::http::StatusCode::BAD_REQUEST);
        let foreign = decode_rgb(b"GIF89a not really", 1000, "image").unwrap_err();
        assert_eq!(
            foreign.status,
            axum::http::StatusCode::UNSUPPORTED_MEDIA_TYPE
        );
        let text = decode_rgb(b"hello", 1000, "image").unwrap_err();
        assert_eq!(text.status, axum::http::StatusCode::UNSUPPORTED_MEDIA_TYPE);
    }

    #[test]
    fn depth_must_be_sixteen_bit() {
        let camera = Camera {
            fx: 500.0,
            fy: 500.0,
            cx: 10.0,
            cy: 10.0,
            width: 20,
            height: 20,
            depth_scale: 0.1,
        };
        let rgb = decode_depth(&png(20, 20), &camera, 1000, "depth").unwrap_err();
        assert_eq!(rgb.code, "bad_depth");
        let depth = image::ImageBuffer::<image::Luma<u16>, _>::from_fn(4, 3, |x, _| {
            image::Luma([x as u16 * 100])
        });
        let mut bytes = Vec::new();
        depth
            .write_to(&mut Cursor::new(&mut bytes), ImageFormat::Png)
            .unwrap();
        let decoded = decode_depth(&bytes, &camera, 1000, "depth").unwrap();
        assert_eq!((decoded.width(), decoded.height()), (4, 3));
        assert_eq!(decoded.depth_mm(2, 1), Some(20.0));
        let camera_error = decode_camera(
            br#"{"fx": -1, "fy": 1, "cx": 0, "cy": 0, "width": 2, "height": 2, "depth_scale": 1}"#,
            "camera",
        )
        .unwrap_err();
        assert_eq!(camera_error.code, "bad_camera");
        assert!(decode_camera(b"{not json", "camera").is_err());
    }
}
