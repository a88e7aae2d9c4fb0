//! The reward ensemble's training state: members on an autodiff device, one Adam each, the
//! RNG; Eq. (2)'s minibatch steps, training by epochs from scratch and incremental
//! fine-tuning with a replay share ([`super::fine_tune`] drives it).

use super::ensemble::{Members, new_members, pair_logits};
use super::{
    Pair, Progress, RewardConfig, RewardEnsemble, batch_accuracy, bradley_terry_loss, check_dims,
    check_pairs, replay_split,
};
use crate::data::Dataset;
use crate::learn::{Error, Result};
use crate::nn::RewardMlp;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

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
