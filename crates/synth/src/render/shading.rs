//! Shading of hits in linear RGB: ambient plus, per light, Lambert diffuse and Blinn-Phong specular
//! under a hard shadow ray; the objects' materials and labels, the bin's checker and the table's;
//! linear to sRGB and its libm-free rounding.

use parry3d::math::{Pose, Vector};

use super::bins::LightBuffer;
use super::geometry::{Hit, SceneGeometry, Surface};
use crate::scene::{Material, ObjectClass, Scene};
use crate::shapes::PartKind;

/// Offset along the normal for shadow-ray origins, metres (keeps a surface from shadowing itself).
pub(super) const SHADOW_BIAS: f32 = 1e-4;

/// `x.round() as u8` (half away from zero) for `x` in [0, 255] or NaN, without a call to libm's
/// `roundf` (baseline x86-64 has no rounding instruction): truncation, plus one where the dropped
/// fraction, which `x - trunc(x)` gives exactly, is at least a half.
pub(super) fn round_to_u8(x: f32) -> u8 {
    let whole = x as u8;
    whole + u8::from(x - f32::from(whole) >= 0.5)
}

/// `x.floor() as i64` (saturating, NaN to 0) without a call to libm's `floorf`: truncation
/// towards zero, minus one where that rounded a negative fraction up.
fn floor_to_i64(x: f32) -> i64 {
    let whole = x as i64;
    if (whole as f32) > x {
        whole.saturating_sub(1)
    } else {
        whole
    }
}

/// An 8-bit sRGB value -> linear [0, 1] (IEC 61966-2-1), the inverse of [`linear_to_srgb`].
pub fn srgb_to_linear(v: u8) -> f32 {
    let c = f32::from(v) / 255.0;
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Linear [0, 1] -> sRGB [0, 1] (IEC 61966-2-1).
pub fn linear_to_srgb(c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    if c <= 0.003_130_8 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// The table's look: a neutral grey with a coarse checker.
fn table_material() -> Material {
    Material {
        albedo: [0.32, 0.30, 0.28],
        specular: 0.05,
        shininess: 8.0,
        label: None,
    }
}

/// Shading of hits: materials, textures, lights with shadow rays.
pub(super) struct Shader<'a> {
    scene: &'a Scene,
    geometry: &'a SceneGeometry,
    /// One light buffer per light of the scene, in [`Scene::lights`] order.
    light_buffers: Vec<LightBuffer>,
    object_from_world: Vec<Pose>,
    table: Material,
}

impl<'a> Shader<'a> {
    pub(super) fn new(scene: &'a Scene, geometry: &'a SceneGeometry) -> Shader<'a> {
        Shader {
            scene,
            geometry,
            light_buffers: scene
                .lights
                .iter()
                .map(|light| LightBuffer::new(light.position_world, geometry))
                .collect(),
            object_from_world: scene
                .objects
                .iter()
                .map(|o| o.world_from_object.inverse())
                .collect(),
            table: table_material(),
        }
    }

    /// Colour where a ray leaves the scene: black.
    pub(super) fn sky(&self) -> [f32; 3] {
        [0.0; 3]
    }

    /// Albedo at world point `p` of `surface`, textures applied.
    fn albedo(&self, surface: Surface, p: Vector) -> ([f32; 3], &Material) {
        match surface {
            Surface::Object { index, part } => {
                let object = &self.scene.objects[index as usize];
                let material = match part {
                    PartKind::Main => &object.material,
                    PartKind::Accent => &object.accent,
                };
                let mut albedo = material.albedo;
                if let (
                    Some(label),
                    PartKind::Main,
                    ObjectClass::Bottle | ObjectClass::Can | ObjectClass::Mesh(_),
                ) = (&material.label, part, object.class)
                {
                    let q = self.object_from_world[index as usize].transform_point(p);
                    if q.z >= label.z_min && q.z <= label.z_max {
                        albedo = label.albedo;
                        if label.stripes > 0 {
                            let turn = q.y.atan2(q.x) / std::f32::consts::TAU + 0.5;
                            let stripe = floor_to_i64(turn * 2.0 * label.stripes as f32);
                            if stripe % 2 == 1 {
                                // Alternate stripes mix the label with the main colour.
                                albedo = std::array::from_fn(|k| {
                                    0.5 * (label.albedo[k] + material.albedo[k])
                                });
                            }
                        }
                    }
                }
                (albedo, material)
            }
            Surface::Bin => {
                let bin = &self.scene.bin;
                let mut albedo = bin.material.albedo;
                if bin.texture_cell > 0.0 {
                    let cell = |v: f32| floor_to_i64(v / bin.texture_cell);
                    // The floor top is z = 0: nudge so it sits inside one layer of cells.
                    if (cell(p.x) + cell(p.y) + cell(p.z - 1e-4)).rem_euclid(2) == 1 {
                        albedo = albedo.map(|a| 0.7 * a);
                    }
                }
                (albedo, &bin.material)
            }
            Surface::Table => {
                if let Some(colour) = self.scene.background.as_ref().and_then(|b| b.colour_at(p)) {
                    return (colour, &self.table);
                }
                let cell = |v: f32| floor_to_i64(v / 0.25);
                let mut albedo = self.table.albedo;
                if (cell(p.x) + cell(p.y)).rem_euclid(2) == 1 {
                    albedo = albedo.map(|a| 0.85 * a);
                }
                (albedo, &self.table)
            }
        }
    }

    /// Linear RGB seen along `origin + t dir` at `hit`.
    pub(super) fn shade(&self, origin: Vector, dir: Vector, hit: &Hit) -> [f32; 3] {
        let p = origin + dir * hit.t;
        let mut n = hit.normal_world;
        if n.dot(dir) > 0.0 {
            n = -n;
        }
        let view = -dir.normalize();
        let (albedo, material) = self.albedo(hit.surface, p);
        let ambient = self.scene.ambient;
        let mut c = [
            ambient[0] * albedo[0],
            ambient[1] * albedo[1],
            ambient[2] * albedo[2],
        ];
        let shadow_origin = p + n * SHADOW_BIAS;
        for (light, buffer) in self.scene.lights.iter().zip(&self.light_buffers) {
            let to_light = light.position_world - shadow_origin;
            let distance = to_light.length();
            let l = to_light / distance;
            let n_dot_l = n.dot(l);
            if n_dot_l <= 0.0 {
                continue;
            }
            // Unit parameter = the light: anything hit before 1 casts the shadow.
            if buffer.occluded(self.geometry, shadow_origin) {
                continue;
            }
            let half = (l + view).normalize_or_zero();
            let specular = material.specular * n.dot(half).max(0.0).powf(material.shininess);
            for (k, channel) in c.iter_mut().enumerate() {
                *channel += light.color[k] * (albedo[k] * n_dot_l + specular);
            }
        }
        c
    }
}

#[cfg(test)]
mod tests {
    use parry3d::math::Rotation;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::render::test_scenes::*;
    use crate::render::{RenderOptions, render};
    use crate::scene::Light;

    /// The libm-free rounding helpers agree with `round` and `floor` everywhere they are used,
    /// halves and their neighbours included.
    #[test]
    fn rounding_helpers_match_std() {
        let neighbours = |x: f32| {
            [
                f32::from_bits(x.to_bits().saturating_sub(1)),
                x,
                f32::from_bits(x.to_bits() + 1),
            ]
        };
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut values: Vec<f32> = (0..=510).flat_map(|k| neighbours(0.5 * k as f32)).collect();
        values.extend((0..100_000).map(|_| 255.0 * rng.random::<f32>()));
        for x in values.into_iter().filter(|x| (0.0..=255.0).contains(x)) {
            assert_eq!(round_to_u8(x), x.round() as u8, "round {x}");
        }
        assert_eq!(round_to_u8(f32::NAN), f32::NAN.round() as u8);
        let mut values: Vec<f32> = (-300..=300)
            .flat_map(|k| neighbours(0.5 * k as f32))
            .chain(neighbours(-0.0))
            .chain([
                f32::NAN,
                f32::INFINITY,
                f32::NEG_INFINITY,
                1e20,
                -1e20,
                9.2e18,
            ])
            .collect();
        values.extend((0..100_000).map(|_| 1e4 * uniform(&mut rng)));
        for x in values {
            assert_eq!(floor_to_i64(x), x.floor() as i64, "floor {x}");
        }
    }

    #[test]
    fn shadow_ray_darkens_the_floor() {
        let mut lit = empty_scene(40, 30, 40.0, 1.0);
        lit.lights = vec![Light {
            position_world: Vector::new(1.0, 0.0, 1.0),
            color: [1.0, 1.0, 1.0],
        }];
        let mut shadowed = lit.clone();
        // The floor centre sees the light through (0.7, 0, 0.7); the camera sees |x| < 0.15 there.
        shadowed.objects.push(cuboid(
            Vector::new(0.01, 0.1, 0.1),
            Pose::from_parts(
                Vector::new(0.7, 0.0, 0.7),
                Rotation::from_rotation_y(std::f32::consts::FRAC_PI_2),
            ),
        ));
        let options = RenderOptions {
            rgb_noise_sigma: 0.0,
            ..RenderOptions::default()
        };
        let a = render(&lit, &SceneGeometry::new(&lit), &options);
        let b = render(&shadowed, &SceneGeometry::new(&shadowed), &options);
        let centre = 3 * (15 * 40 + 20);
        assert!(
            b.instance.iter().all(|&id| id != 0),
            "the plate must be out of view"
        );
        let (lit_red, dark_red) = (a.rgb[centre], b.rgb[centre]);
        assert!(
            dark_red + 60 < lit_red,
            "lit {lit_red} vs shadowed {dark_red}"
        );
        // Ambient only: sRGB of 0.15 * albedo (checker cell 0.5 or 0.35).
        assert!(dark_red > 20);
    }
}
