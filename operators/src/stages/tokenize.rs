//! The tokenize stage: runs a frozen backbone over a camera column once and stores the patch
//! tokens, so that encoder training and rollouts never recompute them.
//!
//! # Schema
//! In: `episode_index`, `frame_index`, an image column (`observation.images.<camera>`, PNG in
//! LeRobot's struct<bytes, path>, its `[H, W, 3]` shape in the field metadata).
//! Out: the input plus `tokens.<camera>`: `FixedSizeList<FixedSizeList<Float32, dim>, patches>`
//! (info.json: float32, shape `[patches, dim]`), its [`TokenGrid`] in the field metadata
//! (`wksp.token_grid`), which patch lookup reads.
//!
//! # State
//! Stateless; frames are tokenized `batch_size` at a time.

use std::sync::Arc;

use arrow::array::{Array, AsArray, FixedSizeListArray, Float32Array, RecordBatch};
use arrow::datatypes::{DataType, Field, SchemaRef};
use serde::{Deserialize, Serialize};

use crate::core::batch;
use crate::core::error::{Error, Location, Result};
use crate::core::op::{BatchOp, Stage, config_value};
use crate::core::schema::{self, EPISODE_INDEX, FRAME_INDEX, IMAGE_GLOBAL, OBSERVATION_IMAGES_PREFIX};
use crate::vision::{Backbone, BackboneConfig, RgbImage, TokenGrid, candle};

/// Prefix of token columns: `tokens.<camera>`.
pub const TOKENS_PREFIX: &str = "tokens.";

/// The token column of an image column: `observation.images.global` -> `tokens.global`.
pub fn tokens_column(image_column: &str) -> String {
    format!("{TOKENS_PREFIX}{}", image_column.strip_prefix(OBSERVATION_IMAGES_PREFIX).unwrap_or(image_column))
}

/// The tokenize stage that wrote the token column `tokens` into `dataset` (from its
/// provenance), the newest if several did: what a rollout needs to make the same tokens.
pub fn tokenizer_of(dataset: &crate::dataset::Dataset, tokens: &str) -> Option<TokenizeConfig> {
    dataset
        .info()
        .wksp_stages
        .iter()
        .rev()
        .filter(|s| s.stage == "tokenize")
        .filter_map(|s| serde_json::from_value::<TokenizeConfig>(s.config.clone()).ok())
        .find(|c| tokens_column(&c.camera) == tokens)
}

/// Tokenize-stage parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TokenizeConfig {
    /// The backbone.
    pub backbone: BackboneConfig,
    /// The image column to tokenize.
    pub camera: String,
    /// Frames per backbone call.
    pub batch_size: usize,
    /// SHA-256 of the backbone's weights file. The stage records it in its provenance when it
    /// runs, so other weights in the same directory make another output; a rollout checks
    /// the weights it loads against it; given in a config, the weights must match it. Absent
    /// for the builtin backbone, and in outputs written before wksp recorded it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weights_sha256: Option<String>,
}

impl Default for TokenizeConfig {
    fn default() -> Self {
        Self { backbone: BackboneConfig::default(), camera: IMAGE_GLOBAL.to_string(), batch_size: 32, weights_sha256: None }
    }
}

impl TokenizeConfig {
    /// This config with the hash of the backbone's weights filled in, streamed from the file;
    /// an error naming the file when a hash was given and the weights differ.
    pub fn pinned(&self) -> Result<Self> {
        let Some(file) = self.backbone.weights_file() else { return Ok(self.clone()) };
        if !file.is_file() {
            // Nothing to hash: plan and build report the missing model, config.json first.
            return Ok(self.clone());
        }
        let hash = crate::dataset::sha256_of_file(&file)?;
        if let Some(expected) = self.weights_sha256.as_ref().filter(|e| **e != hash) {
            return Err(Error::model(
                &file,
                format!("SHA-256 {hash}, but {expected} was recorded: not the weights these tokens (and any model trained on them) were made with"),
            ));
        }
        Ok(Self { weights_sha256: Some(hash), ..self.clone() })
    }

    /// The backbone, its weights checked against the recorded hash first: what a rollout
    /// builds to make the tokens its policy was trained on.
    pub fn build_backbone(&self) -> Result<Box<dyn crate::vision::Backbone>> {
        self.pinned()?;
        self.backbone.build()
    }

    /// Checks the input columns; the frames' `[height, width]`.
    fn frame_size(&self, input: &SchemaRef) -> Result<[usize; 2]> {
        if self.batch_size == 0 {
            return Err(Error::Config("tokenize: batch_size must be at least 1".into()));
        }
        let stage = "tokenize";
        schema::require(input, EPISODE_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
        schema::require(input, FRAME_INDEX, stage, "Int64", |t| t == &DataType::Int64)?;
        schema::require(input, &self.camera, stage, "an image column (struct<bytes, path>)", |t| schema::types_compatible(&schema::image_type(), t))?;
        let field = input.field_with_name(&self.camera).map_err(|_| Error::Internal("required column vanished".into()))?;
        let [height, width, _] = schema::image_shape(field)
            .ok_or_else(|| Error::schema(Location::default().column(&self.camera), "no image shape in the field metadata (wksp.image_shape)"))?;
        Ok([height, width])
    }

    /// The output schema: the input and the token column of `grid` x `dim`.
    fn output(&self, input: &SchemaRef, grid: &TokenGrid, dim: usize) -> Result<SchemaRef> {
        let field = Field::new(tokens_column(&self.camera), schema::tensor_type(grid.patches(), dim), false)
            .with_metadata(std::collections::HashMap::from([grid.metadata()]));
        schema::with_appended(input, vec![field], "tokenize")
    }
}

impl Stage for TokenizeConfig {
    fn name(&self) -> &'static str {
        "tokenize"
    }
    fn config_json(&self) -> Result<serde_json::Value> {
        config_value("tokenize", &self.pinned()?)
    }
    fn plan(&self, input: &SchemaRef) -> Result<SchemaRef> {
        let [height, width] = self.frame_size(input)?;
        // Errors that name their own file (the model's config) pass through as they are.
        let (grid, dim) = self.backbone.token_shape(height, width).map_err(|e| match e {
            Error::Config(m) => Error::schema(Location::default().column(&self.camera), m),
            other => other,
        })?;
        self.output(input, &grid, dim)
    }
    fn build(&self, input: &SchemaRef) -> Result<Box<dyn BatchOp>> {
        let [height, width] = self.frame_size(input)?;
        let backbone = self.backbone.build()?;
        let grid = backbone.grid(height, width).map_err(|e| Error::schema(Location::default().column(&self.camera), e.to_string()))?;
        let output = self.output(input, &grid, backbone.dim())?;
        Ok(Box::new(Tokenizer { config: self.clone(), backbone, size: [height, width], grid, output }))
    }
}

/// The tokenize stage's core; see the module docs.
pub struct Tokenizer {
    config: TokenizeConfig,
    backbone: Box<dyn Backbone>,
    size: [usize; 2],
    grid: TokenGrid,
    output: SchemaRef,
}

impl Tokenizer {
    /// Decodes rows `rows` of the image column, checking each frame's size.
    fn decode(&self, frames: &RecordBatch, rows: std::ops::Range<usize>) -> Result<Vec<RgbImage>> {
        let episodes = batch::i64_column(frames, EPISODE_INDEX)?;
        let indices = batch::i64_column(frames, FRAME_INDEX)?;
        let pngs = batch::png_rows(frames, &self.config.camera)?;
        rows.map(|r| {
            let loc = Location::default().column(&self.config.camera).episode(episodes.value(r)).frame(indices.value(r));
            let png = pngs[r].ok_or_else(|| Error::data(loc.clone(), batch::NO_IMAGE_BYTES))?;
            let image = RgbImage::from_png(png, &loc.to_string())?;
            if [image.height, image.width] != self.size {
                return Err(Error::data(loc, format!("a {}x{} frame in a column of {}x{} frames", image.height, image.width, self.size[0], self.size[1])));
            }
            Ok(image)
        })
        .collect()
    }
}

impl BatchOp for Tokenizer {
    fn name(&self) -> &'static str {
        "Tokenizer"
    }
    fn output_schema(&self) -> SchemaRef {
        self.output.clone()
    }
    fn process(&mut self, frames: RecordBatch) -> Result<Vec<RecordBatch>> {
        let (n, patches, dim) = (frames.num_rows(), self.grid.patches(), self.backbone.dim());
        let mut values = Vec::with_capacity(n * patches * dim);
        for start in (0..n).step_by(self.config.batch_size) {
            let images = self.decode(&frames, start..(start + self.config.batch_size).min(n))?;
            let tokens = self.backbone.tokens(&images)?;
            if tokens.dims() != [images.len(), patches, dim] {
                return Err(Error::Internal(format!(
                    "{} backbone returned {:?}, expected [{}, {patches}, {dim}]",
                    self.backbone.name(),
                    tokens.dims(),
                    images.len()
                )));
            }
            values.extend(tokens.flatten_all().and_then(|t| t.to_vec1::<f32>()).map_err(candle("tokenize"))?);
        }
        let mut columns = frames.columns().to_vec();
        columns.push(Arc::new(tensor_array(values, patches, dim)?));
        Ok(vec![RecordBatch::try_new(self.output.clone(), columns)?])
    }
}

/// `rows * patches * dim` values as a `[patches, dim]` tensor column.
pub fn tensor_array(values: Vec<f32>, patches: usize, dim: usize) -> Result<FixedSizeListArray> {
    let item = Arc::new(Field::new_list_field(DataType::Float32, true));
    let inner = FixedSizeListArray::try_new(item, dim as i32, Arc::new(Float32Array::from(values)), None)?;
    let outer_item = Arc::new(Field::new_list_field(inner.data_type().clone(), true));
    Ok(FixedSizeListArray::try_new(outer_item, patches as i32, Arc::new(inner), None)?)
}

/// The tokens of every row of a tensor column, row-major `[rows, patches * dim]` flattened, with
/// (patches, dim); a schema error naming the column otherwise.
pub fn tensor_rows(frames: &RecordBatch, column: &str) -> Result<(Vec<f32>, usize, usize)> {
    let loc = Location::default().column(column);
    let bad = || Error::schema(loc.clone(), "missing or not a [patches, dim] float32 tensor column (run `wksp tokenize` first)");
    let outer = frames.column_by_name(column).and_then(|c| c.as_fixed_size_list_opt()).ok_or_else(bad)?;
    let inner = outer.values().as_fixed_size_list_opt().ok_or_else(bad)?;
    let values = inner.values().as_primitive_opt::<arrow::datatypes::Float32Type>().ok_or_else(bad)?;
    let (patches, dim) = (outer.value_length() as usize, inner.value_length() as usize);
    let start = outer.offset() * patches * dim + inner.offset() * dim;
    Ok((values.values()[start..start + outer.len() * patches * dim].to_vec(), patches, dim))
}
