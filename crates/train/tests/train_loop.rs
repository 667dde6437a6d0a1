//! The training loop end to end on a tiny model: exact resumption, stop requests, frozen parameters,
//! the run folder's files and the errors for bad data.

mod common;

use std::path::Path;
use std::sync::atomic::AtomicBool;

use burn::prelude::*;
use detr_pose_dataset::augment::AugmentConfig;
use detr_pose_model::config::DenoisingConfig;
use detr_pose_model::input::batch_tensors;
use detr_pose_model::loss::criterion::Criterion;
use detr_pose_train::data::{EpochPlan, Loader, TrainSet};
use detr_pose_train::optim::{
    GroupedGradients, ModelPart, clip_global_norm, freeze_untrained, step, train_only,
};
use detr_pose_train::trainer::{
    EpochStats, RunPaths, Start, TrainConfig, TrainEvent, files, forward_backward, train,
};

use common::{differing_tensors, same_weights, small_config, write_bar_dataset};

/// The device RNG (dropout, initialisation) is process-wide: trainings in one process must not overlap,
/// or they draw from each other's stream. Every test that trains holds this lock.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn paths(root: &std::path::Path, run: &str) -> RunPaths {
    RunPaths {
        train: root.join("train"),
        val: root.join("val"),
        run: root.join(run),
    }
}

fn datasets(root: &std::path::Path) {
    write_bar_dataset(&root.join("train"), 4, 64, 48, 1);
    write_bar_dataset(&root.join("val"), 2, 64, 48, 2);
}

/// The run's metrics.jsonl, every line parsed.
fn metrics_lines(p: &RunPaths) -> Vec<EpochStats> {
    std::fs::read_to_string(p.run.join(files::METRICS))
        .expect("metrics written")
        .lines()
        .map(|l| serde_json::from_str(l).expect("every metrics line parses"))
        .collect()
}

#[test]
fn two_epochs_equal_one_epoch_then_resume() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let device = Device::flex();
    let never = AtomicBool::new(false);

    let straight = paths(dir.path(), "straight");
    let summary = train(
        &small_config(2),
        &straight,
        Start::Scratch,
        &device,
        &never,
        |_| {},
    )
    .expect("two epochs train");
    assert_eq!(summary.epochs_done, 2);

    let resumed = paths(dir.path(), "resumed");
    train(
        &small_config(1),
        &resumed,
        Start::Scratch,
        &device,
        &never,
        |_| {},
    )
    .expect("first epoch trains");
    train(
        &small_config(2),
        &resumed,
        Start::Resume,
        &device,
        &never,
        |_| {},
    )
    .expect("resume trains the second epoch");

    assert!(
        same_weights(
            &straight.run.join(files::LAST),
            &resumed.run.join(files::LAST)
        ),
        "weights after 2 epochs differ from 1 epoch + resume + 1 epoch"
    );

    // metrics.jsonl has one parseable line per epoch, the same in both runs.
    let (la, lb) = (metrics_lines(&straight), metrics_lines(&resumed));
    assert_eq!(la.len(), 2);
    assert_eq!(la[1].loss, lb[1].loss);
    assert_eq!(la[0].loss, lb[0].loss);
    assert!(
        la.iter()
            .all(|s| s.loss.is_finite() && s.val_loss.is_finite())
    );
    // The loader's waits are a share of the epoch's training time (the first batch at least is
    // waited for; a loader that never keeps up would give about 1).
    assert!(
        la.iter()
            .chain(&lb)
            .all(|s| s.loader_wait_share > 0.0 && s.loader_wait_share < 1.0),
        "{:?}",
        la.iter().map(|s| s.loader_wait_share).collect::<Vec<_>>()
    );
    for name in [files::CONFIG, files::STATE, files::OPTIMIZER] {
        assert!(straight.run.join(name).exists(), "{name} missing");
    }
}

/// Issue 24's torn set: a crash after the next epoch's files were written but before they were
/// committed (here: another run's epoch-2 weights over this run's top-level file, its uncommitted step
/// folder beside the committed one, its metrics line appended) must resume from the commit and end
/// as an uninterrupted run does.
#[test]
fn a_torn_checkpoint_set_resumes_from_the_commit_exactly() {
    use detr_pose_train::commit::{CHECKPOINTS, COMMIT};
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let device = Device::flex();
    let never = AtomicBool::new(false);
    let run = |p: &RunPaths, epochs: usize, start: Start| {
        train(&small_config(epochs), p, start, &device, &never, |_| {}).expect("trains");
    };
    let straight = paths(dir.path(), "straight");
    run(&straight, 3, Start::Scratch);
    let torn = paths(dir.path(), "torn");
    run(&torn, 1, Start::Scratch);
    let ahead = paths(dir.path(), "ahead");
    run(&ahead, 1, Start::Scratch);
    run(&ahead, 2, Start::Resume);
    // The tear.
    let ahead_steps: Vec<_> = std::fs::read_dir(ahead.run.join(CHECKPOINTS))
        .expect("step folders")
        .map(|e| e.expect("entry").path())
        .collect();
    assert_eq!(ahead_steps.len(), 1, "one committed set is kept");
    let leftover = torn
        .run
        .join(CHECKPOINTS)
        .join(ahead_steps[0].file_name().expect("name"));
    std::fs::create_dir(&leftover).expect("folder");
    for entry in std::fs::read_dir(&ahead_steps[0]).expect("set") {
        let path = entry.expect("entry").path();
        std::fs::copy(&path, leftover.join(path.file_name().expect("name"))).expect("copy");
    }
    std::fs::remove_file(torn.run.join(files::LAST)).expect("unlink");
    std::fs::copy(ahead.run.join(files::LAST), torn.run.join(files::LAST)).expect("copy");
    let second_line = std::fs::read_to_string(ahead.run.join(files::METRICS))
        .expect("metrics")
        .lines()
        .nth(1)
        .expect("epoch 2")
        .to_string();
    let mut metrics = std::fs::read_to_string(torn.run.join(files::METRICS)).expect("metrics");
    metrics.push_str(&second_line);
    metrics.push_str("\n{\"epoch\": 3, \"lo");
    std::fs::write(torn.run.join(files::METRICS), metrics).expect("append");
    let commit = std::fs::read_to_string(torn.run.join(COMMIT)).expect("commit");
    assert!(commit.contains("\"epochs_done\": 1"), "{commit}");

    run(&torn, 3, Start::Resume);
    assert!(
        same_weights(&straight.run.join(files::LAST), &torn.run.join(files::LAST)),
        "a torn set resumed to other weights than an uninterrupted run"
    );
    let (a, b) = (metrics_lines(&straight), metrics_lines(&torn));
    assert_eq!(b.iter().map(|s| s.epoch).collect::<Vec<_>>(), vec![1, 2, 3]);
    assert_eq!(
        a.iter().map(|s| s.loss).collect::<Vec<_>>(),
        b.iter().map(|s| s.loss).collect::<Vec<_>>()
    );
    // The committed set is the published one, and the leftover folder is gone.
    let steps: Vec<_> = std::fs::read_dir(torn.run.join(CHECKPOINTS))
        .expect("step folders")
        .collect();
    assert_eq!(steps.len(), 1);
}

#[test]
fn resuming_with_settings_that_shape_training_changed_is_refused_naming_them() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let device = Device::flex();
    let never = AtomicBool::new(false);
    let run = paths(dir.path(), "run");
    train(
        &small_config(1),
        &run,
        Start::Scratch,
        &device,
        &never,
        |_| {},
    )
    .expect("trains");
    let mut changed = small_config(2);
    changed.optimizer.lr = 3e-4;
    changed.criterion.w_rot = 10.0;
    changed.model.image_short_side = 40;
    let message = train(&changed, &run, Start::Resume, &device, &never, |_| {})
        .expect_err("refused")
        .to_string();
    for part in [
        "config.json",
        "optimizer.lr: 0.0001 -> 0.0003",
        "criterion.w_rot: 5.0 -> 10.0",
        "48",
    ] {
        assert!(message.contains(part), "{part} not in: {message}");
    }
    let state = std::fs::read_to_string(run.run.join(files::STATE)).expect("state");
    assert!(
        state.contains("\"epochs_done\": 1"),
        "nothing trained: {state}"
    );
    // The schedule's length may change: more epochs and a later drop resume.
    let mut longer = small_config(2);
    longer.optimizer.lr_drop = 7;
    train(&longer, &run, Start::Resume, &device, &never, |_| {}).expect("resumes");
}

#[test]
fn a_stop_request_checkpoints_mid_epoch_and_resumes_exactly() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let device = Device::flex();

    let straight = paths(dir.path(), "straight");
    train(
        &small_config(1),
        &straight,
        Start::Scratch,
        &device,
        &AtomicBool::new(false),
        |_| {},
    )
    .expect("one epoch trains");

    let stopped = paths(dir.path(), "stopped");
    let mut events = Vec::new();
    let summary = train(
        &small_config(1),
        &stopped,
        Start::Scratch,
        &device,
        &AtomicBool::new(true),
        |e| events.push(e),
    )
    .expect("a stop is not an error");
    assert!(summary.stopped);
    assert!(events.iter().any(|e| matches!(
        e,
        TrainEvent::Stopped {
            batches_done: 1,
            ..
        }
    )));
    train(
        &small_config(1),
        &stopped,
        Start::Resume,
        &device,
        &AtomicBool::new(false),
        |_| {},
    )
    .expect("resume after a stop");
    assert!(
        same_weights(
            &straight.run.join(files::LAST),
            &stopped.run.join(files::LAST)
        ),
        "a stop and resume changed the result"
    );
}

/// The first batch of epoch 0 of the dataset in `data` (loader seed 1 when shuffled, 0 otherwise).
fn first_batch(
    data: &Path,
    config: &detr_pose_train::trainer::TrainConfig,
    batch_size: usize,
    augment: AugmentConfig,
    shuffle: bool,
) -> detr_pose_train::data::TrainBatch {
    let set = std::sync::Arc::new(TrainSet::from_dataset(
        &detr_pose_dataset::coco::load_dataset(data).expect("dataset"),
        &config.targets,
    ));
    let plan = EpochPlan {
        batch_size,
        augment: Some(augment),
        seed: u64::from(shuffle),
        epoch: 0,
        shuffle,
        skip_batches: 0,
        workers: 1,
    };
    Loader::start(set, plan)
        .next()
        .expect("one batch")
        .expect("batch loads")
}

/// Every gradient of `grads` in the model's parameter order, flattened (missing ones: none).
fn flat_gradients(
    model: &detr_pose_model::nn::detr::DetrPose,
    grads: &GroupedGradients,
) -> Vec<Vec<f32>> {
    use burn::module::{ModuleVisitor, Param};
    struct Flatten<'a>(&'a GroupedGradients, Vec<Vec<f32>>);
    impl ModuleVisitor for Flatten<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let grad = self
                .0
                .backbone
                .get::<D>(param.id)
                .or(self.0.rest.get::<D>(param.id));
            self.1.push(grad.map_or_else(Vec::new, |g| {
                g.into_data()
                    .convert::<f32>()
                    .try_to_vec::<f32>()
                    .expect("f32")
            }));
        }
    }
    let mut flatten = Flatten(grads, Vec::new());
    model.visit(&mut flatten);
    flatten.1
}

/// Data parallelism: the batch cut into 2 or 3 parts on as many threads gives the whole batch's loss
/// and gradient (no dropout, so the masks cannot differ), to float rounding; with query denoising
/// too (each image's noise follows it into its part, and the parts' denoising divisors are the
/// whole batch's); and with every encoder token scored one-to-many (`--dense-encoder`, whose pair
/// counts per image depend on that image's objects only).
#[test]
fn replicas_sum_to_the_whole_batch_gradient() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    write_bar_dataset(&dir.path().join("train"), 5, 64, 48, 3);
    for (denoising, dense_encoder) in [
        (DenoisingConfig::default(), 0),
        (DenoisingConfig::with_queries(12), 0),
        (DenoisingConfig::default(), 3),
    ] {
        let mut config = small_config(1);
        config.model.dropout = 0.0;
        config.model.query_selection = !denoising.is_off() || dense_encoder > 0;
        config.model.denoising = denoising;
        config.criterion.dense_encoder = dense_encoder;
        let device = Device::flex().autodiff();
        device.seed(5);
        let model = freeze_untrained(config.model.init(&device), config.optimizer.lr_backbone);
        let batch = first_batch(
            &dir.path().join("train"),
            &config,
            5,
            AugmentConfig::for_short_side(48, 64),
            true,
        );
        let counts: Vec<usize> = batch.targets.iter().map(|t| t.len()).collect();
        assert!(
            counts
                .iter()
                .collect::<std::collections::HashSet<_>>()
                .len()
                > 1,
            "{counts:?}"
        );
        let criterion = Criterion::new(config.criterion, config.matcher);
        let whole =
            forward_backward(&model, &criterion, &batch, &device, &denoising, 1, 7).expect("loss");
        assert_eq!(
            whole.denoising > 0.0,
            !denoising.is_off(),
            "{}",
            whole.denoising
        );
        let want = flat_gradients(&model, &whole.grads);
        assert!(want.iter().filter(|g| !g.is_empty()).count() > 10);
        for replicas in [2, 3] {
            let parts =
                forward_backward(&model, &criterion, &batch, &device, &denoising, replicas, 7)
                    .expect("loss");
            assert!(
                (parts.total - whole.total).abs() < 1e-5 * whole.total.abs(),
                "{replicas} replicas, {denoising:?}: loss {} vs {}",
                parts.total,
                whole.total
            );
            assert!(
                (parts.denoising - whole.denoising).abs() <= 1e-5 * whole.denoising.abs(),
                "{replicas} replicas: denoising loss {} vs {}",
                parts.denoising,
                whole.denoising
            );
            assert!((parts.terms.bbox - whole.terms.bbox).abs() < 1e-5 * whole.terms.bbox);
            let got = flat_gradients(&model, &parts.grads);
            for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                assert_eq!(g.len(), w.len(), "parameter {i}");
                let scale = w.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-12);
                let worst = g.iter().zip(w).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                // Parameters whose gradient is 0 in exact arithmetic (an attention key's bias: the
                // softmax ignores a shift) hold rounding noise alone: an absolute floor for those.
                assert!(
                    worst <= 1e-4 * scale + 1e-8,
                    "{replicas} replicas, {denoising:?}, parameter {i}: off by {worst} (largest {scale})"
                );
            }
        }
    }
}

/// Two replicas with dropout on: a run is the same bit for bit however the threads are scheduled,
/// and stops and resumes exactly; `--replicas` outside 1..=batch and a resume with another count are
/// errors.
#[test]
fn two_replica_runs_are_deterministic_and_resume_exactly() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let device = Device::flex();
    let never = AtomicBool::new(false);
    let config = |epochs| {
        let mut c = small_config(epochs);
        c.replicas = 2;
        c
    };
    let straight = paths(dir.path(), "straight");
    train(
        &config(2),
        &straight,
        Start::Scratch,
        &device,
        &never,
        |_| {},
    )
    .expect("trains");
    let resumed = paths(dir.path(), "resumed");
    train(
        &config(1),
        &resumed,
        Start::Scratch,
        &device,
        &never,
        |_| {},
    )
    .expect("trains");
    let mut other = config(2);
    other.replicas = 1;
    let err = train(&other, &resumed, Start::Resume, &device, &never, |_| {})
        .expect_err("another replica count");
    // The library names the settings; their flags are the cli's (--seed, --batch-size, --replicas).
    assert!(err.to_string().contains("replicas 2"), "{err}");
    train(&config(2), &resumed, Start::Resume, &device, &never, |_| {}).expect("resumes");
    assert!(
        same_weights(
            &straight.run.join(files::LAST),
            &resumed.run.join(files::LAST)
        ),
        "two replicas: 2 epochs differ from 1 epoch + resume + 1 epoch"
    );
    let one = paths(dir.path(), "one-replica");
    train(
        &small_config(2),
        &one,
        Start::Scratch,
        &device,
        &never,
        |_| {},
    )
    .expect("trains");
    assert!(
        !same_weights(&straight.run.join(files::LAST), &one.run.join(files::LAST)),
        "dropout masks of two replicas are their own"
    );
    for bad in [0, 3] {
        let mut c = small_config(1);
        c.replicas = bad;
        let err = train(
            &c,
            &paths(dir.path(), "bad"),
            Start::Scratch,
            &device,
            &never,
            |_| {},
        )
        .expect_err("bad replica count");
        // The library names the setting; the binary names the flag (crates/cli/tests/demo.rs).
        assert!(err.to_string().contains("invalid replicas"), "{err}");
    }
}

/// With every encoder token supervised (`--dense-encoder`), a run trains, validates with the same
/// terms (the dense proposals are asked for there too) and resumes exactly; its validation loss is
/// above the same run's without the term, which it includes.
#[test]
fn a_dense_encoder_run_validates_and_resumes_exactly() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let device = Device::flex();
    let never = AtomicBool::new(false);
    let config = |epochs, dense_encoder| {
        let mut c = small_config(epochs);
        c.model.query_selection = true;
        c.criterion.dense_encoder = dense_encoder;
        c
    };
    let run = |name: &str, c: &TrainConfig, start| {
        let p = paths(dir.path(), name);
        train(c, &p, start, &device, &never, |_| {}).expect("trains");
        p
    };
    let straight = run("straight", &config(2, 3), Start::Scratch);
    let resumed = run("resumed", &config(1, 3), Start::Scratch);
    run("resumed", &config(2, 3), Start::Resume);
    assert!(same_weights(
        &straight.run.join(files::LAST),
        &resumed.run.join(files::LAST)
    ));
    let plain = run("plain", &config(1, 0), Start::Scratch);
    let (dense, plain) = (metrics_lines(&straight), metrics_lines(&plain));
    assert!(
        dense
            .iter()
            .all(|s| s.loss.is_finite() && s.val_loss.is_finite())
    );
    assert!(
        dense[0].val_loss > plain[0].val_loss,
        "{} vs {}",
        dense[0].val_loss,
        plain[0].val_loss
    );
}

#[test]
fn gradients_reach_trainable_parameters_and_frozen_ones_stay() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let config = small_config(1);
    let device = Device::flex().autodiff();
    device.seed(3);
    let model = freeze_untrained(config.model.init(&device), config.optimizer.lr_backbone);
    let batch = first_batch(
        &dir.path().join("train"),
        &config,
        4,
        AugmentConfig::none(48, 64),
        false,
    );
    let (images, mask) = batch_tensors(&batch.images, &device);
    let criterion = Criterion::new(config.criterion, config.matcher);
    let losses = criterion
        .forward(&model.forward(images, mask), &batch.targets)
        .expect("loss");
    let snapshot = |m: &detr_pose_model::nn::detr::DetrPose| {
        let data = |t: Tensor<4>| {
            t.into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .expect("f32")
        };
        let data1 = |t: Tensor<2>| {
            t.into_data()
                .convert::<f32>()
                .try_to_vec::<f32>()
                .expect("f32")
        };
        (
            data(m.backbone.as_resnet().expect("resnet").conv1.weight.val()),
            data(
                m.backbone.as_resnet().expect("resnet").layer1[0]
                    .conv1
                    .weight
                    .val(),
            ),
            data(
                m.backbone.as_resnet().expect("resnet").layer2[0]
                    .conv1
                    .weight
                    .val(),
            ),
            data1(m.class_embed.weight.val()),
            m.backbone.as_resnet().expect("resnet").layer2[0]
                .bn1
                .as_ref()
                .map(|bn| {
                    bn.weight
                        .val()
                        .into_data()
                        .convert::<f32>()
                        .try_to_vec::<f32>()
                        .expect("f32")
                }),
        )
    };
    let before = snapshot(&model);
    let mut grads = GroupedGradients::split(losses.total.backward(), &model);
    assert!(
        !grads.backbone.is_empty(),
        "layer2..4 of the backbone get gradients"
    );
    assert!(!grads.rest.is_empty());
    assert!(
        grads
            .backbone
            .get::<4>(model.backbone.as_resnet().expect("resnet").conv1.weight.id)
            .is_none(),
        "conv1 is frozen"
    );
    assert!(
        grads
            .backbone
            .get::<4>(
                model.backbone.as_resnet().expect("resnet").layer1[0]
                    .conv1
                    .weight
                    .id
            )
            .is_none(),
        "layer1 is frozen"
    );
    let norm = clip_global_norm(&model, &mut grads, 0.1);
    assert!(norm > 0.0 && norm.is_finite());
    let model = step(&mut config.optimizer.optimizer(), model, grads, 1e-3, 1e-3);
    let after = snapshot(&model);
    assert_eq!(before.0, after.0, "conv1 must not change");
    assert_eq!(before.1, after.1, "layer1 must not change");
    assert_eq!(before.4, after.4, "frozen batch norm must not change");
    assert_ne!(before.2, after.2, "layer2 must train");
    assert_ne!(before.3, after.3, "the class head must train");
}

/// `--train-only rotation`: only the rotation head gets gradients, the frozen rest runs without
/// dropout (two forward passes agree), and a run from a checkpoint changes the rotation head's
/// tensors and no other; a part the model lacks is refused, naming it.
#[test]
fn train_only_trains_the_named_part_and_freezes_the_rest() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let config = small_config(1);
    assert!(config.model.dropout > 0.0);
    let device = Device::flex().autodiff();
    device.seed(11);
    let full = freeze_untrained(config.model.init(&device), config.optimizer.lr_backbone);
    let model = train_only(full.clone(), &[ModelPart::Rotation]).expect("tiny has a rotation head");
    let batch = first_batch(
        &dir.path().join("train"),
        &config,
        4,
        AugmentConfig::none(48, 64),
        false,
    );
    let run = |m: &detr_pose_model::nn::detr::DetrPose| {
        let (images, mask) = batch_tensors(&batch.images, &device);
        m.forward(images, mask)
    };
    let values = |t: Tensor<3>| {
        t.into_data()
            .convert::<f32>()
            .try_to_vec::<f32>()
            .expect("f32")
    };
    assert_eq!(
        values(run(&model).boxes),
        values(run(&model).boxes),
        "frozen parts run without dropout"
    );
    assert_ne!(
        values(run(&full).boxes),
        values(run(&full).boxes),
        "the untouched model has dropout on (the check above could fail)"
    );
    let criterion = Criterion::new(config.criterion, config.matcher);
    let losses = criterion
        .forward(&run(&model), &batch.targets)
        .expect("loss");
    let grads = GroupedGradients::split(losses.total.backward(), &model);
    assert!(grads.backbone.is_empty(), "the backbone is frozen");
    let with_grad = flat_gradients(&model, &grads)
        .iter()
        .filter(|g| !g.is_empty())
        .count();
    let rotation = model
        .rotation_head
        .as_ref()
        .expect("rotation head")
        .num_params();
    let rotation_tensors = parameter_count(model.rotation_head.as_ref().expect("rotation head"));
    assert!(rotation > 0);
    assert_eq!(
        with_grad, rotation_tensors,
        "only the rotation head's tensors get gradients"
    );

    // Through the trainer: a run from a checkpoint changes the rotation head alone.
    let never = AtomicBool::new(false);
    let base = paths(dir.path(), "base");
    train(
        &config,
        &base,
        Start::Scratch,
        &Device::flex(),
        &never,
        |_| {},
    )
    .expect("base run");
    let mut only = small_config(1);
    only.optimizer.train_only = vec![ModelPart::Rotation];
    let phase = paths(dir.path(), "phase");
    let start = Start::Init {
        path: base.run.join(files::LAST),
        queries: None,
    };
    train(&only, &phase, start, &Device::flex(), &never, |_| {}).expect("phase run");
    let changed = differing_tensors(&base.run.join(files::LAST), &phase.run.join(files::LAST));
    assert!(!changed.is_empty(), "the rotation head trains");
    assert!(
        changed.iter().all(|name| name.contains("rotation")),
        "only the rotation head changes: {changed:?}"
    );

    only.optimizer.train_only = vec![ModelPart::Polarity];
    let error = train(
        &only,
        &paths(dir.path(), "refused"),
        Start::Scratch,
        &Device::flex(),
        &never,
        |_| {},
    )
    .expect_err("a part the model lacks is refused")
    .to_string();
    assert!(error.contains("polarity"), "{error}");
}

/// A small `lite`-shaped model (EfficientNet-Lite blocks, stride-16 tokens, query selection, the
/// rotation head on pixels) for the runs that need its heads.
fn small_lite_config(epochs: usize) -> TrainConfig {
    let mut c = small_config(epochs);
    c.model = detr_pose_model::config::DetrPoseConfig {
        queries: c.model.queries,
        image_short_side: c.model.image_short_side,
        image_long_side: c.model.image_long_side,
        rotation_roi_grid: 3,
        ..detr_pose_model::config::DetrPoseConfig::tiny_lite()
    };
    c.model.validate().expect("a valid small lite layout");
    c
}

/// Recipe part (i) (scripts/train_lite_cpu.sh, stage `model-nms`): `--init` from a file with
/// stride-8 proposals, asking for the cells' and the tokens' suppression while the preset it names
/// has no cells. The run takes the file's cells and the rules (the trainer once validated the
/// preset's layout before loading and refused it: "fine_nms_iou needs stride-8 proposals"); the
/// same request from scratch, where nothing supplies the cells, is still refused.
#[test]
fn a_run_from_a_file_with_cells_takes_their_suppression_rule() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let never = AtomicBool::new(false);
    let device = Device::flex();
    let mut with_cells = small_lite_config(1);
    with_cells.model.fine_queries = 2;
    let base = paths(dir.path(), "base");
    train(&with_cells, &base, Start::Scratch, &device, &never, |_| {}).expect("base run");
    let mut part_i = small_lite_config(1);
    part_i.model.fine_nms_iou = Some(0.7);
    part_i.model.token_nms_iou = Some(0.6);
    assert_eq!(part_i.model.fine_queries, 0, "the preset has no cells");
    let run = paths(dir.path(), "nms");
    let start = Start::Init {
        path: base.run.join(files::LAST),
        queries: None,
    };
    train(&part_i, &run, start, &device, &never, |_| {}).expect("part (i)'s start is taken");
    let saved: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.run.join(files::CONFIG)).expect("config.json"),
    )
    .expect("config parses");
    assert_eq!(saved["model"]["fine_queries"], 2, "the file's cells");
    let iou = |key: &str| saved["model"][key].as_f64().expect("a rule") as f32;
    assert_eq!((iou("fine_nms_iou"), iou("token_nms_iou")), (0.7, 0.6));
    let error = train(
        &part_i,
        &paths(dir.path(), "scratch"),
        Start::Scratch,
        &device,
        &never,
        |_| {},
    )
    .expect_err("no file supplies the cells")
    .to_string();
    assert!(error.contains("fine_nms_iou"), "{error}");
}

/// `--init CKPT --class-on-pixels --train-only class`: the file's model gets a fresh class head on
/// pixels, the phase trains it and the class head and changes no other tensor of the file, and the
/// checkpoint it writes records the head in its config.
#[test]
fn a_class_head_on_pixels_trained_alone_changes_only_the_class_heads() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let never = AtomicBool::new(false);
    let device = Device::flex();
    let base = paths(dir.path(), "base");
    train(
        &small_lite_config(1),
        &base,
        Start::Scratch,
        &device,
        &never,
        |_| {},
    )
    .expect("base run");
    let mut phase_config = small_lite_config(1);
    phase_config.model.class_on_pixels = true;
    phase_config.optimizer.train_only = vec![ModelPart::Class];
    let phase = paths(dir.path(), "phase");
    let start = Start::Init {
        path: base.run.join(files::LAST),
        queries: None,
    };
    train(&phase_config, &phase, start, &device, &never, |_| {}).expect("phase run");
    let read = |p: &Path| std::fs::read(p).expect("checkpoint readable");
    let (before, after) = (
        read(&base.run.join(files::LAST)),
        read(&phase.run.join(files::LAST)),
    );
    let before = safetensors::SafeTensors::deserialize(&before).expect("safetensors");
    let after = safetensors::SafeTensors::deserialize(&after).expect("safetensors");
    let mut changed = Vec::new();
    for name in before.names() {
        let new = after.tensor(name).expect("the file's tensors are all kept");
        if new.data() != before.tensor(name).expect("tensor").data() {
            changed.push(name.to_string());
        }
    }
    assert!(
        changed.iter().all(|n| n.starts_with("class_embed.")),
        "only the class heads change: {changed:?}"
    );
    let added: Vec<&str> = after
        .names()
        .into_iter()
        .filter(|n| before.tensor(n).is_err())
        .collect();
    assert!(
        !added.is_empty() && added.iter().all(|n| n.starts_with("class_roi.")),
        "the new tensors are the head's: {added:?}"
    );
    let out = after.tensor("class_roi.out.weight").expect("output layer");
    assert!(
        out.data().iter().any(|&b| b != 0),
        "the head moved off its zero start"
    );
    let last = phase.run.join(files::LAST);
    let config = detr_pose_model::io::checkpoint::read_checkpoint_config(&read(&last), &last)
        .expect("config");
    assert!(config.class_on_pixels);
}

/// A run with stride-8 proposals (`--fine-queries`) trains its projection and resumes exactly.
#[test]
fn a_run_with_stride8_proposals_trains_them_and_resumes_exactly() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let never = AtomicBool::new(false);
    let device = Device::flex();
    let config = |epochs| {
        let mut c = small_lite_config(epochs);
        c.model.fine_queries = 3;
        c
    };
    let run = |name: &str, c: &TrainConfig, start| {
        let p = paths(dir.path(), name);
        train(c, &p, start, &device, &never, |_| {}).expect("trains");
        p
    };
    let straight = run("straight", &config(2), Start::Scratch);
    let resumed = run("resumed", &config(1), Start::Scratch);
    run("resumed", &config(2), Start::Resume);
    assert!(same_weights(
        &straight.run.join(files::LAST),
        &resumed.run.join(files::LAST)
    ));
    let bytes = std::fs::read(straight.run.join(files::LAST)).expect("checkpoint");
    let file = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    let proj = file
        .tensor("query_selection.fine_proj.weight")
        .expect("the projection is saved");
    assert!(
        proj.data().iter().any(|&b| b != 0),
        "the projection moved off its zero start"
    );
}

/// Float tensors of a module.
fn parameter_count<M: burn::module::Module>(module: &M) -> usize {
    struct Count(usize);
    impl burn::module::ModuleVisitor for Count {
        fn visit_float<const D: usize>(&mut self, _: &burn::module::Param<Tensor<D>>) {
            self.0 += 1;
        }
    }
    let mut count = Count(0);
    module.visit(&mut count);
    count.0
}

/// A fresh one-epoch run in `root/run` that must fail (`why`); its error message.
fn refused_fresh_run(root: &std::path::Path, why: &str) -> String {
    train(
        &small_config(1),
        &paths(root, "run"),
        Start::Scratch,
        &Device::flex(),
        &AtomicBool::new(false),
        |_| {},
    )
    .err()
    .unwrap_or_else(|| panic!("{why}: the run must be refused"))
    .to_string()
}

#[test]
fn a_corrupt_dataset_is_an_error_naming_the_file() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    std::fs::write(dir.path().join("train/annotations.json"), "{\"images\": [").expect("write");
    let text = refused_fresh_run(dir.path(), "corrupt annotations");
    assert!(text.contains("annotations.json"), "{text}");
    assert!(
        !dir.path().join("run").exists(),
        "no run folder for bad input"
    );
    // An empty validation set is refused before anything trains.
    datasets(dir.path());
    let path = dir.path().join("val/annotations.json");
    let mut value: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("read")).expect("json");
    value["images"] = serde_json::json!([]);
    value["annotations"] = serde_json::json!([]);
    std::fs::write(&path, value.to_string()).expect("write");
    let text = refused_fresh_run(dir.path(), "empty validation set");
    assert!(
        text.contains("validation set") && text.contains("no images"),
        "{text}"
    );
    assert!(!dir.path().join("run").exists(), "no run folder");
}

#[test]
fn init_from_an_official_detr_pth_fine_tunes_and_resumes() {
    let _serial = serial();
    let dir = tempfile::tempdir().expect("temporary folder");
    datasets(dir.path());
    let pth = Path::new(env!("CARGO_MANIFEST_DIR")).join("../model/tests/fixtures/notimm.pth");
    let run = paths(dir.path(), "finetune");
    let never = AtomicBool::new(false);
    let summary = train(
        &small_config(1),
        &run,
        Start::Init {
            path: pth,
            queries: None,
        },
        &Device::flex(),
        &never,
        |_| {},
    )
    .expect("fine-tuning from the .pth trains");
    let (loaded, initialised, _) = summary.init_report.expect("an --init report");
    assert!(loaded > 100, "{loaded} tensors loaded");
    // The file has no pose heads: the rotation and visibility MLPs (3 layers, weight + bias) are fresh.
    assert!(initialised >= 12, "{initialised} tensors initialised");
    // The run records the file's architecture (not the tiny preset's), so its checkpoint reloads and
    // the run resumes.
    let saved: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run.run.join(files::CONFIG)).expect("config.json"),
    )
    .expect("config parses");
    assert_ne!(
        saved["model"],
        serde_json::to_value(small_config(1).model).expect("json")
    );
    train(
        &small_config(2),
        &run,
        Start::Resume,
        &Device::flex(),
        &never,
        |_| {},
    )
    .expect("the fine-tuned run resumes");
}
