//! Exact ray acceleration by 2-D binning, for the renderer's camera rays and shadow rays.
//!
//! Both structures bin the scene's primitives by a central projection of their world bounding
//! boxes onto a plane, in a uniform grid of cells, each cell listing the primitives whose projected
//! box may cover it, sorted by a lower bound of where along a ray they can be met:
//!
//! - [`CameraBins`]: the camera's pinhole projection onto the image, in square screen tiles; a
//!   primitive's bound in a tile is the least camera depth of its box, raised where the tile's
//!   rays cross the plane of a box face farther away (see [`tile_depth_bound`]): a least ray
//!   parameter at which a ray of the tile can meet it (camera rays have parameter = depth). A
//!   camera ray walks its tile's list in that order and stops once the bound passes the nearest
//!   hit found.
//! - [`LightBuffer`]: Haines and Greenberg's light buffer (1986) for one point light: projection
//!   from the light onto the plane one metre below it, `(x, y) / depth below the light`; a
//!   primitive's bound is the least depth below the light of its box. A shadow ray towards the
//!   light tests the primitives of its cell that reach above its origin, stopping at the first hit.
//!
//! Every cast is the same closed-form cast of [`super::geometry::Primitive`] as in the BVH walk of
//! [`SceneGeometry`], so the first hit is the BVH's (up to exact ties between primitives, and rays
//! grazing an edge, which the BVH's own box test may drop). The projected rectangles and the bounds
//! carry margins far above the rounding of their computation; a primitive whose box reaches the
//! projection's singular plane (the camera plane, the light's horizontal plane) covers every cell;
//! rays off the grids (camera rays beyond the image, shadow rays from about the light's height)
//! take the BVH.

use parry3d::bounding_volume::Aabb;
use parry3d::math::{Pose, Vector};

use super::{Hit, SceneGeometry, pixel_direction_camera};
use crate::scene::Camera;

/// Side of a screen tile of [`CameraBins`], pixels (4 and 16 render as fast at 640x480).
const TILE_PX: f32 = 8.0;
/// Margin added around a primitive's projected rectangle in the image, pixels.
const SCREEN_MARGIN_PX: f32 = 1.0;
/// Boxes reaching nearer than this to the camera plane (metres of depth) cover the whole image.
const CAMERA_NEAR_M: f32 = 1e-3;
/// Cells per side of a [`LightBuffer`] (32 and 128 measured no faster).
const LIGHT_CELLS: usize = 64;
/// Margin added around a primitive's rectangle on a light's projection plane, in its units
/// (horizontal metres per metre below the light).
const LIGHT_MARGIN: f32 = 1e-4;
/// Boxes reaching nearer than this below a light (metres) are tested by every shadow ray; shadow
/// rays starting nearer than this below it take the BVH.
const LIGHT_NEAR_M: f32 = 1e-3;
/// Margin subtracted from the bounds, metres (rounding of world coordinates is below 1e-6 m).
const BOUND_MARGIN_M: f32 = 1e-5;

/// One primitive in a cell of a [`BinGrid`].
#[derive(Clone, Copy, Debug)]
struct Entry {
    /// Lower bound of the parameter along the grid's rays at which the primitive can be met.
    bound: f32,
    /// Conservative rectangle `[x0, y0, x1, y1]` of the primitive's projection, plane units.
    rect: [f32; 4],
    /// Index in [`SceneGeometry`]'s primitives.
    primitive: u32,
}

impl Entry {
    /// Whether plane point `(x, y)` lies in the rectangle.
    fn covers(&self, x: f32, y: f32) -> bool {
        x >= self.rect[0] && x <= self.rect[2] && y >= self.rect[1] && y <= self.rect[3]
    }
}

/// A uniform grid of cells over a rectangle of a plane; each cell lists the entries whose
/// rectangle overlaps it, in ascending order of bound. Points outside the grid's rectangle fall in
/// the nearest border cell (clamping keeps every entry whose rectangle holds the point).
struct BinGrid {
    /// Plane point of the grid's lower corner.
    origin: [f32; 2],
    /// Cells per plane unit, per axis.
    inv_cell: [f32; 2],
    /// Cells per axis.
    cells: [usize; 2],
    /// Start of cell `k`'s entries in `entries`; `starts[k + 1]` is its end.
    starts: Vec<u32>,
    /// Every cell's entries, cell after cell.
    entries: Vec<Entry>,
}

impl BinGrid {
    /// Bins `entries` into `cells` cells of `cell_size` plane units from `origin`.
    fn new(
        mut entries: Vec<Entry>,
        origin: [f32; 2],
        cell_size: [f32; 2],
        cells: [usize; 2],
    ) -> BinGrid {
        entries.sort_by(|a, b| a.bound.total_cmp(&b.bound));
        let mut grid = BinGrid {
            origin,
            inv_cell: [1.0 / cell_size[0], 1.0 / cell_size[1]],
            cells,
            starts: vec![0; cells[0] * cells[1] + 1],
            entries: Vec::new(),
        };
        let ranges: Vec<[usize; 4]> = entries.iter().map(|e| grid.cell_range(&e.rect)).collect();
        // Counting sort into cells keeps each cell's entries in the order of `entries`.
        for &[x0, y0, x1, y1] in &ranges {
            for y in y0..=y1 {
                for x in x0..=x1 {
                    grid.starts[y * cells[0] + x + 1] += 1;
                }
            }
        }
        for k in 1..grid.starts.len() {
            grid.starts[k] += grid.starts[k - 1];
        }
        let mut next: Vec<u32> = grid.starts[..grid.starts.len() - 1].to_vec();
        let placeholder = Entry {
            bound: 0.0,
            rect: [0.0; 4],
            primitive: 0,
        };
        grid.entries = vec![placeholder; grid.starts[grid.starts.len() - 1] as usize];
        for (entry, &[x0, y0, x1, y1]) in entries.iter().zip(&ranges) {
            for y in y0..=y1 {
                for x in x0..=x1 {
                    let slot = &mut next[y * cells[0] + x];
                    grid.entries[*slot as usize] = *entry;
                    *slot += 1;
                }
            }
        }
        grid
    }

    /// Raises the bound of each entry of each cell to `bound(cell, entry)` where that is higher
    /// (`cell` = `[column, row]`), then restores each cell's ascending order.
    fn raise_bounds(&mut self, bound: impl Fn([usize; 2], &Entry) -> f32) {
        for row in 0..self.cells[1] {
            for column in 0..self.cells[0] {
                let k = row * self.cells[0] + column;
                let cell = &mut self.entries[self.starts[k] as usize..self.starts[k + 1] as usize];
                for entry in cell.iter_mut() {
                    entry.bound = entry.bound.max(bound([column, row], entry));
                }
                cell.sort_by(|a, b| a.bound.total_cmp(&b.bound));
            }
        }
    }

    /// Whether plane point `(x, y)` lies on the grid's rectangle (not clamped to a border cell).
    fn holds(&self, x: f32, y: f32) -> bool {
        let inside = |axis: usize, c: f32| {
            let k = (c - self.origin[axis]) * self.inv_cell[axis];
            k >= 0.0 && k <= self.cells[axis] as f32
        };
        inside(0, x) && inside(1, y)
    }

    /// Column (axis 0) or row (axis 1) of plane coordinate `c`, clamped to the grid (monotone in
    /// `c`; infinities go to the border).
    fn index(&self, axis: usize, c: f32) -> usize {
        // `as usize` truncates towards zero and saturates, negative values and NaN giving 0: the
        // same as flooring, then clamping below.
        let k = ((c - self.origin[axis]) * self.inv_cell[axis]) as usize;
        k.min(self.cells[axis] - 1)
    }

    /// Inclusive cell range `[x0, y0, x1, y1]` of a rectangle.
    fn cell_range(&self, rect: &[f32; 4]) -> [usize; 4] {
        [
            self.index(0, rect[0]),
            self.index(1, rect[1]),
            self.index(0, rect[2]),
            self.index(1, rect[3]),
        ]
    }

    /// The entries of the cell holding plane point `(x, y)`.
    fn cell(&self, x: f32, y: f32) -> &[Entry] {
        let k = self.index(1, y) * self.cells[0] + self.index(0, x);
        &self.entries[self.starts[k] as usize..self.starts[k + 1] as usize]
    }
}

/// Rectangle `[x0, y0, x1, y1]` that holds every point, grown by `margin`.
fn bounding_rect(points: impl Iterator<Item = [f32; 2]>, margin: f32) -> [f32; 4] {
    let mut rect = [
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    ];
    for [x, y] in points {
        rect = [
            rect[0].min(x),
            rect[1].min(y),
            rect[2].max(x),
            rect[3].max(y),
        ];
    }
    [
        rect[0] - margin,
        rect[1] - margin,
        rect[2] + margin,
        rect[3] + margin,
    ]
}

/// The whole plane, for primitives that reach the projection's singular plane.
const EVERYWHERE: [f32; 4] = [
    f32::NEG_INFINITY,
    f32::NEG_INFINITY,
    f32::INFINITY,
    f32::INFINITY,
];

/// Camera-ray acceleration: the primitives binned in screen tiles by the projection of their
/// bounding boxes (see the module docs).
pub(super) struct CameraBins {
    grid: BinGrid,
    /// The camera centre, world frame.
    origin: Vector,
    /// The camera centre in each primitive's part frame.
    origin_in_part: Vec<Vector>,
}

impl CameraBins {
    /// Bins `geometry`'s primitives for `camera`'s rays. Tiles are [`TILE_PX`] pixels square from
    /// the image corner `(u, v) = (-0.5, -0.5)` (OpenCV pixel coordinates, pixel centres at
    /// integers).
    pub(super) fn new(camera: &Camera, geometry: &SceneGeometry) -> CameraBins {
        let k = &camera.intrinsics;
        let camera_from_world = camera.world_from_camera.inverse();
        let entries = geometry
            .aabbs
            .iter()
            .enumerate()
            .map(|(primitive, aabb)| {
                let corners = corners_in(&camera_from_world, aabb);
                let depth_min = corners.iter().map(|p| p.z).fold(f32::INFINITY, f32::min);
                let rect = if depth_min <= CAMERA_NEAR_M {
                    EVERYWHERE
                } else {
                    let project = |p: &Vector| [k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy];
                    bounding_rect(corners.iter().map(project), SCREEN_MARGIN_PX)
                };
                Entry {
                    bound: depth_min - BOUND_MARGIN_M,
                    rect,
                    primitive: primitive as u32,
                }
            })
            .collect();
        let cells = [
            (k.width as f32 / TILE_PX).ceil().max(1.0) as usize,
            (k.height as f32 / TILE_PX).ceil().max(1.0) as usize,
        ];
        let origin = camera.world_from_camera.translation;
        let mut grid = BinGrid::new(entries, [-0.5, -0.5], [TILE_PX, TILE_PX], cells);
        // World directions (camera z = 1) of the rays through the tile corners, row by row.
        let corner = |column: usize, row: usize| {
            let (u, v) = (-0.5 + TILE_PX * column as f32, -0.5 + TILE_PX * row as f32);
            camera
                .world_from_camera
                .transform_vector(pixel_direction_camera(k, u, v))
        };
        let corners: Vec<Vector> = (0..=cells[1])
            .flat_map(|row| (0..=cells[0]).map(move |column| (column, row)))
            .map(|(column, row)| corner(column, row))
            .collect();
        grid.raise_bounds(|[column, row], entry| {
            let at = |c: usize, r: usize| corners[r * (cells[0] + 1) + c];
            let tile = [
                at(column, row),
                at(column + 1, row),
                at(column, row + 1),
                at(column + 1, row + 1),
            ];
            let bound = tile_depth_bound(&geometry.aabbs[entry.primitive as usize], origin, tile);
            bound - BOUND_MARGIN_M * bound.abs().max(1.0)
        });
        CameraBins {
            grid,
            origin,
            origin_in_part: geometry
                .primitives
                .iter()
                .map(|p| p.part_from_world.transform_point(origin))
                .collect(),
        }
    }

    /// First hit with `0 < t < max_t` of the camera ray through continuous image point `(u, v)`
    /// from the camera centre along world `dir`, whose camera-frame z is 1 (so `t` is the depth,
    /// as [`super::camera::CameraRays::dir`] builds it): [`SceneGeometry::cast`] of that ray.
    pub(super) fn cast(
        &self,
        geometry: &SceneGeometry,
        u: f32,
        v: f32,
        dir: Vector,
        max_t: f32,
    ) -> Option<Hit> {
        // Tile bounds hold for the rays through their tile only.
        if !self.grid.holds(u, v) {
            return geometry.cast(self.origin, dir, max_t);
        }
        let mut best: Option<(f32, Vector, u32)> = None;
        let mut best_t = max_t;
        for entry in self.grid.cell(u, v) {
            // A point at depth t lies at ray parameter t: nothing in this or any later entry is
            // nearer than the hit in hand.
            if entry.bound >= best_t {
                break;
            }
            if !entry.covers(u, v) {
                continue;
            }
            let k = entry.primitive as usize;
            let origin = self.origin_in_part[k];
            if let Some((t, normal)) =
                geometry.primitives[k].cast_from_part_origin(origin, dir, best_t)
            {
                best = Some((t, normal, entry.primitive));
                best_t = t;
            }
        }
        let (t, normal, primitive) = best?;
        Some(Hit {
            t,
            normal_world: normal,
            surface: geometry.primitives[primitive as usize].surface,
        })
    }
}

/// Lower bound of the ray parameter at which rays from `origin` with directions inside the
/// pyramid of the four `corner_dirs` (a tile's corner rays) can meet `aabb`; minus infinity where
/// there is none. The box lies beyond the plane of each of its faces that `origin` sees from
/// outside, and a ray crosses such a plane at the parameter `gap / d`, whose reciprocal is linear
/// in the direction `d`: over the pyramid it is least at a corner ray, provided every corner ray
/// moves towards the plane.
fn tile_depth_bound(aabb: &Aabb, origin: Vector, corner_dirs: [Vector; 4]) -> f32 {
    let mut bound = f32::NEG_INFINITY;
    for axis in 0..3 {
        let plane = if origin[axis] < aabb.mins[axis] {
            aabb.mins[axis]
        } else if origin[axis] > aabb.maxs[axis] {
            aabb.maxs[axis]
        } else {
            continue;
        };
        let gap = plane - origin[axis];
        let nearest =
            corner_dirs
                .iter()
                .map(|d| gap / d[axis])
                .fold(f32::INFINITY, |nearest, t| {
                    // A corner ray moving away from the plane (or NaN) leaves no bound.
                    if t > 0.0 {
                        nearest.min(t)
                    } else {
                        f32::NEG_INFINITY
                    }
                });
        bound = bound.max(nearest);
    }
    bound
}

/// The eight corners of `aabb` in the frame `frame_from_world` maps to.
fn corners_in(frame_from_world: &Pose, aabb: &Aabb) -> [Vector; 8] {
    aabb.vertices().map(|c| frame_from_world.transform_point(c))
}

/// Shadow-ray acceleration for one point light: a light buffer (see the module docs). Plane
/// coordinates of a world point `p` below the light `l` are `(p.xy - l.xy) / (l.z - p.z)`, world
/// frame (z up), horizontal metres per metre below the light.
pub(super) struct LightBuffer {
    /// The light, world frame, metres.
    light_world: Vector,
    grid: BinGrid,
}

impl LightBuffer {
    /// Bins `geometry`'s primitives as seen from the point light at `light_world`. The grid
    /// spans the projections of the objects' parts ([`LIGHT_CELLS`] cells a side); the bin and
    /// the table mostly reach past it and fill its border cells.
    pub(super) fn new(light_world: Vector, geometry: &SceneGeometry) -> LightBuffer {
        let entries: Vec<Entry> = geometry
            .aabbs
            .iter()
            .enumerate()
            .map(|(primitive, aabb)| {
                let depth_min = light_world.z - aabb.maxs.z;
                let rect = if depth_min <= LIGHT_NEAR_M {
                    EVERYWHERE
                } else {
                    let corners = aabb.vertices();
                    bounding_rect(
                        corners.iter().map(|&c| light_plane_point(light_world, c)),
                        LIGHT_MARGIN,
                    )
                };
                Entry {
                    bound: depth_min - BOUND_MARGIN_M,
                    rect,
                    primitive: primitive as u32,
                }
            })
            .collect();
        let objects = geometry
            .object_ranges
            .last()
            .map_or(0, |range| range.end)
            .min(entries.len());
        let span = bounding_rect(
            entries[..objects]
                .iter()
                .filter(|e| e.rect[0].is_finite())
                .flat_map(|e| [[e.rect[0], e.rect[1]], [e.rect[2], e.rect[3]]]),
            0.0,
        );
        let (origin, cell_size) = if span[0].is_finite() && span[2] > span[0] && span[3] > span[1] {
            (
                [span[0], span[1]],
                [
                    (span[2] - span[0]) / LIGHT_CELLS as f32,
                    (span[3] - span[1]) / LIGHT_CELLS as f32,
                ],
            )
        } else {
            ([0.0, 0.0], [1.0, 1.0])
        };
        LightBuffer {
            light_world,
            grid: BinGrid::new(entries, origin, cell_size, [LIGHT_CELLS, LIGHT_CELLS]),
        }
    }

    /// Whether anything lies on the shadow ray `origin + t (light - origin)`, `0 < t < 1`, world
    /// frame (the same question as [`SceneGeometry::occluded`] with `dir = light - origin` and
    /// `max_t = 1`).
    pub(super) fn occluded(&self, geometry: &SceneGeometry, origin: Vector) -> bool {
        let to_light = self.light_world - origin;
        let depth = to_light.z;
        if depth <= LIGHT_NEAR_M {
            return geometry.occluded(origin, to_light, 1.0);
        }
        let [x, y] = light_plane_point(self.light_world, origin);
        for entry in self.grid.cell(x, y) {
            // The ray's points lie less than `depth` below the light.
            if entry.bound > depth {
                break;
            }
            if entry.covers(x, y)
                && geometry.primitives[entry.primitive as usize]
                    .cast_world(origin, to_light, 1.0)
                    .is_some()
            {
                return true;
            }
        }
        false
    }
}

/// Plane coordinates of world point `p` (below the light) as seen from `light_world`.
fn light_plane_point(light_world: Vector, p: Vector) -> [f32; 2] {
    let inv_depth = 1.0 / (light_world.z - p.z);
    [
        (p.x - light_world.x) * inv_depth,
        (p.y - light_world.y) * inv_depth,
    ]
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::render::camera::{CameraRays, MAX_DEPTH_M};
    use crate::render::shading::SHADOW_BIAS;
    use crate::sample::{SceneConfig, sample_scene};
    use crate::scene::{ObjectClass, Scene};

    /// Settled 50-object scenes of every class at 640x480.
    fn scenes() -> Vec<Scene> {
        let config = SceneConfig {
            classes: ObjectClass::ALL.to_vec(),
            object_counts: vec![50],
            ..SceneConfig::default()
        };
        [(11, 0), (12, 3), (13, 7)]
            .iter()
            .map(|&(seed, index)| sample_scene(&config, seed, index).expect("scene"))
            .collect()
    }

    /// The grid's and the BVH's first hits agree: both miss, or both hit the same surface at the
    /// same depth (1e-6 relative); another surface only at an exact tie.
    fn assert_same_hit(grid: Option<Hit>, bvh: Option<Hit>, what: &str) {
        match (grid, bvh) {
            (None, None) => {}
            (Some(a), Some(b)) => {
                assert!(
                    (a.t - b.t).abs() <= 1e-6 * b.t,
                    "{what}: grid t {} vs BVH t {}",
                    a.t,
                    b.t
                );
                assert!(
                    a.surface == b.surface || a.t == b.t,
                    "{what}: grid hit {:?} vs BVH hit {:?}",
                    a.surface,
                    b.surface
                );
            }
            (a, b) => panic!("{what}: grid {a:?} vs BVH {b:?}"),
        }
    }

    #[test]
    fn camera_bins_find_the_bvh_hit_of_every_camera_ray() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for scene in scenes() {
            let geometry = SceneGeometry::new(&scene);
            let bins = CameraBins::new(&scene.camera, &geometry);
            let rays = CameraRays::new(&scene.camera);
            let k = &scene.camera.intrinsics;
            let check = |u: f32, v: f32| {
                let dir = rays.dir(k, u, v);
                assert_same_hit(
                    bins.cast(&geometry, u, v, dir, MAX_DEPTH_M),
                    geometry.cast(rays.origin, dir, MAX_DEPTH_M),
                    &format!("ray through ({u}, {v})"),
                );
            };
            for y in 0..k.height {
                for x in 0..k.width {
                    check(x as f32, y as f32);
                }
            }
            // Sub-pixel points anywhere on the image, its border included, and a few beyond it.
            for _ in 0..100_000 {
                let u = rng.random::<f32>() * k.width as f32 - 0.5;
                let v = rng.random::<f32>() * k.height as f32 - 0.5;
                check(u, v);
            }
            for _ in 0..1000 {
                let u = rng.random::<f32>() * 1.2 * k.width as f32 - 0.1 * k.width as f32;
                let v = rng.random::<f32>() * 1.2 * k.height as f32 - 0.1 * k.height as f32;
                check(u, v);
            }
        }
    }

    #[test]
    fn light_buffers_answer_shadow_rays_like_the_bvh() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        for scene in scenes() {
            let geometry = SceneGeometry::new(&scene);
            let rays = CameraRays::new(&scene.camera);
            let k = &scene.camera.intrinsics;
            // The scene's lights, one low beside the bin (boxes reaching above it, rays from above
            // it) and one right over the pile.
            let mut lights: Vec<Vector> = scene.lights.iter().map(|l| l.position_world).collect();
            lights.push(Vector::new(1.2 * scene.bin.half_x, 0.0, 0.12));
            lights.push(Vector::new(0.0, 0.0, 0.45));
            let buffers: Vec<LightBuffer> = lights
                .iter()
                .map(|&l| LightBuffer::new(l, &geometry))
                .collect();
            let (mut shadowed, mut total) = (0, 0);
            for _ in 0..40_000 {
                // Shadow origins as the shader makes them: hit points of camera rays, moved off
                // the surface; and points anywhere in and above the bin.
                let origin = if rng.random_bool(0.75) {
                    let u = rng.random::<f32>() * k.width as f32 - 0.5;
                    let v = rng.random::<f32>() * k.height as f32 - 0.5;
                    let dir = rays.dir(k, u, v);
                    let Some(hit) = geometry.cast(rays.origin, dir, MAX_DEPTH_M) else {
                        continue;
                    };
                    let n = if hit.normal_world.dot(dir) > 0.0 {
                        -hit.normal_world
                    } else {
                        hit.normal_world
                    };
                    rays.origin + dir * hit.t + n * SHADOW_BIAS
                } else {
                    Vector::new(
                        (rng.random::<f32>() * 2.4 - 1.2) * scene.bin.half_x,
                        (rng.random::<f32>() * 2.4 - 1.2) * scene.bin.half_y,
                        rng.random::<f32>() * 0.5 - 0.02,
                    )
                };
                for (light, buffer) in lights.iter().zip(&buffers) {
                    let bvh = geometry.occluded(origin, *light - origin, 1.0);
                    assert_eq!(
                        buffer.occluded(&geometry, origin),
                        bvh,
                        "shadow ray from {origin} to {light}"
                    );
                    total += 1;
                    shadowed += bvh as usize;
                }
            }
            assert!(
                shadowed > total / 20 && shadowed < total - total / 20,
                "{shadowed} of {total} shadow rays blocked: too few of one kind to test"
            );
        }
    }
}
