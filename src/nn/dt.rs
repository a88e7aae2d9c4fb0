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
use burn::tensor::activation::{relu, tanh};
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
    pub fn validate(&self) -> Result<(), super::Error> {
        if self.obs_dim == 0 || self.act_dim == 0 {
            return Err(super::Error::invalid("obs_dim and act_dim must be at least 1"));
        }
        if self.embed_dim == 0 || self.n_head == 0 || self.n_layer == 0 || self.n_inner == 0 {
            return Err(super::Error::invalid("embed_dim, n_head, n_layer and n_inner must be at least 1"));
        }
        if !self.embed_dim.is_multiple_of(self.n_head) {
            return Err(super::Error::Invalid(format!(
                "embed_dim {} is not a multiple of n_head {}",
                self.embed_dim, self.n_head
            )));
        }
        if self.max_ep_len == 0 {
            return Err(super::Error::invalid("max_ep_len must be at least 1"));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(super::Error::Invalid(format!("dropout {} is not in [0, 1)", self.dropout)));
        }
        Ok(())
    }

    /// Builds the model: GPT-2's N(0, 0.02) weights and zero biases inside the blocks, PyTorch's
    /// defaults for the embeddings and heads (the authors' modules outside `GPT2Model`).
    pub fn init(&self, device: &Device) -> DecisionTransformer {
        let d = self.embed_dim;
        let gpt = |i: usize, o: usize| gpt_linear(i, o, device);
        let eps = if crate::learn::mutations::active(crate::learn::mutations::Mutation::LayerNormEpsilon) {
            self.layer_norm_eps * 100.0
        } else {
            self.layer_norm_eps
        };
        let ln = || LayerNormConfig::new(d).with_epsilon(eps).init(device);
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

/// `l` applied to `x` `[B, L, D]` as one `[B·L, D]` matrix product: the same numbers as
/// `l.forward(x)`, but one large product instead of `B` small ones (burn's rank-3 `Linear`
/// broadcasts the weight over the batch; measured on burn-flex, 1.6x slower at B = 500).
fn linear3(l: &Linear, x: Tensor<3>) -> Tensor<3> {
    let [b, n, d] = x.dims();
    let y = l.forward(x.reshape([b * n, d]));
    let out = y.dims()[1];
    y.reshape([b, n, out])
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
        let (q, k, v) = self.qkv(x);
        self.attend(q, k, v, bias, drop, None)
    }

    /// Queries, keys and values `[B, H, L, dh]` of `x` `[B, L, D]` (one fused projection).
    fn qkv(&self, x: Tensor<3>) -> (Tensor<4>, Tensor<4>, Tensor<4>) {
        let [b, l, d] = x.dims();
        let h = self.n_head;
        let qkv = linear3(&self.c_attn, x).reshape([b, l, 3, h, d / h]);
        let head = |i: usize| qkv.clone().narrow(2, i, 1).reshape([b, l, h, d / h]).swap_dims(1, 2);
        (head(0), head(1), head(2))
    }

    /// softmax(q kᵀ / √dh + bias) v with the heads merged and projected: queries `[B, H, Lq, dh]`,
    /// keys and values `[B, H, Lk, dh]`, `bias` `[B, 1, Lq, Lk]` → `[B, Lq, D]`. With `at` =
    /// `Some((t, L))` the one query is token `t` of `L` and dropout uses the full computation's
    /// masks there ([`Dropout::apply_at`]).
    fn attend(
        &self,
        q: Tensor<4>,
        k: Tensor<4>,
        v: Tensor<4>,
        bias: Tensor<4>,
        drop: &mut Dropout,
        at: Option<(usize, usize)>,
    ) -> Tensor<3> {
        let [b, h, lq, dh] = q.dims();
        let scores = q.matmul(k.swap_dims(2, 3)).mul_scalar(1.0 / (dh as f64).sqrt()) + bias;
        let weights = super::fused::softmax_last(scores);
        let weights = match at {
            None => drop.apply(weights),
            Some((t, l)) => drop.apply_at(weights, [b, h, l, l], 2, t),
        };
        let y = weights.matmul(v).swap_dims(1, 2).reshape([b, lq, h * dh]);
        drop_tokens(drop, linear3(&self.c_proj, y), at)
    }
}

/// Dropout on `[B, L, D]` activations, or on token `t` of `L` alone (`at`), with the full
/// computation's mask there.
fn drop_tokens(drop: &mut Dropout, x: Tensor<3>, at: Option<(usize, usize)>) -> Tensor<3> {
    match at {
        None => drop.apply(x),
        Some((t, l)) => {
            let [b, _, d] = x.dims();
            drop.apply_at(x, [b, l, d], 1, t)
        }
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
        self.mlp_residual(x, drop, None)
    }

    /// The MLP half: x + MLP(LN₂(x)) (`at` as in [`Attention::attend`]).
    fn mlp_residual(&self, x: Tensor<3>, drop: &mut Dropout, at: Option<(usize, usize)>) -> Tensor<3> {
        let h = relu(linear3(&self.mlp.c_fc, self.ln_2.forward(x.clone())));
        x + drop_tokens(drop, linear3(&self.mlp.c_proj, h), at)
    }

    /// The block's output at token `t` only, `[B, 1, D]`, from all tokens `x` `[B, L, D]`
    /// (keys and values need them all): the last block when only one position is read. Its
    /// dropout masks are the full computation's, restricted to that token.
    fn forward_at(&self, x: Tensor<3>, bias: Tensor<4>, t: usize, drop: &mut Dropout) -> Tensor<3> {
        let at = Some((t, x.dims()[1]));
        let (q, k, v) = self.attn.qkv(self.ln_1.forward(x.clone()));
        let y = self.attn.attend(q.narrow(2, t, 1), k, v, bias.narrow(2, t, 1), drop, at);
        self.mlp_residual(x.narrow(1, t, 1) + y, drop, at)
    }

    /// The block over a shared prefix `x` `[T, P, D]` (dropout off), with the keys and values
    /// `[T, H, P, dh]` that later tokens attend to.
    fn forward_keeping_kv(&self, x: Tensor<3>, bias: Tensor<4>) -> (Tensor<3>, Tensor<4>, Tensor<4>) {
        let (q, k, v) = self.attn.qkv(self.ln_1.forward(x.clone()));
        let x = x + self.attn.attend(q, k.clone(), v.clone(), bias, &mut Dropout::off(), None);
        (self.mlp_residual(x, &mut Dropout::off(), None), k, v)
    }

    /// The keys and values `[T, H, P, dh]` of a prefix `x` `[T, P, D]` at this block, and nothing
    /// else: what the last block needs of the prefix when only tail tokens are read.
    fn prefix_kv(&self, x: Tensor<3>) -> (Tensor<4>, Tensor<4>) {
        let (_, k, v) = self.attn.qkv(self.ln_1.forward(x));
        (k, v)
    }

    /// The block over tail tokens `x` `[R, T, D]` that attend to a prefix's keys and values
    /// `[R, H, P, dh]` and then to each other; `bias` `[R, 1, T, P + T]`. Dropout off.
    fn forward_tail(&self, x: Tensor<3>, pk: Tensor<4>, pv: Tensor<4>, bias: Tensor<4>) -> Tensor<3> {
        let (q, k, v) = self.attn.qkv(self.ln_1.forward(x.clone()));
        let (k, v) = (Tensor::cat(vec![pk, k], 2), Tensor::cat(vec![pv, v], 2));
        let x = x + self.attn.attend(q, k, v, bias, &mut Dropout::off(), None);
        self.mlp_residual(x, &mut Dropout::off(), None)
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
        let mut x = self.embed(&input, drop);
        for block in &self.blocks {
            x = block.forward(x, input.bias.clone(), drop);
        }
        let x = self.ln_f.forward(x).reshape([b, k, 3, d]);
        let token = |i: usize| x.clone().narrow(2, i, 1).reshape([b, k, d]);
        let actions = tanh(linear3(&self.predict_action, token(1)));
        let states = self.predict_state.as_ref().map(|head| linear3(head, token(2)));
        DtOutput { actions, states }
    }

    /// â at the last step only, `[B, A]`: [`forward`](Self::forward)'s last action (same
    /// dropout masks), with the last block computed at that one token (the n-step bootstrap of
    /// §10.1 reads nothing else).
    pub fn last_actions(&self, input: DtInput, drop: &mut Dropout) -> Tensor<2> {
        let [b, k, _] = input.states.dims();
        let d = self.ln_f.gamma.dims()[0];
        let mut x = self.embed(&input, drop);
        let (last, rest) = self.blocks.split_last().expect("a transformer has a block");
        for block in rest {
            x = block.forward(x, input.bias.clone(), drop);
        }
        let x = last.forward_at(x, input.bias, 3 * (k - 1) + 1, drop);
        tanh(self.predict_action.forward(self.ln_f.forward(x).reshape([b, d])))
    }

    /// The token sequence (R̂_1, s_1, a_1, R̂_2, …) `[B, 3K, D]`: embeddings plus the timestep
    /// embedding, LayerNorm, dropout.
    fn embed(&self, input: &DtInput, drop: &mut Dropout) -> Tensor<3> {
        let [b, k, _] = input.states.dims();
        let d = self.ln_f.gamma.dims()[0];
        let time = self.embed_timestep.forward(input.timesteps.clone());
        let r = linear3(&self.embed_return, input.returns_to_go.clone()) + time.clone();
        let s = linear3(&self.embed_state, input.states.clone()) + time.clone();
        let a = linear3(&self.embed_action, input.actions.clone()) + time;
        // Stack on a new axis after K, then flatten to 3K tokens.
        let x: Tensor<4> = Tensor::stack(vec![r, s, a], 2);
        drop.apply(self.embed_ln.forward(x.reshape([b, 3 * k, d])))
    }

    /// â at the last step for `T·C` candidate rows, `C` per context, that share everything but
    /// their last return-to-go token with their context (K-RTG inference's noisy copies of a
    /// target, §11): the `3(K−1)` tokens before the last step go through the network once per
    /// context, and each row only adds its last return and state tokens, which attend to the
    /// context's keys and values and to each other. A context's `2C` tail tokens are one
    /// query block (a row's pair sees only itself among them), so no key or value is copied
    /// per row. Equal to [`forward`](Self::forward) on the expanded rows (causal attention:
    /// nothing before a token depends on it), without dropout, at about `T + 2TC/(3K)` rows'
    /// cost instead of `TC`.
    ///
    /// `input` holds the `T` contexts (`K ≥ 2` steps; their own last return is unused);
    /// `row_rtg[c·C + j]` is the last return-to-go token of copy `j` of context `c`.
    /// Returns `[T·C, A]`, in that order.
    pub fn last_actions_shared(&self, input: DtInput, copies: usize, row_rtg: &[f32]) -> Tensor<2> {
        let [t, k, _] = input.states.dims();
        assert!(k >= 2, "a shared prefix needs two steps or more");
        assert!(
            copies >= 1 && row_rtg.len() == t * copies,
            "{} rows for {t} contexts of {copies}",
            row_rtg.len()
        );
        let c = copies;
        let device = input.states.device();
        let d = self.ln_f.gamma.dims()[0];
        let p = 3 * (k - 1);
        let time = self.embed_timestep.forward(input.timesteps);
        let r = linear3(&self.embed_return, input.returns_to_go) + time.clone();
        let s = linear3(&self.embed_state, input.states) + time.clone();
        let a = linear3(&self.embed_action, input.actions) + time.clone();
        let first = |x: Tensor<3>| x.narrow(1, 0, k - 1);
        let prefix: Tensor<4> = Tensor::stack(vec![first(r), first(s.clone()), first(a)], 2);
        let mut xp = self.embed_ln.forward(prefix.reshape([t, p, d]));
        // Each copy's last return token (its own value) beside its context's last state
        // token: (R_j, s) pairs, [T, 2C, D].
        let last = |x: Tensor<3>| x.narrow(1, k - 1, 1);
        let rtg = Tensor::<3>::from_data(TensorData::new(row_rtg.to_vec(), [t, c, 1]), &device);
        let r_tail = linear3(&self.embed_return, rtg) + last(time);
        let s_tail = last(s).repeat_dim(1, c);
        let pairs: Tensor<4> = Tensor::stack(vec![r_tail, s_tail], 2);
        let mut xt = self.embed_ln.forward(pairs.reshape([t, 2 * c, d]));
        // Prefix: causal plus its padding; tail: the context's real prefix keys, then its own
        // pair, causally.
        let bias = input.bias.narrow(2, 0, p).narrow(3, 0, p);
        let pad = bias.clone().narrow(2, p - 1, 1); // [T, 1, 1, P]: padding only
        let mut own = vec![MASKED; 4 * c * c];
        for j in 0..c {
            let (rq, sq) = (2 * j, 2 * j + 1);
            own[rq * 2 * c + rq] = 0.0;
            own[sq * 2 * c + rq] = 0.0;
            own[sq * 2 * c + sq] = 0.0;
        }
        let own = Tensor::<4>::from_data(TensorData::new(own, [1, 1, 2 * c, 2 * c]), &device);
        let tail_bias = Tensor::cat(vec![pad.repeat_dim(2, 2 * c), own.repeat_dim(0, t)], 3);
        let last_block = self.blocks.len() - 1;
        for (i, block) in self.blocks.iter().enumerate() {
            // The prefix's own outputs feed the next block only: the last one needs its keys
            // and values alone.
            let (pk, pv) = if i == last_block {
                block.prefix_kv(xp.clone())
            } else {
                let (x, pk, pv) = block.forward_keeping_kv(xp.clone(), bias.clone());
                xp = x;
                (pk, pv)
            };
            xt = block.forward_tail(xt, pk, pv, tail_bias.clone());
        }
        let state_tokens = self.ln_f.forward(xt).reshape([t, c, 2, d]).narrow(2, 1, 1);
        tanh(self.predict_action.forward(state_tokens.reshape([t * c, d])))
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

    /// A two-block network small enough for exact comparisons.
    fn two_blocks(obs: usize, act: usize) -> DtConfig {
        DtConfig {
            embed_dim: 16,
            n_inner: 32,
            n_layer: 2,
            n_head: 2,
            max_ep_len: 20,
            ..DtConfig::new(obs, act)
        }
    }

    #[test]
    fn shared_prefix_rows_equal_the_full_forward() {
        // Three contexts (one left-padded), three rows each that differ in their last return.
        let device = Device::flex();
        let cfg = two_blocks(4, 2);
        let model = cfg.init(&device);
        let (t, k) = (3, 4);
        let full = input(t, k, &cfg, &device, 0.3);
        let mask = [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        let contexts = DtInput { bias: attention_bias(&mask, t, k, &device), ..full };
        let row_context = [0, 0, 0, 1, 1, 1, 2, 2, 2];
        let row_rtg = [0.5, -0.2, 1.5, 0.0, 2.0, -1.0, 0.7, 0.1, -0.4];
        let shared = model.last_actions_shared(contexts.clone(), 3, &row_rtg);
        // The same rows expanded, each with its own last return token.
        let index = Tensor::<1, Int>::from_data(
            TensorData::new(row_context.map(|c| c as i64).to_vec(), [9]),
            &device,
        );
        let pick3 = |x: Tensor<3>| x.select(0, index.clone());
        let mut rtg = pick3(contexts.returns_to_go.clone()).into_data().try_to_vec::<f32>().unwrap();
        for (r, v) in row_rtg.iter().enumerate() {
            rtg[r * k + k - 1] = *v;
        }
        let rows_mask: Vec<f32> =
            row_context.iter().flat_map(|&c| mask[c * k..(c + 1) * k].to_vec()).collect();
        let expanded = DtInput {
            returns_to_go: Tensor::from_data(TensorData::new(rtg, [9, k, 1]), &device),
            states: pick3(contexts.states),
            actions: pick3(contexts.actions),
            timesteps: contexts.timesteps.select(0, index.clone()),
            bias: attention_bias(&rows_mask, 9, k, &device),
        };
        let want = model.forward(expanded, &mut Dropout::off()).actions.narrow(1, k - 1, 1).reshape([9, 2]);
        let (got, want) =
            (shared.into_data().try_to_vec::<f32>().unwrap(), want.into_data().try_to_vec::<f32>().unwrap());
        assert_eq!(got.len(), 18);
        for (x, y) in got.iter().zip(&want) {
            assert!((x - y).abs() < 1e-5, "{got:?} vs {want:?}");
        }
        // The rows of one context differ (each row's own last return reaches its action).
        assert_ne!(got[0..2], got[2..4]);
    }

    #[test]
    fn the_last_step_alone_equals_the_full_forward_with_the_same_dropout() {
        let device = Device::flex();
        let cfg = DtConfig { dropout: 0.3, ..two_blocks(4, 3) };
        let model = cfg.init(&device);
        let (b, k) = (3, 4);
        let mut inp = input(b, k, &cfg, &device, 0.2);
        inp.bias =
            attention_bias(&[0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0], b, k, &device);
        for drop in [Dropout::off(), Dropout::new(0.3, 7)] {
            let full =
                model.forward(inp.clone(), &mut drop.clone()).actions.narrow(1, k - 1, 1).reshape([b, 3]);
            let last = model.last_actions(inp.clone(), &mut drop.clone());
            let (f, l) = (
                full.into_data().try_to_vec::<f32>().unwrap(),
                last.into_data().try_to_vec::<f32>().unwrap(),
            );
            for (x, y) in l.iter().zip(&f) {
                assert!((x - y).abs() < 1e-6, "dropout {}: {l:?} vs {f:?}", drop.is_on());
            }
        }
        // Dropout does change the answer (the check above is not vacuous).
        let off =
            model.last_actions(inp.clone(), &mut Dropout::off()).into_data().try_to_vec::<f32>().unwrap();
        let on = model.last_actions(inp, &mut Dropout::new(0.3, 7)).into_data().try_to_vec::<f32>().unwrap();
        assert_ne!(off, on);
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
