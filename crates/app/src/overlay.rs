//! The pick-list overlay, as the paper's Fig. 7 draws its detections: for each detection its box,
//! an arrow along the predicted direction and a label `name score v visibility`.

use detr_pose_dataset::Detection;
use image::RgbImage;

use crate::draw;

/// Box colour by category id (RGB): 1 orange, 2 blue, 3 green (the generator's bottle, can, box),
/// others magenta.
fn colour(category_id: u64) -> [u8; 3] {
    match category_id {
        1 => [255, 140, 0],
        2 => [30, 144, 255],
        3 => [50, 205, 50],
        _ => [255, 0, 255],
    }
}

/// Image pixels per font pixel of the overlay labels: 8x8 glyphs up to HD, 16x16 from 1280 pixels
/// wide (at 640x480, 16x16 labels of a full bin covered the objects they name).
fn label_scale(image: &RgbImage) -> u32 {
    if image.width() >= 1280 { 2 } else { 1 }
}

/// The overlay: for each detection its box, an arrow from the box centre along the predicted
/// direction (the vector's sense; for bottles base -> neck), as the paper's Fig. 7 draws it,
/// reaching 80 % of the way to the box edge, and a label `name score v visibility` on a strip of the
/// box colour above it.
/// `name` gives each category id's name. The first detection (the first to pick) ends on top.
pub fn overlay(
    image: &RgbImage,
    detections: &[Detection],
    name: impl Fn(u64) -> String,
) -> RgbImage {
    let mut canvas = image.clone();
    for detection in detections.iter().rev() {
        let rgb = colour(detection.category_id);
        let [x0, y0, x1, y1] = detection.bbox_xyxy().map(|v| v as f32);
        draw::rectangle(&mut canvas, detection.bbox.map(|v| v as f32), 2, rgb);
        if let Some([dx, dy]) = detection.rotation.map(|v| v.map(|c| c as f32)) {
            let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
            // Distance from the centre to the box edge along (dx, dy).
            let half = |extent: f32, component: f32| {
                if component.abs() < 1e-6 {
                    f32::INFINITY
                } else {
                    (extent / 2.0) / component.abs()
                }
            };
            let reach = 0.8 * half(x1 - x0, dx).min(half(y1 - y0, dy));
            if reach.is_finite() && reach > 1.0 {
                let tail = [cx, cy];
                let head = [cx + dx * reach, cy + dy * reach];
                let barb = (0.3 * reach).clamp(4.0, 16.0);
                draw::arrow(&mut canvas, tail, head, 2.0, barb, rgb);
            }
        }
        let mut text = format!("{} {:.2}", name(detection.category_id), detection.score);
        if let Some(visibility) = detection.visibility {
            text.push_str(&format!(" v{visibility:.2}"));
        }
        label(&mut canvas, [x0, y0], &text, rgb);
    }
    canvas
}

/// `text` in white on a strip of `background` whose bottom-left corner is `at` (a box's top-left),
/// moved inside the image where it would leave it.
fn label(canvas: &mut RgbImage, at: [f32; 2], text: &str, background: [u8; 3]) {
    let scale = label_scale(canvas);
    let pad = i64::from(scale);
    let width = i64::from(draw::text_width(text, scale)) + 2 * pad;
    let height = 8 * i64::from(scale) + 2 * pad;
    let x0 = (at[0].round() as i64).clamp(0, (i64::from(canvas.width()) - width).max(0));
    let y0 = (at[1].round() as i64 - height).clamp(0, (i64::from(canvas.height()) - height).max(0));
    for y in y0..y0 + height {
        for x in x0..x0 + width {
            draw::put(canvas, x, y, background);
        }
    }
    draw::text(canvas, x0 + pad, y0 + pad, text, scale, [255, 255, 255]);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn detection(visibility: f64, rotation: [f64; 2]) -> Detection {
        Detection {
            image_id: 0,
            category_id: 1,
            bbox: [10.0, 10.0, 40.0, 20.0],
            score: 0.9,
            rotation: Some(rotation),
            visibility: Some(visibility),
            polarity: None,
            probs: None,
            query: Some(0),
        }
    }

    #[test]
    fn overlay_draws_the_box_and_the_arrow_in_the_class_colour() {
        let image = RgbImage::from_pixel(64, 48, image::Rgb([0, 0, 0]));
        let out = overlay(&image, &[detection(0.8, [1.0, 0.0])], |_| "bottle".into());
        assert_eq!(out.dimensions(), (64, 48));
        let orange = [255, 140, 0];
        // The box's left edge, away from the label.
        assert_eq!(out.get_pixel(10, 25).0, orange);
        // The arrow starts at the centre (30, 20) and points right (to x 46), as the paper's Fig. 7.
        assert_eq!(out.get_pixel(30, 20).0, orange);
        assert_eq!(out.get_pixel(40, 20).0, orange);
        assert_eq!(
            out.get_pixel(20, 20).0,
            [0, 0, 0],
            "nothing behind the centre"
        );
        // A pixel inside the box, off the arrow, stays black.
        assert_eq!(out.get_pixel(20, 26).0, [0, 0, 0]);
        // The input is untouched.
        assert_eq!(image.get_pixel(10, 25).0, [0, 0, 0]);
    }
}
