use super::*;
use crate::render::test_scenes::*;
use crate::render::{RenderOptions, render};
use parry3d::math::{Pose, Rotation};
use std::f32::consts::FRAC_PI_2;

fn annotate_scene(scene: &Scene) -> (Render, Vec<ObjectAnnotation>) {
    let geometry = SceneGeometry::new(scene);
    let r = render(scene, &geometry, &RenderOptions::default());
    let a = annotate(scene, &geometry, &r);
    (r, a)
}

/// A flat tile (1 cm thick) of half sizes `hx` (world x) and `hy` (world y) with its centre at
/// world `(x, y, z)`.
fn tile(hx: f32, hy: f32, centre: Vector) -> crate::scene::PlacedObject {
    // Object y -> world z: the tile's thin side faces the camera.
    cuboid(
        Vector::new(hx, 0.005, hy),
        Pose::from_parts(centre, Rotation::from_rotation_x(FRAC_PI_2)),
    )
}

#[test]
fn lone_object_fully_in_view_has_visibility_one() {
    let mut scene = empty_scene(160, 120, 200.0, 1.0);
    scene
        .objects
        .push(tile(0.1, 0.08, Vector::new(0.02, -0.03, 0.005)));
    let (r, a) = annotate_scene(&scene);
    let o = &a[0];
    assert!(o.px_count_visib > 1000);
    assert_eq!(o.px_count_visib, o.px_count_all);
    assert_eq!(o.visibility, 1.0);
    assert_eq!(o.bbox, o.bbox_visib);
    assert_eq!(o.bbox.map(|b| b.map(|v| v as i32)), o.bbox_obj);
    assert_eq!(
        o.visible_counts,
        crate::rle::counts(
            &r.instance.iter().map(|&id| id == 0).collect::<Vec<_>>(),
            160,
            120
        )
    );
    assert!(o.in_coco());
}

#[test]
fn object_half_outside_the_image_has_visibility_near_half() {
    let (width, f, camera_height) = (160u32, 160.0f32, 1.0f32);
    let mut scene = empty_scene(width, 120, f, camera_height);
    // Centre projected onto the right border, u = width - 0.5 (OpenCV pixel centres).
    let depth = camera_height - 0.01;
    let x = (width as f32 - 0.5 - 0.5 * width as f32) * depth / f;
    scene
        .objects
        .push(tile(0.08, 0.06, Vector::new(x, 0.0, 0.005)));
    let (_, a) = annotate_scene(&scene);
    let o = &a[0];
    assert!(
        (o.visibility - 0.5).abs() < 0.06,
        "visibility {}",
        o.visibility
    );
    assert_eq!(o.px_count_in_image, o.px_count_visib);
    let [bx, _, bw, _] = o.bbox.expect("in view");
    assert_eq!(bx + bw, width, "amodal box clipped at the border");
    let [ox, _, ow, _] = o.bbox_obj.expect("silhouette");
    assert!(
        ox + ow > width as i32 + 5,
        "unclipped box continues past the border"
    );
}

#[test]
fn object_under_a_known_plate_has_the_expected_fraction() {
    let (f, camera_height) = (400.0f32, 1.0f32);
    let mut scene = empty_scene(160, 120, f, camera_height);
    let (hx, top_a) = (0.1f32, 0.01f32);
    scene
        .objects
        .push(tile(hx, 0.08, Vector::new(0.0, 0.0, 0.5 * top_a)));
    // A plate at 0.2 m covering world x < e (its top face at 0.205 m makes the edge).
    let (e, top_b) = (0.03f32, 0.205f32);
    scene
        .objects
        .push(tile(0.25, 0.3, Vector::new(e - 0.25, 0.0, top_b - 0.005)));
    let (_, a) = annotate_scene(&scene);
    let near = hx / (camera_height - top_a);
    let edge = e / (camera_height - top_b);
    let expected = (near - edge) / (2.0 * near);
    let got = a[0].visibility;
    assert!(
        (got - expected).abs() < 0.02,
        "visibility {got}, expected {expected}"
    );
    assert!(a[1].visibility > 0.0);
}

#[test]
fn bottle_along_camera_x_points_right() {
    let f = 200.0;
    let mut scene = empty_scene(160, 120, f, 1.0);
    // Object z -> world +x = camera +x (the camera looks down with x along world x).
    let radius = 0.035;
    scene.objects.push(bottle(Pose::from_parts(
        Vector::new(0.02, 0.03, radius),
        Rotation::from_rotation_y(FRAC_PI_2),
    )));
    let (_, a) = annotate_scene(&scene);
    let o = &a[0];
    assert!(
        (o.rotation[0] - 1.0).abs() < 1e-5 && o.rotation[1].abs() < 1e-5,
        "{:?}",
        o.rotation
    );
    let expected = f * 0.25 / (1.0 - radius);
    assert!(
        (o.axis_px - expected).abs() < 1e-2,
        "{} vs {expected}",
        o.axis_px
    );
    assert_eq!(o.class, ObjectClass::Bottle);
    // Pose R maps the object's z onto camera +x.
    let r = o.camera_r_object;
    assert!((r[2] - 1.0).abs() < 1e-5 && r[5].abs() < 1e-5 && r[8].abs() < 1e-5);
}

#[test]
fn upright_can_has_axis_px_near_zero() {
    let f = 160.0;
    let mut scene = empty_scene(160, 120, f, 1.0);
    let (x, height) = (0.02f32, 0.12f32);
    scene.objects.push(can(
        0.03,
        height,
        Pose::from_translation(Vector::new(x, 0.0, 0.5 * height)),
    ));
    let (_, a) = annotate_scene(&scene);
    let o = &a[0];
    // Ends at depths 1 and 1 - h: u differs by f x (1 / (1 - h) - 1).
    let expected = f * x * (1.0 / (1.0 - height) - 1.0);
    assert!(o.axis_px < 1.0);
    assert!(
        (o.axis_px - expected).abs() < 1e-3,
        "{} vs {expected}",
        o.axis_px
    );
    // The top is nearer, so it projects farther out along +x.
    assert!((o.rotation[0] - 1.0).abs() < 1e-4);
}

#[test]
fn hidden_object_is_annotated_but_not_in_coco() {
    let mut scene = empty_scene(80, 60, 80.0, 1.0);
    scene
        .objects
        .push(tile(0.02, 0.02, Vector::new(0.0, 0.0, 0.005)));
    scene
        .objects
        .push(tile(0.1, 0.1, Vector::new(0.0, 0.0, 0.1)));
    let (_, a) = annotate_scene(&scene);
    assert_eq!(a[0].px_count_visib, 0);
    assert_eq!(a[0].visibility, 0.0);
    assert!(a[0].px_count_all > 0);
    assert!(!a[0].in_coco());
    assert!(a[1].in_coco());
}

#[test]
fn one_pass_counts_match_per_object_encoding() {
    let (width, height) = (7usize, 5usize);
    let ids: Vec<u16> = (0..width * height)
        .map(|i| match (i * 7 + i / 3) % 5 {
            0 => 0,
            1 => 1,
            2 => BIN_ID,
            3 => 2,
            _ => BACKGROUND_ID,
        })
        .collect();
    let counts = visible_counts(&ids, width, height, 4);
    for (o, c) in counts.iter().enumerate() {
        let mask: Vec<bool> = ids.iter().map(|&id| id == o as u16).collect();
        assert_eq!(c, &crate::rle::counts(&mask, width, height), "object {o}");
    }
    assert_eq!(counts[3], vec![(width * height) as u32]);
}
