//! The user's own objects: `generate --objects-spec objects.toml` (or `.json`).
//!
//! A spec lists classes; each is either a built-in preset (`preset = "bottle"`, with a count
//! `weight`) or a mesh file (OBJ, STL, PLY) with its units, long axis, symmetry, colours, density,
//! collision geometry and weight:
//!
//! ```toml
//! [[class]]
//! name = "mug"
//! mesh = "mug.obj"            # relative to the spec file
//! units = "mm"                # m (default), cm, mm, in; or scale = 0.001
//! axis = "+z"                 # +x -x +y -y +z -z, [x, y, z], or "principal" (default)
//! symmetry = "none"           # the 2-D direction: none (it has a sign) or flip (either end)
//! continuous = false          # unchanged by any turn about the axis (BOP symmetries_continuous)
//! colour = { hue = [0.0, 1.0], saturation = [0.2, 0.9], value = [0.3, 0.95] }
//! specular = [0.1, 0.5]
//! density = 600.0             # kg / m^3
//! label = { share = 0.8, z = [0.2, 0.8] }  # a printed band on 80 % of them, over this share of
//!                             # the length (0 = base), with 0-8 stripes around it, as on bottles
//! collision = "decomposition" # or "hull"
//! weight = 1.0                # share of the objects, relative to the other classes
//! id = 4                      # category id; default: the class's position in the list (1-based)
//! coco_id = 47                # with `--category-ids coco`
//!
//! [[class]]
//! preset = "bottle"           # bottle (id 1), can (2), box (3): the parametric classes
//! weight = 2.0
//! ```
//!
//! Every mesh is read, placed in the object frame ([`model`]) and given its collision geometry once,
//! when the spec loads. A loaded class lives for the rest of the process (its table entry is
//! leaked on purpose): [`crate::ObjectClass`] stays a `Copy` handle, as the built-in classes are.

pub mod mesh_file;
pub mod model;

use std::path::{Path, PathBuf};

use detr_pose_dataset::coco::Symmetry;
use serde::Deserialize;

use crate::error::SynthError;
use crate::scene::ObjectClass;

pub use model::{AxisChoice, Collision, MeshModel};

/// A class read from a mesh file.
pub struct MeshClass {
    /// Category name (annotations.json).
    pub name: String,
    /// Category id under our numbering.
    pub id: u32,
    /// Category id under COCO's numbering (`--category-ids coco` needs it).
    pub coco_id: Option<u32>,
    /// Symmetry of the 2-D direction.
    pub symmetry: Symmetry,
    /// Whether any turn about the long axis leaves the object unchanged.
    pub continuous: bool,
    /// Hue range (turns), saturation and value ranges of the albedo.
    pub colour: ColourRange,
    /// Specular reflectance range.
    pub specular: [f32; 2],
    /// Density, kg / m^3.
    pub density: f32,
    /// A printed band, as the bottles' and cans' labels, when the spec asks for one.
    pub label: Option<LabelSpec>,
    /// The mesh in the object frame.
    pub model: MeshModel,
}

/// `label = { share, z }`: a band of another colour around the long axis on a share of the objects,
/// over a range of the length (fractions from the base), with 0-8 stripes (the built-in labels'
/// draw).
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LabelSpec {
    /// Share of the objects that carry one.
    #[serde(default = "label_share")]
    pub share: f64,
    /// Where the band lies along the length, fractions from the base (z = -L/2) to the top.
    #[serde(default = "label_z")]
    pub z: [f32; 2],
}

fn label_share() -> f64 {
    0.8
}
fn label_z() -> [f32; 2] {
    [0.2, 0.8]
}

impl std::fmt::Debug for MeshClass {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MeshClass")
            .field("name", &self.name)
            .field("id", &self.id)
            .field("model", &self.model)
            .finish()
    }
}

/// A loaded class is its own identity (each is loaded once per spec).
impl PartialEq for MeshClass {
    fn eq(&self, other: &Self) -> bool {
        std::ptr::eq(self, other)
    }
}

impl Eq for MeshClass {}

impl std::hash::Hash for MeshClass {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        std::ptr::hash(self, state);
    }
}

/// Ranges an albedo is drawn from.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColourRange {
    /// Hue, turns (0 = red; wraps).
    #[serde(default = "any_hue")]
    pub hue: [f32; 2],
    /// Saturation in [0, 1].
    #[serde(default = "default_saturation")]
    pub saturation: [f32; 2],
    /// Value in [0, 1].
    #[serde(default = "default_value")]
    pub value: [f32; 2],
}

fn any_hue() -> [f32; 2] {
    [0.0, 1.0]
}
fn default_saturation() -> [f32; 2] {
    [0.1, 0.9]
}
fn default_value() -> [f32; 2] {
    [0.25, 0.95]
}

impl Default for ColourRange {
    fn default() -> Self {
        Self {
            hue: any_hue(),
            saturation: default_saturation(),
            value: default_value(),
        }
    }
}

/// A loaded spec: the classes to draw from and their count weights.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectsSpec {
    /// The spec file.
    pub path: PathBuf,
    /// Classes in the spec's order.
    pub classes: Vec<ObjectClass>,
    /// Relative share of each class.
    pub weights: Vec<f32>,
    /// CRC-32 of the spec's text and of every mesh file it reads, in order: what a resumed or merged
    /// job compares.
    pub digest: u32,
}

/// One `[[class]]` as written.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ClassEntry {
    name: Option<String>,
    preset: Option<String>,
    mesh: Option<PathBuf>,
    units: Option<String>,
    scale: Option<f64>,
    axis: Option<AxisEntry>,
    #[serde(default)]
    symmetry: Option<String>,
    #[serde(default)]
    continuous: bool,
    #[serde(default)]
    colour: ColourRange,
    specular: Option<[f32; 2]>,
    density: Option<f32>,
    #[serde(default)]
    collision: Collision,
    label: Option<LabelSpec>,
    weight: Option<f32>,
    id: Option<u32>,
    coco_id: Option<u32>,
}

/// `axis = "+y"`, `"principal"` or `[x, y, z]`.
#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum AxisEntry {
    Named(String),
    Vector([f64; 3]),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SpecFile {
    #[serde(rename = "class")]
    classes: Vec<ClassEntry>,
}

/// Default density of a mesh class, kg / m^3 (a hollow plastic part).
pub const DEFAULT_DENSITY: f32 = 400.0;

/// Reads and loads the spec at `path`. Every problem is one error naming the spec (or the mesh
/// file) and the class.
pub fn load_spec(path: &Path) -> Result<ObjectsSpec, SynthError> {
    let fail = |problem: String| SynthError::invalid_file(path, problem);
    let text = std::fs::read_to_string(path).map_err(|e| fail(e.to_string()))?;
    let is_json = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("json"));
    let spec: SpecFile = if is_json {
        serde_json::from_str(&text).map_err(|e| fail(e.to_string()))?
    } else {
        toml::from_str(&text).map_err(|e| fail(e.to_string().trim_end().replace('\n', " ")))?
    };
    if spec.classes.is_empty() {
        return Err(fail("no [[class]] listed".to_string()));
    }
    let folder = path.parent().unwrap_or(Path::new("."));
    let mut digest = crc32fast::Hasher::new();
    digest.update(text.as_bytes());
    let mut classes = Vec::new();
    let mut weights = Vec::new();
    for (position, entry) in spec.classes.into_iter().enumerate() {
        let label = entry
            .name
            .clone()
            .or(entry.preset.clone())
            .unwrap_or_else(|| format!("class {}", position + 1));
        let in_class = |problem: String| fail(format!("[[class]] {label}: {problem}"));
        let weight = entry.weight.unwrap_or(1.0);
        if !(weight.is_finite() && weight > 0.0) {
            return Err(in_class(format!(
                "weight {weight} must be a positive number"
            )));
        }
        let class = match (&entry.preset, &entry.mesh) {
            (Some(_), Some(_)) => {
                return Err(in_class(
                    "give either `preset` or `mesh`, not both".to_string(),
                ));
            }
            (None, None) => return Err(in_class("give `preset` or `mesh`".to_string())),
            (Some(preset), None) => preset_class(preset, &entry).map_err(in_class)?,
            (None, Some(mesh)) => {
                let mesh_path = folder.join(mesh);
                let bytes = std::fs::read(&mesh_path).map_err(|e| {
                    SynthError::invalid_file(
                        &mesh_path,
                        format!("{e} (mesh of [[class]] {label} in {})", path.display()),
                    )
                })?;
                digest.update(&bytes);
                let class = mesh_class(entry, position, &mesh_path).map_err(|problem| {
                    SynthError::invalid_file(
                        &mesh_path,
                        format!("{problem} ([[class]] {label} in {})", path.display()),
                    )
                })?;
                ObjectClass::Mesh(Box::leak(Box::new(class)))
            }
        };
        classes.push(class);
        weights.push(weight);
    }
    check_unique(&classes).map_err(fail)?;
    Ok(ObjectsSpec {
        path: path.to_path_buf(),
        classes,
        weights,
        digest: digest.finalize(),
    })
}

/// A built-in class named by `preset`; only `weight` may go with it.
fn preset_class(preset: &str, entry: &ClassEntry) -> Result<ObjectClass, String> {
    let class = ObjectClass::from_name(preset).ok_or_else(|| {
        let known: Vec<&str> = ObjectClass::ALL.iter().map(|c| c.name()).collect();
        format!("unknown preset '{preset}' (known: {})", known.join(", "))
    })?;
    let extra = [
        ("name", entry.name.is_some()),
        ("units", entry.units.is_some()),
        ("scale", entry.scale.is_some()),
        ("axis", entry.axis.is_some()),
        ("symmetry", entry.symmetry.is_some()),
        ("specular", entry.specular.is_some()),
        ("density", entry.density.is_some()),
        ("id", entry.id.is_some()),
        ("coco_id", entry.coco_id.is_some()),
        ("label", entry.label.is_some()),
    ];
    if let Some((key, _)) = extra.iter().find(|(_, given)| *given) {
        return Err(format!(
            "a preset takes only `weight`; `{key}` belongs to mesh classes"
        ));
    }
    Ok(class)
}

/// Metres per unit of `units`.
fn metres_per_unit(units: &str) -> Result<f64, String> {
    match units {
        "m" => Ok(1.0),
        "cm" => Ok(0.01),
        "mm" => Ok(0.001),
        "in" => Ok(0.0254),
        other => Err(format!("unknown units '{other}' (m, cm, mm or in)")),
    }
}

/// A mesh class from its entry (the `position`-th of the spec).
fn mesh_class(entry: ClassEntry, position: usize, mesh_path: &Path) -> Result<MeshClass, String> {
    let name = entry.name.clone().ok_or("a mesh class needs a `name`")?;
    if name.is_empty() || ObjectClass::from_name(&name).is_some() {
        return Err(format!(
            "name '{name}' is empty or a preset's (use `preset = \"{name}\"` for the built-in class)"
        ));
    }
    let scale = match (entry.scale, &entry.units) {
        (Some(_), Some(_)) => return Err("give `units` or `scale`, not both".to_string()),
        (Some(scale), None) => scale,
        (None, Some(units)) => metres_per_unit(units)?,
        (None, None) => 1.0,
    };
    let axis = match &entry.axis {
        None => AxisChoice::Principal,
        Some(AxisEntry::Vector(v)) => AxisChoice::Given(*v),
        Some(AxisEntry::Named(n)) => match n.as_str() {
            "principal" => AxisChoice::Principal,
            "+x" | "x" => AxisChoice::Given([1.0, 0.0, 0.0]),
            "-x" => AxisChoice::Given([-1.0, 0.0, 0.0]),
            "+y" | "y" => AxisChoice::Given([0.0, 1.0, 0.0]),
            "-y" => AxisChoice::Given([0.0, -1.0, 0.0]),
            "+z" | "z" => AxisChoice::Given([0.0, 0.0, 1.0]),
            "-z" => AxisChoice::Given([0.0, 0.0, -1.0]),
            other => {
                return Err(format!(
                    "unknown axis '{other}' (+x, -x, +y, -y, +z, -z, principal or [x, y, z])"
                ));
            }
        },
    };
    let symmetry = match entry.symmetry.as_deref() {
        None | Some("none") => Symmetry::None,
        Some("flip") => Symmetry::Flip,
        Some(other) => return Err(format!("unknown symmetry '{other}' (none or flip)")),
    };
    let ranges = [
        ("colour.hue", entry.colour.hue, -1.0, 2.0),
        ("colour.saturation", entry.colour.saturation, 0.0, 1.0),
        ("colour.value", entry.colour.value, 0.0, 1.0),
        ("specular", entry.specular.unwrap_or([0.1, 0.5]), 0.0, 1.0),
    ];
    for (key, range, min, max) in ranges {
        crate::look::check_range(key, range, min, max)?;
    }
    if let Some(label) = &entry.label {
        let [low, high] = label.z;
        if !((0.0..=1.0).contains(&label.share) && 0.0 <= low && low < high && high <= 1.0) {
            return Err(format!(
                "label: share {} must be within [0, 1] and z [{low}, {high}] an increasing range within [0, 1]",
                label.share
            ));
        }
    }
    let density = entry.density.unwrap_or(DEFAULT_DENSITY);
    if !(density.is_finite() && density > 0.0) {
        return Err(format!("density {density} must be a positive number"));
    }
    let raw = mesh_file::read_mesh(mesh_path)?;
    let model = model::build_model(&raw, mesh_path.to_path_buf(), scale, axis, entry.collision)?;
    let largest = 2.0 * model.half_extents.iter().fold(0.0f32, |m, &h| m.max(h));
    if !(0.005..=0.6).contains(&largest) {
        return Err(format!(
            "the object is {largest:.4} m long after scaling: expected 0.005 to 0.6 m for a bin (check `units`)"
        ));
    }
    Ok(MeshClass {
        name,
        id: entry.id.unwrap_or(position as u32 + 1),
        coco_id: entry.coco_id,
        symmetry,
        continuous: entry.continuous,
        colour: entry.colour,
        specular: entry.specular.unwrap_or([0.1, 0.5]),
        density,
        label: entry.label,
        model,
    })
}

/// No two classes with the same name or category id.
fn check_unique(classes: &[ObjectClass]) -> Result<(), String> {
    for (i, a) in classes.iter().enumerate() {
        for b in &classes[..i] {
            if a.name() == b.name() {
                return Err(format!("class '{}' is listed twice", a.name()));
            }
            if a.category_id() == b.category_id() {
                return Err(format!(
                    "classes '{}' and '{}' have the same id {} (give `id`)",
                    b.name(),
                    a.name(),
                    a.category_id()
                ));
            }
        }
    }
    Ok(())
}
