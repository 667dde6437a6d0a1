//! End-to-end tests of the generate job: invariants of a small dataset, determinism across thread
//! counts and seeds, shards merged == one run, resume, validation, and (when `DETR_POSE_PYTHON`
//! names a python with pycocotools) the masks read back by pycocotools.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use detr_pose_dataset::classes::CategoryIds;
use detr_pose_synth::ObjectClass;
use detr_pose_synth::bop::BopGtInfo;
use detr_pose_synth::coco::{BoxKind, CocoDataset};
use detr_pose_synth::generate::{GenerateConfig, generate, merge};
use detr_pose_synth::rle;
use detr_pose_synth::sample::SceneConfig;

fn small_config(seed: u64, start_index: u64, images: u64) -> GenerateConfig {
    GenerateConfig {
        scene: SceneConfig {
            width: 160,
            height: 120,
            classes: vec![ObjectClass::Bottle, ObjectClass::Can, ObjectClass::Box],
            weights: Vec::new(),
            object_counts: vec![4, 8],
            look: Default::default(),
        },
        seed,
        start_index,
        images,
        bop: true,
        depth_noise: true,
        ..GenerateConfig::default()
    }
}

fn run(config: &GenerateConfig, out: &Path, threads: usize) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    pool.install(|| generate(config, out, |_, _| {}))
        .expect("generate");
}

/// Every file under `dir` (relative path -> bytes).
fn tree(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut files = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for entry in std::fs::read_dir(&d).expect("readable") {
            let path = entry.expect("entry").path();
            if path.is_dir() {
                stack.push(path);
            } else {
                let bytes = std::fs::read(&path).expect("readable");
                files.insert(path.strip_prefix(dir).expect("inside").to_path_buf(), bytes);
            }
        }
    }
    files
}

fn read_dataset(dir: &Path) -> CocoDataset {
    serde_json::from_slice(&std::fs::read(dir.join("annotations.json")).expect("annotations.json"))
        .expect("valid COCO+pose")
}

fn read_gray(path: &Path) -> image::GrayImage {
    image::open(path).expect("mask png").to_luma8()
}

#[test]
fn small_dataset_satisfies_the_invariants() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("data");
    run(&small_config(11, 0, 6), &out, 2);
    let dataset = read_dataset(&out);
    assert_eq!(dataset.images.len(), 6);
    assert!(
        dataset.annotations.len() >= 15,
        "{} annotations",
        dataset.annotations.len()
    );
    let gt_info: serde_json::Value = serde_json::from_slice(
        &std::fs::read(out.join("bop/train/000000/scene_gt_info.json")).expect("scene_gt_info"),
    )
    .expect("json");
    let mut ids = std::collections::HashSet::new();
    for a in &dataset.annotations {
        assert!(ids.insert(a.id), "annotation ids are unique");
        let image = &dataset.images[a.image_id as usize];
        let (w, h) = (image.width, image.height);
        let norm = a.rotation[0].hypot(a.rotation[1]);
        assert!((norm - 1.0).abs() < 1e-5, "unit rotation, got {norm}");
        assert!((0.0..=1.0).contains(&a.visibility));
        assert!(a.visibility > 0.0);
        let [x, y, bw, bh] = a.bbox;
        assert!(
            bw > 0 && bh > 0 && x + bw <= w && y + bh <= h,
            "bbox {:?} inside {w}x{h}",
            a.bbox
        );
        // The RLE decodes to `area` pixels, all inside the amodal box.
        let counts = rle::string_to_counts(&a.segmentation.counts).expect("valid RLE");
        let mask = rle::decode_counts(&counts, w as usize, h as usize).expect("covers the image");
        let set: Vec<(u32, u32)> = (0..mask.len())
            .filter(|&i| mask[i])
            .map(|i| ((i % w as usize) as u32, (i / w as usize) as u32))
            .collect();
        assert_eq!(set.len() as u64, a.area);
        assert!(
            set.iter()
                .all(|&(px, py)| px >= x && px < x + bw && py >= y && py < y + bh)
        );
        // Visible mask inside the silhouette (BOP mask/ of the same object).
        let infos: Vec<BopGtInfo> =
            serde_json::from_value(gt_info[a.image_id.to_string()].clone()).expect("gt info");
        let gt_id = infos
            .iter()
            .position(|info| {
                info.px_count_visib == a.area && (info.visib_fract - a.visibility).abs() < 1e-6
            })
            .expect("the annotation's BOP entry");
        let silhouette = read_gray(&out.join(format!(
            "bop/train/000000/mask/{:06}_{gt_id:06}.png",
            a.image_id
        )));
        assert!(
            set.iter()
                .all(|&(px, py)| silhouette.get_pixel(px, py).0[0] == 255)
        );
        // Pose: the origin projects near the box centre (unclipped boxes), and the object's z axis
        // projects along the annotated rotation.
        let k = &image.camera;
        let (r, t) = (a.pose.r, a.pose.t);
        let project = |p: [f32; 3]| [k.fx * p[0] / p[2] + k.cx, k.fy * p[1] / p[2] + k.cy];
        let centre = project(t);
        let clipped = x == 0 || y == 0 || x + bw == w || y + bh == h;
        if !clipped {
            let (bcx, bcy) = (
                x as f32 + 0.5 * bw as f32 - 0.5,
                y as f32 + 0.5 * bh as f32 - 0.5,
            );
            let tolerance = 0.2 * bw.max(bh) as f32 + 2.0;
            assert!(
                (centre[0] - bcx).hypot(centre[1] - bcy) < tolerance,
                "centre {centre:?} vs box centre ({bcx}, {bcy})"
            );
        }
        if a.axis_px > 10.0 {
            let eps = 1e-3;
            let tip = project([t[0] + eps * r[2], t[1] + eps * r[5], t[2] + eps * r[8]]);
            let (dx, dy) = (tip[0] - centre[0], tip[1] - centre[1]);
            let cos = (dx * a.rotation[0] + dy * a.rotation[1]) / dx.hypot(dy);
            assert!(cos > 0.98, "pose z axis vs rotation: cos {cos}");
        }
        // Rotation matrix is orthonormal.
        let det = r[0] * (r[4] * r[8] - r[5] * r[7]) - r[1] * (r[3] * r[8] - r[5] * r[6])
            + r[2] * (r[3] * r[7] - r[4] * r[6]);
        assert!((det - 1.0).abs() < 1e-4);
    }
    for image in &dataset.images {
        assert!(out.join(&image.file_name).is_file() && out.join(&image.depth_file).is_file());
        let depth = image::open(out.join(&image.depth_file)).expect("depth png");
        assert_eq!(depth.color(), image::ColorType::L16);
    }
    let categories: Vec<&str> = dataset.categories.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(categories, ["bottle", "can", "box"]);
}

#[test]
fn same_seed_is_identical_across_thread_counts_and_another_seed_differs() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (one, two, other) = (
        dir.path().join("one"),
        dir.path().join("two"),
        dir.path().join("other"),
    );
    run(&small_config(5, 0, 4), &one, 1);
    run(&small_config(5, 0, 4), &two, 2);
    run(&small_config(6, 0, 4), &other, 2);
    let (a, b, c) = (tree(&one), tree(&two), tree(&other));
    assert!(a.len() > 20);
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (path, bytes) in &a {
        assert!(
            bytes == &b[path],
            "{} differs between 1 and 2 threads",
            path.display()
        );
    }
    let image = PathBuf::from("images/000000.png");
    assert_ne!(a[&image], c[&image], "another seed renders another image");
    assert_ne!(
        a[Path::new("annotations.json")],
        c[Path::new("annotations.json")]
    );
}

#[test]
fn shards_merge_into_the_same_bytes_as_one_run_and_resume_keeps_them() {
    let dir = tempfile::tempdir().expect("tempdir");
    let whole = dir.path().join("whole");
    run(&small_config(9, 0, 5), &whole, 2);
    let (first, second) = (dir.path().join("s0"), dir.path().join("s1"));
    run(&small_config(9, 3, 2), &second, 2);
    run(&small_config(9, 0, 3), &first, 2);
    let merged = dir.path().join("merged");
    let report = merge(&merged, &[second.clone(), first.clone()]).expect("merge");
    assert_eq!(report.images, 5);
    let (a, b) = (tree(&whole), tree(&merged));
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (path, bytes) in &a {
        assert!(
            bytes == &b[path],
            "{} differs between one run and merged shards",
            path.display()
        );
    }
    // Overlapping shards are refused before anything is written.
    let bad = dir.path().join("bad");
    assert!(merge(&bad, &[first.clone(), first.clone()]).is_err());
    assert!(!bad.exists());
    // Resume: drop one image's files and annotations.json, run again, get the same bytes.
    std::fs::remove_file(whole.join("records/000002.json")).expect("record");
    std::fs::remove_file(whole.join("images/000002.png")).expect("image");
    std::fs::remove_file(whole.join("annotations.json")).expect("annotations");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("pool");
    let resumed = pool
        .install(|| generate(&small_config(9, 0, 5), &whole, |_, _| {}))
        .expect("resume");
    assert_eq!((resumed.rendered, resumed.resumed), (1, 4));
    assert_eq!(tree(&whole), a);
    // Files damaged behind their records' backs (an image emptied, a depth map deleted, one byte
    // of an image flipped): those images are rendered again, to the same bytes.
    std::fs::write(whole.join("images/000001.png"), b"").expect("emptied");
    std::fs::remove_file(whole.join("depth/000003.png")).expect("deleted");
    let mut flipped = std::fs::read(whole.join("images/000004.png")).expect("image");
    let middle = flipped.len() / 2;
    flipped[middle] ^= 0x01;
    std::fs::write(whole.join("images/000004.png"), &flipped).expect("flipped");
    let repaired = pool
        .install(|| generate(&small_config(9, 0, 5), &whole, |_, _| {}))
        .expect("repair");
    assert_eq!(
        (repaired.rendered, repaired.repaired, repaired.resumed),
        (3, 3, 2)
    );
    assert_eq!(tree(&whole), a);
    // A shard with a damaged file is refused by merge, naming the file, before anything is
    // written.
    let shard_image = first.join("images/000001.png");
    let mut bytes = std::fs::read(&shard_image).expect("image");
    bytes.truncate(bytes.len() - 1);
    std::fs::write(&shard_image, &bytes).expect("truncated");
    let refused = dir.path().join("refused");
    let err = merge(&refused, &[first.clone(), second.clone()]).expect_err("damaged shard");
    let message = err.to_string();
    assert!(
        message.contains("images/000001.png") && message.contains("its record says"),
        "{message}"
    );
    assert!(!refused.exists(), "nothing written");
    // Other settings into the same folder are refused.
    let err = generate(&small_config(10, 0, 5), &whole, |_, _| {}).expect_err("other seed");
    assert!(err.to_string().contains("other settings"), "{err}");
}

#[test]
fn coco_ids_and_modal_boxes_change_only_the_ids_and_the_boxes() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (ours, theirs) = (dir.path().join("ours"), dir.path().join("theirs"));
    // Full bins, so that objects hide each other.
    let mut crowded = small_config(5, 0, 3);
    crowded.scene.object_counts = vec![25];
    run(&crowded, &ours, 2);
    let paper = GenerateConfig {
        category_ids: CategoryIds::Coco,
        bbox: BoxKind::Modal,
        ..crowded.clone()
    };
    run(&paper, &theirs, 2);
    let (a, b) = (read_dataset(&ours), read_dataset(&theirs));
    let ids: Vec<(u32, &str)> = b
        .categories
        .iter()
        .map(|c| (c.id, c.name.as_str()))
        .collect();
    assert_eq!(ids, [(44, "bottle"), (47, "can"), (84, "box")]);
    assert_eq!(a.annotations.len(), b.annotations.len());
    let (mut smaller, mut occluded) = (0, 0);
    for (own, coco) in a.annotations.iter().zip(&b.annotations) {
        let expected = match own.category_id {
            1 => 44,
            2 => 47,
            3 => 84,
            other => panic!("category {other}"),
        };
        assert_eq!(coco.category_id, expected);
        assert_eq!(
            (
                coco.image_id,
                &coco.segmentation,
                coco.rotation,
                coco.visibility
            ),
            (
                own.image_id,
                &own.segmentation,
                own.rotation,
                own.visibility
            )
        );
        // The modal box is the tight box of the visible mask, inside the amodal one.
        let image = &b.images[coco.image_id as usize];
        let (w, h) = (image.width as usize, image.height as usize);
        let counts = rle::string_to_counts(&coco.segmentation.counts).expect("rle");
        let mask = rle::decode_counts(&counts, w, h).expect("mask");
        let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
        for (i, _) in mask.iter().enumerate().filter(|(_, on)| **on) {
            let (x, y) = (i % w, i / w);
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1));
        }
        let modal = [x0, y0, x1 - x0, y1 - y0].map(|v| v as u32);
        assert_eq!(coco.bbox, modal, "annotation {}", coco.id);
        let [ax, ay, aw, ah] = own.bbox;
        let [mx, my, mw, mh] = coco.bbox;
        assert!(mx >= ax && my >= ay && mx + mw <= ax + aw && my + mh <= ay + ah);
        // Only an object partly hidden can have a smaller visible box.
        if mw * mh < aw * ah {
            smaller += 1;
            assert!(own.visibility < 1.0, "annotation {}", own.id);
        }
        occluded += usize::from(own.visibility < 0.95);
    }
    assert!(
        smaller > 0 && smaller <= occluded,
        "{smaller} smaller, {occluded} hidden"
    );
    // The pixels are the same, and BOP numbers its objects as the dataset does.
    assert_eq!(
        std::fs::read(ours.join("images/000002.png")).expect("png"),
        std::fs::read(theirs.join("images/000002.png")).expect("png")
    );
    let gt: serde_json::Value = serde_json::from_slice(
        &std::fs::read(theirs.join("bop/train/000000/scene_gt.json")).expect("scene_gt"),
    )
    .expect("json");
    let obj_ids: Vec<u64> = gt["0"]
        .as_array()
        .expect("image 0")
        .iter()
        .map(|g| g["obj_id"].as_u64().expect("id"))
        .collect();
    assert!(!obj_ids.is_empty() && obj_ids.iter().all(|id| [44, 47, 84].contains(id)));
    // A folder made with one numbering does not resume with the other.
    let err = generate(&crowded, &theirs, |_, _| {}).expect_err("other ids");
    assert!(err.to_string().contains("other settings"), "{err}");
}

#[test]
fn camera_randomisation_changes_the_pixels_only() {
    let dir = tempfile::tempdir().expect("tempdir");
    let (plain, varied) = (dir.path().join("plain"), dir.path().join("varied"));
    let mut config = small_config(6, 0, 3);
    config.rgb_noise_sigma = 0.0;
    run(&config, &plain, 2);
    let camera = GenerateConfig {
        exposure_stops: 1.0,
        blur_px: 2.0,
        ..config.clone()
    };
    run(&camera, &varied, 2);
    let (a, b) = (read_dataset(&plain), read_dataset(&varied));
    assert_eq!(
        a.annotations, b.annotations,
        "labels come from the geometry"
    );
    let job: serde_json::Value =
        serde_json::from_slice(&std::fs::read(varied.join("generate.json")).expect("job"))
            .expect("json");
    assert_eq!(
        (job["exposure_stops"].as_f64(), job["blur_px"].as_f64()),
        (Some(1.0), Some(2.0))
    );
    // Each image gets its own exposure: the mean brightness ratio to the plain render differs
    // between images, and every image's pixels changed.
    let mut ratios = Vec::new();
    for i in 0..3 {
        let name = format!("images/{i:06}.png");
        let (p, v) = (read_rgb(&plain.join(&name)), read_rgb(&varied.join(&name)));
        assert_ne!(p, v, "{name}");
        let mean = |x: &[u8]| x.iter().map(|&c| f64::from(c)).sum::<f64>() / x.len() as f64;
        ratios.push(mean(&v) / mean(&p));
    }
    let spread = ratios.iter().cloned().fold(f64::MIN, f64::max)
        - ratios.iter().cloned().fold(f64::MAX, f64::min);
    assert!(spread > 0.02, "{ratios:?}");
    // Refused beyond its range.
    let mut bad = config.clone();
    bad.blur_px = 50.0;
    assert!(generate(&bad, &dir.path().join("bad"), |_, _| {}).is_err());
}

fn read_rgb(path: &Path) -> Vec<u8> {
    image::open(path).expect("png").to_rgb8().into_raw()
}

#[test]
fn a_folder_left_with_only_a_partial_generate_json_resumes_and_any_other_file_is_refused() {
    let dir = tempfile::tempdir().expect("tempdir");
    let config = small_config(3, 0, 2);
    let whole = dir.path().join("whole");
    run(&config, &whole, 1);
    // A run killed between creating generate.json's temporary and renaming it leaves just that.
    let killed = dir.path().join("killed");
    std::fs::create_dir(&killed).expect("folder");
    std::fs::write(killed.join(".generate.json.tmp"), b"{\"version\": 1, \"see").expect("partial");
    run(&config, &killed, 1);
    assert_eq!(
        tree(&whole),
        tree(&killed),
        "the leftover is gone, the dataset whole"
    );
    // Anything else in a folder without generate.json is someone's data: refused, left as it was.
    let foreign = dir.path().join("foreign");
    std::fs::create_dir(&foreign).expect("folder");
    std::fs::write(foreign.join(".generate.json.tmp"), b"{").expect("partial");
    std::fs::write(foreign.join("notes.txt"), b"mine").expect("file");
    let err = generate(&config, &foreign, |_, _| {}).expect_err("not empty");
    assert!(err.to_string().contains("not empty"), "{err}");
    assert!(err.to_string().contains("foreign"), "{err}");
    assert_eq!(tree(&foreign).len(), 2, "nothing written or removed");
}

#[test]
fn bad_settings_write_nothing() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("never");
    let mut config = small_config(1, 0, 2);
    config.scene.object_counts = vec![0];
    let err = generate(&config, &out, |_, _| {}).expect_err("--objects 0");
    // The library names the setting; the binary names the flag (crates/cli/tests/generate.rs).
    assert!(err.to_string().contains("invalid object counts"), "{err}");
    config = small_config(1, 0, 0);
    assert!(generate(&config, &out, |_, _| {}).is_err());
    config = small_config(1, 0, 2);
    config.scene.width = 0;
    assert!(generate(&config, &out, |_, _| {}).is_err());
    assert!(!out.exists(), "nothing written for bad settings");
    // An output path below a file cannot be created.
    let file = dir.path().join("file");
    std::fs::write(&file, b"x").expect("file");
    let err =
        generate(&small_config(1, 0, 2), &file.join("sub"), |_, _| {}).expect_err("unwritable");
    assert!(err.to_string().contains("file"), "{err}");
}

#[test]
fn pycocotools_decodes_every_mask_to_its_area() {
    let Some(python) = std::env::var_os("DETR_POSE_PYTHON") else {
        println!(
            "skipped: DETR_POSE_PYTHON is not set (scripts/test.sh sets it to .venv's python with pycocotools)"
        );
        return;
    };
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("data");
    run(&small_config(3, 0, 4), &out, 2);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/check_pycocotools.py");
    let output = std::process::Command::new(&python)
        .arg(&script)
        .arg(&out)
        .output()
        .expect("python runs");
    assert!(
        output.status.success(),
        "pycocotools check failed:\n{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
}
