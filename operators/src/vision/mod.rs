//! The vision path: frozen backbones that turn camera frames into patch tokens, and patch
//! lookup from labeled points (the tokenize stage that stores tokens as a tensor column is
//! [`crate::stages::tokenize`]).
//!
//! A backbone maps an RGB frame to `[patches, dim]` tokens on a `rows x cols` grid, row-major
//! (patch `r * cols + c` covers grid row `r`, column `c`), and says which part of the original
//! frame the grid covers ([`TokenGrid::view`]): a model whose preprocessing crops sees less than
//! the frame, and patch lookup must map a point through the same crop.

pub mod builtin;
pub mod dinov2;
pub mod dinov3;
pub mod dinov3_convnext;
pub mod patch;
pub mod preprocess;
mod vit;

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::core::error::{Error, Result};

pub use builtin::{BuiltinBackbone, BuiltinConfig};
pub use patch::{TokenGrid, patch_of};

/// An 8-bit RGB frame, row-major, `height * width * 3` bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    /// Pixels, `[height, width, 3]`.
    pub pixels: Vec<u8>,
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
}

impl RgbImage {
    /// Decodes a PNG (8-bit RGB); `what` names the frame in errors.
    pub fn from_png(bytes: &[u8], what: &str) -> Result<Self> {
        let (pixels, width, height) = crate::sim::camera::decode_png(bytes, what)?;
        Ok(Self { pixels, width, height })
    }
}

/// A frozen image backbone (shared by the sessions of a policy server, hence `Sync`).
pub trait Backbone: Send + Sync {
    /// A short name for provenance and errors (`builtin`, `dinov2`, `dinov3`).
    fn name(&self) -> &str;
    /// Token width.
    fn dim(&self) -> usize;
    /// The patch grid and covered view for frames of `height x width`, or an error saying why
    /// such frames cannot be tokenized.
    fn grid(&self, height: usize, width: usize) -> Result<TokenGrid>;
    /// Patch tokens of a batch of frames of one size: `[batch, rows * cols, dim]`.
    fn tokens(&self, images: &[RgbImage]) -> Result<Tensor>;
}

/// Which backbone to build.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum BackboneConfig {
    /// The seeded convolutional patch encoder (no downloaded weights).
    Builtin(BuiltinConfig),
    /// DINOv2 from a Hugging Face model directory.
    Dinov2 {
        /// The directory with config.json, model.safetensors, preprocessor_config.json.
        path: std::path::PathBuf,
    },
    /// DINOv3 from a Hugging Face model directory: a ViT (`model_type` `dinov3_vit`) or a
    /// ConvNeXt (`dinov3_convnext`), as its `config.json` says.
    Dinov3 {
        /// The directory with config.json, model.safetensors, preprocessor_config.json.
        path: std::path::PathBuf,
    },
}

impl Default for BackboneConfig {
    fn default() -> Self {
        Self::Builtin(BuiltinConfig::default())
    }
}

impl BackboneConfig {
    /// Parses the CLI form: `builtin`, `dinov2:PATH` or `dinov3:PATH`.
    pub fn parse(text: &str) -> Result<Self> {
        match text.split_once(':') {
            None if text == "builtin" => Ok(Self::default()),
            Some(("dinov2", path)) if !path.is_empty() => Ok(Self::Dinov2 { path: path.into() }),
            Some(("dinov3", path)) if !path.is_empty() => Ok(Self::Dinov3 { path: path.into() }),
            _ => Err(Error::Config(format!("unknown backbone '{text}': expected builtin, dinov2:PATH or dinov3:PATH"))),
        }
    }

    /// The patch grid and token width for frames of `height x width`, from the model's
    /// configuration only (no weights are read): what the tokenize stage's plan needs.
    pub fn token_shape(&self, height: usize, width: usize) -> Result<(TokenGrid, usize)> {
        match self {
            Self::Builtin(c) => {
                let backbone = BuiltinBackbone::new(c.clone())?;
                Ok((backbone.grid(height, width)?, backbone.dim()))
            }
            Self::Dinov2 { path } => vit::token_shape(path, height, width, "dinov2"),
            Self::Dinov3 { path } if is_convnext(path)? => dinov3_convnext::token_shape(path, height, width),
            Self::Dinov3 { path } => vit::token_shape(path, height, width, "dinov3"),
        }
    }

    /// The file of trained weights this backbone loads, if any (the builtin one is seeded,
    /// and its config is its identity).
    pub fn weights_file(&self) -> Option<std::path::PathBuf> {
        match self {
            Self::Builtin(_) => None,
            Self::Dinov2 { path } | Self::Dinov3 { path } => Some(path.join("model.safetensors")),
        }
    }

    /// Builds the backbone (loads weights where there are any).
    pub fn build(&self) -> Result<Box<dyn Backbone>> {
        match self {
            Self::Builtin(c) => Ok(Box::new(BuiltinBackbone::new(c.clone())?)),
            Self::Dinov2 { path } => Ok(Box::new(dinov2::Dinov2::load(path)?)),
            Self::Dinov3 { path } if is_convnext(path)? => Ok(Box::new(dinov3_convnext::Dinov3ConvNext::load(path)?)),
            Self::Dinov3 { path } => Ok(Box::new(dinov3::Dinov3::load(path)?)),
        }
    }
}

/// Whether the DINOv3 directory `dir` holds a ConvNeXt (its `config.json`'s `model_type`),
/// not a ViT.
fn is_convnext(dir: &std::path::Path) -> Result<bool> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(|e| crate::core::error::Error::io(&path, e))?;
    let config: serde_json::Value = serde_json::from_str(&text).map_err(|e| crate::core::error::Error::Json { path: path.clone(), source: e })?;
    Ok(config["model_type"] == "dinov3_convnext")
}

/// candle errors inside a backbone, as this crate's error.
pub(crate) fn candle(context: &str) -> impl Fn(candle_core::Error) -> Error + '_ {
    move |e| Error::Internal(format!("{context}: {e}"))
}
