//! The workspace model: the KV-cached step (one step or several at once) equals the full causal pass, every parameter of the
//! encoder and decoder receives a gradient, and the set loss matches its definition.

use candle_core::{DType, Device, IndexOp, Tensor};
use candle_nn::{VarBuilder, VarMap};
use wksp_operators::models::workspace::{ObservationInput, SetDecoder, SetLossConfig, SlotInput, WorkspaceEncoder, WorkspaceModelConfig, set_loss};

fn configs() -> Vec<WorkspaceModelConfig> {
    let state = WorkspaceModelConfig { hidden: 32, slots: 3, trunk_hidden: 24, ..WorkspaceModelConfig::state(3, 1) };
    let patches = WorkspaceModelConfig { observation: ObservationInput::Patches { patches: 5, dim: 6 }, feature_dim: 6, proprio_dim: 2, ..state.clone() };
    let drawn = WorkspaceModelConfig { slot: SlotInput::Noise, ..patches.clone() };
    vec![state, patches, drawn]
}

/// Observations, proprio and the encoder's slot inputs for B histories of T steps.
fn inputs(enc: &WorkspaceEncoder, b: usize, t: usize, dev: &Device) -> (Tensor, Tensor, Tensor) {
    let c = enc.config();
    let obs = match c.observation {
        ObservationInput::State { dim } => Tensor::randn(0f32, 1., (b, t, dim), dev).unwrap(),
        ObservationInput::Patches { patches, dim } => Tensor::randn(0f32, 1., (b, t, patches, dim), dev).unwrap(),
    };
    let proprio = Tensor::randn(0f32, 1., (b, t, c.proprio_dim), dev).unwrap();
    let z = enc.slot_inputs(b, t, |n| Tensor::randn(0f32, 1., n, dev).unwrap().to_vec1().unwrap()).unwrap();
    (obs, proprio, z)
}

#[test]
fn the_kv_cached_step_equals_the_full_causal_pass() {
    let dev = Device::Cpu;
    for c in configs() {
        let map = VarMap::new();
        let enc = WorkspaceEncoder::new(&c, VarBuilder::from_varmap(&map, DType::F32, &dev).pp("encoder")).unwrap();
        let (obs, proprio, z) = inputs(&enc, 2, 7, &dev);
        let full = enc.forward(&obs, &proprio, &z, false).unwrap();
        let mut cache = enc.new_cache();
        for t in 0..7 {
            let w = enc.step(&obs.i((.., t..t + 1)).unwrap(), &proprio.i((.., t..t + 1)).unwrap(), &z.i((.., t..t + 1)).unwrap(), &mut cache).unwrap();
            let diff = (w.squeeze(1).unwrap() - full.i((.., t)).unwrap()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-5, "{:?} {:?}: step {t} differs by {diff}", c.observation, c.slot);
        }
        // Several steps at once (a chunk's frames in one batch) after a single one.
        let mut cache = enc.new_cache();
        let first = enc.step(&obs.i((.., 0..1)).unwrap(), &proprio.i((.., 0..1)).unwrap(), &z.i((.., 0..1)).unwrap(), &mut cache).unwrap();
        let rest = enc.step(&obs.i((.., 1..7)).unwrap(), &proprio.i((.., 1..7)).unwrap(), &z.i((.., 1..7)).unwrap(), &mut cache).unwrap();
        let chunked = Tensor::cat(&[&first, &rest], 1).unwrap();
        let diff = (chunked - &full).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(diff < 1e-5, "{:?} {:?}: a six-step chunk differs by {diff}", c.observation, c.slot);
        // Causality: changing the future leaves the past untouched.
        let mut later = obs.to_vec3::<f32>().ok();
        if let Some(v) = later.as_mut() {
            v[0][6][0] += 10.0;
            let obs2 = Tensor::new(v.clone(), &dev).unwrap();
            let again = enc.forward(&obs2, &proprio, &z, false).unwrap();
            let diff = (again.i((.., 0..6)).unwrap() - full.i((.., 0..6)).unwrap()).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(diff < 1e-6, "the past changed by {diff}");
        }
    }
}

#[test]
fn every_parameter_receives_a_nonzero_gradient() {
    let dev = Device::Cpu;
    for c in configs() {
        let map = VarMap::new();
        let vb = VarBuilder::from_varmap(&map, DType::F32, &dev);
        let enc = WorkspaceEncoder::new(&c, vb.pp("encoder")).unwrap();
        let dec = SetDecoder::new(&c, vb.pp("decoder")).unwrap();
        let (obs, proprio, z) = inputs(&enc, 2, 4, &dev);
        let w = enc.forward(&obs, &proprio, &z, true).unwrap();
        let (feat, logits) = dec.forward(&w.reshape((8, c.hidden)).unwrap(), true).unwrap();
        let targets: Vec<Vec<Vec<f32>>> = (0..8).map(|n| (0..n % 3).map(|k| vec![0.5 * k as f32; c.feature_dim]).collect()).collect();
        let loss = set_loss(&feat, &logits, &targets, &SetLossConfig::default()).unwrap();
        let grads = loss.total.backward().unwrap();
        let data = map.data().lock().unwrap();
        assert!(data.len() > 20);
        for (name, var) in data.iter() {
            let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient"));
            let norm = g.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(norm > 0.0 && norm.is_finite(), "{name}: gradient norm {norm}");
        }
    }
}

#[test]
fn the_set_loss_follows_its_definition() {
    let dev = Device::Cpu;
    // Two slots, one target equal to slot 1's prediction: the matching picks slot 1.
    let feat = Tensor::new(&[[[0.0f32, 0.0], [1.0, 2.0]]], &dev).unwrap();
    let logits = Tensor::new(&[[0.0f32, 3.0]], &dev).unwrap();
    let l = set_loss(&feat, &logits, &[vec![vec![1.0, 2.0]]], &SetLossConfig::default()).unwrap();
    assert!(l.feature.abs() < 1e-7, "{}", l.feature);
    // L_active = mean(CE(σ(0); 0), CE(σ(3); 1)) = (ln 2 + ln(1 + e^-3)) / 2.
    let expected = ((2f64).ln() + (1.0 + (-3f64).exp()).ln()) / 2.0;
    assert!((f64::from(l.active) - expected).abs() < 1e-6, "{} vs {expected}", l.active);
    // With λ1 = 2 and a mismatch of 1 in both components of the one element: L_feat = 1.
    let cfg = SetLossConfig { feature_weight: 2.0, existence_weight: 0.0, ..Default::default() };
    let l = set_loss(&feat, &logits, &[vec![vec![2.0, 3.0]]], &cfg).unwrap();
    assert!((l.feature - 1.0).abs() < 1e-6);
    assert!((l.total.to_scalar::<f32>().unwrap() - 2.0).abs() < 1e-6);
}

#[test]
fn a_learned_slot_is_one_trained_vector_and_draws_no_noise() {
    let dev = Device::Cpu;
    let c = &configs()[1];
    let map = VarMap::new();
    let enc = WorkspaceEncoder::new(c, VarBuilder::from_varmap(&map, DType::F32, &dev).pp("encoder")).unwrap();
    let z = enc.slot_inputs(2, 3, |_| panic!("a learned slot draws no noise")).unwrap();
    assert_eq!(z.dims(), &[2, 3, c.hidden]);
    let slot = map.data().lock().unwrap()["encoder.slot"].as_tensor().to_vec1::<f32>().unwrap();
    for row in z.reshape((6, c.hidden)).unwrap().to_vec2::<f32>().unwrap() {
        assert_eq!(row, slot);
    }
    // Drawn slots take the draws, in order, and add no variable.
    let drawn = WorkspaceModelConfig { slot: SlotInput::Noise, ..c.clone() };
    let map = VarMap::new();
    let enc = WorkspaceEncoder::new(&drawn, VarBuilder::from_varmap(&map, DType::F32, &dev).pp("encoder")).unwrap();
    let z = enc.slot_inputs(1, 2, |n| (0..n).map(|i| i as f32).collect()).unwrap();
    assert_eq!(z.flatten_all().unwrap().to_vec1::<f32>().unwrap(), (0..2 * c.hidden).map(|i| i as f32).collect::<Vec<_>>());
    assert!(!map.data().lock().unwrap().contains_key("encoder.slot"));
}

#[test]
fn a_config_written_before_the_slot_field_reads_as_drawn_slots() {
    let mut json = serde_json::to_value(WorkspaceModelConfig::state(3, 1)).unwrap();
    assert_eq!(json["slot"], "learned");
    json.as_object_mut().unwrap().remove("slot");
    let old: WorkspaceModelConfig = serde_json::from_value(json).unwrap();
    assert_eq!(old.slot, SlotInput::Noise);
}
