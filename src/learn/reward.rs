//! The reward ensemble of DTR's Phase I: paper §"Relabel Offline Data by Ensemble
//! Normalization" and Appendix D2; the authors' code `reward_learning/rlhf/reward_model.py`
//! (dtr-spec.md §§3-4, differences §14.2-3).
//!
//! Each member ψ_m maps one step (s, a) to r̂ ∈ (−1, 1) ([`RewardMlp`]). A segment's logit is its
//! summed reward, and the preference follows Bradley-Terry,
//!   Eq. (1): P_ψ(σ¹ ≻ σ⁰) = exp Σ_t r̂(s¹_t, a¹_t) / Σ_{i∈{0,1}} exp Σ_t r̂(sⁱ_t, aⁱ_t),
//! trained with the soft-label cross-entropy (y = P(b ≻ a); ties y = 0.5 stay in the loss)
//!   Eq. (2): L_CE = −E[(1 − y) log P_ψ(σ⁰ ≻ σ¹) + y log P_ψ(σ¹ ≻ σ⁰)].
//! Members share nothing; each draws its own permutation of the pairs every epoch, and training
//! stops once the epoch's training accuracy passes 0.968 (or after `max_epochs`).
//!
//! Dimension letters: `B` pairs in a batch, `L` steps per segment (the longest in the batch;
//! shorter segments are masked), `I` = obs + action width, `M` members.

use super::samplers::PreferenceModel;
use super::{Error, Result};
use crate::data::Dataset;
use crate::data::labels::{Aggregation, Label, Segment};
use crate::nn::{Backend, RewardMlp, RewardMlpConfig};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::activation::log_softmax;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Every hyperparameter of reward learning, with the authors' defaults and their source.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RewardConfig {
    /// Ensemble size. Authors: `ensemble_size: 3` (dtr-spec §4).
    pub members: usize,
    /// Hidden width. Authors: 256.
    pub hidden: usize,
    /// Hidden layers. Authors: 3.
    pub depth: usize,
    /// LeakyReLU slope. Authors: 0.01 (paper: ReLU, dtr-spec §14.2).
    pub negative_slope: f64,
    /// Adam learning rate. Authors: 3e-4.
    pub lr: f64,
    /// Adam ε. Authors (PyTorch default): 1e-8, where burn's default is 1e-5.
    pub adam_epsilon: f64,
    /// Pairs per minibatch. Authors: 64.
    pub batch_size: usize,
    /// Epoch limit. Authors' code and README: 50 (paper: 100, dtr-spec §14.3).
    pub max_epochs: usize,
    /// Stop once an epoch's training accuracy exceeds this. Authors: 0.968.
    pub stop_accuracy: f64,
    /// A minibatch without any non-tie pair counts as this accuracy. Authors: 0.7.
    pub no_tie_accuracy: f64,
    /// Actions are clipped to ±this before the network sees them. Authors: 0.999.
    pub action_clip: f64,
    /// Share of the labels held out for validation accuracy. Authors: 0 (no split); preflab
    /// reports held-out accuracy by default.
    pub validation_fraction: f64,
    /// Seed of initialization, permutations and the split. Authors' README: 999.
    pub seed: u64,
    /// Compute device.
    pub device: Backend,
}

impl RewardConfig {
    /// Refuses settings that cannot train (zero sizes, a non-positive clip or rate).
    pub fn validate(&self) -> Result<()> {
        let bad = |what: &str| Err(Error::Invalid(format!("reward config: {what}")));
        if self.members == 0 || self.hidden == 0 || self.batch_size == 0 {
            return bad("members, hidden and batch_size must be at least 1");
        }
        // NaN fails these too.
        let positive = |x: f64| x > 0.0 && x.is_finite();
        if !positive(self.action_clip) {
            return bad("action_clip must be positive");
        }
        if !positive(self.lr) || !positive(self.adam_epsilon) {
            return bad("lr and adam_epsilon must be positive");
        }
        if !(0.0..1.0).contains(&self.validation_fraction) {
            return bad("validation_fraction must be in [0, 1)");
        }
        Ok(())
    }
}

impl Default for RewardConfig {
    fn default() -> Self {
        RewardConfig {
            members: 3,
            hidden: 256,
            depth: 3,
            negative_slope: 0.01,
            lr: 3e-4,
            adam_epsilon: 1e-8,
            batch_size: 64,
            max_epochs: 50,
            stop_accuracy: 0.968,
            no_tie_accuracy: 0.7,
            action_clip: 0.999,
            validation_fraction: 0.1,
            seed: 999,
            device: Backend::Flex,
        }
    }
}

/// A label as training needs it: two segments and the target y = P(b ≻ a).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    /// First segment.
    pub a: Segment,
    /// Second segment.
    pub b: Segment,
    /// Target.
    pub y: f32,
}

/// The trainable pairs of a label set: skips left out, and several labels of one pair (k
/// annotators) merged into their mean y, so a pair counts once and cannot sit on both sides of
/// the validation split.
pub fn pairs_of(labels: &[Label]) -> Vec<Pair> {
    crate::data::labels::aggregate(labels, Aggregation::Mean, &Default::default(), None)
        .into_iter()
        .map(|p| Pair { a: p.a, b: p.b, y: p.y as f32 })
        .collect()
}

/// The members, as one module so that one safetensors file holds them all.
#[derive(Module, Debug)]
pub struct Members {
    members: Vec<RewardMlp>,
}

/// Progress of training, reported once per epoch (or per 100 fine-tuning steps).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Progress {
    /// Epochs (or steps) done.
    pub done: usize,
    /// Epoch (or step) limit.
    pub total: usize,
    /// Mean cross-entropy over members and minibatches.
    pub loss: f64,
    /// Training accuracy as the authors compute it (pre-update, non-tie pairs).
    pub accuracy: f64,
}

/// What a training run did.
#[derive(Debug, Clone, Serialize)]
pub struct TrainReport {
    /// Epochs run (or fine-tuning steps, for [`RewardTrainer::fine_tune`]).
    pub epochs: usize,
    /// Whether the accuracy criterion stopped it early.
    pub stopped_early: bool,
    /// Last epoch's training accuracy.
    pub train_accuracy: f64,
    /// Last epoch's mean loss.
    pub train_loss: f64,
    /// Ensemble accuracy on the held-out pairs ([`accuracy`]'s rule), if any were held out.
    pub validation_accuracy: Option<f64>,
    /// Pairs trained on.
    pub train_pairs: usize,
    /// Pairs held out.
    pub validation_pairs: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// Inputs of a batch of segments: rows of obs ⊕ clip(action), zero-padded to the longest, and
/// the mask of real rows.
fn gather(ds: &Dataset, segs: &[Segment], max_len: usize, clip: f32) -> (Vec<f32>, Vec<f32>) {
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
fn pair_logits(net: &RewardMlp, ds: &Dataset, batch: &[Pair], clip: f32, device: &Device) -> Tensor<2> {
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

/// Eq. (2) with soft targets: −mean_b Σ_j y_bj log softmax(logits_b)_j, y_b = (1 − y, y).
///
/// # Shapes
/// - `logits`: `[B, 2]`; `y`: `[B]` values of P(b ≻ a)
pub fn bradley_terry_loss(logits: Tensor<2>, y: &[f32]) -> Tensor<1> {
    let b = y.len();
    let target: Vec<f32> = y.iter().flat_map(|y| [1.0 - y, *y]).collect();
    let target = Tensor::<2>::from_data(TensorData::new(target, [b, 2]), &logits.device());
    (log_softmax(logits, 1) * target).sum_dim(1).mean().neg()
}

/// The authors' minibatch accuracy: non-tie pairs (y ≠ 0.5) whose larger logit is the
/// preferred segment's, or `no_tie` when the batch has no such pair.
fn batch_accuracy(logits: &[f32], batch: &[Pair], no_tie: f64) -> f64 {
    let (mut right, mut n) = (0usize, 0usize);
    for (i, p) in batch.iter().enumerate() {
        if p.y == 0.5 {
            continue;
        }
        n += 1;
        right += usize::from((logits[2 * i + 1] > logits[2 * i]) == (p.y > 0.5));
    }
    if n == 0 { no_tie } else { right as f64 / n as f64 }
}

/// The ensemble's accuracy on labeled pairs from its P(b ≻ a) (members averaged): a strict
/// preference counts as right when P is on its side of 0.5, a tie (y = 0.5) when P is within
/// 0.1 of 0.5.
pub fn accuracy(p_b: &[f64], pairs: &[Pair]) -> f64 {
    let right = p_b
        .iter()
        .zip(pairs)
        .filter(
            |(p, pair)| if pair.y == 0.5 { (**p - 0.5).abs() < 0.1 } else { (**p > 0.5) == (pair.y > 0.5) },
        )
        .count();
    right as f64 / pairs.len().max(1) as f64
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
    members: Members,
    device: Device,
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

fn new_members(config: &RewardConfig, input: usize, device: &Device) -> Members {
    let net = RewardMlpConfig::new(input)
        .with_hidden(config.hidden)
        .with_depth(config.depth)
        .with_negative_slope(config.negative_slope);
    Members { members: (0..config.members).map(|_| net.init(device)).collect() }
}

/// How long incremental retraining runs and how much it replays.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FineTune {
    /// Minibatch steps per member (the most, with `stop_accuracy`).
    pub steps: usize,
    /// Share of each minibatch drawn from the old labels.
    pub replay: f64,
    /// Stop once the mean training accuracy of the last `check_every` steps passes this: the
    /// authors' per-epoch criterion of [`RewardConfig::stop_accuracy`], with a pass over the
    /// new pairs as the epoch. `None`: run every step.
    #[serde(default)]
    pub stop_accuracy: Option<f64>,
    /// Steps per accuracy check under `stop_accuracy` (0: every 100).
    #[serde(default)]
    pub check_every: usize,
}

impl FineTune {
    /// `steps` steps replaying a `replay` share, no early stop.
    pub fn fixed(steps: usize, replay: f64) -> FineTune {
        FineTune { steps, replay, stop_accuracy: None, check_every: 0 }
    }
}

/// The training state: members on an autodiff device, one Adam each, the RNG. Kept by the
/// server between label batches so that retraining continues where it stopped.
pub struct RewardTrainer {
    config: RewardConfig,
    obs_dim: usize,
    act_dim: usize,
    nets: Vec<RewardMlp>,
    optims: Vec<burn::optim::ModuleOptimizer>,
    rng: ChaCha8Rng,
    device: Device,
}

impl RewardTrainer {
    /// Fresh members for `ds`'s widths.
    pub fn new(config: RewardConfig, ds: &Dataset) -> Result<RewardTrainer> {
        config.validate()?;
        let device = config.device.device()?.autodiff();
        let nets = crate::nn::seeded_init(&device, config.seed, || {
            let members = new_members(&config, ds.obs_dim() + ds.act_dim(), &device).members;
            members.iter().for_each(crate::nn::materialize);
            members
        });
        let optims =
            nets.iter().map(|_| AdamConfig::new().with_epsilon(config.adam_epsilon as f32).init()).collect();
        let rng = ChaCha8Rng::seed_from_u64(config.seed);
        Ok(RewardTrainer { obs_dim: ds.obs_dim(), act_dim: ds.act_dim(), config, nets, optims, rng, device })
    }

    fn check_dims(&self, ds: &Dataset) -> Result<()> {
        check_dims(self.obs_dim, self.act_dim, ds)
    }

    /// One optimizer step of member `m` on `batch`; returns (loss, pre-update accuracy).
    fn step(&mut self, m: usize, ds: &Dataset, batch: &[Pair]) -> (f64, f64) {
        let logits = pair_logits(&self.nets[m], ds, batch, self.config.action_clip as f32, &self.device);
        let ys: Vec<f32> = batch.iter().map(|p| p.y).collect();
        let loss = bradley_terry_loss(logits.clone(), &ys);
        let logit_values: Vec<f32> = logits.inner().into_data().try_to_vec::<f32>().expect("f32 logits");
        let loss_value = f64::from(loss.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(loss.backward(), &self.nets[m]);
        let net = self.nets[m].clone();
        self.nets[m] = self.optims[m].step(self.config.lr, net, grads);
        (loss_value, batch_accuracy(&logit_values, batch, self.config.no_tie_accuracy))
    }

    /// Trains from the current weights on `pairs` by epochs, as the authors do: each member
    /// its own permutation each epoch, stop when the epoch accuracy passes `stop_accuracy`.
    pub fn train_epochs(
        &mut self,
        ds: &Dataset,
        pairs: &[Pair],
        progress: &mut dyn FnMut(Progress),
        cancel: &dyn Fn() -> bool,
    ) -> Result<(usize, bool, f64, f64)> {
        self.check_dims(ds)?;
        check_pairs(ds, pairs)?;
        let n = pairs.len();
        let bs = self.config.batch_size;
        let batches = n.div_ceil(bs);
        let mut last = (0, false, 0.0, 0.0);
        for epoch in 0..self.config.max_epochs {
            let perms: Vec<Vec<usize>> = (0..self.nets.len())
                .map(|_| {
                    let mut p: Vec<usize> = (0..n).collect();
                    p.shuffle(&mut self.rng);
                    p
                })
                .collect();
            let (mut loss_sum, mut acc_sum, mut count) = (0.0, 0.0, 0usize);
            for i in 0..batches {
                if cancel() {
                    return Err(Error::Cancelled);
                }
                for (m, perm) in perms.iter().enumerate() {
                    let batch: Vec<Pair> =
                        perm[i * bs..((i + 1) * bs).min(n)].iter().map(|&k| pairs[k]).collect();
                    let (l, a) = self.step(m, ds, &batch);
                    loss_sum += l;
                    acc_sum += a;
                    count += 1;
                }
            }
            let (loss, acc) = (loss_sum / count as f64, acc_sum / count as f64);
            progress(Progress { done: epoch + 1, total: self.config.max_epochs, loss, accuracy: acc });
            last = (epoch + 1, false, acc, loss);
            if acc > self.config.stop_accuracy {
                last.1 = true;
                break;
            }
        }
        Ok(last)
    }

    /// Incremental retraining: `steps` minibatch steps per member (fewer once `stop_accuracy`
    /// is passed), each batch drawn from the new pairs and, for a `replay` share of it, from
    /// the old ones (so earlier labels are not forgotten), continuing from the current weights
    /// and optimizer state. Returns the last loss, accuracy and the steps run.
    pub fn fine_tune(
        &mut self,
        ds: &Dataset,
        new: &[Pair],
        old: &[Pair],
        schedule: FineTune,
        progress: &mut dyn FnMut(Progress),
        cancel: &dyn Fn() -> bool,
    ) -> Result<(f64, f64, usize)> {
        self.check_dims(ds)?;
        check_pairs(ds, new)?;
        if !old.is_empty() {
            check_pairs(ds, old)?;
        }
        let FineTune { steps, replay, stop_accuracy, check_every } = schedule;
        let check_every = if check_every == 0 { 100 } else { check_every };
        let mut window = 0.0;
        let bs = self.config.batch_size;
        let (n_new, n_old) = replay_split(bs, replay, !old.is_empty());
        let (mut loss, mut acc) = (0.0, 0.0);
        use rand::Rng;
        for s in 0..steps {
            if cancel() {
                return Err(Error::Cancelled);
            }
            let (mut ls, mut a_s) = (0.0, 0.0);
            for m in 0..self.nets.len() {
                let mut batch: Vec<Pair> = Vec::with_capacity(bs);
                for _ in 0..n_new.max(1) {
                    batch.push(new[self.rng.random_range(0..new.len())]);
                }
                for _ in 0..n_old {
                    batch.push(old[self.rng.random_range(0..old.len())]);
                }
                let (l, a) = self.step(m, ds, &batch);
                ls += l;
                a_s += a;
            }
            loss = ls / self.nets.len() as f64;
            acc = a_s / self.nets.len() as f64;
            if (s + 1) % 100 == 0 || s + 1 == steps {
                progress(Progress { done: s + 1, total: steps, loss, accuracy: acc });
            }
            window += acc;
            if (s + 1) % check_every == 0 {
                let mean = window / check_every as f64;
                window = 0.0;
                if stop_accuracy.is_some_and(|stop| mean > stop) {
                    progress(Progress { done: s + 1, total: steps, loss, accuracy: acc });
                    return Ok((loss, acc, s + 1));
                }
            }
        }
        Ok((loss, acc, steps))
    }

    /// A copy for inference (no autodiff).
    pub fn ensemble(&self) -> Result<RewardEnsemble> {
        let device = self.config.device.device()?;
        let members = Members { members: self.nets.iter().map(|n| n.valid()).collect() };
        Ok(RewardEnsemble {
            config: self.config.clone(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            members,
            device,
        })
    }

    /// Continues from a saved ensemble (fresh Adam moments: burn cannot restore them from the
    /// inference copy).
    pub fn from_ensemble(e: &RewardEnsemble, seed: u64) -> Result<RewardTrainer> {
        let device = e.config.device.device()?.autodiff();
        // fork moves the weights onto the autodiff device; train() turns gradient tracking back
        // on (the inference copy has it off).
        let nets: Vec<RewardMlp> =
            e.members.members.iter().map(|n| n.clone().fork(&device).train()).collect();
        let optims = nets
            .iter()
            .map(|_| AdamConfig::new().with_epsilon(e.config.adam_epsilon as f32).init())
            .collect();
        Ok(RewardTrainer {
            config: e.config.clone(),
            obs_dim: e.obs_dim,
            act_dim: e.act_dim,
            nets,
            optims,
            rng: ChaCha8Rng::seed_from_u64(seed),
            device,
        })
    }
}

/// The dataset has the widths the model was built for.
fn check_dims(obs_dim: usize, act_dim: usize, ds: &Dataset) -> Result<()> {
    if (ds.obs_dim(), ds.act_dim()) != (obs_dim, act_dim) {
        return Err(Error::Invalid(format!(
            "the reward model expects obs {obs_dim} + action {act_dim}, the dataset has {} + {}",
            ds.obs_dim(),
            ds.act_dim()
        )));
    }
    Ok(())
}

fn check_pairs(ds: &Dataset, pairs: &[Pair]) -> Result<()> {
    if pairs.is_empty() {
        return Err(Error::Invalid("no labeled pairs to train on (skips do not count)".into()));
    }
    if let Some(p) =
        pairs.iter().find(|p| p.a.end() > ds.len() || p.b.end() > ds.len() || p.a.len == 0 || p.b.len == 0)
    {
        return Err(Error::Invalid(format!(
            "pair ({}+{}, {}+{}) runs past the dataset's {} rows",
            p.a.start,
            p.a.len,
            p.b.start,
            p.b.len,
            ds.len()
        )));
    }
    Ok(())
}

/// Splits `pairs` into (held out, trained on): a pair is held out when a hash of its two
/// segments (in either order) and `seed` falls below `fraction`. The split depends on each
/// pair alone, not on which others are present, so as labels arrive a held-out pair stays held
/// out: reward versions trained on growing label sets are scored on nested held-out sets and
/// a fine-tune never trains on a pair an earlier version was scored on. (A seeded shuffle of
/// the whole set, the usual split, reshuffles with every new label.)
pub fn holdout(pairs: &[Pair], fraction: f64, seed: u64) -> (Vec<Pair>, Vec<Pair>) {
    let fraction = fraction.clamp(0.0, 0.9);
    let key = |s: Segment| ((s.start as u64) << 20) ^ s.len as u64;
    pairs.iter().partition(|p| {
        let (lo, hi) = if key(p.a) <= key(p.b) { (p.a, p.b) } else { (p.b, p.a) };
        let mut h = splitmix(seed ^ 0x5eed);
        for x in [lo.start as u64, lo.len as u64, hi.start as u64, hi.len as u64] {
            h = splitmix(h ^ x);
        }
        ((h >> 11) as f64 / (1u64 << 53) as f64) < fraction
    })
}

/// SplitMix64's finalizer: a well-mixed 64-bit hash step.
fn splitmix(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Trains an ensemble from scratch on `labels` (skips left out), holding out
/// `validation_fraction` of the pairs (seeded) to report accuracy on.
pub fn train(
    config: &RewardConfig,
    ds: &Dataset,
    labels: &[Label],
    progress: &mut dyn FnMut(Progress),
    cancel: &dyn Fn() -> bool,
) -> Result<(RewardEnsemble, TrainReport)> {
    let t0 = std::time::Instant::now();
    let pairs = pairs_of(labels);
    let (val, train_pairs) = holdout(&pairs, config.validation_fraction, config.seed);
    let (val, train_pairs) = (val.as_slice(), train_pairs.as_slice());
    let mut trainer = RewardTrainer::new(config.clone(), ds)?;
    let (epochs, stopped_early, train_accuracy, train_loss) =
        trainer.train_epochs(ds, train_pairs, progress, cancel)?;
    let ensemble = trainer.ensemble()?;
    let validation_accuracy =
        if val.is_empty() { None } else { Some(accuracy(&ensemble.predict(ds, val)?, val)) };
    let report = TrainReport {
        epochs,
        stopped_early,
        train_accuracy,
        train_loss,
        validation_accuracy,
        train_pairs: train_pairs.len(),
        validation_pairs: val.len(),
        seconds: t0.elapsed().as_secs_f64(),
    };
    Ok((ensemble, report))
}

/// Pairs per minibatch of `batch_size` in a fine-tune: `(new, replayed)`. A `replay` share
/// of each batch comes from the labels the model already learned (none when there are none).
pub fn replay_split(batch_size: usize, replay: f64, has_old: bool) -> (usize, usize) {
    let old = if has_old { ((batch_size as f64) * replay.clamp(0.0, 1.0)).round() as usize } else { 0 };
    (batch_size - old.min(batch_size), old.min(batch_size))
}

/// How an incremental retraining runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Retrain {
    /// Minibatch steps per member (the most, with `early_stop`).
    pub steps: usize,
    /// Share of each minibatch replayed from the labels the model already learned.
    pub replay: f64,
    /// Stop, as training from scratch does, once a pass over the new pairs has a mean
    /// training accuracy above the model's `stop_accuracy`.
    pub early_stop: bool,
}

/// The labels of `set` that a model trained on `seen` has not learned, and the rest:
/// `(new, old)`. New are the pairs it never saw and those it saw with another target (a pair
/// that got one more label since).
pub fn split_seen(set: &[Label], seen: &[Label]) -> (Vec<Label>, Vec<Label>) {
    let key = |l: &Label| (l.a, l.b, l.y.map(f64::to_bits));
    let seen: std::collections::HashSet<_> = seen.iter().map(key).collect();
    let (old, new): (Vec<Label>, Vec<Label>) = set.iter().cloned().partition(|l| seen.contains(&key(l)));
    (new, old)
}

/// Incremental retraining (DTR's phase I as labels arrive): continues `prev` on the `new`
/// labels, replaying `old` ones so they are not forgotten. Held-out pairs are chosen by
/// [`holdout`] with `prev`'s seed, a split that depends only on each pair, so a fine-tune
/// never trains on a pair an earlier version was scored on; the report's validation accuracy
/// is over the held-out pairs of both sets. `seed` drives the minibatch draws and
/// `validation_fraction` the held-out share.
#[allow(clippy::too_many_arguments)]
pub fn fine_tune(
    prev: &RewardEnsemble,
    seed: u64,
    validation_fraction: f64,
    ds: &Dataset,
    new: &[Label],
    old: &[Label],
    run: Retrain,
    progress: &mut dyn FnMut(Progress),
    cancel: &dyn Fn() -> bool,
) -> Result<(RewardEnsemble, TrainReport)> {
    let t0 = std::time::Instant::now();
    let (val_new, train_new) = holdout(&pairs_of(new), validation_fraction, prev.config.seed);
    let (val_old, train_old) = holdout(&pairs_of(old), validation_fraction, prev.config.seed);
    let mut trainer = RewardTrainer::from_ensemble(prev, seed)?;
    // A pass over the new pairs: the new share of each batch is what a step sees of them.
    let (new_per_batch, _) = replay_split(prev.config.batch_size, run.replay, !train_old.is_empty());
    let schedule = FineTune {
        steps: run.steps,
        replay: run.replay,
        stop_accuracy: run.early_stop.then_some(prev.config.stop_accuracy),
        check_every: train_new.len().div_ceil(new_per_batch.max(1)),
    };
    let (loss, acc, steps_run) = trainer.fine_tune(ds, &train_new, &train_old, schedule, progress, cancel)?;
    let ensemble = trainer.ensemble()?;
    let val: Vec<Pair> = val_new.into_iter().chain(val_old).collect();
    let validation_accuracy =
        if val.is_empty() { None } else { Some(accuracy(&ensemble.predict(ds, &val)?, &val)) };
    let report = TrainReport {
        epochs: steps_run,
        stopped_early: steps_run < run.steps,
        train_accuracy: acc,
        train_loss: loss,
        validation_accuracy,
        train_pairs: train_new.len() + train_old.len(),
        validation_pairs: val.len(),
        seconds: t0.elapsed().as_secs_f64(),
    };
    Ok((ensemble, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fine_tune_learns_what_is_new_or_changed_and_replays_the_rest() {
        let seg = |start| Segment { start, len: 5 };
        let label = |a, b, y| Label::by_teacher(seg(a), seg(b), Some(y), "t");
        let seen = vec![label(0, 10, 1.0), label(20, 30, 0.0), label(40, 50, 0.5)];
        // One pair unchanged, one with a new target (one more label), one never seen.
        let set = vec![label(0, 10, 1.0), label(20, 30, 0.25), label(60, 70, 1.0)];
        let (new, old) = split_seen(&set, &seen);
        assert_eq!(new, vec![set[1].clone(), set[2].clone()]);
        assert_eq!(old, vec![set[0].clone()]);
        // The batch split: half of 64 replayed, none without old labels, never past the batch.
        assert_eq!(replay_split(64, 0.5, true), (32, 32));
        assert_eq!(replay_split(64, 0.5, false), (64, 0));
        assert_eq!(replay_split(64, 7.0, true), (0, 64));
    }

    #[test]
    fn loss_matches_a_hand_computed_value() {
        // logits (0, 1): log softmax = (−1.3132617, −0.3132617); y = 1 → 0.3132617.
        // logits (2, 0): (−0.126928, −2.126928); y = 0.5 → (0.126928 + 2.126928)/2 = 1.126928.
        // Mean: 0.7200949.
        let dev = Device::flex();
        let logits = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 1.0, 2.0, 0.0], [2, 2]), &dev);
        let loss: f32 = bradley_terry_loss(logits, &[1.0, 0.5]).into_scalar();
        assert!((loss - 0.720_094_9).abs() < 1e-6, "{loss}");
    }

    #[test]
    fn holdout_is_stable_as_pairs_arrive() {
        let seg = |s| Segment { start: s, len: 10 };
        let pairs: Vec<Pair> = (0..400).map(|i| Pair { a: seg(i * 7), b: seg(i * 13 + 3), y: 1.0 }).collect();
        let (val_small, _) = holdout(&pairs[..200], 0.1, 7);
        let (val_all, train_all) = holdout(&pairs, 0.1, 7);
        assert!(val_small.iter().all(|p| val_all.contains(p)), "a held-out pair left the held-out set");
        assert_eq!(val_all.len() + train_all.len(), 400);
        assert!((20..=60).contains(&val_all.len()), "{} held out of 400 at 10%", val_all.len());
        // The same pair swapped is held out the same way.
        let swapped: Vec<Pair> = pairs.iter().map(|p| Pair { a: p.b, b: p.a, y: 1.0 - p.y }).collect();
        assert_eq!(holdout(&swapped, 0.1, 7).0.len(), val_all.len());
        assert!(holdout(&pairs, 0.0, 7).0.is_empty());
    }

    #[test]
    fn accuracy_rules() {
        let seg = |s| Segment { start: s, len: 1 };
        let pairs = [
            Pair { a: seg(0), b: seg(1), y: 1.0 },
            Pair { a: seg(0), b: seg(1), y: 0.0 },
            Pair { a: seg(0), b: seg(1), y: 0.5 },
            Pair { a: seg(0), b: seg(1), y: 0.5 },
        ];
        assert_eq!(accuracy(&[0.9, 0.2, 0.55, 0.7], &pairs), 0.75);
        assert_eq!(batch_accuracy(&[0.0, 1.0, 1.0, 0.0, 5.0, 5.0, 0.0, 0.0], &pairs, 0.7), 1.0);
        assert_eq!(batch_accuracy(&[0.0, 1.0], &pairs[2..3], 0.7), 0.7);
    }
}
