//! Ray-cast renderer (parry3d): RGB with shading and shadows, depth and instance ids from the same rays.
//!
//! The scene's parts (object parts from [`crate::shapes::parts`], the bin's cuboids and a table
//! under the bin) go into one parry [`Bvh`](parry3d::partitioning::Bvh), which
//! [`SceneGeometry::cast`] and [`SceneGeometry::occluded`] walk best-first. [`render`] takes exact
//! 2-D bins instead (module `bins`): its camera rays look up the primitives of their screen tile,
//! nearest first, and its shadow rays those of their cell in a light buffer per light; the hits are
//! the BVH's (up to exact ties). Parts are intersected in closed form where the part is a cuboid,
//! cylinder, cone, ball or convex polyhedron (the bottle shoulder), which is several times faster
//! than parry's generic GJK ray cast for support-map shapes; any other shape falls back to parry's
//! own `RayCast`.
//!
//! Per pixel the ray through the pixel centre gives the instance id and the depth; the colour is
//! ambient + for each light (hard shadow by a shadow ray) Lambert diffuse + Blinn-Phong specular,
//! in linear RGB, with the bin's checker texture and the labels' stripes. Pixels at an edge (a
//! neighbour with another id, a depth step or a colour step) are supersampled 2x2 and averaged in
//! linear RGB (adaptive anti-aliasing); then gamma to sRGB and optional seeded Gaussian sensor
//! noise.
//!
//! Conventions: OpenCV camera frame (x right, y down, z forward) and OpenCV pixel coordinates: a
//! camera point projects to `u = fx x / z + cx`, `v = fy y / z + cy`, and pixel (i, j) is centred
//! on `(u, v) = (i, j)`, so the intrinsics are the OpenCV/BOP `K` as they stand. (COCO boxes count
//! whole pixels: a box `[x, y, w, h]` spans pixel columns x..x+w-1, i.e. `u` from x - 0.5 to
//! x + w - 0.5.) Depth is z in the camera frame (distance along the optical axis), metres.
//!
//! One concept a file:
//!
//! - `ray_shapes`: closed-form ray casts against a part's shape in its own frame (cuboid,
//!   cylinder, cone, ball, convex polyhedron as planes), parry's `RayCast` for anything else;
//! - `geometry`: the scene's parts in world frame and their BVH, [`SceneGeometry`], with the
//!   first [`Hit`] of a ray and what it hit ([`Surface`], [`BIN_ID`], [`BACKGROUND_ID`]);
//! - `camera`: pinhole rays and projection, [`pixel_direction_camera`] and
//!   [`project_camera_point`];
//! - `bins`: exact 2-D binning of camera rays (screen tiles) and shadow rays (light buffers);
//! - `shading`: materials, textures, lights with shadow rays, [`linear_to_srgb`];
//! - `frame`: the entry point [`render`] with [`RenderOptions`] -> [`Render`] (anti-aliasing,
//!   sensor noise by [`standard_normal`]);
//! - `alone`: one object's silhouette for visibility, [`render_alone`] -> [`AloneMask`], and
//!   [`bbox_of`];
//! - `depth`: sensor-like depth, [`noisy_depth`], and its PNG values, [`depth_to_u16`].

mod alone;
mod bins;
mod camera;
mod depth;
mod frame;
mod geometry;
mod ray_shapes;
mod shading;

/// Hand-built scenes for the renderer's and the annotator's tests, and a seeded uniform draw.
#[cfg(test)]
pub(crate) mod test_scenes;

pub use alone::{AloneMask, bbox_of, render_alone};
pub use camera::{pixel_direction_camera, project_camera_point};
pub use depth::{depth_to_u16, noisy_depth};
pub use frame::{Render, RenderOptions, render, standard_normal};
pub use geometry::{BACKGROUND_ID, BIN_ID, Hit, SceneGeometry, Surface};
pub use shading::{linear_to_srgb, srgb_to_linear};
