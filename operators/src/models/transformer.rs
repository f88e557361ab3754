//! Transformer layers in candle with gradients everywhere: layer norm is our fused op with its
//! own backward ([`super::fused`]; candle's fused `LayerNorm` has none), attention is one op
//! each way that never forms the score matrix ([`super::flash_attention`]: scale and causal mask
//! inside), and self-attention keeps a KV cache for step-by-step decoding.
//!
//! Shapes: `B` batch, `T` tokens, `D` model width, `H` heads, `D/H` head width.

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{Init, Module, VarBuilder};

use super::linear::{Linear, linear};

/// Layer norm over the last dimension, `y = (x − mean) / √(var + eps) · weight + bias`.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    /// Weight 1 and bias 0 at `vb` (`weight`, `bias`), as PyTorch initializes them.
    pub fn new(dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?, bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))? })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        super::fused::layer_norm(x, &self.weight, &self.bias, 1e-5)
    }
}

/// Two-layer MLP with GELU: `fc2(gelu(fc1(x)))`.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    /// `input -> hidden -> output` at `vb.pp("fc1")`, `vb.pp("fc2")`.
    pub fn new(input: usize, hidden: usize, output: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc1: linear(input, hidden, vb.pp("fc1"))?, fc2: linear(hidden, output, vb.pp("fc2"))? })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward(x)?.gelu_erf()?)
    }
}

/// Multi-head attention with separate query and key/value inputs.
#[derive(Debug, Clone)]
pub struct Attention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

/// Keys and values of the tokens seen so far, `[B, H, T, D/H]` each.
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    kv: Option<(Tensor, Tensor)>,
}

impl KvCache {
    /// Tokens cached.
    pub fn len(&self) -> usize {
        self.kv.as_ref().map_or(0, |(k, _)| k.dim(2).unwrap_or(0))
    }
    /// Whether nothing is cached.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl Attention {
    /// `dim` wide with `heads` heads at `vb` (`q`, `k`, `v`, `o`).
    pub fn new(dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        if heads == 0 || !dim.is_multiple_of(heads) {
            candle_core::bail!("attention width {dim} is not divisible by {heads} heads");
        }
        Ok(Self {
            q: linear(dim, dim, vb.pp("q"))?,
            k: linear(dim, dim, vb.pp("k"))?,
            v: linear(dim, dim, vb.pp("v"))?,
            o: linear(dim, dim, vb.pp("o"))?,
            heads,
        })
    }

    /// `[B, T, D] -> [B, H, T, D/H]`.
    fn split(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        x.reshape((b, t, self.heads, d / self.heads))?.transpose(1, 2)?.contiguous()
    }

    fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor, causal: bool) -> Result<Tensor> {
        let (b, h, tq, hd) = q.dims4()?;
        // Never the `[B, H, Tq, Tk]` scores: memory linear in the episode's length.
        let out = super::flash_attention::attention(q, k, v, 1.0 / (hd as f64).sqrt(), causal)?;
        self.o.forward(&out.transpose(1, 2)?.reshape((b, tq, h * hd))?)
    }

    /// Queries `[B, Tq, D]` attend to `kv` `[B, Tk, D]`, causally or not: with `causal`, query
    /// i sees keys `0..=Tk − Tq + i`. Returns `[B, Tq, D]`.
    pub fn forward(&self, x: &Tensor, kv: &Tensor, causal: bool) -> Result<Tensor> {
        let q = self.split(&self.q.forward(x)?)?;
        let k = self.split(&self.k.forward(kv)?)?;
        let v = self.split(&self.v.forward(kv)?)?;
        self.attend(&q, &k, &v, causal)
    }

    /// The attention probabilities of `x` `[B, T, D]` attending to itself, `[B, H, T, T]`
    /// (query, key), causally or not: what [`Attention::forward`] weighs its values by. For
    /// analysis only: it materializes the scores that the forward never does.
    pub fn weights(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        let q = self.split(&self.q.forward(x)?)?;
        let k = self.split(&self.k.forward(x)?)?;
        let (_, _, t, hd) = q.dims4()?;
        let scores = (q.matmul(&k.transpose(2, 3)?.contiguous()?)? * (1.0 / (hd as f64).sqrt()))?;
        let scores = match causal {
            true => {
                let mask: Vec<f32> = (0..t).flat_map(|i| (0..t).map(move |j| if j > i { f32::NEG_INFINITY } else { 0.0 })).collect();
                scores.broadcast_add(&Tensor::from_vec(mask, (t, t), x.device())?.to_dtype(scores.dtype())?)?
            }
            false => scores,
        };
        candle_nn::ops::softmax_last_dim(&scores)
    }

    /// Self-attention of new tokens `[B, n, D]` over the cache plus themselves (causally
    /// among the new ones), extending the cache.
    pub fn step(&self, x: &Tensor, cache: &mut KvCache) -> Result<Tensor> {
        let q = self.split(&self.q.forward(x)?)?;
        let (k_new, v_new) = (self.split(&self.k.forward(x)?)?, self.split(&self.v.forward(x)?)?);
        let (k, v) = match cache.kv.take() {
            Some((k, v)) => (Tensor::cat(&[&k, &k_new], 2)?, Tensor::cat(&[&v, &v_new], 2)?),
            None => (k_new, v_new),
        };
        let out = self.attend(&q, &k, &v, true)?;
        // Detached: the cache outlives the step, and a tracked one would keep every earlier
        // step's forward graph alive through `cat`.
        cache.kv = Some((k.detach(), v.detach()));
        Ok(out)
    }
}

/// Pre-norm self-attention block: `x + attn(ln1(x))`, then `x + mlp(ln2(x))`.
#[derive(Debug, Clone)]
pub struct SelfAttentionBlock {
    ln1: LayerNorm,
    attn: Attention,
    ln2: LayerNorm,
    mlp: Mlp,
    dropout: f32,
}

impl SelfAttentionBlock {
    /// A block of width `dim`, MLP width `dim · mlp_ratio`.
    pub fn new(dim: usize, heads: usize, mlp_ratio: f64, dropout: f32, vb: VarBuilder) -> Result<Self> {
        let hidden = (dim as f64 * mlp_ratio).round() as usize;
        Ok(Self {
            ln1: LayerNorm::new(dim, vb.pp("ln1"))?,
            attn: Attention::new(dim, heads, vb.pp("attn"))?,
            ln2: LayerNorm::new(dim, vb.pp("ln2"))?,
            mlp: Mlp::new(dim, hidden, dim, vb.pp("mlp"))?,
            dropout,
        })
    }

    /// `[B, T, D] -> [B, T, D]`, token i attending to tokens `0..=i` if `causal`.
    pub fn forward(&self, x: &Tensor, causal: bool, train: bool) -> Result<Tensor> {
        let h = self.ln1.forward(x)?;
        let x = (x + dropout(&self.attn.forward(&h, &h, causal)?, self.dropout, train)?)?;
        let h = self.mlp.forward(&self.ln2.forward(&x)?)?;
        &x + dropout(&h, self.dropout, train)?
    }

    /// The block's attention probabilities over `x` `[B, T, D]` (its input), `[B, H, T, T]`.
    pub fn attention_weights(&self, x: &Tensor, causal: bool) -> Result<Tensor> {
        self.attn.weights(&self.ln1.forward(x)?, causal)
    }

    /// New tokens `[B, n, D]` through the block with a KV cache (inference).
    pub fn step(&self, x: &Tensor, cache: &mut KvCache) -> Result<Tensor> {
        let x = (x + self.attn.step(&self.ln1.forward(x)?, cache)?)?;
        &x + self.mlp.forward(&self.ln2.forward(&x)?)?
    }
}

/// DETR decoder layer: queries self-attend, cross-attend to one memory token, then an MLP
/// (pre-norm).
///
/// Attention over a single key puts all weight on it whatever the query, so cross-attention to
/// one token is `o(v(memory))` for every query: query and key projections (and a norm of the
/// queries before them) would receive no gradient and are left out; `cross_attn.v` and
/// `cross_attn.o` keep `Attention`'s key names.
#[derive(Debug, Clone)]
pub struct CrossAttentionBlock {
    ln1: LayerNorm,
    self_attn: Attention,
    cross_v: Linear,
    cross_o: Linear,
    ln2: LayerNorm,
    mlp: Mlp,
    dropout: f32,
}

impl CrossAttentionBlock {
    /// A layer of width `dim`, MLP width `dim · mlp_ratio`.
    pub fn new(dim: usize, heads: usize, mlp_ratio: f64, dropout: f32, vb: VarBuilder) -> Result<Self> {
        let hidden = (dim as f64 * mlp_ratio).round() as usize;
        Ok(Self {
            ln1: LayerNorm::new(dim, vb.pp("ln1"))?,
            self_attn: Attention::new(dim, heads, vb.pp("self_attn"))?,
            cross_v: linear(dim, dim, vb.pp("cross_attn.v"))?,
            cross_o: linear(dim, dim, vb.pp("cross_attn.o"))?,
            ln2: LayerNorm::new(dim, vb.pp("ln2"))?,
            mlp: Mlp::new(dim, hidden, dim, vb.pp("mlp"))?,
            dropout,
        })
    }

    /// Queries `[B, Q, D]` over one memory token `[B, 1, D]` -> `[B, Q, D]`.
    pub fn forward(&self, q: &Tensor, memory: &Tensor, train: bool) -> Result<Tensor> {
        self.attend_memory(&self.self_attend(q, train)?, memory, train)
    }

    /// The first half: `q + self_attn(ln1(q))`, the queries among themselves.
    pub fn self_attend(&self, q: &Tensor, train: bool) -> Result<Tensor> {
        let h = self.ln1.forward(q)?;
        q + dropout(&self.self_attn.forward(&h, &h, false)?, self.dropout, train)?
    }

    /// The second half, after [`Self::self_attend`]: the memory token, then the MLP.
    pub fn attend_memory(&self, q: &Tensor, memory: &Tensor, train: bool) -> Result<Tensor> {
        let attended = self.cross_o.forward(&self.cross_v.forward(memory)?)?.broadcast_as(q.shape())?;
        let q = (q + dropout(&attended, self.dropout, train)?)?;
        &q + dropout(&self.mlp.forward(&self.ln2.forward(&q)?)?, self.dropout, train)?
    }

    /// Whether training draws dropout masks (then identical inputs give different outputs).
    pub fn drops_out(&self, train: bool) -> bool {
        train && self.dropout > 0.0
    }
}

/// Dropout in training, identity otherwise.
pub fn dropout(x: &Tensor, p: f32, train: bool) -> Result<Tensor> {
    if train && p > 0.0 { candle_nn::ops::dropout(x, p) } else { Ok(x.clone()) }
}

/// Fixed sinusoidal embedding of positions `0..n`, `[n, dim]` (sin on even, cos on odd
/// components, Vaswani et al.).
pub fn sinusoidal(n: usize, dim: usize, device: &Device) -> Result<Tensor> {
    let mut values = vec![0f32; n * dim];
    for p in 0..n {
        for i in 0..dim {
            let freq = (10000f64).powf(-((i / 2 * 2) as f64) / dim as f64);
            let angle = p as f64 * freq;
            values[p * dim + i] = if i % 2 == 0 { angle.sin() } else { angle.cos() } as f32;
        }
    }
    Tensor::from_vec(values, (n, dim), device)?.to_dtype(DType::F32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    #[test]
    fn the_kv_cache_keeps_no_graph_across_steps() {
        // Weights from a VarMap are variables, so every output is tracked; a tracked cache would
        // keep each earlier step's graph alive until the episode ends.
        let map = VarMap::new();
        let attn = Attention::new(8, 2, VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu)).unwrap();
        let mut cache = KvCache::default();
        for t in 0..3 {
            let x = Tensor::ones((1, 1, 8), DType::F32, &Device::Cpu).unwrap();
            assert!(attn.step(&x, &mut cache).unwrap().track_op());
            let (k, v) = cache.kv.as_ref().unwrap();
            assert!(!k.track_op() && !v.track_op(), "step {t}");
        }
        assert_eq!(cache.len(), 3);
    }

    #[test]
    fn the_weights_are_what_the_forward_weighs_its_values_by() {
        let map = VarMap::new();
        let attn = Attention::new(8, 2, VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu)).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 5, 8), &Device::Cpu).unwrap();
        for causal in [true, false] {
            let weights = attn.weights(&x, causal).unwrap();
            assert_eq!(weights.dims(), [2, 2, 5, 5]);
            // Brute force: the heads' values weighted by them, joined and projected.
            let v = attn.split(&attn.v.forward(&x).unwrap()).unwrap();
            let joined = weights.matmul(&v).unwrap().transpose(1, 2).unwrap().reshape((2, 5, 8)).unwrap();
            let expected = attn.o.forward(&joined).unwrap();
            let got = attn.forward(&x, &x, causal).unwrap();
            let gap = (got - expected).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(gap < 1e-5, "causal {causal}: {gap}");
            let rows = weights.flatten_to(2).unwrap().to_vec2::<f32>().unwrap();
            for (r, row) in rows.iter().enumerate() {
                assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5, "row {r}");
                let query = r % 5;
                assert!(!causal || row[query + 1..].iter().all(|&p| p == 0.0), "row {r} sees ahead: {row:?}");
            }
        }
    }
}
