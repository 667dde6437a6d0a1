//! Blender Cycles renders the ray caster's scenes (`--renderer cycles`): its object index pass
//! agrees with the ray caster's instance mask object by object (IoU >= 0.98), so the labels, which
//! come from the ray caster, fit Cycles' pixels; its image is lit like the ray caster's. Needs
//! Blender (scripts/setup_blender.sh installs Debian's package; the README's test command runs it).

use detr_pose_synth::cycles::{CyclesOptions, check_blender, render_cycles};
use detr_pose_synth::objects::load_spec;
use detr_pose_synth::render::{RenderOptions, SceneGeometry, render};
use detr_pose_synth::sample::{SceneConfig, sample_scene};
use detr_pose_synth::{ObjectClass, Scene};

/// Per object with at least 150 visible pixels in the ray caster's render: the IoU of its pixels
/// there and in Cycles' index pass; and the mean sRGB level of both images.
fn compare(scene: &Scene) -> (Vec<(usize, f64)>, f64, f64) {
    let geometry = SceneGeometry::new(scene);
    let ours = render(
        scene,
        &geometry,
        &RenderOptions {
            rgb_noise_sigma: 0.0,
            ..RenderOptions::default()
        },
    );
    let options = CyclesOptions {
        samples: 8,
        ..CyclesOptions::default()
    };
    let work = tempfile::tempdir().expect("temporary folder");
    let theirs = render_cycles(scene, &options, 0.0, 1, work.path()).expect("Cycles renders");
    let mut ious = Vec::new();
    for index in 0..scene.objects.len() {
        let a: Vec<bool> = ours.instance.iter().map(|&i| i as usize == index).collect();
        let b: Vec<bool> = theirs
            .object_index
            .iter()
            .map(|&i| i as usize == index + 1)
            .collect();
        let visible = a.iter().filter(|&&x| x).count();
        if visible < 150 {
            continue;
        }
        let both = a.iter().zip(&b).filter(|(x, y)| **x && **y).count();
        let either = a.iter().zip(&b).filter(|(x, y)| **x || **y).count();
        ious.push((index, both as f64 / either as f64));
    }
    let mean = |rgb: &[u8]| rgb.iter().map(|&v| f64::from(v)).sum::<f64>() / rgb.len() as f64;
    (ious, mean(&ours.rgb), mean(&theirs.rgb))
}

#[test]
fn cycles_pixels_fit_the_ray_casters_labels() {
    check_blender().expect("Blender is installed (bash scripts/setup_blender.sh)");
    let config = SceneConfig {
        width: 320,
        height: 240,
        object_counts: vec![10],
        ..SceneConfig::default()
    };
    // Bottles and cans (labels, caps, can ends), then the example meshes.
    let spec = load_spec(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../examples/objects/objects.toml"),
    )
    .expect("the example spec");
    let meshes = SceneConfig {
        classes: spec.classes.clone(),
        ..config.clone()
    };
    for (config, seed) in [(&config, 5), (&meshes, 6)] {
        let scene = sample_scene(config, seed, 0).expect("scene");
        let (ious, ours, theirs) = compare(&scene);
        assert!(ious.len() >= 5, "{ious:?}");
        for (index, iou) in &ious {
            let class: ObjectClass = scene.objects[*index].class;
            assert!(
                *iou >= 0.98,
                "object {index} ({}): IoU {iou:.4} of {ious:?}",
                class.name()
            );
        }
        // Lit alike: the path tracer's mean level within a third of the ray caster's (it adds
        // interreflections and occludes the ambient light by the walls, so they are not equal).
        assert!(
            (theirs / ours - 1.0).abs() < 0.33,
            "mean sRGB level {theirs:.1} (Cycles) against {ours:.1} (ray caster)"
        );
    }

    // A background image on the table: Cycles draws it where the ray caster does (a red and blue
    // image large enough to fill the view under the bin).
    let dir = tempfile::tempdir().expect("temporary folder");
    std::fs::create_dir_all(dir.path().join("bg")).expect("folder");
    let mut picture = image::RgbImage::new(8, 8);
    for (x, _, p) in picture.enumerate_pixels_mut() {
        *p = if x < 4 {
            image::Rgb([230, 20, 20])
        } else {
            image::Rgb([20, 20, 230])
        };
    }
    picture.save(dir.path().join("bg/a.png")).expect("png");
    std::fs::write(
        dir.path().join("look.toml"),
        "[background]\nimages = \"bg\"\nsize_m = [40.0, 40.0]\n",
    )
    .expect("write");
    let look = detr_pose_synth::look::load_look(&dir.path().join("look.toml")).expect("look");
    let scene = sample_scene(
        &SceneConfig {
            look,
            ..config.clone()
        },
        5,
        0,
    )
    .expect("scene");
    let geometry = SceneGeometry::new(&scene);
    let ours = render(&scene, &geometry, &RenderOptions::default());
    let work = tempfile::tempdir().expect("temporary folder");
    let options = CyclesOptions {
        samples: 8,
        ..CyclesOptions::default()
    };
    let theirs = render_cycles(&scene, &options, 0.0, 1, work.path()).expect("Cycles renders");
    let table: Vec<usize> = ours
        .instance
        .iter()
        .enumerate()
        .filter(|(_, id)| **id == detr_pose_synth::render::BACKGROUND_ID)
        .map(|(i, _)| i)
        .collect();
    let coloured = |rgb: &[u8]| {
        table
            .iter()
            .filter(|&&i| {
                let p = &rgb[3 * i..3 * i + 3];
                (p[0] as i32 - p[1] as i32).max(p[2] as i32 - p[1] as i32) > 30
            })
            .count()
    };
    assert!(table.len() > 500, "{}", table.len());
    assert!(coloured(&ours.rgb) * 10 > table.len() * 9);
    assert!(
        coloured(&theirs.rgb) * 10 > table.len() * 8,
        "{} of {} table pixels coloured in Cycles' image",
        coloured(&theirs.rgb),
        table.len()
    );
}
