//! Parity with Hugging Face `transformers` (5.27.1) on tiny random DINOv2 and DINOv3 (ViT and
//! ConvNeXt) models:
//! the processor's pixel values (center crop, rescale, normalize) and the model's last hidden
//! state to 1e-4, and our resize within two 8-bit levels of the processor's. Golden files:
//! `data/golden/make_dino_golden.py`.

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use wksp_operators::vision::dinov2::Dinov2;
use wksp_operators::vision::dinov3::Dinov3;
use wksp_operators::vision::preprocess::Preprocessor;
use wksp_operators::vision::{Backbone, RgbImage, TokenGrid};

fn golden_dir(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/golden").join(name)
}

fn golden(name: &str) -> (serde_json::Value, RgbImage) {
    let dir = golden_dir(name);
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("golden.json")).unwrap()).unwrap();
    let frame = RgbImage::from_png(&std::fs::read(dir.join("frame.png")).unwrap(), "frame.png").unwrap();
    (json, frame)
}

/// Worst difference, in 8-bit levels, between our preprocessing of `resized.png` (a frame the
/// processor must resize) and the processor's.
fn resize_error(name: &str, json: &serde_json::Value) -> f64 {
    let dir = golden_dir(name);
    let p = Preprocessor::load(&dir).unwrap();
    let frame = RgbImage::from_png(&std::fs::read(dir.join("resized.png")).unwrap(), "resized.png").unwrap();
    let ours = p.pixels(&frame).unwrap();
    let want = floats(&json["resized_pixel_values"]);
    assert_eq!(ours.len(), want.len());
    // Back to levels: (v * std + mean) * 255 per channel.
    let plane = ours.len() / 3;
    ours.iter().zip(&want).enumerate().map(|(i, (a, b))| f64::from((a - b).abs()) * p.image_std[i / plane] * 255.0).fold(0.0, f64::max)
}

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

fn worst(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

/// Our preprocessing and forward pass against the golden of model `name`: asserts pixel values
/// and the last hidden state within 1e-4 and resized pixels within two levels; returns the
/// golden hidden state and the frame.
fn parity(name: &str, forward: impl Fn(&Tensor) -> Vec<f32>) -> (Vec<f32>, RgbImage) {
    let (json, frame) = golden(name);
    let pixels = Preprocessor::load(&golden_dir(name)).unwrap().pixels(&frame).unwrap();
    let want_pixels = floats(&json["pixel_values"]);
    let pixel_error = worst(&pixels, &want_pixels);
    let shape: Vec<usize> = json["pixel_values_shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    let hidden = forward(&Tensor::from_vec(want_pixels, shape, &Device::Cpu).unwrap());
    let want = floats(&json["last_hidden_state"]);
    let hidden_error = worst(&hidden, &want);
    let levels = resize_error(name, &json);
    println!(
        "{name} vs transformers {}: pixel values worst abs error {pixel_error:.2e}, last hidden state {hidden_error:.2e}; a resized frame's pixels within {levels:.2} levels",
        json["transformers"]
    );
    assert!(pixel_error < 1e-4 && hidden_error < 1e-4);
    assert!(levels < 2.0, "resizing within two 8-bit levels of transformers: {levels}");
    (want, frame)
}

fn flat(t: Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn dinov2_matches_transformers() {
    let model = Dinov2::load(&golden_dir("dinov2-tiny")).unwrap();
    let (want, frame) = parity("dinov2-tiny", |x| flat(model.forward(x).unwrap()));
    // As a backbone: the patch rows (CLS dropped) on a 6x6 grid over the center crop.
    assert_eq!(model.grid(24, 28).unwrap(), TokenGrid { grid: [6, 6], view: [2.0 / 28.0, 0.0, 26.0 / 28.0, 1.0] });
    assert!(worst(&flat(model.tokens(&[frame]).unwrap()), &want[32..]) < 1e-4);
}

#[test]
fn dinov3_matches_transformers() {
    let model = Dinov3::load(&golden_dir("dinov3-tiny")).unwrap();
    let (want, frame) = parity("dinov3-tiny", |x| flat(model.forward(x).unwrap()));
    // As a backbone: the 36 patch rows after CLS and 2 registers, over the whole frame.
    assert_eq!(model.grid(24, 24).unwrap(), TokenGrid::full([6, 6]));
    assert!(worst(&flat(model.tokens(&[frame]).unwrap()), &want[3 * 32..]) < 1e-4);
}

#[test]
fn dinov3_convnext_matches_transformers() {
    use wksp_operators::vision::BackboneConfig;
    use wksp_operators::vision::dinov3_convnext::Dinov3ConvNext;
    let model = Dinov3ConvNext::load(&golden_dir("dinov3-convnext-tiny")).unwrap();
    let (want, frame) = parity("dinov3-convnext-tiny", |x| flat(model.forward(x).unwrap()));
    // As a backbone: the 3x3 positions of the stride-32 grid after the pooled token, 32 wide.
    assert_eq!(model.grid(96, 96).unwrap(), TokenGrid::full([3, 3]));
    assert!(worst(&flat(model.tokens(std::slice::from_ref(&frame)).unwrap()), &want[32..]) < 1e-4);
    // `dinov3:DIR` reads the architecture from config.json, for the plan and for the build.
    let config = BackboneConfig::parse(&format!("dinov3:{}", golden_dir("dinov3-convnext-tiny").display())).unwrap();
    assert_eq!(config.token_shape(96, 96).unwrap(), (TokenGrid::full([3, 3]), 32));
    let built = config.build().unwrap();
    assert_eq!(built.name(), "dinov3-convnext");
    assert!(worst(&flat(built.tokens(&[frame]).unwrap()), &want[32..]) < 1e-4);
    // A frame the grid does not divide: the last partial 32-pixel rows and columns are dropped.
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(golden_dir("dinov3-convnext-tiny")).unwrap().flatten() {
        std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
    }
    let processor = dir.path().join("preprocessor_config.json");
    let text = std::fs::read_to_string(&processor).unwrap().replace("\"height\": 96", "\"height\": 80");
    std::fs::write(&processor, text).unwrap();
    let grid = Dinov3ConvNext::load(dir.path()).unwrap().grid(96, 96).unwrap();
    assert_eq!(grid.grid, [2, 3]);
    assert!((grid.view[3] - 64.0 / 80.0).abs() < 1e-12, "{grid:?}");
}

#[test]
fn a_tokenize_plan_reads_the_model_config_but_no_weights_and_its_build_loads_them_once() {
    use std::sync::Arc;
    use wksp_operators::core::op::Stage;
    use wksp_operators::core::schema;
    use wksp_operators::stages::tokenize::TokenizeConfig;
    use wksp_operators::vision::BackboneConfig;
    // The model directory without its weights.
    let dir = tempfile::tempdir().unwrap();
    for file in ["config.json", "preprocessor_config.json"] {
        std::fs::copy(golden_dir("dinov3-tiny").join(file), dir.path().join(file)).unwrap();
    }
    let field = schema::image_field(schema::IMAGE_GLOBAL, 64, 64);
    let input = Arc::new(arrow::datatypes::Schema::new(vec![
        arrow::datatypes::Field::new(schema::EPISODE_INDEX, arrow::datatypes::DataType::Int64, false),
        arrow::datatypes::Field::new(schema::FRAME_INDEX, arrow::datatypes::DataType::Int64, false),
        field,
    ]));
    let stage = TokenizeConfig { backbone: BackboneConfig::Dinov3 { path: dir.path().to_path_buf() }, ..Default::default() };
    let planned = stage.plan(&input).unwrap();
    // The same output schema as the loaded model gives, from the real directory.
    let full = TokenizeConfig { backbone: BackboneConfig::Dinov3 { path: golden_dir("dinov3-tiny") }, ..Default::default() };
    assert_eq!(planned, full.build(&input).unwrap().output_schema());
    let err = stage.build(&input).err().unwrap().to_string();
    assert!(err.contains("model.safetensors"), "{err}");
}

#[test]
fn the_tokenize_stage_records_its_weights_hash_and_a_rollout_refuses_other_weights() {
    use sha2::{Digest, Sha256};
    use wksp_operators::core::op::Stage;
    use wksp_operators::stages::tokenize::TokenizeConfig;
    use wksp_operators::vision::BackboneConfig;
    let dir = tempfile::tempdir().unwrap();
    for entry in std::fs::read_dir(golden_dir("dinov3-tiny")).unwrap().flatten() {
        std::fs::copy(entry.path(), dir.path().join(entry.file_name())).unwrap();
    }
    let weights = dir.path().join("model.safetensors");
    let sha256 = |bytes: &[u8]| -> String { Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect() };
    let stage = TokenizeConfig { backbone: BackboneConfig::Dinov3 { path: dir.path().to_path_buf() }, ..Default::default() };
    let recorded = stage.config_json().unwrap();
    let original = std::fs::read(&weights).unwrap();
    assert_eq!(recorded["weights_sha256"], serde_json::json!(sha256(&original)), "the provenance holds sha256sum's hash");
    let pinned: TokenizeConfig = serde_json::from_value(recorded.clone()).unwrap();
    assert!(pinned.build_backbone().is_ok(), "the same weights load");
    // Other weights in the same directory (one byte of the last tensor changed): another
    // fingerprint for the stage, and a refusal where the old hash was recorded.
    let mut changed = original.clone();
    *changed.last_mut().unwrap() ^= 1;
    std::fs::write(&weights, &changed).unwrap();
    assert_ne!(stage.config_json().unwrap(), recorded);
    let err = pinned.build_backbone().err().unwrap().to_string();
    assert!(err.contains("model.safetensors") && err.contains("not the weights these tokens"), "{err}");
    // The builtin backbone has no weights file, and records no hash.
    assert!(TokenizeConfig::default().config_json().unwrap().get("weights_sha256").is_none());
}
