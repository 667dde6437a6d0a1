//! The look file (`generate --look`): its defaults make today's images byte for byte, and each
//! range it sets is the range the sampler draws from.

use detr_pose_synth::generate::{GenerateConfig, generate};
use detr_pose_synth::look::{Look, load_look};
use detr_pose_synth::sample::{SceneConfig, sample_scene};

#[test]
fn defaults_change_nothing_and_ranges_are_drawn_from() {
    let dir = tempfile::tempdir().expect("temporary folder");
    // A file that spells out every default is the default.
    let defaults = dir.path().join("defaults.toml");
    std::fs::write(
        &defaults,
        "[lights]\ncount = [1, 2]\nfirst_intensity = [0.7, 1.1]\nother_intensity = [0.3, 0.6]\n\
         height_m = [0.8, 1.8]\nspread = 1.3\ntint_min = 0.8\nambient = [0.05, 0.2]\n\
         [camera]\ndistance_m = [0.9, 1.6]\ntilt_deg = [0.0, 25.0]\nfill = [0.80, 0.95]\ntarget_jitter = 0.05\n\
         [bin]\nsaturation = [0.0, 0.7]\nvalue = [0.15, 0.8]\nspecular = [0.0, 0.2]\nchecker_share = 0.6\n\
         checker_cell_m = [0.02, 0.08]\n",
    )
    .expect("write");
    let look = load_look(&defaults).expect("loads");
    assert!(look.is_default(), "{look:?}");
    let small = |look: Look| GenerateConfig {
        scene: SceneConfig {
            width: 96,
            height: 72,
            object_counts: vec![4],
            look,
            ..SceneConfig::default()
        },
        images: 2,
        seed: 12,
        ..GenerateConfig::default()
    };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    generate(&small(Look::default()), &a, |_, _| {}).expect("generates");
    generate(&small(look), &b, |_, _| {}).expect("generates");
    for file in ["images/000001.png", "annotations.json", "generate.json"] {
        assert_eq!(
            std::fs::read(a.join(file)).expect("a"),
            std::fs::read(b.join(file)).expect("b"),
            "{file}"
        );
    }

    // Three lights, a camera at 1.25 m and no checker: every scene follows.
    let wide = dir.path().join("wide.toml");
    std::fs::write(
        &wide,
        "[lights]\ncount = [3, 3]\n[camera]\ndistance_m = [1.25, 1.25]\ntilt_deg = [0.0, 0.0]\n[bin]\nchecker_share = 0.0\n",
    )
    .expect("write");
    let look = load_look(&wide).expect("loads");
    let config = SceneConfig {
        object_counts: vec![3],
        look,
        ..SceneConfig::default()
    };
    for index in 0..6 {
        let scene = sample_scene(&config, 5, index).expect("scene");
        assert_eq!(scene.lights.len(), 3);
        assert_eq!(scene.bin.texture_cell, 0.0);
        let eye = scene.camera.world_from_camera.translation;
        // Straight down from 1.25 m over an aim point near the floor centre.
        assert!((eye.z - 1.25).abs() < 1e-4, "{eye:?}");
    }

    // A bad range names the key and the file.
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "[camera]\ndistance_m = [2.0, 1.0]\n").expect("write");
    let error = load_look(&bad).expect_err("refused").to_string();
    assert!(
        error.contains("bad.toml") && error.contains("camera.distance_m"),
        "{error}"
    );
    std::fs::write(&bad, "[camera]\nzoom = 2\n").expect("write");
    let error = load_look(&bad).expect_err("refused").to_string();
    assert!(
        error.contains("unknown field") && error.contains("zoom"),
        "{error}"
    );
}

/// Background images: each scene lays one on the table (here a two-colour image large enough to fill
/// the view under the bin), the ray caster draws it, and generate.json records the images' CRC-32;
/// the objects, lights and camera stay what they were without it.
#[test]
fn background_images_cover_the_table() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let folder = dir.path().join("backgrounds");
    std::fs::create_dir_all(&folder).expect("folder");
    let mut picture = image::RgbImage::new(8, 8);
    for (x, _, p) in picture.enumerate_pixels_mut() {
        *p = if x < 4 {
            image::Rgb([230, 20, 20])
        } else {
            image::Rgb([20, 20, 230])
        };
    }
    picture.save(folder.join("a.png")).expect("png");
    let path = dir.path().join("look.toml");
    std::fs::write(
        &path,
        "[background]\nimages = \"backgrounds\"\nsize_m = [40.0, 40.0]\n",
    )
    .expect("write");
    let look = load_look(&path).expect("loads");
    assert_eq!(look.background.loaded.len(), 1);
    let plain = SceneConfig {
        width: 160,
        height: 120,
        object_counts: vec![3],
        ..SceneConfig::default()
    };
    let pictured = SceneConfig {
        look,
        ..plain.clone()
    };
    let (a, b) = (
        sample_scene(&plain, 8, 0).expect("scene"),
        sample_scene(&pictured, 8, 0).expect("scene"),
    );
    assert_eq!(a.objects, b.objects);
    assert_eq!(a.camera, b.camera);
    assert!(a.background.is_none() && b.background.is_some());
    let render = |scene: &detr_pose_synth::Scene| {
        let geometry = detr_pose_synth::render::SceneGeometry::new(scene);
        detr_pose_synth::render::render(
            scene,
            &geometry,
            &detr_pose_synth::render::RenderOptions::default(),
        )
    };
    let table = detr_pose_synth::render::BACKGROUND_ID;
    let frame = render(&b);
    let coloured = frame
        .instance
        .iter()
        .zip(frame.rgb.chunks_exact(3))
        .filter(|(id, _)| **id == table)
        .map(|(_, p)| {
            (p[0] as i32 - p[1] as i32)
                .abs()
                .max((p[2] as i32 - p[1] as i32).abs())
        })
        .filter(|d| *d > 40)
        .count();
    let table_pixels = frame.instance.iter().filter(|id| **id == table).count();
    assert!(table_pixels > 500, "{table_pixels}");
    assert!(
        coloured * 10 > table_pixels * 9,
        "{coloured} of {table_pixels} table pixels show the image"
    );
    let grey = render(&a);
    assert_eq!(grey.instance, frame.instance, "the same geometry");

    // generate.json records the images' digest, and a resumed job with the same look finds its
    // image done.
    let config = GenerateConfig {
        scene: pictured,
        images: 1,
        ..GenerateConfig::default()
    };
    let out = dir.path().join("data");
    generate(&config, &out, |_, _| {}).expect("generates");
    let job = std::fs::read_to_string(out.join("generate.json")).expect("written");
    assert!(
        job.contains("crc32") && job.contains("backgrounds"),
        "{job}"
    );
    let again = generate(&config, &out, |_, _| {}).expect("resumes");
    assert_eq!((again.rendered, again.resumed), (0, 1));
}
