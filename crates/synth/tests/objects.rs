//! The user's objects (`--objects-spec`): the example spec loads with the sizes its script gives,
//! a mesh renders and annotates as the built-in class of the same shape does, a dataset of mesh
//! classes settles, annotates and writes BOP models, and a bad spec is one error naming the file.

use std::path::{Path, PathBuf};

use detr_pose_synth::annotate::annotate;
use detr_pose_synth::generate::{GenerateConfig, generate};
use detr_pose_synth::objects::{load_spec, mesh_file::ply_text};
use detr_pose_synth::render::{RenderOptions, SceneGeometry, render};
use detr_pose_synth::sample::{SceneConfig, sample_scene};
use detr_pose_synth::{ObjectClass, ObjectShape, PlacedObject, Symmetry};
use parry3d::math::{Pose, Rotation, Vector};

fn examples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/objects/objects.toml")
}

fn mesh_of(class: ObjectClass) -> &'static detr_pose_synth::objects::MeshClass {
    match class {
        ObjectClass::Mesh(mesh) => mesh,
        other => panic!("{other:?} is not a mesh class"),
    }
}

/// The example spec: three mesh classes with the ids, symmetries and sizes
/// scripts/make_example_meshes.py and objects.toml give them.
#[test]
fn the_example_spec_loads_with_its_sizes() {
    let spec = load_spec(&examples()).expect("the example spec loads");
    let names: Vec<&str> = spec.classes.iter().map(|c| c.name()).collect();
    assert_eq!(names, ["mug", "bracket", "tee"]);
    let ids: Vec<u32> = spec.classes.iter().map(|c| c.category_id()).collect();
    assert_eq!(ids, [1, 2, 3]);
    assert_eq!(spec.classes[2].symmetry(), Symmetry::Flip);
    assert_eq!(spec.classes[0].symmetry(), Symmetry::None);
    // Half lengths along the given axes: the mug's 95 mm height, the bracket's 120 mm leg, the
    // tee's 110 mm run.
    for (class, half) in spec.classes.iter().zip([0.0475, 0.060, 0.055]) {
        let model = &mesh_of(*class).model;
        assert!(
            (model.half_length - half).abs() < 1e-4,
            "{}: {} m",
            class.name(),
            model.half_length
        );
        assert!(!model.convex_parts.is_empty());
    }
    // The mug's handle is concave: V-HACD keeps it apart from the cup (more than one part).
    assert!(mesh_of(spec.classes[0]).model.convex_parts.len() > 1);
    // The mug's printed band: on about 70 % of the mugs, over 30-75 % of its 95 mm height.
    let mut rng = detr_pose_synth::sample::scene_rng(1, 2, 0);
    let mugs: Vec<_> = (0..200)
        .map(|_| detr_pose_synth::sample::sample_object(spec.classes[0], &mut rng))
        .collect();
    let labelled: Vec<_> = mugs
        .iter()
        .filter_map(|m| m.material.label.clone())
        .collect();
    assert!(
        (110..=170).contains(&labelled.len()),
        "{} of 200",
        labelled.len()
    );
    for label in &labelled {
        assert!(
            (label.z_min - (-0.0475 + 0.3 * 0.095)).abs() < 1e-4,
            "{label:?}"
        );
        assert!(
            (label.z_max - (-0.0475 + 0.75 * 0.095)).abs() < 1e-4,
            "{label:?}"
        );
    }
    // Loading again reads the same files: the same digest.
    assert_eq!(load_spec(&examples()).expect("loads").digest, spec.digest);
}

/// A cylinder of 96 facets in a PLY file (mm) against the built-in can of the same size at the same
/// pose: the same pixels (IoU >= 0.98), the same direction and projected length.
#[test]
fn a_cylinder_mesh_renders_and_annotates_as_the_built_in_can() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let (radius, height, sides) = (0.035f32, 0.12f32, 96usize);
    let mut vertices = Vec::new();
    for z in [-0.5 * height, 0.5 * height] {
        for k in 0..sides {
            let a = std::f32::consts::TAU * k as f32 / sides as f32;
            vertices.push([radius * a.cos(), radius * a.sin(), z]);
        }
    }
    vertices.push([0.0, 0.0, -0.5 * height]);
    vertices.push([0.0, 0.0, 0.5 * height]);
    let n = sides as u32;
    let mut triangles = Vec::new();
    for k in 0..n {
        let j = (k + 1) % n;
        triangles.push([k, j, n + j]);
        triangles.push([k, n + j, n + k]);
        triangles.push([2 * n, j, k]);
        triangles.push([2 * n + 1, n + k, n + j]);
    }
    std::fs::write(
        dir.path().join("cyl.ply"),
        ply_text(&vertices, &triangles, 1000.0),
    )
    .expect("write");
    std::fs::write(
        dir.path().join("spec.toml"),
        "[[class]]\nname = \"cylinder\"\nmesh = \"cyl.ply\"\nunits = \"mm\"\naxis = \"+z\"\nsymmetry = \"flip\"\ncollision = \"hull\"\n",
    )
    .expect("write");
    let spec = load_spec(&dir.path().join("spec.toml")).expect("spec");
    let config = SceneConfig {
        width: 320,
        height: 240,
        object_counts: vec![1],
        ..SceneConfig::default()
    };
    let base = sample_scene(&config, 7, 0).expect("scene");
    let pose = Pose::from_parts(
        Vector::new(0.02, -0.03, radius),
        Rotation::from_rotation_z(0.6) * Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2),
    );
    let place = |class: ObjectClass, shape: ObjectShape| {
        let mut scene = base.clone();
        let mut object: PlacedObject = scene.objects[0].clone();
        object.class = class;
        object.shape = shape;
        object.world_from_object = pose;
        scene.objects = vec![object];
        scene
    };
    let can = place(ObjectClass::Can, ObjectShape::Can { radius, height });
    let mesh = place(spec.classes[0], ObjectShape::Mesh(mesh_of(spec.classes[0])));
    let options = RenderOptions {
        antialias: false,
        rgb_noise_sigma: 0.0,
        ..RenderOptions::default()
    };
    let mut masks = Vec::new();
    let mut notes = Vec::new();
    for scene in [&can, &mesh] {
        let geometry = SceneGeometry::new(scene);
        let frame = render(scene, &geometry, &options);
        let objects = annotate(scene, &geometry, &frame);
        masks.push(
            frame
                .instance
                .iter()
                .map(|&id| id == 0)
                .collect::<Vec<bool>>(),
        );
        notes.push(objects[0].clone());
    }
    let both = masks[0]
        .iter()
        .zip(&masks[1])
        .filter(|(a, b)| **a && **b)
        .count();
    let either = masks[0]
        .iter()
        .zip(&masks[1])
        .filter(|(a, b)| **a || **b)
        .count();
    assert!(both > 500, "the object is in view: {both} pixels");
    let iou = both as f64 / either as f64;
    assert!(iou >= 0.98, "mask IoU {iou}");
    let dot =
        notes[0].rotation[0] * notes[1].rotation[0] + notes[0].rotation[1] * notes[1].rotation[1];
    assert!(
        dot > 0.9999,
        "{:?} vs {:?}",
        notes[0].rotation,
        notes[1].rotation
    );
    assert!((notes[0].axis_px - notes[1].axis_px).abs() < 0.5);
    assert!((notes[0].visibility - notes[1].visibility).abs() < 0.02);
}

/// A dataset of the example classes: every object settles inside the bin (generate checks it),
/// annotations name the spec's categories, BOP gets the models in millimetres, and a resumed job
/// accepts the folder while another spec is refused.
#[test]
fn a_dataset_of_mesh_classes_generates_with_bop_models() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let spec = load_spec(&examples()).expect("spec");
    let config = GenerateConfig {
        scene: SceneConfig {
            width: 160,
            height: 120,
            classes: spec.classes.clone(),
            weights: spec.weights.clone(),
            object_counts: vec![4, 12],
            look: Default::default(),
        },
        images: 2,
        seed: 3,
        bop: true,
        objects_spec: Some(spec.clone()),
        ..GenerateConfig::default()
    };
    let out = dir.path().join("data");
    let report = generate(&config, &out, |_, _| {}).expect("generates");
    assert_eq!(report.rendered, 2);
    let coco: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("annotations.json")).expect("written"))
            .expect("json");
    let categories: Vec<(u64, &str, &str)> = coco["categories"]
        .as_array()
        .expect("categories")
        .iter()
        .map(|c| {
            (
                c["id"].as_u64().expect("id"),
                c["name"].as_str().expect("name"),
                c["symmetry"].as_str().expect("symmetry"),
            )
        })
        .collect();
    assert_eq!(
        categories,
        [
            (1, "mug", "none"),
            (2, "bracket", "none"),
            (3, "tee", "flip")
        ]
    );
    let annotations = coco["annotations"].as_array().expect("annotations");
    assert!(annotations.len() >= 10, "{} annotations", annotations.len());
    let mut seen = std::collections::BTreeSet::new();
    for a in annotations {
        seen.insert(a["category_id"].as_u64().expect("id"));
        let r = &a["rotation"];
        let norm = r[0].as_f64().expect("x").hypot(r[1].as_f64().expect("y"));
        assert!((norm - 1.0).abs() < 1e-4, "{r}");
    }
    assert_eq!(seen.len(), 3, "every class appears in 16 objects: {seen:?}");
    // BOP's models: one PLY per class in millimetres, models_info with the bracket's diameter
    // (corner to corner: sqrt(120^2 + 30^2 + 60^2) = 137.5 mm) and the tee's flip.
    for id in 1..=3 {
        let ply = out.join(format!("bop/models/obj_{id:06}.ply"));
        let mesh = detr_pose_synth::objects::mesh_file::read_mesh(&ply).expect("a readable PLY");
        assert!(mesh.triangles.len() > 10);
    }
    let info: serde_json::Value = serde_json::from_slice(
        &std::fs::read(out.join("bop/models/models_info.json")).expect("written"),
    )
    .expect("json");
    let diameter = info["2"]["diameter"].as_f64().expect("diameter");
    assert!((diameter - 137.5).abs() < 0.5, "{diameter}");
    assert_eq!(
        info["3"]["symmetries_discrete"].as_array().map(Vec::len),
        Some(1)
    );
    assert!(info["1"].get("symmetries_discrete").is_none());
    // Resuming with the same spec finds everything done.
    let again = generate(&config, &out, |_, _| {}).expect("resumes");
    assert_eq!((again.rendered, again.resumed), (0, 2));
    // Another spec (the tee alone) is refused for this folder.
    let tee = dir.path().join("tee.toml");
    let text = std::fs::read_to_string(examples()).expect("spec");
    let tee_only = &text[text.find("[[class]]\nname = \"tee\"").expect("tee entry")..];
    std::fs::write(
        &tee,
        tee_only.replace(
            "tee.ply",
            &examples().with_file_name("tee.ply").display().to_string(),
        ),
    )
    .expect("write");
    let other = load_spec(&tee).expect("spec");
    let refused = GenerateConfig {
        scene: SceneConfig {
            classes: other.classes.clone(),
            weights: other.weights.clone(),
            ..config.scene.clone()
        },
        objects_spec: Some(other),
        ..config.clone()
    };
    assert!(generate(&refused, &out, |_, _| {}).is_err());
}

/// Each mistake in a spec is one error naming the file (the spec, or the mesh) and the class.
#[test]
fn bad_specs_are_one_error_naming_the_file_and_the_class() {
    let dir = tempfile::tempdir().expect("temporary folder");
    let mesh = examples().with_file_name("bracket.stl");
    let cases = [
        (
            "[[class]]\nname = \"a\"\nmesh = \"missing.obj\"\n",
            "missing.obj",
            "[[class]] a",
        ),
        (
            &format!(
                "[[class]]\nname = \"a\"\nmesh = \"{}\"\nunits = \"furlong\"\n",
                mesh.display()
            ),
            "bracket.stl",
            "unknown units 'furlong'",
        ),
        (
            &format!("[[class]]\nname = \"a\"\nmesh = \"{}\"\n", mesh.display()),
            "bracket.stl",
            "check `units`",
        ),
        (
            "[[class]]\npreset = \"can\"\ndensity = 3.0\n",
            "spec.toml",
            "a preset takes only `weight`",
        ),
        (
            "[[class]]\npreset = \"kettle\"\n",
            "spec.toml",
            "unknown preset 'kettle'",
        ),
        (
            "[[class]]\nname = \"a\"\nmesh = \"m.obj\"\ncolor = 1\n",
            "spec.toml",
            "unknown field",
        ),
        (
            &format!(
                "[[class]]\npreset = \"bottle\"\n[[class]]\nname = \"a\"\nmesh = \"{}\"\nunits = \"mm\"\nid = 1\n",
                mesh.display()
            ),
            "spec.toml",
            "the same id 1",
        ),
        ("class = []\n", "spec.toml", "no [[class]]"),
    ];
    for (text, file, problem) in cases {
        let path = dir.path().join("spec.toml");
        std::fs::write(&path, text).expect("write");
        let error = load_spec(&path).expect_err(text).to_string();
        assert!(!error.contains('\n'), "one line: {error}");
        assert!(
            error.contains(file) && error.contains(problem),
            "{text}: {error}"
        );
    }
}
