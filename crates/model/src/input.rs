//! The network's input: a padded [`ImageBatch`] (plain `f32` / `bool` buffers from the dataset crate)
//! as the two tensors [`crate::nn::detr::DetrPose::forward`] takes, DETR's `NestedTensor` (`tensors`,
//! `mask`).

use burn::prelude::*;
use detr_pose_dataset::batch::ImageBatch;

/// `(images [batch, 3, H, W], padding_mask [batch, H, W] true = padding)` on `device`.
pub fn batch_tensors(batch: &ImageBatch, device: &Device) -> (Tensor<4>, Tensor<3, Bool>) {
    let images = Tensor::<4>::from_data(
        TensorData::new(batch.pixels.clone(), batch.pixel_dims()),
        device,
    );
    let mask = Tensor::<3, Bool>::from_data(
        TensorData::new(batch.padding_mask.clone(), batch.mask_dims()),
        device,
    );
    (images, mask)
}

/// Each image's unpadded `(width, height)` in cells of a padding mask `[batch, h, w]` (row-major,
/// true = padding; images sit top-left, so the first row and column count it), at least 1 each.
pub fn unpadded_sizes(padded: &[bool], h: usize, w: usize) -> Vec<(usize, usize)> {
    padded
        .chunks_exact(h * w)
        .map(|image| {
            let width = (0..w).filter(|&x| !image[x]).count().max(1);
            let height = (0..h).filter(|&y| !image[y * w]).count().max(1);
            (width, height)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use detr_pose_dataset::image::NormalizedImage;

    #[test]
    fn tensors_keep_values_and_mask() {
        let _rng = crate::test_rng::lock();
        let image = |height: usize, width: usize, value: f32| NormalizedImage {
            pixels: vec![value; 3 * height * width],
            height,
            width,
        };
        let batch = ImageBatch::from_images(&[image(2, 3, 1.5), image(1, 1, -2.0)]).unwrap();
        let (images, mask) = batch_tensors(&batch, &Device::flex());
        assert_eq!(images.dims(), [2, 3, 2, 3]);
        assert_eq!(mask.dims(), [2, 2, 3]);
        let pixels = images.into_data().try_into_vec::<f32>().unwrap();
        assert_eq!(pixels, batch.pixels);
        let padding = mask.into_data().try_into_vec::<bool>().unwrap();
        assert_eq!(padding, batch.padding_mask);
        // Image 1 occupies only (0, 0).
        assert_eq!(padding[6..12], [false, true, true, true, true, true]);
        assert_eq!(unpadded_sizes(&padding, 2, 3), vec![(3, 2), (1, 1)]);
    }
}
