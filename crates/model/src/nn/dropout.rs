//! Dropout masks that stay the same whichever thread draws them first (data-parallel training).
//!
//! burn's `Dropout` draws its Bernoulli masks from the device's one generator. Two shards of a batch
//! trained on two threads would share that generator in an order that depends on scheduling, so the
//! masks, and the whole run, would change from run to run. Inside [`with_mask_seed`] the masks come
//! instead from a generator owned by the calling thread (ChaCha8 from that seed), so a shard's masks
//! depend on its seed alone. Outside it they come from the device, drawn exactly as
//! `Dropout::forward` draws them (a single-threaded run is unchanged, draw for draw; tested in
//! `tests/device_rng.rs`, a process of its own, as the device generator is global).

use std::cell::RefCell;

use burn::nn::Dropout;
use burn::prelude::*;
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;

thread_local! {
    /// The calling thread's mask generator, set by [`with_mask_seed`].
    static MASKS: RefCell<Option<ChaCha8Rng>> = const { RefCell::new(None) };
}

/// Runs `f` with this thread's dropout masks drawn from a ChaCha8 generator seeded with `seed`; the
/// previous generator (usually none) is back afterwards, also when `f` panics.
pub fn with_mask_seed<R>(seed: u64, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<ChaCha8Rng>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let previous = self.0.take();
            MASKS.with(|m| *m.borrow_mut() = previous);
        }
    }
    let previous = MASKS.with(|m| m.replace(Some(ChaCha8Rng::seed_from_u64(seed))));
    let _restore = Restore(previous);
    f()
}

/// `layer` applied to `input`: identity off the autodiff device, for a frozen layer and at
/// probability 0; otherwise `input * mask / (1 - p)` with mask ~ Bernoulli(1 - p), the mask from
/// [`with_mask_seed`]'s generator when one is set, else from the device (burn's `Dropout::forward`).
pub fn dropout<const D: usize>(layer: &Dropout, input: Tensor<D>) -> Tensor<D> {
    if !layer.training.is_enabled() || !input.device().is_autodiff() || layer.prob == 0.0 {
        return input;
    }
    let shape = input.shape();
    let keep = 1.0 - layer.prob;
    let Some(mask) = MASKS.with(|m| {
        m.borrow_mut()
            .as_mut()
            .map(|rng| scaled_bernoulli(rng, shape.num_elements(), keep))
    }) else {
        return layer.forward(input);
    };
    // One multiplication by `mask / (1 - p)`: the same values, bit for bit, as `input * mask` then
    // `* (1 / (1 - p))` (x * 1 = x), with one autodiff node fewer.
    let mask = Tensor::<D>::from_data(TensorData::new(mask, shape), &input.device());
    input * mask
}

/// Mask elements per rayon task in [`scaled_bernoulli`].
const MASK_CHUNK: usize = 1 << 16;

/// `count` draws of Bernoulli(`keep`) from 32-bit uniforms (`u < keep * 2^32`), as 0 for a dropped
/// element and `1 / keep` for a kept one (the inverted-dropout scale).
///
/// Element `i` takes the generator's `i`-th next word, exactly as `count` calls of `next_u32`
/// would, and the generator ends where they would leave it; but the words are produced in
/// chunks of [`MASK_CHUNK`], each from a copy of the generator moved to its own word position
/// (ChaCha is seekable), filled in bulk and thresholded in a loop the compiler vectorises, the
/// chunks split over the calling thread's rayon pool. The attention weights' masks of a `lite`
/// step are some 30 million words; drawn one call at a time on one thread they were 4 % of the
/// step's samples (`Vec::from_iter` and ChaCha's refill).
fn scaled_bernoulli(rng: &mut ChaCha8Rng, count: usize, keep: f64) -> Vec<f32> {
    use rayon::prelude::*;
    let threshold = (keep * 4_294_967_296.0).min(u32::MAX as f64) as u32;
    let scale = (1.0 / keep) as f32;
    let start = rng.get_word_pos();
    let (seed, stream) = (rng.get_seed(), rng.get_stream());
    let mut mask = vec![0.0f32; count];
    mask.par_chunks_mut(MASK_CHUNK)
        .enumerate()
        .for_each(|(chunk, out)| {
            let mut words = ChaCha8Rng::from_seed(seed);
            words.set_stream(stream);
            words.set_word_pos(start + (chunk * MASK_CHUNK) as u128);
            let mut bytes = vec![0u8; out.len() * 4];
            words.fill_bytes(&mut bytes);
            for (m, word) in out.iter_mut().zip(bytes.chunks_exact(4)) {
                let u = u32::from_le_bytes([word[0], word[1], word[2], word[3]]);
                *m = if u < threshold { scale } else { 0.0 };
            }
        });
    rng.set_word_pos(start + count as u128);
    mask
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::DropoutConfig;

    fn ones(device: &Device) -> Tensor<2> {
        Tensor::<2>::ones([64, 128], device)
    }

    fn values(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().unwrap()
    }

    #[test]
    fn a_seeded_mask_depends_on_the_seed_alone_and_keeps_one_minus_p() {
        let device = Device::flex().autodiff();
        let layer = DropoutConfig::new(0.25).init();
        let a = with_mask_seed(7, || values(dropout(&layer, ones(&device))));
        // Another thread, and the device generator reseeded in between: the same mask.
        let _rng = crate::test_rng::seed(&device, 123);
        let b = std::thread::spawn({
            let device = device.clone();
            let layer = layer.clone();
            move || with_mask_seed(7, || values(dropout(&layer, ones(&device))))
        })
        .join()
        .unwrap();
        assert_eq!(a, b);
        let c = with_mask_seed(8, || values(dropout(&layer, ones(&device))));
        assert_ne!(a, c);
        // Kept values are scaled by 1 / (1 - p); about 3/4 are kept.
        let kept = a.iter().filter(|&&v| v != 0.0).count() as f64 / a.len() as f64;
        assert!((kept - 0.75).abs() < 0.02, "kept share {kept}");
        assert!(a.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.75).abs() < 1e-6));
    }

    #[test]
    fn chunked_masks_are_the_word_by_word_masks() {
        // The draws as they were made before the chunks: one next_u32 per element, in order.
        let word_by_word = |rng: &mut ChaCha8Rng, count: usize, keep: f64| -> Vec<f32> {
            let threshold = (keep * 4_294_967_296.0).min(u32::MAX as f64) as u32;
            let scale = (1.0 / keep) as f32;
            (0..count)
                .map(|_| {
                    if rng.next_u32() < threshold {
                        scale
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        for (count, keep) in [(1, 0.9), (1000, 0.9), (2 * MASK_CHUNK + 37, 0.75)] {
            let mut chunked = ChaCha8Rng::seed_from_u64(41);
            let mut reference = ChaCha8Rng::seed_from_u64(41);
            // Start off a block boundary, as a layer after another does.
            chunked.next_u32();
            reference.next_u32();
            let got = scaled_bernoulli(&mut chunked, count, keep);
            let want = word_by_word(&mut reference, count, keep);
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{count} draws at keep {keep}"
            );
            assert_eq!(got.len(), want.len());
            // And the generator is left where the word-by-word draws leave it.
            assert_eq!(
                chunked.next_u32(),
                reference.next_u32(),
                "{count}: the next word"
            );
        }
    }

    #[test]
    fn identity_off_the_autodiff_device_and_when_frozen() {
        let _rng = crate::test_rng::lock();
        let layer = DropoutConfig::new(0.5).init();
        let plain = Device::flex();
        assert!(
            with_mask_seed(3, || values(dropout(&layer, ones(&plain))))
                .iter()
                .all(|&v| v == 1.0)
        );
        let frozen = layer.freeze();
        let device = Device::flex().autodiff();
        assert!(
            with_mask_seed(3, || values(dropout(&frozen, ones(&device))))
                .iter()
                .all(|&v| v == 1.0)
        );
    }
}
