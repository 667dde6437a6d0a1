//! Training data: a COCO+pose dataset as samples, augmented, normalised and batched on background threads.
//!
//! Determinism: the order of an epoch is a seeded shuffle of `(seed, epoch)`, and the augmentation of one
//! image draws from an RNG seeded by `(seed, epoch, image index)`, so a batch's content does not depend on
//! how many loader threads there are or which thread made it.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::mpsc;

use detr_pose_dataset::augment::{AugmentConfig, Sample, Target, augment};
use detr_pose_dataset::batch::ImageBatch;
use detr_pose_dataset::coco::{Dataset, Symmetry};
use detr_pose_dataset::image::{load_rgb, normalize_imagenet};
use detr_pose_model::loss::criterion::ImageTargets;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;

use crate::error::TrainError;

/// Which annotations become training targets.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TargetFilter {
    /// Objects whose visibility is below this are left out (0 keeps every object with a visible pixel).
    pub min_visibility: f32,
    /// A direction counts as defined when the projected axis is at least this long, pixels (an axis
    /// pointing at the camera has no image direction).
    pub min_axis_px: f32,
}

impl Default for TargetFilter {
    fn default() -> Self {
        Self {
            min_visibility: 0.0,
            min_axis_px: 10.0,
        }
    }
}

/// One training image: where it is and its targets in its own pixels.
#[derive(Clone, Debug)]
pub struct TrainItem {
    /// COCO image id.
    pub image_id: u64,
    /// Image file.
    pub path: PathBuf,
    /// Targets, pixels of the file.
    pub targets: Vec<Target>,
}

/// A dataset as a list of training items.
#[derive(Clone, Debug)]
pub struct TrainSet {
    /// The items, in annotations.json order.
    pub items: Vec<TrainItem>,
}

impl TrainSet {
    /// Builds the items from a loaded (validated) dataset. Objects with no visible pixel, or below
    /// `filter.min_visibility`, are left out: the network cannot see them.
    pub fn from_dataset(dataset: &Dataset, filter: &TargetFilter) -> Self {
        let items = dataset
            .images()
            .iter()
            .map(|image| {
                let targets = dataset
                    .annotations_of(image.id)
                    .into_iter()
                    .filter(|a| a.area > 0.0 && a.visibility as f32 >= filter.min_visibility)
                    .map(|a| {
                        let [x, y, w, h] = a.bbox.map(|v| v as f32);
                        let flip = dataset
                            .category(a.category_id)
                            .is_some_and(|c| c.symmetry == Symmetry::Flip);
                        Target {
                            label: a.category_id as usize,
                            box_xyxy_px: [x, y, x + w, y + h],
                            rotation: a.rotation.map(|v| v as f32),
                            visibility: a.visibility as f32,
                            flip,
                            angle_defined: a.axis_px as f32 >= filter.min_axis_px,
                        }
                    })
                    .collect();
                TrainItem {
                    image_id: image.id,
                    path: dataset.image_path(image),
                    targets,
                }
            })
            .collect();
        Self { items }
    }

    /// Number of images.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether there are no images.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
}

/// Converts the pixel targets of an image `width` x `height` into the criterion's form: boxes (cx, cy, w, h)
/// normalised by the unpadded image size, as DETR's targets, and which directions are defined.
pub fn image_targets(targets: &[Target], width: u32, height: u32) -> ImageTargets {
    let (w, h) = (width as f32, height as f32);
    let mut out = ImageTargets::default();
    for t in targets {
        let [x0, y0, x1, y1] = t.box_xyxy_px;
        out.labels.push(t.label);
        out.boxes.extend([
            (x0 + x1) / 2.0 / w,
            (y0 + y1) / 2.0 / h,
            (x1 - x0) / w,
            (y1 - y0) / h,
        ]);
        out.rotation.extend(t.rotation);
        out.visibility.push(t.visibility);
        out.flip.push(t.flip);
        // End-on objects (projected axis under `min_axis_px`) have no direction to learn.
        out.rotation_defined.push(t.angle_defined);
    }
    out
}

/// A padded image batch with its targets.
#[derive(Clone, Debug)]
pub struct TrainBatch {
    /// Normalised, padded pixels and the padding mask.
    pub images: ImageBatch,
    /// Targets per image, normalised by each image's unpadded size.
    pub targets: Vec<ImageTargets>,
    /// Per image and object: whether its direction is defined (axis long enough in the image).
    pub angle_defined: Vec<Vec<bool>>,
    /// Indices into the [`TrainSet`] of the images.
    pub indices: Vec<usize>,
}

/// The order in which epoch `epoch` visits the items: a shuffle seeded by `(seed, epoch)`.
pub fn epoch_order(len: usize, seed: u64, epoch: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..len).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, epoch as u64, u64::MAX));
    order.shuffle(&mut rng);
    order
}

/// The RNG of one image's augmentation in one epoch.
pub fn sample_rng(seed: u64, epoch: usize, index: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix(seed, epoch as u64, index as u64))
}

/// SplitMix64 over the three values: independent, well-spread seeds for nearby inputs.
fn mix(a: u64, b: u64, c: u64) -> u64 {
    let mut state = a;
    for v in [b, c] {
        state = state.wrapping_add(v).wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        state = z ^ (z >> 31);
    }
    state
}

/// Reads one item and augments it (`augment` = None: no augmentation at all, the file's own size).
pub fn load_sample(
    item: &TrainItem,
    config: Option<&AugmentConfig>,
    rng: &mut ChaCha8Rng,
) -> Result<Sample, TrainError> {
    let image = load_rgb(&item.path)?;
    let sample = Sample {
        image,
        targets: item.targets.clone(),
    };
    Ok(match config {
        Some(config) => augment(sample, config, rng),
        None => sample,
    })
}

/// Builds one batch from the items at `indices`, each augmented with its own `(seed, epoch, index)` RNG.
pub fn make_batch(
    set: &TrainSet,
    indices: &[usize],
    augment: Option<&AugmentConfig>,
    seed: u64,
    epoch: usize,
) -> Result<TrainBatch, TrainError> {
    let mut normalized = Vec::with_capacity(indices.len());
    let mut targets = Vec::with_capacity(indices.len());
    let mut angle_defined = Vec::with_capacity(indices.len());
    for &index in indices {
        let mut rng = sample_rng(seed, epoch, index);
        let sample = load_sample(&set.items[index], augment, &mut rng)?;
        let (width, height) = sample.image.dimensions();
        targets.push(image_targets(&sample.targets, width, height));
        angle_defined.push(sample.targets.iter().map(|t| t.angle_defined).collect());
        normalized.push(normalize_imagenet(&sample.image));
    }
    let images = ImageBatch::from_images(&normalized)?;
    Ok(TrainBatch {
        images,
        targets,
        angle_defined,
        indices: indices.to_vec(),
    })
}

/// Settings of one pass over the data.
#[derive(Clone, Debug)]
pub struct EpochPlan {
    /// Images per batch.
    pub batch_size: usize,
    /// Augmentation (None for validation).
    pub augment: Option<AugmentConfig>,
    /// Run seed.
    pub seed: u64,
    /// Epoch number (0-based); with `shuffle`, picks the order.
    pub epoch: usize,
    /// Shuffle (training) or keep the file order (validation).
    pub shuffle: bool,
    /// Batches to skip at the start (resuming inside an epoch).
    pub skip_batches: usize,
    /// Loader threads (at least 1).
    pub workers: usize,
}

impl EpochPlan {
    /// The batches of the epoch as lists of item indices; the last batch may be smaller.
    pub fn batches(&self, len: usize) -> Vec<Vec<usize>> {
        let order = if self.shuffle {
            epoch_order(len, self.seed, self.epoch)
        } else {
            (0..len).collect()
        };
        order
            .chunks(self.batch_size.max(1))
            .map(<[usize]>::to_vec)
            .skip(self.skip_batches)
            .collect()
    }
}

/// Batches of one epoch, made by `workers` background threads a few batches ahead of the consumer and
/// handed out in order. Dropping it stops the threads after the batch they are on.
pub struct Loader {
    receiver: mpsc::Receiver<(usize, Result<TrainBatch, TrainError>)>,
    pending: BTreeMap<usize, Result<TrainBatch, TrainError>>,
    next: usize,
    total: usize,
    _workers: Vec<std::thread::JoinHandle<()>>,
}

impl Loader {
    /// Starts loading the epoch described by `plan` over `set`.
    pub fn start(set: Arc<TrainSet>, plan: EpochPlan) -> Self {
        let batches = Arc::new(plan.batches(set.len()));
        let total = batches.len();
        let workers = plan.workers.max(1);
        // Prefetch bound: each worker may be two batches ahead.
        let (sender, receiver) = mpsc::sync_channel(2 * workers);
        let plan = Arc::new(plan);
        let handles = (0..workers)
            .map(|worker| {
                let (set, batches, plan, sender) =
                    (set.clone(), batches.clone(), plan.clone(), sender.clone());
                std::thread::spawn(move || {
                    for b in (worker..batches.len()).step_by(workers) {
                        let batch = make_batch(
                            &set,
                            &batches[b],
                            plan.augment.as_ref(),
                            plan.seed,
                            plan.epoch,
                        );
                        if sender.send((b, batch)).is_err() {
                            return;
                        }
                    }
                })
            })
            .collect();
        Self {
            receiver,
            pending: BTreeMap::new(),
            next: 0,
            total,
            _workers: handles,
        }
    }

    /// Number of batches this loader yields in all.
    pub fn len(&self) -> usize {
        self.total
    }

    /// Whether the epoch has no batches.
    pub fn is_empty(&self) -> bool {
        self.total == 0
    }
}

impl Iterator for Loader {
    type Item = Result<TrainBatch, TrainError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.next >= self.total {
            return None;
        }
        while !self.pending.contains_key(&self.next) {
            match self.receiver.recv() {
                Ok((b, batch)) => {
                    self.pending.insert(b, batch);
                }
                Err(_) => {
                    self.next = self.total;
                    return Some(Err(TrainError::LoaderStopped));
                }
            }
        }
        let batch = self.pending.remove(&self.next);
        self.next += 1;
        batch
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_set(dir: &std::path::Path, count: usize) -> TrainSet {
        let items = (0..count)
            .map(|i| {
                let mut image = image::RgbImage::new(40 + i as u32, 30);
                image.put_pixel(1, 1, image::Rgb([i as u8 * 10, 0, 0]));
                let path = dir.join(format!("{i}.png"));
                image.save(&path).expect("temporary folder is writable");
                TrainItem {
                    image_id: i as u64,
                    path,
                    targets: vec![Target {
                        label: 1,
                        box_xyxy_px: [2.0, 3.0, 12.0, 23.0],
                        rotation: [0.0, 1.0],
                        visibility: 0.75,
                        flip: false,
                        angle_defined: true,
                    }],
                }
            })
            .collect();
        TrainSet { items }
    }

    #[test]
    fn targets_are_normalised_by_the_unpadded_size() {
        let t = image_targets(&write_set_targets(), 40, 30);
        assert_eq!(
            t.boxes[..4],
            [7.0 / 40.0, 13.0 / 30.0, 10.0 / 40.0, 20.0 / 30.0]
        );
        assert_eq!(t.labels, vec![1]);
        assert_eq!(t.visibility, vec![0.75]);
    }

    fn write_set_targets() -> Vec<Target> {
        vec![Target {
            label: 1,
            box_xyxy_px: [2.0, 3.0, 12.0, 23.0],
            rotation: [0.0, 1.0],
            visibility: 0.75,
            flip: false,
            angle_defined: true,
        }]
    }

    #[test]
    fn epoch_order_is_a_seeded_permutation() {
        let a = epoch_order(50, 7, 0);
        let mut sorted = a.clone();
        sorted.sort();
        assert_eq!(sorted, (0..50).collect::<Vec<_>>());
        assert_eq!(a, epoch_order(50, 7, 0));
        assert_ne!(a, epoch_order(50, 7, 1));
        assert_ne!(a, epoch_order(50, 8, 0));
    }

    #[test]
    fn loader_batches_do_not_depend_on_thread_count() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let set = Arc::new(write_set(dir.path(), 7));
        let plan = |workers| EpochPlan {
            batch_size: 3,
            augment: Some(AugmentConfig::for_short_side(24, 100)),
            seed: 5,
            epoch: 2,
            shuffle: true,
            skip_batches: 0,
            workers,
        };
        let one: Vec<TrainBatch> = Loader::start(set.clone(), plan(1))
            .map(|b| b.expect("batch"))
            .collect();
        let three: Vec<TrainBatch> = Loader::start(set.clone(), plan(3))
            .map(|b| b.expect("batch"))
            .collect();
        assert_eq!(one.len(), 3);
        assert_eq!(
            one.iter().map(|b| b.indices.len()).collect::<Vec<_>>(),
            vec![3, 3, 1]
        );
        for (a, b) in one.iter().zip(&three) {
            assert_eq!(a.indices, b.indices);
            assert_eq!(a.images, b.images);
            assert_eq!(a.targets, b.targets);
        }
        // Every image appears once.
        let mut seen: Vec<usize> = one.iter().flat_map(|b| b.indices.clone()).collect();
        seen.sort();
        assert_eq!(seen, (0..7).collect::<Vec<_>>());
        // Skipping resumes at the same batches.
        let mut resumed = plan(2);
        resumed.skip_batches = 1;
        let rest: Vec<TrainBatch> = Loader::start(set, resumed)
            .map(|b| b.expect("batch"))
            .collect();
        assert_eq!(rest.len(), 2);
        assert_eq!(rest[0].indices, one[1].indices);
        assert_eq!(rest[0].images, one[1].images);
    }

    #[test]
    fn a_missing_image_is_an_error_naming_it() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let mut set = write_set(dir.path(), 2);
        set.items[1].path = dir.path().join("gone.png");
        let plan = EpochPlan {
            batch_size: 1,
            augment: None,
            seed: 0,
            epoch: 0,
            shuffle: false,
            skip_batches: 0,
            workers: 2,
        };
        let results: Vec<_> = Loader::start(Arc::new(set), plan).collect();
        assert!(results[0].is_ok());
        let err = results[1].as_ref().expect_err("missing file");
        assert!(err.to_string().contains("gone.png"), "{err}");
    }
}
