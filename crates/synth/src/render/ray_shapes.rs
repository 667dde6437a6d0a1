//! Closed-form ray casts against a part's shape in the part frame: cuboid (slabs), cylinder and
//! cone (quadrics with their caps), ball, and convex polyhedron (half-spaces), several times faster
//! than parry's generic GJK ray cast for support-map shapes; [`LocalShape::Other`] falls back to
//! parry's own `RayCast`. Rays starting inside a shape report nothing (closed shapes are seen from
//! outside).

use parry3d::math::Vector;
use parry3d::query::Ray;
use parry3d::shape::SharedShape;

/// A part's shape in closed form, in the part frame.
pub(super) enum LocalShape {
    /// Axis-aligned box of these half extents.
    Cuboid(Vector),
    /// Cylinder along the part's y axis.
    Cylinder { half_height: f32, radius: f32 },
    /// Cone along y, base (radius) at -half_height, apex at +half_height.
    Cone { half_height: f32, radius: f32 },
    /// Ball about the origin.
    Ball(f32),
    /// Convex polyhedron as the intersection of half-spaces `normal . x <= offset`.
    Planes(Vec<(Vector, f32)>),
    /// Anything else: parry's own ray cast.
    Other(SharedShape),
}

impl LocalShape {
    pub(super) fn from_shared(shape: &SharedShape) -> LocalShape {
        if let Some(c) = shape.as_cuboid() {
            LocalShape::Cuboid(c.half_extents)
        } else if let Some(c) = shape.as_cylinder() {
            LocalShape::Cylinder {
                half_height: c.half_height,
                radius: c.radius,
            }
        } else if let Some(c) = shape.as_cone() {
            LocalShape::Cone {
                half_height: c.half_height,
                radius: c.radius,
            }
        } else if let Some(b) = shape.as_ball() {
            LocalShape::Ball(b.radius)
        } else if let Some(p) = shape.as_convex_polyhedron() {
            let points = p.points();
            let vertices = p.vertices_adj_to_face();
            let planes = p
                .faces()
                .iter()
                .map(|face| {
                    let vertex = vertices[face.first_vertex_or_edge as usize] as usize;
                    (face.normal, face.normal.dot(points[vertex]))
                })
                .collect();
            LocalShape::Planes(planes)
        } else {
            LocalShape::Other(shape.clone())
        }
    }

    /// First entry of the ray `origin + t dir` (part frame) with `0 < t < max_t`: `(t, outward
    /// normal, part frame)`. Rays starting inside report nothing (closed shapes seen from outside).
    pub(super) fn cast(&self, origin: Vector, dir: Vector, max_t: f32) -> Option<(f32, Vector)> {
        match self {
            LocalShape::Cuboid(half) => cast_cuboid(*half, origin, dir, max_t),
            LocalShape::Cylinder {
                half_height,
                radius,
            } => cast_cylinder(*half_height, *radius, origin, dir, max_t),
            LocalShape::Cone {
                half_height,
                radius,
            } => cast_cone(*half_height, *radius, origin, dir, max_t),
            LocalShape::Ball(radius) => cast_ball(*radius, origin, dir, max_t),
            LocalShape::Planes(planes) => cast_planes(planes, origin, dir, max_t),
            LocalShape::Other(shape) => {
                let ray = Ray::new(origin, dir);
                let hit = shape.cast_local_ray_and_get_normal(&ray, max_t, false)?;
                // A triangle mesh (a mesh class) may be hit from behind a face: the normal that
                // faces the ray, as shading and shadow offsets expect.
                let normal = if hit.normal.dot(dir) > 0.0 {
                    -hit.normal
                } else {
                    hit.normal
                };
                (hit.time_of_impact > 0.0).then_some((hit.time_of_impact, normal))
            }
        }
    }
}

fn cast_cuboid(half: Vector, o: Vector, d: Vector, max_t: f32) -> Option<(f32, Vector)> {
    let mut t_near = f32::NEG_INFINITY;
    let mut t_far = max_t;
    let mut axis = 0;
    for i in 0..3 {
        if d[i] == 0.0 {
            if o[i].abs() > half[i] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[i];
        let mut t0 = (-half[i] - o[i]) * inv;
        let mut t1 = (half[i] - o[i]) * inv;
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
        }
        if t0 > t_near {
            t_near = t0;
            axis = i;
        }
        t_far = t_far.min(t1);
    }
    if t_near <= 0.0 || t_near > t_far || t_near >= max_t {
        return None;
    }
    let mut normal = Vector::ZERO;
    normal[axis] = -d[axis].signum();
    Some((t_near, normal))
}

/// Smallest root above zero of `a t^2 + 2 b t + c = 0` and the larger root, if real.
fn quadratic_roots(a: f32, b: f32, c: f32) -> Option<(f32, f32)> {
    if a.abs() < 1e-12 {
        return None;
    }
    let disc = b * b - a * c;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let (r0, r1) = ((-b - s) / a, (-b + s) / a);
    Some(if r0 < r1 { (r0, r1) } else { (r1, r0) })
}

fn cast_cylinder(h: f32, r: f32, o: Vector, d: Vector, max_t: f32) -> Option<(f32, Vector)> {
    let mut best: Option<(f32, Vector)> = None;
    let mut consider = |t: f32, n: Vector| {
        if t > 0.0 && t < max_t && best.is_none_or(|(bt, _)| t < bt) {
            best = Some((t, n));
        }
    };
    let a = d.x * d.x + d.z * d.z;
    let b = o.x * d.x + o.z * d.z;
    let c = o.x * o.x + o.z * o.z - r * r;
    if let Some((t0, _)) = quadratic_roots(a, b, c) {
        let y = o.y + t0 * d.y;
        if y.abs() <= h {
            let p = o + d * t0;
            consider(t0, Vector::new(p.x, 0.0, p.z) / r);
        }
    }
    if d.y != 0.0 {
        for (cap, sign) in [(h, 1.0f32), (-h, -1.0f32)] {
            let t = (cap - o.y) / d.y;
            let p = o + d * t;
            if p.x * p.x + p.z * p.z <= r * r && d.y * sign < 0.0 {
                consider(t, Vector::new(0.0, sign, 0.0));
            }
        }
    }
    // A ray starting inside would see the far wall first; closed shapes are only seen from outside.
    if c < 0.0 && o.y.abs() < h {
        return None;
    }
    best
}

fn cast_cone(h: f32, r: f32, o: Vector, d: Vector, max_t: f32) -> Option<(f32, Vector)> {
    // Side: x^2 + z^2 = k^2 (h - y)^2, k = r / (2 h), for y in [-h, h].
    let k = r / (2.0 * h);
    let k2 = k * k;
    let w = h - o.y;
    let a = d.x * d.x + d.z * d.z - k2 * d.y * d.y;
    let b = o.x * d.x + o.z * d.z + k2 * w * d.y;
    let c = o.x * o.x + o.z * o.z - k2 * w * w;
    let mut best: Option<(f32, Vector)> = None;
    if let Some((t0, t1)) = quadratic_roots(a, b, c) {
        for t in [t0, t1] {
            let p = o + d * t;
            if t > 0.0 && t < max_t && p.y.abs() <= h && best.is_none_or(|(bt, _)| t < bt) {
                let normal = Vector::new(p.x, k2 * (h - p.y), p.z).normalize_or_zero();
                if normal.dot(d) < 0.0 {
                    best = Some((t, normal));
                }
            }
        }
    }
    if d.y > 0.0 {
        let t = (-h - o.y) / d.y;
        let p = o + d * t;
        if t > 0.0
            && t < max_t
            && p.x * p.x + p.z * p.z <= r * r
            && best.is_none_or(|(bt, _)| t < bt)
        {
            best = Some((t, Vector::new(0.0, -1.0, 0.0)));
        }
    }
    best
}

fn cast_ball(r: f32, o: Vector, d: Vector, max_t: f32) -> Option<(f32, Vector)> {
    let (t0, _) = quadratic_roots(d.dot(d), o.dot(d), o.dot(o) - r * r)?;
    (t0 > 0.0 && t0 < max_t).then(|| (t0, (o + d * t0) / r))
}

fn cast_planes(
    planes: &[(Vector, f32)],
    o: Vector,
    d: Vector,
    max_t: f32,
) -> Option<(f32, Vector)> {
    let mut t_near = f32::NEG_INFINITY;
    let mut t_far = max_t;
    let mut normal = Vector::ZERO;
    for &(n, offset) in planes {
        let denom = n.dot(d);
        let num = offset - n.dot(o);
        if denom == 0.0 {
            if num < 0.0 {
                return None;
            }
            continue;
        }
        let t = num / denom;
        if denom < 0.0 {
            if t > t_near {
                t_near = t;
                normal = n;
            }
        } else {
            t_far = t_far.min(t);
        }
        if t_near > t_far {
            return None;
        }
    }
    (t_near > 0.0 && t_near < max_t).then_some((t_near, normal))
}

#[cfg(test)]
mod tests {
    use parry3d::shape::{Cone, Cuboid, Cylinder};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::render::test_scenes::uniform;

    /// Closed-form ray casts agree with parry's generic (GJK) ray cast on random rays from outside.
    #[test]
    fn closed_form_ray_casts_match_parry() {
        let shapes: Vec<SharedShape> = vec![
            SharedShape::new(Cuboid::new(Vector::new(0.1, 0.2, 0.3))),
            SharedShape::new(Cylinder::new(0.15, 0.05)),
            SharedShape::new(Cone::new(0.1, 0.08)),
            SharedShape::ball(0.12),
            SharedShape::convex_hull(&[
                Vector::new(0.1, 0.0, -0.1),
                Vector::new(-0.1, 0.05, -0.1),
                Vector::new(0.0, -0.1, -0.1),
                Vector::new(0.03, 0.02, 0.12),
                Vector::new(0.06, -0.04, 0.1),
            ])
            .expect("hull"),
        ];
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for shape in &shapes {
            let local = LocalShape::from_shared(shape);
            assert!(
                !matches!(local, LocalShape::Other(_)),
                "closed form expected"
            );
            let mut hits = 0;
            for _ in 0..2000 {
                let origin = Vector::new(uniform(&mut rng), uniform(&mut rng), uniform(&mut rng))
                    .normalize()
                    * 0.8;
                let target =
                    Vector::new(uniform(&mut rng), uniform(&mut rng), uniform(&mut rng)) * 0.15;
                let dir = (target - origin) * (0.5 + rng.random::<f32>());
                let ours = local.cast(origin, dir, 10.0);
                let theirs =
                    shape.cast_local_ray_and_get_normal(&Ray::new(origin, dir), 10.0, true);
                // No sample of the ray before `t_end` lies more than 0.1 mm inside the shape.
                let outside_until = |t_end: f32| {
                    (0..4000).all(|k| {
                        let p = origin + dir * (t_end * k as f32 / 4000.0);
                        !shape.contains_local_point(p)
                            || (shape.project_local_point(p, false).point - p).length() < 1e-4
                    })
                };
                match ours {
                    Some((t, n)) => {
                        hits += 1;
                        let p = origin + dir * t;
                        let gap = (shape.project_local_point(p, false).point - p).length();
                        assert!(
                            gap < 1e-5,
                            "{:?}: our hit is {gap} m off the surface",
                            shape.shape_type()
                        );
                        assert!(
                            outside_until(t),
                            "{:?}: an earlier hit was missed",
                            shape.shape_type()
                        );
                        // The normal is unit and points out of the surface (inward steps may leave the shape
                        // through a nearby face, so only the outward step is checked).
                        assert!((n.length() - 1.0).abs() < 1e-4);
                        assert!(!shape.contains_local_point(p + n * 5e-5));
                    }
                    // parry's GJK reports grazing hits up to millimetres off the surface, so its
                    // hit only says where to look: the ray must stay outside well past it.
                    None => {
                        let t_end = theirs.map_or(10.0, |h| h.time_of_impact + 0.05 / dir.length());
                        assert!(
                            outside_until(t_end),
                            "{:?}: missed a hit: o {origin} d {dir}",
                            shape.shape_type()
                        );
                    }
                }
            }
            assert!(
                hits > 200,
                "{:?}: too few hits ({hits}) to test",
                shape.shape_type()
            );
        }
    }
}
