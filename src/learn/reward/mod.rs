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

/// Revision of the reward learner and relabeling, for the results' records: raise it when a
/// change alters the trained ensemble or the rewards it writes (beyond float rounding).
pub const REVISION: u32 = 1;

mod ensemble;
mod trainer;

pub use ensemble::{Members, RewardEnsemble};
pub use trainer::{FineTune, RewardTrainer};

use super::{Error, Result};
use crate::data::Dataset;
use crate::data::labels::{Aggregation, Label, Segment};
use crate::nn::Backend;
use burn::prelude::*;
use burn::tensor::activation::log_softmax;
use serde::{Deserialize, Serialize};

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
pub(super) fn batch_accuracy(logits: &[f32], batch: &[Pair], no_tie: f64) -> f64 {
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

/// The 95% Wilson score interval of an accuracy measured on `n` pairs (Wilson 1927): what a
/// held-out accuracy on a handful of pairs can and cannot say. `(0, 1)` when `n` is 0.
pub fn accuracy_interval(accuracy: f64, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (z, n) = (1.959964, n as f64);
    let centre = (accuracy + z * z / (2.0 * n)) / (1.0 + z * z / n);
    let half = z / (1.0 + z * z / n) * (accuracy * (1.0 - accuracy) / n + z * z / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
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
    let new_pairs = pairs_of(new);
    if new_pairs.is_empty() {
        return Err(Error::Invalid("no new labels to train on: the new ones are all skips".into()));
    }
    let (val_new, train_new) = holdout(&new_pairs, validation_fraction, prev.config.seed);
    // The split is per pair, so a few new labels may all fall in the held-out share: then a
    // fine-tune has nothing to learn from (and a model equal to its parent is no new version).
    if train_new.is_empty() {
        return Err(Error::Invalid(format!(
            "no new labels to train on: the {} new pair{} held out for validation (a share of {:.0}% of \
             pairs is); label a few more",
            val_new.len(),
            if val_new.len() == 1 { " is" } else { "s are" },
            100.0 * validation_fraction
        )));
    }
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

/// The dataset has the widths the model was built for.
pub(super) fn check_dims(obs_dim: usize, act_dim: usize, ds: &Dataset) -> Result<()> {
    if (ds.obs_dim(), ds.act_dim()) != (obs_dim, act_dim) {
        return Err(Error::Invalid(format!(
            "the reward model expects obs {obs_dim} + action {act_dim}, the dataset has {} + {}",
            ds.obs_dim(),
            ds.act_dim()
        )));
    }
    Ok(())
}

pub(super) fn check_pairs(ds: &Dataset, pairs: &[Pair]) -> Result<()> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_accuracy_on_few_pairs_has_a_wide_interval() {
        // Wilson's interval: 5 of 10 right is 23.7% to 76.3%; 9 of 9, 70.1% to 100%.
        let (lo, hi) = accuracy_interval(0.5, 10);
        assert!((lo - 0.2366).abs() < 1e-3 && (hi - 0.7634).abs() < 1e-3, "{lo} {hi}");
        let (lo, hi) = accuracy_interval(1.0, 9);
        assert!((lo - 0.7009).abs() < 1e-3 && hi == 1.0, "{lo} {hi}");
        let (lo, hi) = accuracy_interval(0.9, 1000);
        assert!(hi - lo < 0.04, "many pairs, a narrow interval: {lo} {hi}");
        assert_eq!(accuracy_interval(0.0, 0), (0.0, 1.0));
    }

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
