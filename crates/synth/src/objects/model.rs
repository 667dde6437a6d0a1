//! A mesh placed in the object frame, with what the renderer and the physics need of it.
//!
//! The object frame is the built-in classes' (crates/synth/src/scene.rs): origin at the centre of
//! the axis-aligned bounding box, z along the long axis, metres. From the file's frame:
//!
//! ```text
//! p_m   = scale p_file                                 units to metres
//! C     = surface covariance of the mesh (area-weighted, exact per triangle)
//! z     = the given axis, or C's first eigenvector      (`axis = "principal"`)
//! x     = first eigenvector of C restricted to z's normal plane; y = z x x
//! p_obj = R p_m - centre                               R = [x y z]^T, centre = the AABB midpoint
//! ```
//!
//! A principal axis has no sign of its own: +z (and +x) point to the end that reaches farther from
//! the surface centroid, a deterministic choice; a class whose ends differ names its axis (`+y`).
//!
//! Collision geometry: the physics collides convex parts, either parry's V-HACD decomposition of
//! the mesh (default) or its convex hull, computed once per mesh file when the spec is loaded.
//! Containment and penetration checks run on the same parts; rays are cast against the triangle
//! mesh itself through parry's BVH.

use std::path::PathBuf;
use std::time::Instant;

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use parry3d::math::Vector;
use parry3d::shape::SharedShape;
use parry3d::transformation::vhacd::VHACDParameters;

use super::mesh_file::RawMesh;

/// Which axis of the file's frame is the long axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum AxisChoice {
    /// The surface's first principal axis.
    Principal,
    /// This direction of the file's frame (need not be unit).
    Given([f64; 3]),
}

/// What the physics collides.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Collision {
    /// parry's V-HACD approximate convex decomposition (concave parts such as a mug's handle).
    #[default]
    Decomposition,
    /// One convex hull (fast; fills every concavity).
    Hull,
}

/// A mesh in the object frame.
pub struct MeshModel {
    /// The file it was read from.
    pub source: PathBuf,
    /// The triangle mesh the renderer casts rays against (parry TriMesh, its own BVH inside), in
    /// the object frame, metres: [`MeshModel::vertices`] and [`MeshModel::triangles`] are its.
    pub render_shape: SharedShape,
    /// Convex parts in the object frame: the physics' colliders and the containment checks.
    pub convex_parts: Vec<SharedShape>,
    /// Half the extent along z, metres.
    pub half_length: f32,
    /// Largest distance from the origin of a vertex of the mesh or of its convex parts (V-HACD's
    /// hulls may reach a little past the mesh), metres.
    pub bounding_radius: f32,
    /// Half extents of the bounding box along x, y, z, metres.
    pub half_extents: [f32; 3],
    /// Seconds the collision geometry took to compute.
    pub collision_seconds: f64,
}

impl MeshModel {
    fn mesh(&self) -> &parry3d::shape::TriMesh {
        self.render_shape
            .as_trimesh()
            .expect("a mesh model's render shape is its triangle mesh")
    }

    /// Vertices, object frame, metres (the buffer as built: the TriMesh is made without flags,
    /// which keep it as given).
    pub fn vertices(&self) -> &[Vector] {
        self.mesh().vertices()
    }

    /// Triangles, indices into [`MeshModel::vertices`].
    pub fn triangles(&self) -> &[[u32; 3]] {
        self.mesh().indices()
    }
}

impl std::fmt::Debug for MeshModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MeshModel")
            .field("source", &self.source)
            .field("vertices", &self.vertices().len())
            .field("triangles", &self.triangles().len())
            .field("convex_parts", &self.convex_parts.len())
            .field("half_extents", &self.half_extents)
            .finish()
    }
}

/// Area-weighted mean and covariance of the surface of `points` (metres) and `triangles`: for a
/// triangle of area A and corners a, b, c, E[p] = s / 3 and E[p p^T] = (a a^T + b b^T + c c^T +
/// s s^T) / 12 with s = a + b + c (uniform density on the triangle).
fn surface_moments(
    points: &[Vector3<f64>],
    triangles: &[[u32; 3]],
) -> (f64, Vector3<f64>, Matrix3<f64>) {
    let mut area = 0.0;
    let mut first = Vector3::zeros();
    let mut second = Matrix3::zeros();
    for t in triangles {
        let [a, b, c] = t.map(|i| points[i as usize]);
        let w = 0.5 * (b - a).cross(&(c - a)).norm();
        let s = a + b + c;
        area += w;
        first += w * s / 3.0;
        second += w
            * (a * a.transpose() + b * b.transpose() + c * c.transpose() + s * s.transpose())
            / 12.0;
    }
    if area <= 0.0 {
        return (0.0, Vector3::zeros(), Matrix3::zeros());
    }
    let mean = first / area;
    (area, mean, second / area - mean * mean.transpose())
}

/// The unit eigenvector of the largest eigenvalue of symmetric `m`.
fn first_eigenvector(m: &Matrix3<f64>) -> Vector3<f64> {
    let eigen = SymmetricEigen::new(*m);
    let (best, _) =
        eigen
            .eigenvalues
            .iter()
            .enumerate()
            .fold((0, f64::NEG_INFINITY), |(bi, bv), (i, &v)| {
                if v > bv { (i, v) } else { (bi, bv) }
            });
    eigen.eigenvectors.column(best).normalize()
}

/// `axis` turned, if need be, to point where the points reach farther from `centre`.
fn towards_farther_end(
    axis: Vector3<f64>,
    points: &[Vector3<f64>],
    centre: Vector3<f64>,
) -> Vector3<f64> {
    let (low, high) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            let d = (p - centre).dot(&axis);
            (lo.min(d), hi.max(d))
        });
    if high >= -low { axis } else { -axis }
}

/// Builds the model of `raw` (read from `source`): units scaled by `scale` to metres, the long axis
/// chosen by `axis`, collision geometry by `collision`.
pub fn build_model(
    raw: &RawMesh,
    source: PathBuf,
    scale: f64,
    axis: AxisChoice,
    collision: Collision,
) -> Result<MeshModel, String> {
    if !(scale.is_finite() && scale > 0.0) {
        return Err(format!("scale {scale} must be a positive number"));
    }
    let points: Vec<Vector3<f64>> = raw
        .vertices
        .iter()
        .map(|v| Vector3::from(*v) * scale)
        .collect();
    let (area, mean, covariance) = surface_moments(&points, &raw.triangles);
    if area <= 0.0 {
        return Err("the mesh's triangles have no area".to_string());
    }
    let z = match axis {
        AxisChoice::Principal => towards_farther_end(first_eigenvector(&covariance), &points, mean),
        AxisChoice::Given(v) => {
            let v = Vector3::from(v);
            if !(v.norm() > 0.0 && v.iter().all(|c| c.is_finite())) {
                return Err(format!("axis {v:?} is not a direction"));
            }
            v.normalize()
        }
    };
    // The covariance restricted to the plane normal to z: its first eigenvector is x.
    let project = Matrix3::identity() - z * z.transpose();
    let in_plane = project * covariance * project;
    let mut x = first_eigenvector(&in_plane);
    x = (project * x).try_normalize(1e-12).unwrap_or_else(|| {
        // A body of revolution about z: any normal direction will do.
        let seed = if z.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        (project * seed).normalize()
    });
    x = towards_farther_end(x, &points, mean);
    let y = z.cross(&x);
    let rotated: Vec<Vector3<f64>> = points
        .iter()
        .map(|p| Vector3::new(x.dot(p), y.dot(p), z.dot(p)))
        .collect();
    let (low, high) = rotated.iter().fold(
        (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        ),
        |(lo, hi), p| (lo.inf(p), hi.sup(p)),
    );
    let centre = 0.5 * (low + high);
    let vertices: Vec<Vector> = rotated
        .iter()
        .map(|p| {
            let q = p - centre;
            Vector::new(q.x as f32, q.y as f32, q.z as f32)
        })
        .collect();
    let half = 0.5 * (high - low);
    let half_extents = [half.x as f32, half.y as f32, half.z as f32];
    let render_shape = SharedShape::trimesh(vertices.clone(), raw.triangles.clone())
        .map_err(|e| format!("not a usable triangle mesh: {e:?}"))?;
    let started = Instant::now();
    let convex_parts = convex_parts(&vertices, &raw.triangles, collision)?;
    let collision_seconds = started.elapsed().as_secs_f64();
    let part_points = convex_parts
        .iter()
        .filter_map(|p| p.as_convex_polyhedron())
        .flat_map(|p| p.points().iter().copied());
    let bounding_radius = vertices
        .iter()
        .copied()
        .chain(part_points)
        .map(|v| v.length())
        .fold(0.0f32, f32::max);
    Ok(MeshModel {
        source,
        render_shape,
        convex_parts,
        half_length: half_extents[2],
        bounding_radius,
        half_extents,
        collision_seconds,
    })
}

/// The convex parts the physics collides (object frame).
fn convex_parts(
    vertices: &[Vector],
    triangles: &[[u32; 3]],
    collision: Collision,
) -> Result<Vec<SharedShape>, String> {
    let hull = || {
        SharedShape::convex_hull(vertices)
            .ok_or_else(|| "the mesh has no convex hull (flat?)".to_string())
    };
    match collision {
        Collision::Hull => Ok(vec![hull()?]),
        Collision::Decomposition => {
            let compound = SharedShape::convex_decomposition_with_params(
                vertices,
                triangles,
                &VHACDParameters::default(),
            );
            let parts: Vec<SharedShape> = compound
                .as_compound()
                .map(|c| c.shapes().iter().map(|(_, s)| s.clone()).collect())
                .unwrap_or_default();
            // V-HACD finds nothing in a mesh that encloses no volume (an open sheet): its hull.
            if parts.is_empty() {
                Ok(vec![hull()?])
            } else {
                Ok(parts)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A box 0.1 x 0.3 x 0.05 (file units mm, corner at the origin) along file y: the principal axis
    /// is y, the object frame is centred, z spans +-0.15 m and x is the 0.1 m side.
    fn box_mesh(size: [f64; 3], corner: [f64; 3]) -> RawMesh {
        let mut vertices = Vec::new();
        for i in 0..8 {
            vertices.push([
                corner[0] + if i & 1 == 1 { size[0] } else { 0.0 },
                corner[1] + if i & 2 == 2 { size[1] } else { 0.0 },
                corner[2] + if i & 4 == 4 { size[2] } else { 0.0 },
            ]);
        }
        let quads = [
            [0, 2, 3, 1],
            [4, 5, 7, 6],
            [0, 1, 5, 4],
            [2, 6, 7, 3],
            [0, 4, 6, 2],
            [1, 3, 7, 5],
        ];
        let triangles = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        RawMesh {
            vertices,
            triangles,
        }
    }

    #[test]
    fn a_box_gets_its_long_side_as_z_centred_in_metres() {
        let raw = box_mesh([100.0, 300.0, 50.0], [20.0, -40.0, 7.0]);
        let model = build_model(
            &raw,
            "box.obj".into(),
            1e-3,
            AxisChoice::Principal,
            Collision::Hull,
        )
        .expect("model");
        let [hx, hy, hz] = model.half_extents;
        assert!((hz - 0.15).abs() < 1e-6, "{:?}", model.half_extents);
        assert!(
            (hx - 0.05).abs() < 1e-6 && (hy - 0.025).abs() < 1e-6,
            "{:?}",
            model.half_extents
        );
        assert!((model.half_length - 0.15).abs() < 1e-6);
        let r = (0.05f32.powi(2) + 0.025f32.powi(2) + 0.15f32.powi(2)).sqrt();
        assert!((model.bounding_radius - r).abs() < 1e-6);
        assert_eq!(model.convex_parts.len(), 1);
        // A given axis wins over the principal one: file z (the 50 mm side) becomes object z.
        let given = build_model(
            &raw,
            "box.obj".into(),
            1e-3,
            AxisChoice::Given([0.0, 0.0, -2.0]),
            Collision::Hull,
        )
        .expect("model");
        assert!(
            (given.half_length - 0.025).abs() < 1e-6,
            "{:?}",
            given.half_extents
        );
        assert!(
            (given.half_extents[0] - 0.15).abs() < 1e-6,
            "x is the longest remaining side"
        );
    }

    #[test]
    fn degenerate_meshes_and_scales_are_refused() {
        let flat = RawMesh {
            vertices: vec![[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
            triangles: vec![[0, 1, 2]],
        };
        let e = build_model(
            &flat,
            "f.obj".into(),
            1.0,
            AxisChoice::Principal,
            Collision::Hull,
        )
        .expect_err("no area");
        assert!(e.contains("no area"), "{e}");
        let raw = box_mesh([1.0; 3], [0.0; 3]);
        let e = build_model(
            &raw,
            "b.obj".into(),
            0.0,
            AxisChoice::Principal,
            Collision::Hull,
        )
        .expect_err("scale");
        assert!(e.contains("scale"), "{e}");
        let e = build_model(
            &raw,
            "b.obj".into(),
            1.0,
            AxisChoice::Given([0.0; 3]),
            Collision::Hull,
        )
        .expect_err("axis");
        assert!(e.contains("axis"), "{e}");
    }
}
