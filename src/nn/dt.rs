//! The Decision Transformer policy of DTR (dtr-spec.md §8; the authors' `ql_DT.py` on kzl's
//! `trajectory_gpt2.py`): tokens (R̂_t, s_t, a_t) with a learned timestep embedding, LayerNorm,
//! embedding dropout, pre-LN GPT-2 blocks with no positional table (causal attention, ReLU
//! MLP where burn's stock encoder uses GELU), a final LayerNorm, and a tanh action head on the
//! state token, so â_t depends on R̂_{≤t}, s_{≤t}, a_{<t}. An optional state head on the action
//! token predicts s_{t+1} (the paper's auxiliary loss, off in the authors' default, §14.1).
//!
//! Written by hand rather than with `burn::nn::transformer` to get GPT-2's exact layout (one
//! fused q,k,v projection `c_attn`, additive −1e4 masks), the ReLU, and [`Dropout`] masks that
//! are seeded per step. Weight names follow GPT-2 (`blocks.i.attn.c_attn`, `ln_1`, `mlp.c_fc`),
//! and burn's `Linear` stores weights `[in, out]`, like GPT-2's `Conv1D`.
//!
//! Dimension letters: `B` batch, `K` context steps, `L = 3K` tokens, `D` embed width, `H`
//! heads, `O` observation width, `A` action width.

use super::dropout::Dropout;
use burn::nn::{Embedding, EmbeddingConfig, Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::TensorData;
use burn::tensor::activation::{relu, softmax, tanh};
use serde::{Deserialize, Serialize};

/// The additive score of a masked attention entry (GPT-2's `masked_bias` and its padding mask).
const MASKED: f32 = -1e4;

/// Shape of a Decision Transformer. Defaults: the authors' (dtr-spec.md §8, §13.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DtConfig {
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Token width (`embed_dim`). Authors: 256.
    pub embed_dim: usize,
    /// GPT blocks (`n_layer`). Authors: 4.
    pub n_layer: usize,
    /// Attention heads (`n_head`). Authors: 4.
    pub n_head: usize,
    /// MLP inner width (`n_inner`). Authors: 4 · embed = 1024.
    pub n_inner: usize,
    /// Rows of the timestep table (`max_ep_len`). Authors: 1000.
    pub max_ep_len: usize,
    /// Embedding, attention and residual dropout. Authors: 0.1.
    pub dropout: f64,
    /// LayerNorm ε. GPT-2: 1e-5.
    pub layer_norm_eps: f64,
    /// Build the state head (predicts s_{t+1} from the action token).
    pub state_head: bool,
}

impl DtConfig {
    /// The authors' architecture for the given widths.
    pub fn new(obs_dim: usize, act_dim: usize) -> DtConfig {
        DtConfig {
            obs_dim,
            act_dim,
            embed_dim: 256,
            n_layer: 4,
            n_head: 4,
            n_inner: 1024,
            max_ep_len: 1000,
            dropout: 0.1,
            layer_norm_eps: 1e-5,
            state_head: false,
        }
    }

    /// Refuses shapes that cannot be built.
    pub fn validate(&self) -> Result<(), String> {
        if self.obs_dim == 0 || self.act_dim == 0 {
            return Err("obs_dim and act_dim must be at least 1".into());
        }
        if self.embed_dim == 0 || self.n_head == 0 || self.n_layer == 0 || self.n_inner == 0 {
            return Err("embed_dim, n_head, n_layer and n_inner must be at least 1".into());
        }
        if !self.embed_dim.is_multiple_of(self.n_head) {
            return Err(format!("embed_dim {} is not a multiple of n_head {}", self.embed_dim, self.n_head));
        }
        if self.max_ep_len == 0 {
            return Err("max_ep_len must be at least 1".into());
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("dropout {} is not in [0, 1)", self.dropout));
        }
        Ok(())
    }

    /// Builds the model: GPT-2's N(0, 0.02) weights and zero biases inside the blocks, PyTorch's
    /// defaults for the embeddings and heads (the authors' modules outside `GPT2Model`).
    pub fn init(&self, device: &Device) -> DecisionTransformer {
        let d = self.embed_dim;
        let gpt = |i: usize, o: usize| gpt_linear(i, o, device);
        let ln = || LayerNormConfig::new(d).with_epsilon(self.layer_norm_eps).init(device);
        let blocks = (0..self.n_layer)
            .map(|_| Block {
                ln_1: ln(),
                attn: Attention { c_attn: gpt(d, 3 * d), c_proj: gpt(d, d), n_head: self.n_head },
                ln_2: ln(),
                mlp: Mlp { c_fc: gpt(d, self.n_inner), c_proj: gpt(self.n_inner, d) },
            })
            .collect();
        DecisionTransformer {
            embed_timestep: EmbeddingConfig::new(self.max_ep_len, d).init(device),
            embed_return: LinearConfig::new(1, d).init(device),
            embed_state: LinearConfig::new(self.obs_dim, d).init(device),
            embed_action: LinearConfig::new(self.act_dim, d).init(device),
            embed_ln: ln(),
            blocks,
            ln_f: ln(),
            predict_action: LinearConfig::new(d, self.act_dim).init(device),
            predict_state: self.state_head.then(|| LinearConfig::new(d, self.obs_dim).init(device)),
        }
    }
}

fn gpt_linear(input: usize, output: usize, device: &Device) -> Linear {
    let mut l = LinearConfig::new(input, output)
        .with_initializer(Initializer::Normal { mean: 0.0, std: 0.02 })
        .init(device);
    l.bias = Some(burn::module::Param::from_tensor(Tensor::zeros([output], device)));
    l
}

/// Causal self-attention with one fused q,k,v projection.
#[derive(Module, Debug)]
pub struct Attention {
    c_attn: Linear,
    c_proj: Linear,
    n_head: usize,
}

impl Attention {
    /// `x` `[B, L, D]`, `bias` `[B, 1, L, L]` additive scores → `[B, L, D]`.
    fn forward(&self, x: Tensor<3>, bias: Tensor<4>, drop: &mut Dropout) -> Tensor<3> {
        let [b, l, d] = x.dims();
        let h = self.n_head;
        let dh = d / h;
        let qkv = self.c_attn.forward(x).reshape([b, l, 3, h, dh]);
        let head = |i: usize| qkv.clone().narrow(2, i, 1).reshape([b, l, h, dh]).swap_dims(1, 2);
        let (q, k, v) = (head(0), head(1), head(2)); // [B, H, L, dh]
        let scores = q.matmul(k.swap_dims(2, 3)).mul_scalar(1.0 / (dh as f64).sqrt()) + bias;
        let weights = drop.apply(softmax(scores, 3));
        let y = weights.matmul(v).swap_dims(1, 2).reshape([b, l, d]);
        drop.apply(self.c_proj.forward(y))
    }
}

/// The position-wise MLP: D → n_inner (ReLU) → D.
#[derive(Module, Debug)]
pub struct Mlp {
    c_fc: Linear,
    c_proj: Linear,
}

/// One pre-LN GPT-2 block.
#[derive(Module, Debug)]
pub struct Block {
    ln_1: LayerNorm,
    attn: Attention,
    ln_2: LayerNorm,
    mlp: Mlp,
}

impl Block {
    fn forward(&self, x: Tensor<3>, bias: Tensor<4>, drop: &mut Dropout) -> Tensor<3> {
        let x = x.clone() + self.attn.forward(self.ln_1.forward(x), bias, drop);
        let h = relu(self.mlp.c_fc.forward(self.ln_2.forward(x.clone())));
        x + drop.apply(self.mlp.c_proj.forward(h))
    }
}

/// The policy network.
#[derive(Module, Debug)]
pub struct DecisionTransformer {
    embed_timestep: Embedding,
    embed_return: Linear,
    embed_state: Linear,
    embed_action: Linear,
    embed_ln: LayerNorm,
    blocks: Vec<Block>,
    ln_f: LayerNorm,
    predict_action: Linear,
    predict_state: Option<Linear>,
}

/// One batch of contexts, already on the device.
#[derive(Debug, Clone)]
pub struct DtInput {
    /// Return-to-go tokens `[B, K, 1]` (scaled).
    pub returns_to_go: Tensor<3>,
    /// Normalized states `[B, K, O]`.
    pub states: Tensor<3>,
    /// Actions `[B, K, A]` (the current step's is a placeholder; it is never attended to by
    /// the state token that predicts it).
    pub actions: Tensor<3>,
    /// Timesteps `[B, K]`, each below `max_ep_len`.
    pub timesteps: Tensor<2, Int>,
    /// Additive attention bias `[B, 1, 3K, 3K]` from [`attention_bias`].
    pub bias: Tensor<4>,
}

/// What the network predicts.
#[derive(Debug, Clone)]
pub struct DtOutput {
    /// â_t for every position `[B, K, A]`, in (−1, 1).
    pub actions: Tensor<3>,
    /// ŝ_{t+1} from the action tokens `[B, K, O]`, when the state head exists.
    pub states: Option<Tensor<3>>,
}

impl DecisionTransformer {
    /// The forward pass; `drop` decides whether (and with which masks) dropout runs.
    pub fn forward(&self, input: DtInput, drop: &mut Dropout) -> DtOutput {
        let [b, k, _] = input.states.dims();
        let d = self.ln_f.gamma.dims()[0];
        let time = self.embed_timestep.forward(input.timesteps);
        let r = self.embed_return.forward(input.returns_to_go) + time.clone();
        let s = self.embed_state.forward(input.states) + time.clone();
        let a = self.embed_action.forward(input.actions) + time;
        // (R_1, s_1, a_1, R_2, …): stack on a new axis after K, then flatten to 3K tokens.
        let x: Tensor<4> = Tensor::stack(vec![r, s, a], 2);
        let mut x = drop.apply(self.embed_ln.forward(x.reshape([b, 3 * k, d])));
        for block in &self.blocks {
            x = block.forward(x, input.bias.clone(), drop);
        }
        let x = self.ln_f.forward(x).reshape([b, k, 3, d]);
        let token = |i: usize| x.clone().narrow(2, i, 1).reshape([b, k, d]);
        let actions = tanh(self.predict_action.forward(token(1)));
        let states = self.predict_state.as_ref().map(|head| head.forward(token(2)));
        DtOutput { actions, states }
    }
}

/// The additive attention bias `[B, 1, 3K, 3K]` for per-step masks `mask` (`B` rows of `K`
/// 0/1 values; 0 = left padding): −1e4 on future tokens (causal) plus −1e4 on padded keys,
/// GPT-2's two masks. Built on the host: it is small next to the activations.
pub fn attention_bias(mask: &[f32], batch: usize, k: usize, device: &Device) -> Tensor<4> {
    let l = 3 * k;
    let mut bias = vec![0f32; batch * l * l];
    for bi in 0..batch {
        for i in 0..l {
            let row = &mut bias[(bi * l + i) * l..(bi * l + i + 1) * l];
            for (j, v) in row.iter_mut().enumerate() {
                if j > i {
                    *v += MASKED;
                }
                if mask[bi * k + j / 3] == 0.0 {
                    *v += MASKED;
                }
            }
        }
    }
    Tensor::from_data(TensorData::new(bias, [batch, 1, l, l]), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(b: usize, k: usize, cfg: &DtConfig, device: &Device, last_action: f32) -> DtInput {
        let n = b * k;
        let f = |w: usize, s: f32| {
            Tensor::<3>::from_data(
                TensorData::new((0..n * w).map(|i| ((i as f32) * s).sin()).collect::<Vec<_>>(), [b, k, w]),
                device,
            )
        };
        let mut acts: Vec<f32> = (0..n * cfg.act_dim).map(|i| ((i as f32) * 0.7).cos()).collect();
        let last = acts.len() - 1;
        acts[last] = last_action;
        let mask = vec![1f32; n];
        DtInput {
            returns_to_go: f(1, 0.3),
            states: f(cfg.obs_dim, 0.1),
            actions: Tensor::from_data(TensorData::new(acts, [b, k, cfg.act_dim]), device),
            timesteps: Tensor::from_data(
                TensorData::new((0..n as i64).map(|i| i % k as i64).collect::<Vec<_>>(), [b, k]),
                device,
            ),
            bias: attention_bias(&mask, b, k, device),
        }
    }

    #[test]
    fn causal_and_shapes() {
        let device = Device::flex();
        let mut cfg = DtConfig::new(5, 2);
        cfg.embed_dim = 32;
        cfg.n_inner = 64;
        cfg.n_layer = 2;
        cfg.max_ep_len = 50;
        let model = cfg.init(&device);
        let a = model.forward(input(2, 6, &cfg, &device, 0.0), &mut Dropout::off());
        assert_eq!(a.actions.dims(), [2, 6, 2]);
        // The last action token is the only thing changed: every state-token prediction,
        // the last one included, must stay bit-identical (it attends to a_{<t} only).
        let b = model.forward(input(2, 6, &cfg, &device, 0.9), &mut Dropout::off());
        let (va, vb) = (
            a.actions.into_data().try_to_vec::<f32>().unwrap(),
            b.actions.into_data().try_to_vec::<f32>().unwrap(),
        );
        assert_eq!(va, vb);
        assert!(va.iter().all(|v| v.abs() < 1.0));
    }

    #[test]
    fn padding_is_masked() {
        // Left padding must not change the predictions at real positions.
        let device = Device::flex();
        let mut cfg = DtConfig::new(3, 1);
        cfg.embed_dim = 16;
        cfg.n_inner = 32;
        cfg.n_layer = 1;
        cfg.n_head = 2;
        cfg.max_ep_len = 20;
        let model = cfg.init(&device);
        let full = input(1, 4, &cfg, &device, 0.0);
        let short = model.forward(
            DtInput {
                returns_to_go: full.returns_to_go.clone().narrow(1, 2, 2),
                states: full.states.clone().narrow(1, 2, 2),
                actions: full.actions.clone().narrow(1, 2, 2),
                timesteps: full.timesteps.clone().narrow(1, 2, 2),
                bias: attention_bias(&[1.0, 1.0], 1, 2, &device),
            },
            &mut Dropout::off(),
        );
        // Same two steps, left-padded with two garbage steps that the mask hides.
        let padded = model.forward(
            DtInput { bias: attention_bias(&[0.0, 0.0, 1.0, 1.0], 1, 4, &device), ..full },
            &mut Dropout::off(),
        );
        let s = short.actions.into_data().try_to_vec::<f32>().unwrap();
        let p = padded.actions.narrow(1, 2, 2).into_data().try_to_vec::<f32>().unwrap();
        for (x, y) in s.iter().zip(&p) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
    }
}
