//! The trained reward ensemble for inference: Eq. (1)'s per-step rewards r̂ summed over a
//! segment, each member's P(b ≻ a), the member mean, saving and loading (`config.json` beside
//! `members.safetensors`).

use super::{Pair, RewardConfig, TrainReport, check_dims};
use crate::data::Dataset;
use crate::data::labels::Segment;
use crate::learn::samplers::PreferenceModel;
use crate::learn::{Error, Result};
use crate::nn::{Backend, RewardMlp, RewardMlpConfig};
use burn::module::Module;
use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The members, as one module so that one safetensors file holds them all.
#[derive(Module, Debug)]
pub struct Members {
    pub(super) members: Vec<RewardMlp>,
}

/// Inputs of a batch of segments: rows of obs ⊕ clip(action), zero-padded to the longest, and
/// the mask of real rows.
pub(super) fn gather(ds: &Dataset, segs: &[Segment], max_len: usize, clip: f32) -> (Vec<f32>, Vec<f32>) {
    let (od, ad) = (ds.obs_dim(), ds.act_dim());
    let width = od + ad;
    let mut x = vec![0f32; segs.len() * max_len * width];
    let mut mask = vec![0f32; segs.len() * max_len];
    for (i, s) in segs.iter().enumerate() {
        for t in 0..s.len {
            let row = s.start + t;
            let at = (i * max_len + t) * width;
            x[at..at + od].copy_from_slice(ds.observations.row(row));
            for (dst, a) in x[at + od..at + width].iter_mut().zip(ds.actions.row(row)) {
                *dst = a.clamp(-clip, clip);
            }
            mask[i * max_len + t] = 1.0;
        }
    }
    (x, mask)
}

/// Segment logits `[B, 2]` = (Σ_t r̂ over a, Σ_t r̂ over b) for one member.
pub(super) fn pair_logits(
    net: &RewardMlp,
    ds: &Dataset,
    batch: &[Pair],
    clip: f32,
    device: &Device,
) -> Tensor<2> {
    let b = batch.len();
    let l = batch.iter().map(|p| p.a.len.max(p.b.len)).max().unwrap_or(1);
    let segs: Vec<Segment> = batch.iter().map(|p| p.a).chain(batch.iter().map(|p| p.b)).collect();
    let (x, mask) = gather(ds, &segs, l, clip);
    let width = ds.obs_dim() + ds.act_dim();
    let x = Tensor::<2>::from_data(TensorData::new(x, [2 * b * l, width]), device); // [2BL, I]
    let mask = Tensor::<3>::from_data(TensorData::new(mask, [2, b, l]), device); // [2, B, L]
    let r = net.forward(x).reshape([2, b, l]) * mask; // [2, B, L]
    r.sum_dim(2).reshape([2, b]).transpose() // [B, 2]
}

/// A trained ensemble for inference.
#[derive(Debug)]
pub struct RewardEnsemble {
    /// The settings it was trained with.
    pub config: RewardConfig,
    /// Observation width it expects.
    pub obs_dim: usize,
    /// Action width it expects.
    pub act_dim: usize,
    pub(super) members: Members,
    pub(super) device: Device,
}

/// What `config.json` of a saved model holds.
#[derive(Debug, Serialize, Deserialize)]
struct SavedConfig {
    config: RewardConfig,
    obs_dim: usize,
    act_dim: usize,
    #[serde(default)]
    report: Option<serde_json::Value>,
}

impl RewardEnsemble {
    fn check_dims(&self, ds: &Dataset) -> Result<()> {
        check_dims(self.obs_dim, self.act_dim, ds)
    }

    /// Per-member P(b ≻ a) = σ(Σ r̂(b) − Σ r̂(a)) for `pairs`, as `[pairs][members]`.
    pub fn member_probabilities(&self, ds: &Dataset, pairs: &[(Segment, Segment)]) -> Result<Vec<Vec<f64>>> {
        self.check_dims(ds)?;
        let batch: Vec<Pair> = pairs.iter().map(|(a, b)| Pair { a: *a, b: *b, y: 0.0 }).collect();
        let mut out = vec![Vec::with_capacity(self.members.members.len()); pairs.len()];
        for chunk_start in (0..batch.len()).step_by(256) {
            let chunk = &batch[chunk_start..(chunk_start + 256).min(batch.len())];
            for net in &self.members.members {
                let logits = pair_logits(net, ds, chunk, self.config.action_clip as f32, &self.device);
                let l: Vec<f32> = logits.into_data().try_to_vec::<f32>().expect("f32 logits");
                for i in 0..chunk.len() {
                    let d = f64::from(l[2 * i + 1] - l[2 * i]);
                    out[chunk_start + i].push(1.0 / (1.0 + (-d).exp()));
                }
            }
        }
        Ok(out)
    }

    /// The ensemble-mean P(b ≻ a) of labeled pairs.
    pub fn predict(&self, ds: &Dataset, pairs: &[Pair]) -> Result<Vec<f64>> {
        let pp: Vec<(Segment, Segment)> = pairs.iter().map(|p| (p.a, p.b)).collect();
        Ok(self
            .member_probabilities(ds, &pp)?
            .iter()
            .map(|m| m.iter().sum::<f64>() / m.len() as f64)
            .collect())
    }

    /// Every member's reward for every raw row, `[M][N]`, in batches of `batch` rows.
    pub fn rewards(&self, ds: &Dataset, batch: usize) -> Result<Vec<Vec<f32>>> {
        self.check_dims(ds)?;
        let width = self.obs_dim + self.act_dim;
        let n = ds.len();
        let mut out = vec![Vec::with_capacity(n); self.members.members.len()];
        let mut x = Vec::with_capacity(batch * width);
        for start in (0..n).step_by(batch.max(1)) {
            let end = (start + batch).min(n);
            x.clear();
            for row in start..end {
                x.extend_from_slice(ds.observations.row(row));
                x.extend(
                    ds.actions
                        .row(row)
                        .iter()
                        .map(|a| a.clamp(-(self.config.action_clip as f32), self.config.action_clip as f32)),
                );
            }
            let t = Tensor::<2>::from_data(TensorData::new(x.clone(), [end - start, width]), &self.device);
            for (m, net) in self.members.members.iter().enumerate() {
                let r: Vec<f32> =
                    net.forward(t.clone()).into_data().try_to_vec::<f32>().expect("f32 rewards");
                out[m].extend(r);
            }
        }
        Ok(out)
    }

    /// Saves `config.json` and `members.safetensors` into `dir`.
    pub fn save(&self, dir: &Path, report: Option<&TrainReport>) -> Result<()> {
        let fail = |problem: String| Error::File { path: dir.to_path_buf(), problem };
        std::fs::create_dir_all(dir).map_err(|e| fail(e.to_string()))?;
        let saved = SavedConfig {
            config: self.config.clone(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            report: report.map(|r| serde_json::to_value(r).expect("reports serialize")),
        };
        let json = serde_json::to_string_pretty(&saved).expect("configs serialize");
        std::fs::write(dir.join("config.json"), json).map_err(|e| fail(e.to_string()))?;
        let weights = dir.join("members.safetensors");
        self.members
            .save_into(&mut SafetensorsStore::from_file(&weights).overwrite(true))
            .map_err(|e| fail(format!("writing {}: {e}", weights.display())))
    }

    /// Loads a model saved by [`RewardEnsemble::save`] onto `device` (`None`: its own).
    pub fn load(dir: &Path, device: Option<Backend>) -> Result<RewardEnsemble> {
        let fail = |problem: String| Error::File { path: dir.to_path_buf(), problem };
        let text = std::fs::read_to_string(dir.join("config.json"))
            .map_err(|e| fail(format!("config.json: {e}")))?;
        let saved: SavedConfig =
            serde_json::from_str(&text).map_err(|e| fail(format!("config.json: {e}")))?;
        let mut config = saved.config;
        if let Some(d) = device {
            config.device = d;
        }
        config.validate().map_err(|e| fail(format!("config.json: {e}")))?;
        let dev = config.device.device()?;
        let mut members = new_members(&config, saved.obs_dim + saved.act_dim, &dev);
        let weights = dir.join("members.safetensors");
        let applied = members
            .load_from(&mut SafetensorsStore::from_file(&weights))
            .map_err(|e| fail(format!("{}: {e}", weights.display())))?;
        if !applied.missing.is_empty() {
            return Err(fail(format!(
                "{} lacks {} tensors (another architecture?)",
                weights.display(),
                applied.missing.len()
            )));
        }
        Ok(RewardEnsemble { config, obs_dim: saved.obs_dim, act_dim: saved.act_dim, members, device: dev })
    }
}

impl PreferenceModel for RewardEnsemble {
    fn member_probs(&self, ds: &Dataset, pairs: &[(Segment, Segment)]) -> Result<Vec<Vec<f64>>> {
        self.member_probabilities(ds, pairs)
    }
}

pub(super) fn new_members(config: &RewardConfig, input: usize, device: &Device) -> Members {
    let net = RewardMlpConfig::new(input)
        .with_hidden(config.hidden)
        .with_depth(config.depth)
        .with_negative_slope(config.negative_slope);
    Members { members: (0..config.members).map(|_| net.init(device)).collect() }
}
