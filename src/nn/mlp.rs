//! The reward model's member network (dtr-spec.md §4): obs ⊕ action → 256 → 256 → 256 → 1, the
//! authors' LeakyReLU(0.01) between layers (the paper says ReLU, §14.2) and tanh on the output,
//! so each per-step reward lies in (−1, 1).

use burn::nn::{LeakyRelu, LeakyReluConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::tanh;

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
    act: LeakyRelu,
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
            act: LeakyReluConfig::new().with_negative_slope(self.negative_slope).init(),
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
            h = self.act.forward(layer.forward(h));
        }
        tanh(self.out.forward(h))
    }
}
