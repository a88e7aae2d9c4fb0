//! Twin Q critics (dtr-spec.md §9; the authors' `ql_DT.py::Critic`): two independent MLPs on
//! normalized state ⊕ action, three hidden layers of 256 with Mish in the authors' code, where
//! the paper's "follow TD3BC" suggests two ReLU layers (§14.10; both are options here).
//! Also the small MLPs of the baselines (TD3+BC's actor, IQL's value and actor).

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{relu, tanh};
use serde::{Deserialize, Serialize};

/// A hidden-layer nonlinearity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Activation {
    /// x · tanh(softplus(x)): the authors' critic.
    #[default]
    Mish,
    /// max(x, 0): TD3+BC's and IQL's networks.
    Relu,
}

/// Mish, x · tanh(softplus(x)): on a CPU one fused pass ([`super::fused::mish`]), elsewhere
/// [`mish_ops`].
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    super::fused::mish(x)
}

/// Mish through one exponential in burn's ops: with n = eˣ,
/// tanh(ln(1 + n)) = (n² + 2n) / (n² + 2n + 2). burn's `mish` calls libm's expm1, log1p and
/// tanh element by element, which took a fifth of a small DTR step (perf); this form costs one
/// exp and a few vector ops, forward and backward. x is capped at 20 inside the exponential,
/// where the ratio is 1 in f32 anyway.
pub fn mish_ops<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let n = x.clone().clamp_max(20.0).exp();
    let p = n.clone() * n.add_scalar(2.0);
    x * p.clone() / p.add_scalar(2.0)
}

/// A plain MLP: `depth` hidden layers of `hidden` units, a linear output, optional tanh.
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
    out: Linear,
    mish: bool,
    tanh_out: bool,
}

/// Shape of an [`Mlp`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MlpConfig {
    /// Input width.
    pub input: usize,
    /// Output width.
    pub output: usize,
    /// Hidden width.
    pub hidden: usize,
    /// Hidden layers.
    pub depth: usize,
    /// Hidden nonlinearity.
    pub activation: Activation,
    /// Squash the output with tanh (actors).
    pub tanh_out: bool,
}

impl MlpConfig {
    /// Builds the network with PyTorch's default `Linear` initialization.
    pub fn init(&self, device: &Device) -> Mlp {
        let mut width = self.input;
        let layers = (0..self.depth)
            .map(|_| {
                let l = LinearConfig::new(width, self.hidden).init(device);
                width = self.hidden;
                l
            })
            .collect();
        Mlp {
            layers,
            out: LinearConfig::new(width, self.output).init(device),
            mish: self.activation == Activation::Mish,
            tanh_out: self.tanh_out,
        }
    }
}

impl Mlp {
    /// `x` `[N, input]` → `[N, output]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mut h = x;
        for layer in &self.layers {
            h = layer.forward(h);
            h = if self.mish { mish(h) } else { relu(h) };
        }
        let y = self.out.forward(h);
        if self.tanh_out { tanh(y) } else { y }
    }
}

/// Q1 and Q2, each `(s ⊕ a) → 1`.
#[derive(Module, Debug)]
pub struct TwinQ {
    q1: Mlp,
    q2: Mlp,
}

impl TwinQ {
    /// Two independent critics for inputs of width `obs + act`.
    pub fn new(
        obs_dim: usize,
        act_dim: usize,
        hidden: usize,
        depth: usize,
        activation: Activation,
        device: &Device,
    ) -> TwinQ {
        let cfg =
            MlpConfig { input: obs_dim + act_dim, output: 1, hidden, depth, activation, tanh_out: false };
        TwinQ { q1: cfg.init(device), q2: cfg.init(device) }
    }

    /// `(Q1, Q2)` of `[N, obs ⊕ act]` rows, each `[N, 1]`.
    pub fn forward(&self, sa: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        (self.q1.forward(sa.clone()), self.q2.forward(sa))
    }

    /// min(Q1, Q2), `[N, 1]`.
    pub fn min(&self, sa: Tensor<2>) -> Tensor<2> {
        let (a, b) = self.forward(sa);
        a.min_pair(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::TensorData;

    #[test]
    fn mish_matches_the_definition() {
        let xs: Vec<f32> = (-400..=400).map(|i| i as f32 * 0.1).collect();
        let n = xs.len();
        let t = Tensor::<1>::from_data(TensorData::new(xs.clone(), [n]), &Device::flex());
        let got = mish(t).into_data().try_to_vec::<f32>().unwrap();
        for (x, g) in xs.iter().zip(got) {
            let want = f64::from(*x) * f64::from(*x).exp().ln_1p().tanh();
            assert!((f64::from(g) - want).abs() < 1e-5 * (1.0 + want.abs()), "mish({x}) = {g}, want {want}");
        }
    }
}
