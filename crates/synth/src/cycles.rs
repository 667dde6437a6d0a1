//! Blender Cycles as a second renderer (`generate --renderer cycles`): the settled scene, exactly as
//! the ray caster sees it, exported to Blender and path traced; masks, depth, visibility and every
//! annotation still come from the ray caster on the same geometry, so the labels fit the pixels.
//!
//! Each image is one headless Blender process (`blender -b --factory-startup -P SCRIPT -- SCENE`):
//! [`scene_description`] writes the scene as JSON (camera intrinsics and pose, the lights, the
//! ambient term, every part as a triangle mesh in its object's frame with the object's pose, and
//! the materials), and the script this module embeds ([`BLENDER_SCRIPT`], shipped in the binary and
//! written next to the scene) builds it and renders it with Cycles on the CPU:
//!
//! - camera: the pinhole of the intrinsics (square pixels), principal point moved by Blender's lens
//!   shift, OpenCV pixel centres (pixel i covers [i - 0.5, i + 0.5), as the ray caster's);
//! - lights: each point light becomes a spherical area light of radius `light_radius_m` (soft
//!   shadows) whose power gives, at the bin's centre, the irradiance the ray caster's unattenuated
//!   light gives there (`P = 4 pi^2 d^2 c`: Cycles' diffuse radiance is albedo E / pi); further away
//!   it falls off with the square of the distance, as light does. The ambient term is the world's
//!   uniform background (occluded by the bin's walls, unlike the ray caster's);
//! - materials: Principled BSDF with the albedo, the specular level, a roughness from the
//!   Blinn-Phong exponent (`r = (2 / (n + 2))^(1/4)`, Beckmann's alpha = r^2), metal for the cans'
//!   ends; labels with their stripes, the bin's checker and the table's from the same formulas in
//!   shader nodes;
//! - film: Standard view transform (linear to sRGB, as the ray caster's), exposure in stops, 8-bit
//!   PNG; the object index pass (index + 1 per object) read back as the instance image, which the
//!   tests compare with the ray caster's.
//!
//! A missing Blender is one error naming Debian's package (or `$DETR_POSE_BLENDER`).

use std::path::{Path, PathBuf};
use std::process::Command;

use parry3d::math::{Mat3, Pose, Vector};
use parry3d::shape::SharedShape;
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};

use crate::error::SynthError;
use crate::scene::{Material, ObjectClass, Scene};
use crate::shapes::{self, PartKind};

/// The Blender script that builds and renders a scene description (embedded in the binary).
pub const BLENDER_SCRIPT: &str = include_str!("cycles/render_scene.py");

/// Facets of a cylinder's triangle mesh (smooth-shaded in Blender).
const CYLINDER_FACETS: u32 = 64;

/// Which renderer makes the RGB image.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Renderer {
    /// The project's ray caster (Lambert + Blinn-Phong, hard shadows).
    #[default]
    Raycast,
    /// Blender Cycles on the CPU.
    Cycles(CyclesOptions),
}

impl Renderer {
    /// Whether this is the default (for `skip_serializing_if`).
    pub fn is_raycast(&self) -> bool {
        *self == Renderer::Raycast
    }
}

/// Cycles' settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CyclesOptions {
    /// Path-tracing samples per pixel.
    pub samples: u32,
    /// OpenImageDenoise on the result (Debian's Blender is built without it: refused there).
    pub denoise: bool,
    /// Radius of the spherical area lights, metres (the softness of the shadows).
    pub light_radius_m: f32,
    /// Render threads of each Blender process (0 = all cores); a machine setting, not recorded in
    /// generate.json.
    #[serde(default, skip_serializing)]
    pub threads: usize,
}

impl Default for CyclesOptions {
    fn default() -> Self {
        Self {
            samples: 64,
            denoise: false,
            light_radius_m: 0.05,
            threads: 0,
        }
    }
}

/// Cycles' output for one image.
pub struct CyclesRender {
    /// sRGB, `[height, width, 3]`.
    pub rgb: Vec<u8>,
    /// Object index pass: the object's index + 1 per pixel, 0 where no object is (bin, table, sky).
    pub object_index: Vec<u16>,
}

/// The Blender executable: `$DETR_POSE_BLENDER`, else `blender` on the PATH.
pub fn blender_command() -> PathBuf {
    std::env::var_os("DETR_POSE_BLENDER").map_or_else(|| PathBuf::from("blender"), PathBuf::from)
}

/// Whether Blender starts (`blender --version`); the error says how to install it.
pub fn check_blender() -> Result<(), SynthError> {
    let blender = blender_command();
    match Command::new(&blender).arg("--version").output() {
        Ok(out) if out.status.success() => Ok(()),
        _ => Err(SynthError::InvalidConfig {
            what: "renderer",
            problem: format!(
                "cycles needs Blender, and `{}` does not run: install Debian's `blender` package (apt-get install blender) or set DETR_POSE_BLENDER",
                blender.display()
            ),
        }),
    }
}

/// Whether this Blender has OpenImageDenoise (Debian's is built without it); the error says so.
pub fn check_denoiser() -> Result<(), SynthError> {
    let probe =
        "import bpy, sys; sys.exit(0 if 'openimagedenoise' in dir(bpy.app.build_options) else 3)";
    let status = Command::new(blender_command())
        .args([
            "-b",
            "--factory-startup",
            "-noaudio",
            "--python-exit-code",
            "4",
            "--python-expr",
            probe,
        ])
        .output()
        .map(|out| out.status.code());
    match status {
        Ok(Some(0)) => Ok(()),
        _ => Err(SynthError::InvalidConfig {
            what: "cycles denoise",
            problem: format!(
                "`{}` is built without OpenImageDenoise (Debian's is): render without --cycles-denoise (more samples instead), or set DETR_POSE_BLENDER to a Blender from blender.org",
                blender_command().display()
            ),
        }),
    }
}

/// A row-major 4x4 of a pose.
fn matrix(pose: &Pose) -> [f32; 16] {
    let r = Mat3::from_quat(pose.rotation);
    let t = pose.translation;
    [
        r.x_axis.x, r.y_axis.x, r.z_axis.x, t.x, r.x_axis.y, r.y_axis.y, r.z_axis.y, t.y,
        r.x_axis.z, r.y_axis.z, r.z_axis.z, t.z, 0.0, 0.0, 0.0, 1.0,
    ]
}

/// A part's shape as a triangle mesh in its own frame.
fn triangles(shape: &SharedShape) -> (Vec<Vector>, Vec<[u32; 3]>) {
    if let Some(c) = shape.as_cylinder() {
        c.to_trimesh(CYLINDER_FACETS)
    } else if let Some(c) = shape.as_cuboid() {
        c.to_trimesh()
    } else if let Some(p) = shape.as_convex_polyhedron() {
        p.to_trimesh()
    } else if let Some(m) = shape.as_trimesh() {
        (m.vertices().to_vec(), m.indices().to_vec())
    } else {
        unreachable!("object and bin parts are cylinders, cuboids, convex polyhedra or meshes")
    }
}

/// Blinn-Phong exponent -> Principled roughness (Beckmann alpha = sqrt(2 / (n + 2)) = r^2).
fn roughness(shininess: f32) -> f32 {
    (2.0 / (shininess.max(0.0) + 2.0)).powf(0.25)
}

fn material_json(material: &Material, metallic: bool) -> Value {
    json!({
        "albedo": material.albedo,
        "specular": material.specular,
        "roughness": roughness(material.shininess),
        "metallic": if metallic { 1.0 } else { 0.0 },
        "label": material.label.as_ref().map(|l| json!({
            "albedo": l.albedo, "z_min": l.z_min, "z_max": l.z_max, "stripes": l.stripes,
        })),
    })
}

/// The scene as the Blender script reads it (see the module documentation).
pub fn scene_description(
    scene: &Scene,
    options: &CyclesOptions,
    exposure_stops: f32,
    seed: u64,
) -> Value {
    let k = &scene.camera.intrinsics;
    let objects: Vec<Value> = scene
        .objects
        .iter()
        .enumerate()
        .map(|(index, object)| {
            let parts: Vec<Value> = shapes::render_parts(&object.shape)
                .iter()
                .map(|part| {
                    let (vertices, faces) = triangles(&part.shape);
                    let vertices: Vec<f32> = vertices
                        .iter()
                        .flat_map(|v| part.object_from_part.transform_point(*v).to_array())
                        .collect();
                    let faces: Vec<u32> = faces.iter().flatten().copied().collect();
                    let (material, metallic) = match part.kind {
                        PartKind::Main => (&object.material, false),
                        // A can's ends are bare metal; a bottle's cap is plastic.
                        PartKind::Accent => (&object.accent, object.class == ObjectClass::Can),
                    };
                    json!({
                        "vertices": vertices,
                        "triangles": faces,
                        "material": material_json(material, metallic),
                        "labelled": matches!(
                            object.class,
                            ObjectClass::Bottle | ObjectClass::Can | ObjectClass::Mesh(_)
                        ) && part.kind == PartKind::Main,
                    })
                })
                .collect();
            json!({
                "index": index,
                "world_from_object": matrix(&object.world_from_object),
                "parts": parts,
            })
        })
        .collect();
    let bin: Vec<Value> = shapes::bin_parts(&scene.bin)
        .iter()
        .map(|(pose, shape)| {
            let (vertices, faces) = triangles(shape);
            json!({
                "vertices": vertices.iter().flat_map(|v| pose.transform_point(*v).to_array()).collect::<Vec<f32>>(),
                "triangles": faces.iter().flatten().copied().collect::<Vec<u32>>(),
            })
        })
        .collect();
    let centre = Vector::ZERO;
    let lights: Vec<Value> = scene
        .lights
        .iter()
        .map(|light| {
            let d2 = (light.position_world - centre).length_squared();
            let peak = light.color.iter().fold(0.0f32, |m, &c| m.max(c)).max(1e-6);
            json!({
                "position": light.position_world.to_array(),
                "color": light.color.map(|c| c / peak),
                "power_w": 4.0 * std::f32::consts::PI.powi(2) * d2 * peak,
                "radius_m": options.light_radius_m,
            })
        })
        .collect();
    json!({
        "width": k.width,
        "height": k.height,
        "camera": {
            "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
            "world_from_camera": matrix(&scene.camera.world_from_camera),
        },
        "ambient": scene.ambient,
        "lights": lights,
        "objects": objects,
        "bin": {
            "parts": bin,
            "material": material_json(&scene.bin.material, false),
            "texture_cell": scene.bin.texture_cell,
            "table_top": -scene.bin.wall_thickness,
            "table_image": scene.background.as_ref().map(|b| json!({
                "path": b.image.path.canonicalize().unwrap_or_else(|_| b.image.path.clone()),
                "size_m": b.size_m,
                "centre_m": b.centre_m,
                "angle": b.angle,
            })),
        },
        "samples": options.samples,
        "denoise": options.denoise,
        "threads": options.threads,
        "exposure_stops": exposure_stops,
        "seed": seed % (1 << 31),
    })
}

/// Renders `scene` with Cycles in a temporary folder under `work`: the RGB image and the object
/// index pass. Blender's own failure (a missing denoiser, a crash) is the error, with its last
/// lines.
pub fn render_cycles(
    scene: &Scene,
    options: &CyclesOptions,
    exposure_stops: f32,
    seed: u64,
    work: &Path,
) -> Result<CyclesRender, SynthError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |error| SynthError::Io { path, error }
    };
    std::fs::create_dir_all(work).map_err(io(work))?;
    let dir = tempfile_dir(work).map_err(io(work))?;
    let result = (|| {
        let script = dir.join("render_scene.py");
        std::fs::write(&script, BLENDER_SCRIPT).map_err(io(&script))?;
        let description = dir.join("scene.json");
        let text = serde_json::to_vec(&scene_description(scene, options, exposure_stops, seed))
            .expect("a scene description serialises");
        std::fs::write(&description, text).map_err(io(&description))?;
        let output = Command::new(blender_command())
            .args(["-b", "--factory-startup", "-noaudio", "-P"])
            .arg(&script)
            .arg("--")
            .arg(&description)
            .arg(&dir)
            .output()
            .map_err(|e| SynthError::InvalidConfig {
                what: "renderer",
                problem: format!(
                    "cycles needs Blender ({e}): install Debian's `blender` package (apt-get install blender) or set DETR_POSE_BLENDER"
                ),
            })?;
        let k = &scene.camera.intrinsics;
        let (width, height) = (k.width as usize, k.height as usize);
        let rgb_path = dir.join("rgb.png");
        let index_path = dir.join("index.u16");
        if !output.status.success() || !rgb_path.exists() || !index_path.exists() {
            let log = format!(
                "{}\n{}",
                String::from_utf8_lossy(&output.stdout),
                String::from_utf8_lossy(&output.stderr)
            );
            let reason = log
                .lines()
                .rfind(|l| l.contains("DETR_POSE_ERROR") || l.contains("Error"))
                .map(|l| l.replace("DETR_POSE_ERROR: ", ""))
                .unwrap_or_else(|| format!("Blender exited with {}", output.status));
            return Err(SynthError::InvalidConfig {
                what: "renderer",
                problem: format!("cycles: {reason}"),
            });
        }
        let image = image::open(&rgb_path)
            .map_err(|e| SynthError::invalid_file(&rgb_path, e))?
            .to_rgb8();
        if (image.width() as usize, image.height() as usize) != (width, height) {
            return Err(SynthError::InvalidConfig {
                what: "renderer",
                problem: format!(
                    "cycles wrote {}x{}, not {width}x{height}",
                    image.width(),
                    image.height()
                ),
            });
        }
        let raw = std::fs::read(&index_path).map_err(io(&index_path))?;
        if raw.len() != 2 * width * height {
            return Err(SynthError::InvalidConfig {
                what: "renderer",
                problem: format!(
                    "cycles' index pass has {} bytes, not {}",
                    raw.len(),
                    2 * width * height
                ),
            });
        }
        let object_index = raw
            .chunks_exact(2)
            .map(|b| u16::from_le_bytes([b[0], b[1]]))
            .collect();
        Ok(CyclesRender {
            rgb: image.into_raw(),
            object_index,
        })
    })();
    let _ = std::fs::remove_dir_all(&dir);
    result
}

/// A fresh folder under `work` for one render (process id and a counter make it unique).
fn tempfile_dir(work: &Path) -> std::io::Result<PathBuf> {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let dir = work.join(format!(".cycles-{}-{n}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    Ok(dir)
}
