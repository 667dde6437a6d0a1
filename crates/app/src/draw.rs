//! Raster drawing on RGB images for overlays and contact sheets: thick lines, rectangles,
//! arrows, mask tints and text (the 8x8 bitmap font of `font8x8`, scaled by whole pixels; no
//! system fonts). Coordinates are image pixels, x right, y down, pixel (i, j) centred on (i, j);
//! everything is clipped to the image.

use font8x8::UnicodeFonts;
use image::{Rgb, RgbImage};

/// Sets pixel `(x, y)` if it is inside the image.
pub fn put(image: &mut RgbImage, x: i64, y: i64, color: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < image.width() && (y as u32) < image.height() {
        image.put_pixel(x as u32, y as u32, Rgb(color));
    }
}

/// A line `width` pixels wide: every pixel within `width / 2` of the segment.
pub fn thick_line(image: &mut RgbImage, from: [f32; 2], to: [f32; 2], width: f32, color: [u8; 3]) {
    let r = (0.5 * width).max(0.5);
    let (x_min, x_max) = (from[0].min(to[0]) - r, from[0].max(to[0]) + r);
    let (y_min, y_max) = (from[1].min(to[1]) - r, from[1].max(to[1]) + r);
    let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
    let length2 = dx * dx + dy * dy;
    for y in (y_min.floor() as i64)..=(y_max.ceil() as i64) {
        for x in (x_min.floor() as i64)..=(x_max.ceil() as i64) {
            let (px, py) = (x as f32 - from[0], y as f32 - from[1]);
            let t = if length2 > 0.0 {
                ((px * dx + py * dy) / length2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (ex, ey) = (px - t * dx, py - t * dy);
            if ex * ex + ey * ey <= r * r {
                put(image, x, y, color);
            }
        }
    }
}

/// The outline of the box `[x, y, w, h]` (COCO: pixel columns x..x+w-1), `width` pixels thick,
/// drawn inside the box.
pub fn rectangle(image: &mut RgbImage, bbox: [f32; 4], width: u32, color: [u8; 3]) {
    let [x, y, w, h] = bbox.map(|v| v.round() as i64);
    for k in 0..width as i64 {
        let (x0, y0, x1, y1) = (x + k, y + k, x + w - 1 - k, y + h - 1 - k);
        if x0 > x1 || y0 > y1 {
            break;
        }
        for xi in x0..=x1 {
            put(image, xi, y0, color);
            put(image, xi, y1, color);
        }
        for yi in y0..=y1 {
            put(image, x0, yi, color);
            put(image, x1, yi, color);
        }
    }
}

/// An arrow from `from` to `to` with a head of two strokes, each `head` pixels long at 25 degrees.
pub fn arrow(
    image: &mut RgbImage,
    from: [f32; 2],
    to: [f32; 2],
    width: f32,
    head: f32,
    color: [u8; 3],
) {
    thick_line(image, from, to, width, color);
    let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
    let length = dx.hypot(dy);
    if length == 0.0 {
        return;
    }
    let (ux, uy) = (dx / length, dy / length);
    let (s, c) = 25f32.to_radians().sin_cos();
    for sign in [-1.0f32, 1.0] {
        // The shaft direction turned by +-25 degrees, pointing back from the tip.
        let (bx, by) = (-(ux * c - sign * uy * s), -(sign * ux * s + uy * c));
        thick_line(
            image,
            to,
            [to[0] + head * bx, to[1] + head * by],
            width,
            color,
        );
    }
}

/// Blends `color` over the pixels where `mask` (row-major, the image's size) is set, with
/// opacity `alpha` in [0, 1].
pub fn tint(image: &mut RgbImage, mask: &[bool], color: [u8; 3], alpha: f32) {
    assert_eq!(
        mask.len(),
        (image.width() * image.height()) as usize,
        "mask must match the image"
    );
    for (pixel, &m) in image.pixels_mut().zip(mask) {
        if m {
            for (channel, &target) in pixel.0.iter_mut().zip(&color) {
                let blended = (1.0 - alpha) * f32::from(*channel) + alpha * f32::from(target);
                *channel = blended.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

/// Draws `text` with its top-left corner at `(x, y)`, each font pixel `scale` x `scale` image
/// pixels (8 * scale pixels per character); characters the font lacks are drawn as `?`.
pub fn text(image: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, color: [u8; 3]) {
    let scale = scale.max(1) as i64;
    for (i, ch) in text.chars().enumerate() {
        let glyph = font8x8::BASIC_FONTS
            .get(ch)
            .or_else(|| font8x8::BASIC_FONTS.get('?'))
            .unwrap_or([0; 8]);
        let left = x + i as i64 * 8 * scale;
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                // font8x8 stores the leftmost pixel in the least significant bit.
                if bits & (1 << col) != 0 {
                    for sy in 0..scale {
                        for sx in 0..scale {
                            put(
                                image,
                                left + col * scale + sx,
                                y + row as i64 * scale + sy,
                                color,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// Width in pixels of `text` drawn at `scale`.
pub fn text_width(text: &str, scale: u32) -> u32 {
    text.chars().count() as u32 * 8 * scale.max(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    const WHITE: [u8; 3] = [255, 255, 255];

    fn count_set(image: &RgbImage) -> usize {
        image.pixels().filter(|p| p.0 != [0, 0, 0]).count()
    }

    #[test]
    fn rectangle_outlines_the_coco_box() {
        let mut image = RgbImage::new(12, 12);
        rectangle(&mut image, [2.0, 3.0, 5.0, 4.0], 1, WHITE);
        assert_eq!(count_set(&image), 2 * 5 + 2 * 4 - 4);
        assert_eq!(image.get_pixel(6, 6).0, WHITE);
        assert_eq!(image.get_pixel(7, 6).0, [0, 0, 0]);
    }

    #[test]
    fn thick_line_has_its_width() {
        let mut image = RgbImage::new(20, 20);
        thick_line(&mut image, [2.0, 10.0], [17.0, 10.0], 3.0, WHITE);
        let column: Vec<bool> = (0..20).map(|y| image.get_pixel(10, y).0 == WHITE).collect();
        assert_eq!(column.iter().filter(|&&b| b).count(), 3);
        assert!(column[9] && column[10] && column[11]);
    }

    #[test]
    fn arrow_head_points_back_from_the_tip() {
        let mut image = RgbImage::new(30, 30);
        arrow(&mut image, [5.0, 15.0], [25.0, 15.0], 1.0, 6.0, WHITE);
        // Head strokes go back (left) and to both sides of the shaft.
        assert_eq!(image.get_pixel(21, 13).0, WHITE);
        assert_eq!(image.get_pixel(21, 17).0, WHITE);
        assert_eq!(image.get_pixel(27, 13).0, [0, 0, 0]);
    }

    #[test]
    fn tint_blends_only_masked_pixels() {
        let mut image = RgbImage::from_pixel(2, 1, Rgb([100, 100, 100]));
        tint(&mut image, &[true, false], [200, 0, 100], 0.5);
        assert_eq!(image.get_pixel(0, 0).0, [150, 50, 100]);
        assert_eq!(image.get_pixel(1, 0).0, [100, 100, 100]);
    }

    #[test]
    fn text_draws_glyphs_at_scale() {
        let mut image = RgbImage::new(40, 20);
        text(&mut image, 0, 0, "I", 2, WHITE);
        let set = count_set(&image);
        let glyph = font8x8::BASIC_FONTS.get('I').expect("I exists");
        let bits: u32 = glyph.iter().map(|b| b.count_ones()).sum();
        assert_eq!(set as u32, 4 * bits);
        assert_eq!(text_width("abc", 2), 48);
    }
}
