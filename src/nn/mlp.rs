//! The reward model's member network (dtr-spec.md §4): obs ⊕ action → 256 → 256 → 256 → 1, the
//! authors' LeakyReLU(0.01) between layers (the paper says ReLU, §14.2) and tanh on the output,
//! so each per-step reward lies in (−1, 1).

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{relu, tanh};

/// Shape of one reward network.
#[derive(Config, Debug, PartialEq)]
pub struct RewardMlpConfig {
    /// Input width: observation + action dimensions.
    pub input: usize,
    /// Hidden width. Authors: 256.
    #[config(default = 256)]
    pub hidden: usize,
    /// Hidden layers. Authors: 3.
    #[config(default = 3)]
    pub depth: usize,
    /// LeakyReLU negative slope. Authors: PyTorch's default 0.01.
    #[config(default = 0.01)]
    pub negative_slope: f64,
}

/// One member: per-step reward r̂_ψ(s, a) ∈ (−1, 1).
#[derive(Module, Debug)]
pub struct RewardMlp {
    layers: Vec<Linear>,
    out: Linear,
    negative_slope: f64,
}

impl RewardMlpConfig {
    /// Builds the network on `device` (PyTorch's default uniform(±1/√fan_in) initialization,
    /// which is burn's default for `Linear` as well).
    pub fn init(&self, device: &Device) -> RewardMlp {
        let mut layers = Vec::with_capacity(self.depth);
        let mut width = self.input;
        for _ in 0..self.depth {
            layers.push(LinearConfig::new(width, self.hidden).init(device));
            width = self.hidden;
        }
        RewardMlp {
            layers,
            out: LinearConfig::new(width, 1).init(device),
            negative_slope: self.negative_slope,
        }
    }
}

impl RewardMlp {
    /// # Shapes
    /// - `x`: `[N, input]` rows of obs ⊕ clipped action
    /// - returns `[N, 1]` rewards
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mut h = x;
        for layer in &self.layers {
            h = leaky_relu(layer.forward(h), self.negative_slope);
        }
        tanh(self.out.forward(h))
    }
}

/// LeakyReLU as s·x + (1 − s)·relu(x): the same function, but built from ops that burn's
/// autodiff runs fused (relu and its backward), where `burn::nn::LeakyRelu` decomposes into a
/// compare + `mask_where` that took a fifth of a training step (perf, flex backend).
/// Without autodiff (inference), burn's own fused op is the faster one.
fn leaky_relu<const D: usize>(x: Tensor<D>, slope: f64) -> Tensor<D> {
    if !x.device().is_autodiff() {
        return burn::tensor::activation::leaky_relu(x, slope);
    }
    x.clone().mul_scalar(slope) + relu(x).mul_scalar(1.0 - slope)
}
