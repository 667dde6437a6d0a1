//! Object geometry: parts of bottles, cans and boxes as parry3d shapes, shared by physics and renderer.
//!
//! Every object is a union of convex parts (cylinders, a convex-hull frustum, a cuboid) placed in the
//! object frame: origin at the bounding-box centre, z along the long axis, bottles from base (-z) to
//! cap (+z). parry3d's cylinders stand along their own y axis, so each cylinder part's pose carries
//! a +90 degree rotation about x that turns part y into object z. The bin is a floor and four walls
//! ([`bin_parts`]), world frame, floor top at z = 0.

use parry3d::math::{Pose, Rotation, Vector};
use parry3d::shape::SharedShape;

use crate::scene::{Bin, ObjectShape};

/// Segments around the circle of the shoulder frustum's convex hull (its vertices lie on the circles).
const FRUSTUM_SEGMENTS: usize = 32;

/// Which of an object's two materials a part is drawn with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PartKind {
    /// [`crate::PlacedObject::material`]: bottle body, shoulder and neck; can wall; box.
    Main,
    /// [`crate::PlacedObject::accent`]: bottle cap; can end discs.
    Accent,
}

/// One convex part of an object.
#[derive(Clone)]
pub struct ShapePart {
    /// Material the part is drawn with.
    pub kind: PartKind,
    /// Part frame -> object frame (metres).
    pub object_from_part: Pose,
    /// The convex shape in the part frame.
    pub shape: SharedShape,
}

impl std::fmt::Debug for ShapePart {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShapePart")
            .field("kind", &self.kind)
            .field("object_from_part", &self.object_from_part)
            .field("shape", &self.shape.shape_type())
            .finish()
    }
}

/// A z-axis cylinder part of the given radius between object heights `z_min` and `z_max` (metres).
fn cylinder_z(kind: PartKind, radius: f32, z_min: f32, z_max: f32) -> ShapePart {
    let half_height = 0.5 * (z_max - z_min);
    let centre = Vector::new(0.0, 0.0, 0.5 * (z_min + z_max));
    // parry cylinders stand on y; rotate part y onto object z.
    let y_to_z = Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2);
    ShapePart {
        kind,
        object_from_part: Pose::from_parts(centre, y_to_z),
        shape: SharedShape::cylinder(half_height, radius),
    }
}

/// A convex solid about the z axis, centred on the origin: a regular `sides`-gon of circumradius
/// `r_low` at z = -`half_height` joined to one of `r_high` at +`half_height`, vertex i at angle
/// 2 pi i / `sides` (metres). Built as an explicit convex mesh (caps as fans, sides as quads), which
/// is much cheaper than a convex hull of the same points.
pub(crate) fn z_frustum(r_low: f32, r_high: f32, half_height: f32, sides: usize) -> SharedShape {
    let mut points = Vec::with_capacity(2 * sides);
    for (radius, z) in [(r_low, -half_height), (r_high, half_height)] {
        for i in 0..sides {
            let angle = std::f32::consts::TAU * i as f32 / sides as f32;
            let (s, c) = angle.sin_cos();
            points.push(Vector::new(radius * c, radius * s, z));
        }
    }
    let n = sides as u32;
    let mut triangles = Vec::with_capacity(4 * sides);
    // Counter-clockwise seen from outside: the bottom cap reversed, the top cap as is.
    for i in 1..n - 1 {
        triangles.push([0, i + 1, i]);
        triangles.push([n, n + i, n + i + 1]);
    }
    for i in 0..n {
        let j = (i + 1) % n;
        triangles.push([i, j, n + j]);
        triangles.push([i, n + j, n + i]);
    }
    SharedShape::convex_mesh(points, &triangles)
        .expect("a frustum of two regular polygons is a closed convex mesh")
}

/// The frustum between two z-axis circles: radius `r_low` at `z_min`, `r_high` at `z_max` (object
/// frame, metres). Vertices lie on the circles, so the solid is inscribed in the true frustum.
fn frustum_z(kind: PartKind, r_low: f32, r_high: f32, z_min: f32, z_max: f32) -> ShapePart {
    ShapePart {
        kind,
        object_from_part: Pose::from_translation(Vector::new(0.0, 0.0, 0.5 * (z_min + z_max))),
        shape: z_frustum(r_low, r_high, 0.5 * (z_max - z_min), FRUSTUM_SEGMENTS),
    }
}

/// Thickness of a can's end discs (the accent-coloured lids), metres, for a can of `height`.
pub fn can_end_thickness(height: f32) -> f32 {
    (0.04 * height).clamp(0.002, 0.005)
}

/// The convex parts of an object, object frame. Bottles: body, shoulder frustum, neck (Main) and cap
/// (Accent), stacked from z = -total/2 up to z = +total/2. Cans: the wall (Main) between two end discs
/// (Accent). Boxes: one cuboid (Main).
pub fn parts(shape: &ObjectShape) -> Vec<ShapePart> {
    match *shape {
        ObjectShape::Bottle {
            body_radius,
            body_height,
            shoulder_height,
            neck_radius,
            neck_height,
            cap_radius,
            cap_height,
        } => {
            let base = -half_length(shape);
            let body_top = base + body_height;
            let shoulder_top = body_top + shoulder_height;
            let neck_top = shoulder_top + neck_height;
            let cap_top = neck_top + cap_height;
            vec![
                cylinder_z(PartKind::Main, body_radius, base, body_top),
                frustum_z(
                    PartKind::Main,
                    body_radius,
                    neck_radius,
                    body_top,
                    shoulder_top,
                ),
                cylinder_z(PartKind::Main, neck_radius, shoulder_top, neck_top),
                cylinder_z(PartKind::Accent, cap_radius, neck_top, cap_top),
            ]
        }
        ObjectShape::Can { radius, height } => {
            let half = 0.5 * height;
            let end = can_end_thickness(height);
            vec![
                cylinder_z(PartKind::Accent, radius, -half, -half + end),
                cylinder_z(PartKind::Main, radius, -half + end, half - end),
                cylinder_z(PartKind::Accent, radius, half - end, half),
            ]
        }
        ObjectShape::Box { half_extents } => vec![ShapePart {
            kind: PartKind::Main,
            object_from_part: Pose::IDENTITY,
            shape: SharedShape::cuboid(half_extents.x, half_extents.y, half_extents.z),
        }],
        // The mesh's convex parts (its collision geometry): what the physics collides and the
        // containment and penetration checks measure; the renderer draws the mesh itself
        // ([`render_parts`]).
        ObjectShape::Mesh(class) => class
            .model
            .convex_parts
            .iter()
            .map(|shape| ShapePart {
                kind: PartKind::Main,
                object_from_part: Pose::IDENTITY,
                shape: shape.clone(),
            })
            .collect(),
    }
}

/// What the renderer draws of an object, object frame: its [`parts`], but for a mesh class the
/// triangle mesh itself (not its convex parts).
pub fn render_parts(shape: &ObjectShape) -> Vec<ShapePart> {
    match shape {
        ObjectShape::Mesh(class) => vec![ShapePart {
            kind: PartKind::Main,
            object_from_part: Pose::IDENTITY,
            shape: class.model.render_shape.clone(),
        }],
        _ => parts(shape),
    }
}

/// Half extent of the object along its object-frame z (the long axis), metres.
pub fn half_length(shape: &ObjectShape) -> f32 {
    match *shape {
        ObjectShape::Bottle {
            body_height,
            shoulder_height,
            neck_height,
            cap_height,
            ..
        } => 0.5 * (body_height + shoulder_height + neck_height + cap_height),
        ObjectShape::Can { height, .. } => 0.5 * height,
        ObjectShape::Box { half_extents } => half_extents.z,
        ObjectShape::Mesh(class) => class.model.half_length,
    }
}

/// Radius of a sphere about the object-frame origin that encloses the whole object, metres.
pub fn bounding_radius(shape: &ObjectShape) -> f32 {
    let half = half_length(shape);
    match *shape {
        // The body is the widest part and reaches the base, so its bottom rim is the farthest point
        // (the cap is narrower than the body).
        ObjectShape::Bottle {
            body_radius,
            cap_radius,
            ..
        } => half.hypot(body_radius.max(cap_radius)),
        ObjectShape::Can { radius, .. } => half.hypot(radius),
        ObjectShape::Box { half_extents } => half_extents.length(),
        ObjectShape::Mesh(class) => class.model.bounding_radius,
    }
}

/// The bin as fixed cuboids, world frame (metres): the floor (top face at z = 0, `wall_thickness`
/// thick) first, then the walls at -x, +x, -y, +y, from z = 0 to `wall_height`, standing outside the
/// inner footprint `[-half_x, half_x] x [-half_y, half_y]`. The floor spans the walls' outer extent.
pub fn bin_parts(bin: &Bin) -> Vec<(Pose, SharedShape)> {
    let t = bin.wall_thickness;
    let h = bin.wall_height;
    let floor = (
        Pose::from_translation(Vector::new(0.0, 0.0, -0.5 * t)),
        SharedShape::cuboid(bin.half_x + t, bin.half_y + t, 0.5 * t),
    );
    let wall_x = SharedShape::cuboid(0.5 * t, bin.half_y + t, 0.5 * h);
    let wall_y = SharedShape::cuboid(bin.half_x, 0.5 * t, 0.5 * h);
    let x = bin.half_x + 0.5 * t;
    let y = bin.half_y + 0.5 * t;
    vec![
        floor,
        (
            Pose::from_translation(Vector::new(-x, 0.0, 0.5 * h)),
            wall_x.clone(),
        ),
        (Pose::from_translation(Vector::new(x, 0.0, 0.5 * h)), wall_x),
        (
            Pose::from_translation(Vector::new(0.0, -y, 0.5 * h)),
            wall_y.clone(),
        ),
        (Pose::from_translation(Vector::new(0.0, y, 0.5 * h)), wall_y),
    ]
}

#[cfg(test)]
mod tests;
