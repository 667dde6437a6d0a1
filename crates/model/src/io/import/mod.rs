//! Loading weights into [`DetrPose`] from the checkpoint kinds of docs/design.md ("Checkpoint kinds"): our own checkpoint, the
//! official facebookresearch/detr `.pth` and a Hugging Face `DetrForObjectDetection` (folder or its
//! `model.safetensors`).
//!
//! For a foreign file the architecture is inferred from the tensors (blocks per stage from the
//! `layerN.M` keys, widths, d_model, ffn, layer counts, queries and classes from shapes; heads from
//! Hugging Face's config.json, else DETR's 8). The fine-tuning rules: a class head whose size differs
//! from the requested class count is initialised afresh, as are rotation / visibility heads the file
//! lacks; anything else missing or of the wrong shape is a [`ModelError`] naming the file, the tensor
//! and both shapes. What was loaded, initialised and left unused is returned as a [`LoadReport`].

pub mod efficientnet;
pub mod huggingface;
pub mod keys;
pub mod pytorch;
pub mod targets;

use std::collections::{BTreeMap, BTreeSet};
use std::io::Read;
use std::path::{Path, PathBuf};

use burn::prelude::*;
use burn::store::ModuleSnapshot;
use burn::store::burn_pack::Tensor as PackTensor;
use burn::tensor::{Bytes, DType};

use crate::config::{BackboneConfig, DetrPoseConfig, ResNetConfig};
use crate::error::ModelError;
use crate::io::checkpoint;
use crate::nn::detr::DetrPose;
use keys::{Layout, Naming, SourceRef, source_ref};

/// The kinds of weight file [`load_model`] reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CheckpointKind {
    /// This project's checkpoint (safetensors + config in the metadata).
    Own,
    /// facebookresearch/detr `.pth` (`{"model": state_dict}`).
    OfficialPth,
    /// Hugging Face folder (config.json + model.safetensors).
    HuggingFaceFolder,
    /// Hugging Face `model.safetensors` alone.
    HuggingFaceSafetensors,
}

/// What the caller wants from the loaded model; `None` = as the file has it.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LoadRequest {
    /// Class count (class head `num_classes + 1`); a different count than the file's gives a fresh
    /// class head.
    pub num_classes: Option<usize>,
    /// Whether the model gets a rotation head (fresh if the file lacks it). `None`: as the file.
    pub with_rotation: Option<bool>,
    /// Whether the model gets a visibility head (fresh if the file lacks it). `None`: as the file.
    pub with_visibility: Option<bool>,
    /// Attention heads for files that do not record them (`.pth`, a lone model.safetensors); default 8.
    pub heads: Option<usize>,
    /// Dropout for training; `None`: the file's config (DETR 0.1 for foreign files).
    pub dropout: Option<f64>,
    /// Lattice of the rotation head on pixels (`DetrPoseConfig::rotation_roi_grid`; a change from
    /// the file's gives a fresh rotation head); applied to EfficientNet-Lite models only, `None`:
    /// as the file.
    pub rotation_roi_grid: Option<usize>,
    /// Query denoising for training (`DetrPoseConfig::denoising`; with it on, a file without the
    /// denoising label embedding gets a fresh one); `None`: as the file.
    pub denoising: Option<crate::config::DenoisingConfig>,
    /// The polarity head (`DetrPoseConfig::polarity_head`; fresh when the file lacks it), applied to
    /// models with the rotation head on pixels only; `None`: as the file.
    pub polarity_head: Option<bool>,
    /// The class head on pixels (`DetrPoseConfig::class_on_pixels`; fresh, a zero correction, when
    /// the file lacks it), applied to models with the rotation head on pixels and query selection
    /// only; `None`: as the file.
    pub class_on_pixels: Option<bool>,
    /// The axis lattice (`DetrPoseConfig::axis_lattice`; fresh, a zero correction, when the file
    /// lacks it), applied to models with the rotation head on pixels only; `None`: as the file.
    pub axis_lattice: Option<bool>,
    /// Deformable cross-attention's points per head and level (`DetrPoseConfig::deformable_points`;
    /// 0 = DETR's attention), applied to models with query selection and the rotation head on
    /// pixels only. A file trained with DETR's attention gives each layer's deformable attention
    /// that attention's value and output projections and fresh offsets and weights
    /// (`warm_start_key` in this file); `None`: as the file.
    pub deformable_points: Option<usize>,
    /// Queries taken from the stride-8 map (`DetrPoseConfig::fine_queries`; a file without its
    /// projection gets a fresh one, zero, so its cells start as their parent tokens); `None`: as the
    /// file.
    pub fine_queries: Option<usize>,
    /// The stride-8 cells' suppression IoU (`DetrPoseConfig::fine_nms_iou`; no tensors); `None`:
    /// as the file.
    pub fine_nms_iou: Option<f32>,
    /// The stride-16 tokens' suppression IoU among themselves (`DetrPoseConfig::token_nms_iou`;
    /// no tensors); `None`: as the file.
    pub token_nms_iou: Option<f32>,
    /// The visibility head's activation (`DetrPoseConfig::visibility_activation`; no parameter
    /// changes, only what the output goes through); `None`: as the file.
    pub visibility_activation: Option<crate::config::VisibilityActivation>,
    /// Object queries (`DetrPoseConfig::queries`); a count other than the file's resizes the learnt
    /// query content `query_embed` (see [`resize_rows`]); `None`: as the file.
    pub queries: Option<usize>,
    /// Seed of the freshly initialised parts.
    pub seed: u64,
}

/// What a load did, by parameter.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LoadReport {
    /// The file's kind.
    pub kind: Option<CheckpointKind>,
    /// Model parameters (our paths) filled from the file.
    pub loaded: Vec<String>,
    /// Model parameters initialised afresh (new class head, pose heads the file lacks).
    pub initialised: Vec<String>,
    /// Keys of the file that no parameter used.
    pub unused: Vec<String>,
    /// Parameters filled from the file with another row count (`query_embed.weight` when the request
    /// changes the query count); also listed in `loaded`.
    pub resized: Vec<String>,
}

/// A tensor read from a file, as f32, in the file's layout.
#[derive(Clone, Debug, PartialEq)]
pub struct SourceTensor {
    /// Shape in the file.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

/// All tensors of a file by key, with the file's path for error messages.
#[derive(Clone, Debug)]
pub struct Source {
    /// The file.
    pub path: PathBuf,
    /// Tensors by key.
    pub tensors: BTreeMap<String, SourceTensor>,
}

impl Source {
    /// Refuses a file with a NaN or infinite value in any tensor, naming the first such tensor (in
    /// key order) and how many of its values are affected.
    pub fn check_finite(&self) -> Result<(), ModelError> {
        for (key, tensor) in &self.tensors {
            let mut bad = tensor
                .data
                .iter()
                .enumerate()
                .filter(|(_, v)| !v.is_finite());
            if let Some((first, _)) = bad.next() {
                return Err(ModelError::NonFinite {
                    path: self.path.clone(),
                    key: key.clone(),
                    count: 1 + bad.count(),
                    first,
                });
            }
        }
        Ok(())
    }

    fn shape(&self, key: &str, target: &str) -> Result<&[usize], ModelError> {
        self.tensors
            .get(key)
            .map(|t| t.shape.as_slice())
            .ok_or_else(|| ModelError::MissingTensor {
                path: self.path.clone(),
                key: key.to_string(),
                target: target.to_string(),
            })
    }

    fn key(&self, naming: Naming, path: &str, rank: usize) -> String {
        source_ref(naming, path, rank)
            .map(|r| r.key)
            .unwrap_or_else(|| path.to_string())
    }

    /// Dimension `dim` of the tensor holding our parameter `path`.
    fn dim(
        &self,
        naming: Naming,
        path: &str,
        rank: usize,
        dim: usize,
    ) -> Result<usize, ModelError> {
        let key = self.key(naming, path, rank);
        let shape = self.shape(&key, path)?;
        shape
            .get(dim)
            .copied()
            .ok_or_else(|| ModelError::Architecture {
                path: self.path.clone(),
                reason: format!("tensor `{key}` has shape {shape:?}, expected rank {rank}"),
            })
    }

    fn has(&self, naming: Naming, path: &str, rank: usize) -> bool {
        self.tensors.contains_key(&self.key(naming, path, rank))
    }
}

/// Converts little-endian bytes of `dtype` to f32; `None` for non-float dtypes.
pub(crate) fn floats_from_bytes(bytes: &[u8], dtype: DType) -> Option<Vec<f32>> {
    let words = |n: usize| bytes.chunks_exact(n);
    Some(match dtype {
        DType::F32 => words(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        DType::F64 => words(8)
            .map(|c| {
                let mut b = [0u8; 8];
                b.copy_from_slice(c);
                f64::from_le_bytes(b) as f32
            })
            .collect(),
        DType::F16 => words(2)
            .map(|c| burn::tensor::f16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32())
            .collect(),
        DType::BF16 => words(2)
            .map(|c| burn::tensor::bf16::from_bits(u16::from_le_bytes([c[0], c[1]])).to_f32())
            .collect(),
        _ => return None,
    })
}

/// Sniffs the kind of `path`: a folder is a Hugging Face folder; a zip / pickle file a `.pth`; a
/// safetensors file ours when its metadata says so, else Hugging Face's.
pub fn sniff(path: &Path) -> Result<CheckpointKind, ModelError> {
    let io = |source| ModelError::Io {
        path: path.to_path_buf(),
        error: source,
    };
    if path.is_dir() {
        return Ok(CheckpointKind::HuggingFaceFolder);
    }
    let mut head = [0u8; 8];
    let mut file = std::fs::File::open(path).map_err(io)?;
    let n = file.read(&mut head).map_err(io)?;
    if n >= 4 && &head[..4] == b"PK\x03\x04" || n >= 2 && head[0] == 0x80 {
        return Ok(CheckpointKind::OfficialPth);
    }
    if n == 8 {
        let header_len = u64::from_le_bytes(head);
        let mut brace = [0u8; 1];
        if header_len > 1 && file.read(&mut brace).map_err(io)? == 1 && brace[0] == b'{' {
            return Ok(if checkpoint::is_own_checkpoint(path)? {
                CheckpointKind::Own
            } else {
                CheckpointKind::HuggingFaceSafetensors
            });
        }
    }
    Err(ModelError::NotACheckpoint {
        path: path.to_path_buf(),
        reason: "neither safetensors, a PyTorch .pth nor a Hugging Face folder".to_string(),
    })
}

/// Loads any checkpoint kind (see [`sniff`]), building the architecture the file implies, adjusted
/// by `request` (fresh class head / pose heads as the fine-tuning rules say). Returns the model on
/// `device`, its config and what was loaded. Seeds `device` with `request.seed` before building, so
/// the fresh parts are reproducible.
pub fn load_model(
    path: &Path,
    request: &LoadRequest,
    device: &Device,
) -> Result<(DetrPose, DetrPoseConfig, LoadReport), ModelError> {
    let kind = sniff(path)?;
    let (source, naming, config, file_classes, heads_in_file) = match kind {
        CheckpointKind::Own => {
            let (source, config) = checkpoint::read_checkpoint(path)?;
            let classes = config.num_classes;
            let heads = (config.with_rotation, config.with_visibility);
            (source, Naming::Own, config, classes, heads)
        }
        CheckpointKind::OfficialPth => {
            let source = pytorch::read_pth(path)?;
            let heads = request.heads.unwrap_or(8);
            let config = infer_config(&source, Naming::Official, heads)?;
            let classes = config.num_classes;
            (source, Naming::Official, config, classes, (false, false))
        }
        CheckpointKind::HuggingFaceFolder | CheckpointKind::HuggingFaceSafetensors => {
            let (source, naming, file_heads) = huggingface::read(path)?;
            let heads = request.heads.or(file_heads).unwrap_or(8);
            let config = infer_config(&source, naming, heads)?;
            let classes = config.num_classes;
            (source, naming, config, classes, (false, false))
        }
    };
    let file = FileContents {
        kind,
        source,
        naming,
        config,
        file_classes,
        heads_in_file,
    };
    build(path, file, request, device)
}

/// [`load_model`] of our own checkpoint held in memory (a model embedded in the binary); `name`
/// stands for the file in errors and reports.
pub fn load_own_bytes(
    bytes: &[u8],
    name: &Path,
    request: &LoadRequest,
    device: &Device,
) -> Result<(DetrPose, DetrPoseConfig, LoadReport), ModelError> {
    let (source, config) = checkpoint::read_checkpoint_bytes(bytes, name)?;
    let file = FileContents {
        kind: CheckpointKind::Own,
        source,
        naming: Naming::Own,
        file_classes: config.num_classes,
        heads_in_file: (config.with_rotation, config.with_visibility),
        config,
    };
    build(name, file, request, device)
}

/// What a weight file holds, read but not yet applied.
struct FileContents {
    kind: CheckpointKind,
    source: Source,
    naming: Naming,
    config: DetrPoseConfig,
    file_classes: usize,
    heads_in_file: (bool, bool),
}

/// Builds the network `file` implies, adjusted by `request`, and fills it.
fn build(
    path: &Path,
    file: FileContents,
    request: &LoadRequest,
    device: &Device,
) -> Result<(DetrPose, DetrPoseConfig, LoadReport), ModelError> {
    let FileContents {
        kind,
        source,
        naming,
        mut config,
        file_classes,
        heads_in_file,
    } = file;
    source.check_finite()?;
    let file_queries = QueryLayout::of(&config);
    if let Some(classes) = request.num_classes {
        config.num_classes = classes;
    }
    config.with_rotation = request.with_rotation.unwrap_or(heads_in_file.0);
    config.with_visibility = request.with_visibility.unwrap_or(heads_in_file.1);
    if let Some(dropout) = request.dropout {
        config.dropout = dropout;
    }
    if let (Some(grid), BackboneConfig::EfficientNetLite(_)) =
        (request.rotation_roi_grid, &config.backbone)
    {
        config.rotation_roi_grid = grid;
    }
    if let Some(denoising) = request.denoising {
        config.denoising = denoising;
    }
    if let Some(polarity) = request.polarity_head {
        config.polarity_head = polarity && config.rotation_roi_grid > 0;
    }
    if let Some(fine) = request.fine_queries {
        config.fine_queries = fine;
    }
    if let Some(iou) = request.fine_nms_iou {
        config.fine_nms_iou = Some(iou);
    }
    if let Some(iou) = request.token_nms_iou {
        config.token_nms_iou = Some(iou);
    }
    if let Some(on) = request.axis_lattice {
        config.axis_lattice = on && config.rotation_roi_grid > 0;
    }
    if let Some(points) = request.deformable_points {
        config.deformable_points = if config.rotation_roi_grid > 0 && config.query_selection {
            points
        } else {
            0
        };
    }
    if let Some(on) = request.class_on_pixels {
        config.class_on_pixels = on && config.rotation_roi_grid > 0 && config.query_selection;
    }
    if let Some(activation) = request.visibility_activation {
        config.visibility_activation = activation;
    }
    if let Some(queries) = request.queries.filter(|&q| q != config.queries) {
        if !config.query_selection {
            return Err(ModelError::Architecture {
                path: path.to_path_buf(),
                reason: format!(
                    "{} queries asked of a model with {}: changing the count needs query selection \
                     (there the learnt rows are contents in rank order; DETR's are positions, and \
                     repeating them would give duplicate queries)",
                    queries, config.queries
                ),
            });
        }
        config.queries = queries;
    }
    config
        .validate()
        .map_err(|reason| ModelError::Architecture {
            path: path.to_path_buf(),
            reason,
        })?;
    device.seed(request.seed);
    let mut model = config.init(device);
    let fresh_class_head = config.num_classes != file_classes;
    let resize_queries = (request.queries.is_some() && config.query_selection)
        .then(|| (file_queries, QueryLayout::of(&config)));
    let mut report = apply_source(
        &mut model,
        &source,
        naming,
        fresh_class_head,
        resize_queries,
    )?;
    report.kind = Some(kind);
    Ok((model, config, report))
}

/// Infers the network of a DETR-layout file (official or Hugging Face names).
pub fn infer_config(
    source: &Source,
    naming: Naming,
    heads: usize,
) -> Result<DetrPoseConfig, ModelError> {
    let stem_width = source.dim(naming, "backbone.conv1.weight", 4, 0)?;
    let mut depths = [0usize; 4];
    let mut widths = [0usize; 4];
    let mut expansion = 0;
    for stage in 0..4 {
        let block = |i: usize, part: &str| format!("backbone.layer{}.{i}.{part}", stage + 1);
        while source.has(naming, &block(depths[stage], "conv1.weight"), 4) {
            depths[stage] += 1;
        }
        if depths[stage] == 0 {
            let key = source.key(naming, &block(0, "conv1.weight"), 4);
            return Err(ModelError::MissingTensor {
                path: source.path.clone(),
                key,
                target: block(0, "conv1.weight"),
            });
        }
        widths[stage] = source.dim(naming, &block(0, "conv1.weight"), 4, 0)?;
        let out = source.dim(naming, &block(0, "conv3.weight"), 4, 0)?;
        expansion = out / widths[stage];
    }
    let count = |stack: &str| {
        (0..)
            .take_while(|i| {
                source.has(
                    naming,
                    &format!("transformer.{stack}.layers.{i}.linear1.weight"),
                    2,
                )
            })
            .count()
    };
    let encoder_layers = count("encoder");
    let decoder_layers = count("decoder");
    let d_model = source.dim(naming, "input_proj.weight", 4, 0)?;
    // PyTorch Linear weights are [out, in].
    let ffn = source.dim(naming, "transformer.decoder.layers.0.linear1.weight", 2, 0)?;
    let queries = source.dim(naming, "query_embed.weight", 2, 0)?;
    let classes_plus_one = source.dim(naming, "class_embed.weight", 2, 0)?;
    let config = DetrPoseConfig {
        backbone: BackboneConfig::ResNet(ResNetConfig {
            stem_width,
            depths,
            widths,
            expansion,
        }),
        d_model,
        heads,
        encoder_layers,
        decoder_layers,
        ffn,
        queries,
        num_classes: classes_plus_one.saturating_sub(1),
        with_rotation: false,
        with_visibility: false,
        ..DetrPoseConfig::r50()
    };
    config
        .validate()
        .map_err(|reason| ModelError::Architecture {
            path: source.path.clone(),
            reason,
        })?;
    Ok(config)
}

/// The stored shape a parameter of burn shape `target` has in the file under `layout`.
fn stored_shape(target: &[usize], layout: Layout) -> Vec<usize> {
    match (layout, target) {
        (Layout::Same, _) => target.to_vec(),
        (Layout::Transposed, [a, b]) => vec![*b, *a],
        (Layout::InProj(_), [d_in, d]) => vec![3 * d, *d_in],
        (Layout::InProj(_), [d]) => vec![3 * d],
        _ => target.to_vec(),
    }
}

/// The parameter's values (burn layout) from a stored tensor already checked to have
/// [`stored_shape`].
fn convert(tensor: &SourceTensor, target: &[usize], layout: Layout) -> Vec<f32> {
    match (layout, target) {
        (Layout::Transposed, [d_in, d_out]) => transpose(&tensor.data, *d_out, *d_in),
        (Layout::InProj(part), [d_in, d]) => {
            let rows = &tensor.data[part * d * d_in..(part + 1) * d * d_in]; // [d, d_in]
            transpose(rows, *d, *d_in)
        }
        (Layout::InProj(part), [d]) => tensor.data[part * d..(part + 1) * d].to_vec(),
        _ => tensor.data.clone(),
    }
}

/// `[rows, cols]` row-major -> `[cols, rows]` row-major.
fn transpose(data: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0; data.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = data[r * cols + c];
        }
    }
    out
}

/// The learnt query content, the one parameter whose row count is the query count.
const QUERY_CONTENT: &str = "query_embed.weight";

/// `rows` rows of width `width` from a row-major `[n, width]` matrix: its first `rows` rows, the last
/// one repeated as often as needed. With query selection the rows are the content of the queries in
/// rank order (best proposal first), so a grown model gives every extra query, which sits on a
/// proposal ranked below all the trained ones, the content of the lowest-ranked trained query, and
/// a cut one keeps the best-ranked rows. (Repeating the rows cyclically instead, so that query 64
/// started as query 0, gave the extra queries the content of the most confident ones: after a
/// 2-epoch fine-tune from 64 to 128 queries, half the test images' top pick was a ghost.)
pub fn resize_rows(data: &[f32], width: usize, rows: usize) -> Vec<f32> {
    let n = data.len() / width;
    (0..rows)
        .flat_map(|r| {
            let source = r.min(n - 1);
            data[source * width..(source + 1) * width].iter().copied()
        })
        .collect()
}

/// How the rows of the query content divide (query selection): the first `queries - fine` are the
/// kept stride-16 tokens' in rank order, the last `fine` the kept stride-8 cells' in rank order
/// (`DetrPoseConfig::fine_queries`; crates/model/src/nn/query_selection.rs concatenates them so).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct QueryLayout {
    /// Rows in all (`DetrPoseConfig::queries`).
    pub queries: usize,
    /// Of them, the stride-8 cells' (`DetrPoseConfig::fine_queries`).
    pub fine: usize,
}

impl QueryLayout {
    /// The layout of `config`'s queries.
    pub fn of(config: &DetrPoseConfig) -> Self {
        Self {
            queries: config.queries,
            fine: config.fine_queries,
        }
    }
}

/// The query content `data` (`[file.queries, width]`, row-major) for the layout `wanted`: each
/// block resized on its own by [`resize_rows`], the tokens' to `wanted.queries - wanted.fine` rows
/// and the cells' to `wanted.fine`, so that a cell's content stays a cell's when the token count
/// changes. A file without cells (`file.fine` 0) is resized as one block, its last row repeated for
/// every new query (the cells' included), as before the blocks were told apart.
pub fn resize_query_content(
    data: &[f32],
    width: usize,
    file: QueryLayout,
    wanted: QueryLayout,
) -> Vec<f32> {
    if file.fine == 0 {
        return resize_rows(data, width, wanted.queries);
    }
    let (tokens, cells) = data.split_at((file.queries - file.fine) * width);
    let mut out = resize_rows(tokens, width, wanted.queries - wanted.fine);
    if wanted.fine > 0 {
        out.extend(resize_rows(cells, width, wanted.fine));
    }
    out
}

/// Parts a file may lack, initialised afresh: the pose heads (the polarity head and the axis lattice
/// included), the class head on pixels, the stride-8 proposals' projection and the denoising label embedding (a file
/// trained without denoising).
fn may_start_fresh(path: &str) -> bool {
    path.starts_with("rotation_head.")
        || path.starts_with("rotation_roi.")
        || path.starts_with("visibility_head.")
        || path.starts_with("polarity_head.")
        || path.starts_with("class_roi.")
        || path.starts_with("axis_lattice.")
        || path.starts_with("query_selection.fine_proj.")
        || path.starts_with("denoising_labels.")
        || path.starts_with("deformable_fine.")
        || path.contains(".deformable_attn.")
}

/// Where a file trained with DETR's cross-attention holds the parameter `path` of a deformable
/// cross-attention that it lacks: the value and output projections are the same maps in both
/// (each attention's output is a weighted sum of value-projected memory rows, projected out), so a
/// layer's deformable attention starts from its trained attention's (own files only; the
/// offsets and weights start fresh).
fn warm_start_key(path: &str) -> Option<String> {
    let (layer, rest) = path.split_once(".deformable_attn.")?;
    let source = match rest {
        "value_proj.weight" => "value.weight",
        "value_proj.bias" => "value.bias",
        "output_proj.weight" => "output.weight",
        "output_proj.bias" => "output.bias",
        _ => return None,
    };
    Some(format!("{layer}.multihead_attn.{source}"))
}

/// Fills `model` from `source` by the key table; returns the report (kind unset). With
/// `resize_queries` (the file's layout and the wanted one), a `query_embed.weight` of the right
/// width is resized by [`resize_query_content`] where the layouts differ, instead of refused.
pub fn apply_source(
    model: &mut DetrPose,
    source: &Source,
    naming: Naming,
    fresh_class_head: bool,
    resize_queries: Option<(QueryLayout, QueryLayout)>,
) -> Result<LoadReport, ModelError> {
    let mut report = LoadReport::default();
    let mut used = BTreeSet::new();
    let mut tensors = Vec::new();
    for target in targets::targets(model) {
        let path = target.name;
        let shape = target.shape;
        if fresh_class_head && (path.starts_with("class_embed.") || path.starts_with("class_roi."))
        {
            report.initialised.push(path);
            continue;
        }
        let found = source_ref(naming, &path, shape.len())
            .and_then(|r| source.tensors.get(&r.key).map(|t| (r, t)))
            .or_else(|| {
                let key = warm_start_key(&path).filter(|_| naming == Naming::Own)?;
                let stored = source.tensors.get(&key)?;
                Some((
                    SourceRef {
                        key,
                        layout: Layout::Same,
                    },
                    stored,
                ))
            });
        let Some((reference, stored)) = found else {
            if may_start_fresh(&path) {
                report.initialised.push(path);
                continue;
            }
            return Err(ModelError::MissingTensor {
                path: source.path.clone(),
                key: source.key(naming, &path, shape.len()),
                target: path,
            });
        };
        let expected = stored_shape(&shape, reference.layout);
        let resize = resize_queries.filter(|(file, wanted)| {
            path == QUERY_CONTENT
                && file != wanted
                && stored.shape.len() == 2
                && stored.shape[0] == file.queries
                && file.fine < file.queries
                && stored.shape[1] == shape[1]
                && shape[0] == wanted.queries
        });
        let values = if let Some((file, wanted)) = resize {
            report.resized.push(path.clone());
            resize_query_content(&stored.data, stored.shape[1], file, wanted)
        } else if stored.shape != expected {
            return Err(ModelError::Shape {
                path: source.path.clone(),
                key: reference.key,
                expected,
                found: stored.shape.clone(),
            });
        } else {
            convert(stored, &shape, reference.layout)
        };
        tensors.push(PackTensor::new(
            path.clone(),
            DType::F32,
            shape,
            None,
            Bytes::from_elems(values),
        ));
        used.insert(reference.key);
        report.loaded.push(path);
    }
    if !report.initialised.is_empty() {
        // Fresh parameters take their initial values as before the lazy listing: every
        // parameter's drawn in the order of the visit (what `collect` did), so that a head
        // started afresh gets the same weights for the same seed as it always has.
        let _ = model.collect(None, None, true);
    }
    report.unused = apply_listing_unused(model, tensors, source, &used)?;
    Ok(report)
}

/// Applies `tensors` (burn paths) to `module` and returns the keys of `source` that no parameter used.
pub(crate) fn apply_listing_unused<M: ModuleSnapshot>(
    module: &mut M,
    tensors: Vec<PackTensor>,
    source: &Source,
    used: &BTreeSet<String>,
) -> Result<Vec<String>, ModelError> {
    let result = module.apply(tensors, None, None, true);
    if !result.errors.is_empty() {
        return Err(ModelError::Architecture {
            path: source.path.clone(),
            reason: format!("applying tensors failed: {:?}", result.errors),
        });
    }
    Ok(source
        .tensors
        .keys()
        .filter(|k| !used.contains(*k))
        .cloned()
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A load whose every parameter is in the file draws no random number (the tiny layout, none
    /// of whose layers draws while it is built); one with a fresh head gives that head the weights
    /// the seed gave it when every initial value was drawn first.
    #[test]
    fn a_full_load_draws_nothing_and_a_fresh_head_keeps_its_seeds_weights() {
        use crate::io::checkpoint::save_checkpoint;
        let device = Device::flex();
        let _rng = crate::test_rng::seed(&device, 1);
        let draw = |device: &Device| crate::test_rng::next_draws(device, 16);
        let dir = tempfile::tempdir().expect("temporary folder");
        let config = DetrPoseConfig::tiny();
        let path = dir.path().join("tiny.safetensors");
        save_checkpoint(&config.init(&device), &config, &path).expect("saves");

        let request = LoadRequest {
            seed: 5,
            ..LoadRequest::default()
        };
        let (_, _, report) = load_model(&path, &request, &device).expect("loads");
        assert!(report.initialised.is_empty(), "{:?}", report.initialised);
        let after_load = draw(&device);
        device.seed(5);
        assert_eq!(after_load, draw(&device), "the load drew random numbers");

        // Two more classes: a fresh class head, drawn as `collect` drew it on a fresh model.
        let request = LoadRequest {
            seed: 5,
            num_classes: Some(config.num_classes + 2),
            ..LoadRequest::default()
        };
        let (loaded, wider, report) = load_model(&path, &request, &device).expect("loads");
        assert!(
            report
                .initialised
                .iter()
                .any(|p| p.starts_with("class_embed."))
        );
        device.seed(5);
        let fresh = wider.init(&device);
        let _ = fresh.collect(None, None, true);
        let weights = |m: &DetrPose| -> Vec<f32> {
            m.class_embed
                .weight
                .val()
                .into_data()
                .try_into_vec::<f32>()
                .expect("f32")
        };
        assert_eq!(weights(&loaded), weights(&fresh));
    }

    #[test]
    fn query_content_keeps_the_tokens_and_the_cells_in_their_own_blocks() {
        // Rows of width 2, row r = [r, -r]: 6 tokens' rows then 4 cells'.
        let data: Vec<f32> = (0..10).flat_map(|r| [r as f32, -(r as f32)]).collect();
        let rows = |v: Vec<f32>| -> Vec<f32> { v.chunks(2).map(|row| row[0]).collect() };
        let layout = |queries, fine| QueryLayout { queries, fine };
        let file = layout(10, 4);
        // Grown tokens: the last token's row repeated, then the cells' rows as they were.
        assert_eq!(
            rows(resize_query_content(&data, 2, file, layout(12, 4))),
            [0., 1., 2., 3., 4., 5., 5., 5., 6., 7., 8., 9.]
        );
        // More cells: the last cell's row repeated; fewer of each: the best-ranked kept.
        assert_eq!(
            rows(resize_query_content(&data, 2, file, layout(12, 6))),
            [0., 1., 2., 3., 4., 5., 6., 7., 8., 9., 9., 9.]
        );
        assert_eq!(
            rows(resize_query_content(&data, 2, file, layout(5, 2))),
            [0., 1., 2., 6., 7.]
        );
        assert_eq!(
            rows(resize_query_content(&data, 2, file, layout(4, 0))),
            [0., 1., 2., 3.]
        );
        // A file without cells is one block: every new row, a cell's too, repeats its last.
        let plain = &data[..12];
        assert_eq!(
            rows(resize_query_content(plain, 2, layout(6, 0), layout(9, 2))),
            [0., 1., 2., 3., 4., 5., 5., 5., 5.]
        );
        assert_eq!(
            resize_query_content(plain, 2, layout(6, 0), layout(9, 2)),
            resize_rows(plain, 2, 9)
        );
        // The values travel whole.
        assert_eq!(
            resize_query_content(&data, 2, file, layout(7, 1))[12..],
            [6.0, -6.0]
        );
    }

    #[test]
    fn transpose_and_in_proj_slices() {
        assert_eq!(
            transpose(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 2, 3),
            vec![1.0, 4.0, 2.0, 5.0, 3.0, 6.0]
        );
        // in_proj_weight [3 d, d_in] with d = 1, d_in = 2: rows q = [1, 2], k = [3, 4], v = [5, 6].
        let stored = SourceTensor {
            shape: vec![3, 2],
            data: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        };
        assert_eq!(stored_shape(&[2, 1], Layout::InProj(1)), vec![3, 2]);
        assert_eq!(convert(&stored, &[2, 1], Layout::InProj(1)), vec![3.0, 4.0]);
        let bias = SourceTensor {
            shape: vec![3],
            data: vec![7.0, 8.0, 9.0],
        };
        assert_eq!(convert(&bias, &[1], Layout::InProj(2)), vec![9.0]);
    }

    #[test]
    fn float_conversion_reads_each_dtype() {
        let f32_bytes: Vec<u8> = [1.5f32, -2.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        assert_eq!(
            floats_from_bytes(&f32_bytes, DType::F32),
            Some(vec![1.5, -2.0])
        );
        let f64_bytes: Vec<u8> = [0.25f64].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(floats_from_bytes(&f64_bytes, DType::F64), Some(vec![0.25]));
        let half = burn::tensor::f16::from_f32(3.0).to_bits().to_le_bytes();
        assert_eq!(floats_from_bytes(&half, DType::F16), Some(vec![3.0]));
        assert_eq!(floats_from_bytes(&[0, 0, 0, 0], DType::I32), None);
    }

    #[test]
    fn r50_maps_onto_exactly_the_official_key_list() {
        let _rng = crate::test_rng::lock();
        let listed = include_str!("../../../tests/fixtures/detr-r50-state-dict-keys.tsv");
        let want: BTreeMap<&str, &str> =
            listed.lines().filter_map(|l| l.split_once('\t')).collect();
        let device = Device::flex();
        let config = DetrPoseConfig {
            num_classes: 91,
            with_rotation: false,
            with_visibility: false,
            ..DetrPoseConfig::r50()
        };
        let model = config.init(&device);
        let mut got = BTreeMap::new();
        for target in model.collect(None, None, true) {
            let shape = target.shape.as_slice().to_vec();
            let r = source_ref(Naming::Official, &target.name, shape.len()).expect("mapped");
            let stored = format!("{:?}", stored_shape(&shape, r.layout));
            if let Some(previous) = got.insert(r.key.clone(), stored.clone()) {
                assert_eq!(previous, stored, "{} maps inconsistently", r.key);
            }
        }
        let got: BTreeMap<&str, &str> = got.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
        let missing: Vec<_> = want.keys().filter(|k| !got.contains_key(*k)).collect();
        let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
        assert!(
            missing.is_empty(),
            "official keys no parameter reads: {missing:?}"
        );
        assert!(
            extra.is_empty(),
            "parameters mapped to keys DETR lacks: {extra:?}"
        );
        for (key, shape) in &want {
            assert_eq!(got[key], *shape, "shape of {key}");
        }
    }
}
