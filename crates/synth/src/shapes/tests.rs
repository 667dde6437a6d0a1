use super::*;
use crate::scene::Material;
use parry3d::bounding_volume::{Aabb, BoundingVolume};
use parry3d::query::Ray;

fn bottle() -> ObjectShape {
    ObjectShape::Bottle {
        body_radius: 0.035,
        body_height: 0.16,
        shoulder_height: 0.04,
        neck_radius: 0.014,
        neck_height: 0.03,
        cap_radius: 0.016,
        cap_height: 0.015,
    }
}

fn all_shapes() -> Vec<ObjectShape> {
    vec![
        bottle(),
        ObjectShape::Can {
            radius: 0.033,
            height: 0.12,
        },
        ObjectShape::Box {
            half_extents: Vector::new(0.03, 0.05, 0.08),
        },
    ]
}

/// Union of the parts' AABBs in the object frame.
fn object_aabb(shape: &ObjectShape) -> Aabb {
    let mut aabb = Aabb::new_invalid();
    for part in parts(shape) {
        aabb.merge(&part.shape.compute_aabb(&part.object_from_part));
    }
    aabb
}

#[test]
fn parts_span_half_length_along_z_centred_on_origin() {
    for shape in all_shapes() {
        let aabb = object_aabb(&shape);
        let half = half_length(&shape);
        assert!((aabb.maxs.z - half).abs() < 1e-5, "{shape:?}: {aabb:?}");
        assert!((aabb.mins.z + half).abs() < 1e-5, "{shape:?}: {aabb:?}");
        // The bounding-box centre is the origin in x and y too.
        assert!((aabb.mins.x + aabb.maxs.x).abs() < 1e-5, "{shape:?}");
        assert!((aabb.mins.y + aabb.maxs.y).abs() < 1e-5, "{shape:?}");
    }
    assert!((half_length(&bottle()) - 0.1225).abs() < 1e-6);
}

#[test]
fn bounding_radius_encloses_every_part_tightly() {
    for shape in all_shapes() {
        let radius = bounding_radius(&shape);
        let aabb = object_aabb(&shape);
        let parts = parts(&shape);
        let inside = |p: Vector| {
            parts
                .iter()
                .any(|part| part.shape.contains_point(&part.object_from_part, p))
        };
        // A 21^3 grid over the AABB: every point inside a part lies within the radius, and the
        // farthest such point is close to it (the radius is tight, not merely safe).
        let steps = 20;
        let mut farthest = 0.0f32;
        for i in 0..=steps {
            for j in 0..=steps {
                for k in 0..=steps {
                    let t = Vector::new(i as f32, j as f32, k as f32) / steps as f32;
                    let p = aabb.mins + (aabb.maxs - aabb.mins) * t;
                    if inside(p) {
                        assert!(p.length() <= radius + 1e-5, "{shape:?}: {p:?}");
                        farthest = farthest.max(p.length());
                    }
                }
            }
        }
        assert!(
            farthest > 0.97 * radius,
            "{shape:?}: {farthest} vs {radius}"
        );
    }
}

#[test]
fn bottle_cap_is_the_accent_at_plus_z() {
    let shape = bottle();
    let parts = parts(&shape);
    assert_eq!(parts.len(), 4);
    let accents: Vec<_> = parts
        .iter()
        .filter(|p| p.kind == PartKind::Accent)
        .collect();
    assert_eq!(accents.len(), 1);
    let cap = accents[0].shape.compute_aabb(&accents[0].object_from_part);
    assert!((cap.maxs.z - half_length(&shape)).abs() < 1e-5);
    assert!((cap.mins.z - (half_length(&shape) - 0.015)).abs() < 1e-5);
    assert!((cap.maxs.x - 0.016).abs() < 1e-5);
    // A ray down the axis from above hits the cap first, at the top; one from below hits the
    // body's base, which is Main.
    let hit = |origin: Vector, dir: Vector| {
        parts
            .iter()
            .filter_map(|p| {
                p.shape
                    .cast_ray(&p.object_from_part, &Ray::new(origin, dir), 1.0, true)
                    .map(|toi| (toi, p.kind))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .expect("the axis ray hits the bottle")
    };
    let (toi, kind) = hit(Vector::new(0.0, 0.0, 0.5), Vector::new(0.0, 0.0, -1.0));
    assert_eq!(kind, PartKind::Accent);
    assert!((0.5 - toi - half_length(&shape)).abs() < 1e-5);
    let (_, kind) = hit(Vector::new(0.0, 0.0, -0.5), Vector::new(0.0, 0.0, 1.0));
    assert_eq!(kind, PartKind::Main);
}

#[test]
fn shoulder_narrows_from_body_to_neck() {
    let parts = parts(&bottle());
    let shoulder = &parts[1];
    // Halfway up the shoulder the radius is the mean of body and neck radii (hull vertices on the
    // circles: inscribed, so at most cos(pi/32) smaller).
    let z_mid = -half_length(&bottle()) + 0.16 + 0.02;
    let expected = 0.5 * (0.035 + 0.014);
    let inside = Vector::new(expected * 0.99, 0.0, z_mid);
    let outside = Vector::new(expected * 1.01, 0.0, z_mid);
    assert!(
        shoulder
            .shape
            .contains_point(&shoulder.object_from_part, inside)
    );
    assert!(
        !shoulder
            .shape
            .contains_point(&shoulder.object_from_part, outside)
    );
}

#[test]
fn can_has_accent_ends_and_main_wall() {
    let can = ObjectShape::Can {
        radius: 0.03,
        height: 0.1,
    };
    let kinds: Vec<_> = parts(&can).iter().map(|p| p.kind).collect();
    assert_eq!(
        kinds,
        vec![PartKind::Accent, PartKind::Main, PartKind::Accent]
    );
    let top = &parts(&can)[2];
    let aabb = top.shape.compute_aabb(&top.object_from_part);
    assert!((aabb.maxs.z - 0.05).abs() < 1e-6);
    assert!((aabb.maxs.z - aabb.mins.z - can_end_thickness(0.1)).abs() < 1e-6);
}

#[test]
fn bin_parts_enclose_the_inner_footprint() {
    let bin = Bin {
        half_x: 0.3,
        half_y: 0.2,
        wall_height: 0.15,
        wall_thickness: 0.01,
        material: Material {
            albedo: [0.5; 3],
            specular: 0.0,
            shininess: 1.0,
            label: None,
        },
        texture_cell: 0.0,
    };
    let parts = bin_parts(&bin);
    assert_eq!(parts.len(), 5);
    let floor = parts[0].1.compute_aabb(&parts[0].0);
    assert!(floor.maxs.z.abs() < 1e-6);
    // Points just inside the footprint are free; points just past each inner wall face are not.
    let free = |p: Vector| !parts.iter().any(|(pose, s)| s.contains_point(pose, p));
    assert!(free(Vector::new(0.299, 0.199, 0.001)));
    assert!(free(Vector::new(-0.299, -0.199, 0.149)));
    assert!(!free(Vector::new(0.301, 0.0, 0.1)));
    assert!(!free(Vector::new(-0.301, 0.0, 0.1)));
    assert!(!free(Vector::new(0.0, 0.201, 0.1)));
    assert!(!free(Vector::new(0.0, -0.201, 0.1)));
    assert!(!free(Vector::new(0.0, 0.0, -0.001)));
    // Above the walls is open.
    assert!(free(Vector::new(0.305, 0.0, 0.151)));
}
