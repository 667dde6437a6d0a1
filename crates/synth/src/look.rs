//! Domain randomisation as configuration (`generate --look look.toml`): the ranges the sampler draws
//! the lights, the camera and the bin from. Every default is the sampler's own constant, and the
//! draws are the same in number and order, so a look file of defaults (or none) makes the same images
//! byte for byte; a range changes only the values its draws map to.
//!
//! ```toml
//! [lights]
//! count = [1, 3]              # lights per image (default [1, 2]: one or two, even odds)
//! first_intensity = [0.7, 1.1]
//! other_intensity = [0.3, 0.6]
//! height_m = [0.8, 1.8]       # above the floor
//! spread = 1.3                # how far out, in bin half sizes
//! tint_min = 0.8              # each channel of the tint in [tint_min, 1] (1 = white)
//! ambient = [0.05, 0.2]
//!
//! [camera]
//! distance_m = [0.9, 1.6]
//! tilt_deg = [0.0, 25.0]      # from vertical
//! fill = [0.80, 0.95]         # share of the image the floor spans
//! target_jitter = 0.05        # aim point, in bin half sizes
//!
//! [bin]
//! saturation = [0.0, 0.7]
//! value = [0.15, 0.8]
//! specular = [0.0, 0.2]
//! checker_share = 0.6         # bins with a checker floor
//! checker_cell_m = [0.02, 0.08]
//!
//! [background]
//! images = "backgrounds/"     # PNG / JPEG files (relative to this file): the table under the bin
//! size_m = [1.5, 3.0]         # side of the square each image covers, metres
//! ```
//!
//! With background images, each scene lays one of them (sorted by name, drawn per image from a
//! stream of its own, so nothing else about the scene changes) flat on the table, turned and moved
//! at random; both renderers draw it (crates/synth/src/render/shading.rs, the Cycles script).
//!
//! Exposure, blur and sensor noise are flags of their own (`--exposure-stops`, `--blur-px`,
//! `--rgb-noise`); object colours belong to the classes (the objects spec's `colour`).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::SynthError;

/// The ranges of one look; `Default` is the sampler's own.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Look {
    /// Lights and the ambient term.
    pub lights: LightLook,
    /// Where the camera stands.
    pub camera: CameraLook,
    /// The bin's colour, gloss and floor texture.
    pub bin: BinLook,
    /// Images on the table under the bin.
    pub background: BackgroundLook,
}

/// Background images: a folder, and the size each image covers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BackgroundLook {
    /// Folder of PNG / JPEG images (relative to the look file); none = the grey checker table.
    pub images: Option<std::path::PathBuf>,
    /// Side of the square each image covers on the table, metres.
    pub size_m: [f32; 2],
    /// The folder's images, loaded by [`load_look`] (sorted by name); not part of the file.
    #[serde(skip)]
    pub loaded: Vec<std::sync::Arc<BackgroundImage>>,
    /// CRC-32 of the images' bytes in order (generate.json records it, so a resume sees the same).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub crc32: Option<u32>,
}

impl Default for BackgroundLook {
    fn default() -> Self {
        Self {
            images: None,
            size_m: [1.5, 3.0],
            loaded: Default::default(),
            crc32: None,
        }
    }
}

/// One background image in linear RGB.
#[derive(Clone, PartialEq)]
pub struct BackgroundImage {
    /// The file.
    pub path: std::path::PathBuf,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// Linear RGB, row-major from the top row.
    pub linear: Vec<[f32; 3]>,
}

impl std::fmt::Debug for BackgroundImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "BackgroundImage({}, {}x{})",
            self.path.display(),
            self.width,
            self.height
        )
    }
}

impl BackgroundImage {
    /// The colour at texture coordinates (u, v) in [0, 1)^2 (u along the image's width, v up from
    /// its bottom row), nearest texel; `None` outside.
    pub fn at(&self, u: f32, v: f32) -> Option<[f32; 3]> {
        if !(0.0..1.0).contains(&u) || !(0.0..1.0).contains(&v) {
            return None;
        }
        let column = ((u * self.width as f32) as u32).min(self.width - 1);
        let row = (((1.0 - v) * self.height as f32) as u32).min(self.height - 1);
        Some(self.linear[(row * self.width + column) as usize])
    }
}

/// Light ranges.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LightLook {
    /// Lights per image, inclusive; `[1, 2]` draws one or two at even odds (one draw, as always).
    pub count: [u32; 2],
    /// Intensity of the first light.
    pub first_intensity: [f32; 2],
    /// Intensity of every other light.
    pub other_intensity: [f32; 2],
    /// Height above the floor, metres.
    pub height_m: [f32; 2],
    /// How far out over the bin, in its half sizes.
    pub spread: f32,
    /// Lowest value of each tint channel (1 = white light only).
    pub tint_min: f32,
    /// Ambient level.
    pub ambient: [f32; 2],
}

impl Default for LightLook {
    fn default() -> Self {
        Self {
            count: [1, 2],
            first_intensity: [0.7, 1.1],
            other_intensity: [0.3, 0.6],
            height_m: [0.8, 1.8],
            spread: 1.3,
            tint_min: 0.8,
            ambient: [0.05, 0.2],
        }
    }
}

/// Camera ranges.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraLook {
    /// Distance from the aim point, metres.
    pub distance_m: [f32; 2],
    /// Tilt from vertical, degrees.
    pub tilt_deg: [f32; 2],
    /// Share of the image the floor's projection spans in its limiting direction.
    pub fill: [f32; 2],
    /// Aim point's offset from the floor centre, in bin half sizes.
    pub target_jitter: f32,
}

impl Default for CameraLook {
    fn default() -> Self {
        Self {
            distance_m: [0.9, 1.6],
            tilt_deg: [0.0, 25.0],
            fill: [0.80, 0.95],
            target_jitter: 0.05,
        }
    }
}

/// Bin ranges.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BinLook {
    /// Saturation of its colour.
    pub saturation: [f32; 2],
    /// Value of its colour.
    pub value: [f32; 2],
    /// Specular reflectance.
    pub specular: [f32; 2],
    /// Share of bins with a checker floor.
    pub checker_share: f64,
    /// Checker cell size, metres.
    pub checker_cell_m: [f32; 2],
}

impl Default for BinLook {
    fn default() -> Self {
        Self {
            saturation: [0.0, 0.7],
            value: [0.15, 0.8],
            specular: [0.0, 0.2],
            checker_share: 0.6,
            checker_cell_m: [0.02, 0.08],
        }
    }
}

impl Look {
    /// Whether this is the sampler's own look (for `skip_serializing_if`).
    pub fn is_default(&self) -> bool {
        *self == Look::default()
    }

    /// Every range increasing and within its bounds; the error names the key.
    pub fn validate(&self) -> Result<(), String> {
        let ranges: [(&str, [f32; 2], f32, f32); 12] = [
            ("background.size_m", self.background.size_m, 0.1, 100.0),
            (
                "lights.first_intensity",
                self.lights.first_intensity,
                0.0,
                10.0,
            ),
            (
                "lights.other_intensity",
                self.lights.other_intensity,
                0.0,
                10.0,
            ),
            ("lights.height_m", self.lights.height_m, 0.3, 10.0),
            ("lights.ambient", self.lights.ambient, 0.0, 2.0),
            ("camera.distance_m", self.camera.distance_m, 0.3, 10.0),
            ("camera.tilt_deg", self.camera.tilt_deg, 0.0, 60.0),
            ("camera.fill", self.camera.fill, 0.1, 1.0),
            ("bin.saturation", self.bin.saturation, 0.0, 1.0),
            ("bin.value", self.bin.value, 0.0, 1.0),
            ("bin.specular", self.bin.specular, 0.0, 1.0),
            ("bin.checker_cell_m", self.bin.checker_cell_m, 0.001, 1.0),
        ];
        for (key, range, min, max) in ranges {
            check_range(key, range, min, max)?;
        }
        let [a, b] = self.lights.count;
        if !(1 <= a && a <= b && b <= 8) {
            return Err(format!(
                "lights.count [{a}, {b}] must be increasing within [1, 8]"
            ));
        }
        if !(0.0..=1.0).contains(&self.lights.tint_min) {
            return Err(format!(
                "lights.tint_min {} must be within [0, 1]",
                self.lights.tint_min
            ));
        }
        if !(0.0..=5.0).contains(&self.lights.spread) {
            return Err(format!(
                "lights.spread {} must be within [0, 5]",
                self.lights.spread
            ));
        }
        if !(0.0..=1.0).contains(&self.camera.target_jitter) {
            return Err(format!(
                "camera.target_jitter {} must be within [0, 1]",
                self.camera.target_jitter
            ));
        }
        if !(0.0..=1.0).contains(&self.bin.checker_share) {
            return Err(format!(
                "bin.checker_share {} must be within [0, 1]",
                self.bin.checker_share
            ));
        }
        Ok(())
    }
}

/// `[low, high]` of the setting `key` is finite, increasing and within `[min, max]`; the error names
/// the key (the look file's ranges and the objects spec's).
pub(crate) fn check_range(
    key: &str,
    [low, high]: [f32; 2],
    min: f32,
    max: f32,
) -> Result<(), String> {
    if low.is_finite() && high.is_finite() && min <= low && low <= high && high <= max {
        Ok(())
    } else {
        Err(format!(
            "{key} [{low}, {high}] must be an increasing range within [{min}, {max}]"
        ))
    }
}

/// Reads a look file (TOML); one error naming the file and the key.
pub fn load_look(path: &Path) -> Result<Look, SynthError> {
    let fail = |problem: String| SynthError::invalid_file(path, problem);
    let text = std::fs::read_to_string(path).map_err(|e| fail(e.to_string()))?;
    let mut look: Look =
        toml::from_str(&text).map_err(|e| fail(e.to_string().trim_end().replace('\n', " ")))?;
    look.validate().map_err(fail)?;
    if let Some(folder) = look.background.images.clone() {
        let folder = path.parent().unwrap_or(Path::new(".")).join(folder);
        let (images, crc32) = load_backgrounds(&folder)?;
        look.background.images = Some(folder);
        look.background.loaded = images.into_iter().map(std::sync::Arc::new).collect();
        look.background.crc32 = Some(crc32);
    }
    Ok(look)
}

/// The PNG and JPEG files of `folder`, sorted by name, in linear RGB; and the CRC-32 of their bytes.
fn load_backgrounds(folder: &Path) -> Result<(Vec<BackgroundImage>, u32), SynthError> {
    let entries = std::fs::read_dir(folder)
        .map_err(|e| SynthError::invalid_file(folder, format!("background images: {e}")))?;
    let mut paths: Vec<std::path::PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg"))
        })
        .collect();
    paths.sort();
    if paths.is_empty() {
        return Err(SynthError::invalid_file(
            folder,
            "no PNG or JPEG background images in the folder".to_string(),
        ));
    }
    let mut crc = crc32fast::Hasher::new();
    let mut images = Vec::new();
    for path in paths {
        let bytes =
            std::fs::read(&path).map_err(|e| SynthError::invalid_file(&path, e.to_string()))?;
        crc.update(&bytes);
        let rgb = image::load_from_memory(&bytes)
            .map_err(|e| SynthError::invalid_file(&path, format!("not a readable image: {e}")))?
            .to_rgb8();
        images.push(BackgroundImage {
            path: path.clone(),
            width: rgb.width(),
            height: rgb.height(),
            linear: rgb
                .pixels()
                .map(|p| p.0.map(crate::render::srgb_to_linear))
                .collect(),
        });
    }
    Ok((images, crc.finalize()))
}
