//! Padded batches with padding masks, as DETR's `NestedTensor` (`util/misc.py`,
//! `nested_tensor_from_tensor_list`): every image is copied into the top-left corner of a zero canvas of
//! the batch's largest height and largest width, and the mask is `true` on the padding.

use crate::error::DatasetError;
use crate::image::NormalizedImage;

/// A batch of normalised images padded to a common size.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageBatch {
    /// `[batch, 3, height, width]` normalised pixels, row-major; padding holds 0.
    pub pixels: Vec<f32>,
    /// `[batch, height, width]`, `true` where the pixel is padding (outside that image).
    pub padding_mask: Vec<bool>,
    /// Per image, its own `(height, width)` in pixels before padding (the size boxes are normalised by).
    pub image_sizes: Vec<[usize; 2]>,
    /// Padded height in pixels: the largest image height in the batch.
    pub height: usize,
    /// Padded width in pixels: the largest image width in the batch.
    pub width: usize,
}

impl ImageBatch {
    /// Pads `images` to the largest height and width among them. Errors on an empty list or an image
    /// whose pixel buffer does not hold `3 * height * width` values.
    pub fn from_images(images: &[NormalizedImage]) -> Result<Self, DatasetError> {
        if images.is_empty() {
            return Err(DatasetError::InvalidConfig {
                what: "batch",
                problem: "no images".into(),
            });
        }
        for (index, image) in images.iter().enumerate() {
            if image.pixels.len() != 3 * image.height * image.width {
                return Err(DatasetError::InvalidConfig {
                    what: "batch",
                    problem: format!(
                        "image {index} holds {} values, expected 3 x {} x {}",
                        image.pixels.len(),
                        image.height,
                        image.width
                    ),
                });
            }
        }
        let height = images.iter().map(|image| image.height).max().unwrap_or(0);
        let width = images.iter().map(|image| image.width).max().unwrap_or(0);
        let batch = images.len();
        let mut pixels = vec![0f32; batch * 3 * height * width];
        let mut padding_mask = vec![true; batch * height * width];
        for (b, image) in images.iter().enumerate() {
            for channel in 0..3 {
                for y in 0..image.height {
                    let source_start = (channel * image.height + y) * image.width;
                    let target_start = ((b * 3 + channel) * height + y) * width;
                    pixels[target_start..target_start + image.width]
                        .copy_from_slice(&image.pixels[source_start..source_start + image.width]);
                }
            }
            for y in 0..image.height {
                let start = (b * height + y) * width;
                padding_mask[start..start + image.width].fill(false);
            }
        }
        Ok(Self {
            pixels,
            padding_mask,
            image_sizes: images.iter().map(|i| [i.height, i.width]).collect(),
            height,
            width,
        })
    }

    /// Number of images.
    pub fn batch_size(&self) -> usize {
        self.image_sizes.len()
    }

    /// `[batch, 3, height, width]` of [`Self::pixels`].
    pub fn pixel_dims(&self) -> [usize; 4] {
        [self.batch_size(), 3, self.height, self.width]
    }

    /// `[batch, height, width]` of [`Self::padding_mask`].
    pub fn mask_dims(&self) -> [usize; 3] {
        [self.batch_size(), self.height, self.width]
    }

    /// The images `images` of the batch, still padded to the whole batch's size (a shard of a
    /// data-parallel step sees the pixels and padding it would have seen in the whole batch).
    /// Panics when the range is out of the batch.
    pub fn slice(&self, images: std::ops::Range<usize>) -> ImageBatch {
        let plane = self.height * self.width;
        ImageBatch {
            pixels: self.pixels[images.start * 3 * plane..images.end * 3 * plane].to_vec(),
            padding_mask: self.padding_mask[images.start * plane..images.end * plane].to_vec(),
            image_sizes: self.image_sizes[images].to_vec(),
            height: self.height,
            width: self.width,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An image whose value at (channel, y, x) is `channel * 100 + y * 10 + x + offset`.
    fn image(height: usize, width: usize, offset: f32) -> NormalizedImage {
        let mut pixels = Vec::new();
        for channel in 0..3 {
            for y in 0..height {
                for x in 0..width {
                    pixels.push((channel * 100 + y * 10 + x) as f32 + offset);
                }
            }
        }
        NormalizedImage {
            pixels,
            height,
            width,
        }
    }

    #[test]
    fn a_slice_keeps_its_images_and_the_whole_batchs_padding() {
        let images = [image(2, 5, 0.0), image(4, 3, 0.5), image(1, 1, 0.25)];
        let whole = ImageBatch::from_images(&images).unwrap();
        let part = whole.slice(1..3);
        assert_eq!(part.pixel_dims(), [2, 3, 4, 5]);
        assert_eq!(part.image_sizes, vec![[4, 3], [1, 1]]);
        let plane = 4 * 5;
        assert_eq!(part.pixels, whole.pixels[3 * plane..]);
        assert_eq!(part.padding_mask, whole.padding_mask[plane..]);
        // The middle image alone would be padded to its own size; its slice is not.
        assert_eq!(ImageBatch::from_images(&images[1..2]).unwrap().width, 3);
        assert_eq!(whole.slice(1..2).width, 5);
    }

    #[test]
    fn pads_to_the_largest_height_and_width() {
        // Neither image is the largest in both dimensions.
        let batch = ImageBatch::from_images(&[image(2, 5, 0.0), image(4, 3, 0.5)]).unwrap();
        assert_eq!(batch.pixel_dims(), [2, 3, 4, 5]);
        assert_eq!(batch.mask_dims(), [2, 4, 5]);
        assert_eq!(batch.pixels.len(), 2 * 3 * 4 * 5);
        assert_eq!(batch.padding_mask.len(), 2 * 4 * 5);
        assert_eq!(batch.image_sizes, vec![[2, 5], [4, 3]]);
        let mask = |b: usize, y: usize, x: usize| batch.padding_mask[(b * 4 + y) * 5 + x];
        let pixel =
            |b: usize, c: usize, y: usize, x: usize| batch.pixels[((b * 3 + c) * 4 + y) * 5 + x];
        for y in 0..4 {
            for x in 0..5 {
                assert_eq!(mask(0, y, x), y >= 2, "image 0 at ({y}, {x})");
                assert_eq!(mask(1, y, x), x >= 3, "image 1 at ({y}, {x})");
                for c in 0..3 {
                    let inside0 = y < 2;
                    let inside1 = x < 3;
                    let want0 = if inside0 {
                        (c * 100 + y * 10 + x) as f32
                    } else {
                        0.0
                    };
                    let want1 = if inside1 {
                        (c * 100 + y * 10 + x) as f32 + 0.5
                    } else {
                        0.0
                    };
                    assert_eq!(pixel(0, c, y, x), want0);
                    assert_eq!(pixel(1, c, y, x), want1);
                }
            }
        }
    }

    #[test]
    fn a_single_image_has_no_padding() {
        let single = image(3, 4, 1.0);
        let batch = ImageBatch::from_images(std::slice::from_ref(&single)).unwrap();
        assert!(batch.padding_mask.iter().all(|pad| !pad));
        assert_eq!(batch.pixels, single.pixels);
    }

    #[test]
    fn empty_and_inconsistent_inputs_are_errors() {
        assert!(ImageBatch::from_images(&[]).is_err());
        let mut bad = image(2, 2, 0.0);
        bad.pixels.pop();
        let err = ImageBatch::from_images(&[bad]).unwrap_err();
        assert!(err.to_string().contains("11 values"));
    }
}
