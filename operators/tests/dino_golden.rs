//! Parity with Hugging Face `transformers` (5.27.1) on a tiny random DINOv2: the processor's
//! pixel values (center crop, rescale, normalize) and the model's last hidden state, to 1e-4.
//! Golden files: `data/golden/make_dino_golden.py`.

use std::path::PathBuf;

use candle_core::{Device, Tensor};
use wksp_operators::vision::dinov2::Dinov2;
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

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

fn worst(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

#[test]
fn dinov2_matches_transformers() {
    let (json, frame) = golden("dinov2-tiny");
    let pixels = Preprocessor::load(&golden_dir("dinov2-tiny")).unwrap().pixels(&frame).unwrap();
    let want_pixels = floats(&json["pixel_values"]);
    let pixel_error = worst(&pixels, &want_pixels);
    let model = Dinov2::load(&golden_dir("dinov2-tiny")).unwrap();
    let input = Tensor::from_vec(want_pixels, (1, 3, 24, 24), &Device::Cpu).unwrap();
    let hidden: Vec<f32> = model.forward(&input).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let want = floats(&json["last_hidden_state"]);
    let hidden_error = worst(&hidden, &want);
    println!("dinov2 vs transformers {}: pixel values worst abs error {pixel_error:.2e}, last hidden state {hidden_error:.2e}", json["transformers"]);
    assert!(pixel_error < 1e-4 && hidden_error < 1e-4);
    // As a backbone: the patch rows (CLS dropped) on a 6x6 grid over the center crop.
    assert_eq!(model.grid(24, 28).unwrap(), TokenGrid { grid: [6, 6], view: [2.0 / 28.0, 0.0, 26.0 / 28.0, 1.0] });
    let tokens: Vec<f32> = model.tokens(&[frame]).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    assert!(worst(&tokens, &want[32..]) < 1e-4);
}
