//! DTR's inference (paper Eq. (11), the authors' `get_action`): K return-to-go targets per
//! step, their actions scored by the target critic, argmax or softmax over noisy copies,
//! every running episode in one forward pass.

use super::config::*;
use super::trainer::*;
use crate::learn::optim::tensor_values;
use crate::learn::trajectories::Trajectories;
use crate::nn::critic::TwinQ;
use crate::nn::dropout::Dropout;
use crate::nn::dt::{DecisionTransformer, DtInput, attention_bias};
use burn::prelude::*;
use burn::tensor::TensorData;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// What a policy needs at test time, saved in bundles.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InferenceSettings {
    /// Per-dimension state mean.
    pub state_mean: Vec<f32>,
    /// Per-dimension state std.
    pub state_std: Vec<f32>,
    /// The largest path return (learned-reward units).
    pub max_return: f64,
    /// Returns-to-go are divided by this.
    pub rtg_scale: f64,
    /// Targets as multiples of `max_return`.
    pub rtg_multipliers: Vec<f64>,
    /// How a multiplier becomes a target (bundles made before the option: `signed`, which
    /// is what they did for a non-negative `max_return`).
    #[serde(default)]
    pub rtg_rule: RtgRule,
    /// Candidate selection.
    pub selection: Selection,
    /// Copies per target under `softmax`.
    pub copies_per_target: usize,
    /// σ of the return-to-go noise under `softmax`.
    pub rtg_noise: f64,
    /// Each step lowers a target by R0 / this.
    pub rtg_decrement_steps: usize,
    /// Context length K.
    pub context_len: usize,
    /// Timesteps are clipped below this.
    pub max_ep_len: usize,
    /// The map back to the environment's action box.
    pub action_scale: Option<crate::learn::trajectories::ActionScale>,
}

impl InferenceSettings {
    /// The return-to-go target R0 of multiplier `c` (Eq. 11), unscaled.
    pub fn target(&self, c: f64) -> f64 {
        self.rtg_rule.target(c, self.max_return)
    }

    /// The settings of a trained run.
    pub fn of(config: &DtrConfig, data: &Trajectories) -> InferenceSettings {
        InferenceSettings {
            state_mean: data.state_mean.clone(),
            state_std: data.state_std.clone(),
            max_return: data.max_return(),
            rtg_scale: config.rtg_scale,
            rtg_multipliers: config.rtg_multipliers.clone(),
            rtg_rule: config.rtg_rule,
            selection: if config.critic { config.selection } else { Selection::Argmax },
            copies_per_target: config.copies_per_target,
            rtg_noise: config.rtg_noise,
            rtg_decrement_steps: config.rtg_decrement_steps,
            context_len: config.context_len,
            max_ep_len: config.max_ep_len,
            action_scale: data.action_scale.clone(),
        }
    }
}

/// One chosen action with what chose it.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// The action, in the environment's units.
    pub action: Vec<f32>,
    /// min(Q1', Q2') of the chosen candidate (`None` without a critic).
    pub q: Option<f32>,
    /// The (unscaled) return-to-go the chosen candidate was conditioned on (return-
    /// conditioned policies only).
    pub rtg: Option<f64>,
    /// Candidates scored.
    pub candidates: usize,
    /// Each candidate's current return-to-go token (scaled; noise included), and its
    /// min(Q1', Q2') (empty without a critic); `chosen` indexes both.
    pub candidate_rtgs: Vec<f32>,
    /// See `candidate_rtgs`.
    pub scores: Vec<f32>,
    /// The chosen candidate.
    pub chosen: usize,
    /// Under `softmax`, each candidate's probability of being drawn, softmax(Q) (empty
    /// otherwise).
    pub probabilities: Vec<f64>,
}

/// The most candidate rows one forward pass of [`DtrPolicy::act_batch`] scores; more
/// episodes are decided in groups of at most this many rows, so the activations stay bounded
/// whatever the number of episodes (a group always holds at least one episode).
pub const MAX_POLICY_ROWS: usize = 2048;

/// The return-conditioned policy at test time: the online actor with dropout off and the
/// target critics (§11), for one episode or many side by side.
pub struct DtrPolicy {
    actor: DecisionTransformer,
    critic: Option<TwinQ>,
    settings: InferenceSettings,
    obs_dim: usize,
    act_dim: usize,
    device: Device,
    episodes: Vec<EpisodeContext>,
}

/// One episode's history and randomness.
struct EpisodeContext {
    rng: ChaCha8Rng,
    /// Normalized states so far.
    states: Vec<Vec<f32>>,
    /// Actions so far (the current step's is zero until chosen).
    actions: Vec<Vec<f32>>,
    /// Per target: its current return-to-go (scaled) history.
    rtgs: Vec<Vec<f32>>,
}

impl DtrPolicy {
    /// A policy from networks on a non-autodiff device.
    pub fn new(
        actor: DecisionTransformer,
        critic: Option<TwinQ>,
        settings: InferenceSettings,
        obs_dim: usize,
        act_dim: usize,
        device: Device,
    ) -> DtrPolicy {
        DtrPolicy { actor, critic, settings, obs_dim, act_dim, device, episodes: Vec::new() }
    }

    /// The settings in use.
    pub fn settings(&self) -> &InferenceSettings {
        &self.settings
    }

    /// Starts a single episode; `seed` drives the candidate noise and sampling.
    pub fn reset(&mut self, seed: u64) {
        self.reset_batch(&[seed]);
    }

    /// Starts one episode per seed (numbered by their place); each seed drives that
    /// episode's candidate noise and sampling only.
    pub fn reset_batch(&mut self, seeds: &[u64]) {
        let s = &self.settings;
        let start: Vec<Vec<f32>> =
            s.rtg_multipliers.iter().map(|c| vec![(s.target(*c) / s.rtg_scale) as f32]).collect();
        self.episodes = seeds
            .iter()
            .map(|&seed| EpisodeContext {
                rng: ChaCha8Rng::seed_from_u64(seed),
                states: Vec::new(),
                actions: Vec::new(),
                rtgs: start.clone(),
            })
            .collect();
    }

    /// The single episode's action for observation `obs`, then the return-to-go decrement.
    pub fn act(&mut self, obs: &[f32]) -> Decision {
        if self.episodes.is_empty() {
            self.reset(0);
        }
        self.act_batch(&[0], &[obs]).pop().expect("one decision per episode")
    }

    /// Candidate rows per episode: a row per target, times the noisy copies under softmax.
    fn rows_per_episode(&self) -> usize {
        let s = &self.settings;
        let copies =
            if s.selection == Selection::Softmax && self.critic.is_some() { s.copies_per_target } else { 1 };
        s.rtg_multipliers.len() * copies
    }

    /// The actions of `episodes` (numbers from [`DtrPolicy::reset_batch`]) at observations
    /// `obs`, then each one's return-to-go decrement of §11.5. All their candidates are
    /// scored in one forward pass (groups of at most [`MAX_POLICY_ROWS`] rows).
    pub fn act_batch(&mut self, episodes: &[usize], obs: &[&[f32]]) -> Vec<Decision> {
        assert_eq!(episodes.len(), obs.len(), "one observation per episode");
        let per_group = (MAX_POLICY_ROWS / self.rows_per_episode().max(1)).max(1);
        let mut out = Vec::with_capacity(episodes.len());
        for (eps, obs) in episodes.chunks(per_group).zip(obs.chunks(per_group)) {
            out.extend(self.act_group(eps, obs));
        }
        out
    }

    fn act_group(&mut self, episodes: &[usize], obs: &[&[f32]]) -> Vec<Decision> {
        let s = self.settings.clone();
        let (o, a, k) = (self.obs_dim, self.act_dim, s.context_len);
        let n_targets = s.rtg_multipliers.len();
        let copies =
            if s.selection == Selection::Softmax && self.critic.is_some() { s.copies_per_target } else { 1 };
        let rows = n_targets * copies;
        // One context per target when the copies share their history (all but the last
        // return token), else one per row.
        let shared = copies > 1 && k >= 2;
        let per_ep = if shared { n_targets } else { rows };
        let n = episodes.len();
        let contexts = n * per_ep;
        let mut st = Vec::with_capacity(contexts * k * o);
        let mut ac = Vec::with_capacity(contexts * k * a);
        let mut ts = Vec::with_capacity(contexts * k);
        let mut mask = Vec::with_capacity(contexts * k);
        let mut context_rtg = Vec::with_capacity(contexts * k);
        // Per row: its current return token (noise included) and its state; the rows of a
        // context are its `copies` consecutive ones.
        let mut row_rtg = Vec::with_capacity(n * rows);
        let mut cur = Vec::with_capacity(n * rows * o);
        for (&e, obs) in episodes.iter().zip(obs) {
            let ep = &mut self.episodes[e];
            let norm: Vec<f32> =
                obs.iter().enumerate().map(|(d, v)| (*v - s.state_mean[d]) / s.state_std[d]).collect();
            ep.states.push(norm);
            ep.actions.push(vec![0.0; a]);
            let t = ep.states.len();
            let real = t.min(k);
            let pad = k - real;
            let mut est = vec![0f32; k * o];
            let mut eac = vec![0f32; k * a];
            let mut ets = vec![0i64; k];
            let mut emask = vec![0f32; k];
            for j in 0..real {
                let idx = t - real + j;
                est[(pad + j) * o..(pad + j + 1) * o].copy_from_slice(&ep.states[idx]);
                eac[(pad + j) * a..(pad + j + 1) * a].copy_from_slice(&ep.actions[idx]);
                ets[pad + j] = idx.min(s.max_ep_len - 1) as i64;
                emask[pad + j] = 1.0;
            }
            let mut rtg = vec![0f32; rows * k];
            for target in 0..n_targets {
                for c in 0..copies {
                    let r = target * copies + c;
                    let hist = &ep.rtgs[target];
                    for j in 0..real {
                        rtg[r * k + pad + j] = hist[hist.len() - real + j];
                    }
                    // The code's noise: every row past the first `n_targets` (its `bs`).
                    if copies > 1 && r >= n_targets {
                        let z: f64 = ep.rng.sample(StandardNormal);
                        rtg[r * k + k - 1] += (z * s.rtg_noise) as f32;
                    }
                }
            }
            for c in 0..per_ep {
                st.extend_from_slice(&est);
                ac.extend_from_slice(&eac);
                ts.extend_from_slice(&ets);
                mask.extend_from_slice(&emask);
                let r = if shared { c * copies } else { c };
                context_rtg.extend_from_slice(&rtg[r * k..(r + 1) * k]);
            }
            for r in 0..rows {
                row_rtg.push(rtg[r * k + k - 1]);
                cur.extend_from_slice(&ep.states[t - 1]);
            }
        }
        let input = DtInput {
            returns_to_go: t3(context_rtg, [contexts, k, 1], &self.device),
            states: t3(st, [contexts, k, o], &self.device),
            actions: t3(ac, [contexts, k, a], &self.device),
            timesteps: Tensor::from_data(TensorData::new(ts, [contexts, k]), &self.device),
            bias: attention_bias(&mask, contexts, k, &self.device),
        };
        let cand = if shared {
            self.actor.last_actions_shared(input, copies, &row_rtg)
        } else {
            self.actor.last_actions(input, &mut Dropout::off())
        };
        let values = tensor_values(&cand);
        let q_all = self.critic.as_ref().map(|critic| {
            let cur = t2(cur, [n * rows, o], &self.device);
            tensor_values(&critic.min(Tensor::cat(vec![cur, cand], 1)))
        });
        let mut out = Vec::with_capacity(n);
        for (i, &e) in episodes.iter().enumerate() {
            let ep = &mut self.episodes[e];
            let scores = q_all.as_ref().map(|q| q[i * rows..(i + 1) * rows].to_vec()).unwrap_or_default();
            let probabilities = match (&q_all, s.selection) {
                (Some(_), Selection::Softmax) => softmax(&scores),
                _ => Vec::new(),
            };
            let chosen = match (&q_all, s.selection) {
                (None, _) => 0,
                (Some(_), Selection::Argmax) => argmax(&scores),
                (Some(_), Selection::Softmax) => sample_softmax(&scores, &mut ep.rng),
            };
            let q = scores.get(chosen).copied();
            let row = i * rows + chosen;
            let unit = values[row * a..(row + 1) * a].to_vec();
            *ep.actions.last_mut().expect("pushed above") = unit.clone();
            let mut action = unit;
            if let Some(sc) = &s.action_scale {
                sc.from_unit(&mut action);
            }
            let used_rtg = f64::from(row_rtg[row]) * s.rtg_scale;
            for (target, hist) in ep.rtgs.iter_mut().enumerate() {
                let r0 = s.target(s.rtg_multipliers[target]) / s.rtg_scale;
                let last = *hist.last().expect("non-empty");
                hist.push(last - (r0 / s.rtg_decrement_steps as f64) as f32);
            }
            let candidate_rtgs = row_rtg[i * rows..(i + 1) * rows].to_vec();
            out.push(Decision {
                action,
                q,
                rtg: Some(used_rtg),
                candidates: rows,
                candidate_rtgs,
                scores,
                chosen,
                probabilities,
            });
        }
        out
    }
}

fn argmax(q: &[f32]) -> usize {
    q.iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (i, v)| if *v > best.1 { (i, *v) } else { best })
        .0
}

/// exp(Q − max Q) of each candidate: softmax(Q) before it is normalized
/// (`ql_DT.py::get_action`'s `F.softmax(q_value)`).
fn softmax_weights(q: &[f32]) -> Vec<f64> {
    let max = q.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let temperature =
        if crate::learn::mutations::active(crate::learn::mutations::Mutation::SoftmaxTemperature) {
            2.0
        } else {
            1.0
        };
    q.iter().map(|v| (f64::from(v - max) / temperature).exp()).collect()
}

/// softmax(Q): each candidate's probability of being drawn under `softmax` selection.
pub fn softmax(q: &[f32]) -> Vec<f64> {
    let w = softmax_weights(q);
    let total: f64 = w.iter().sum();
    w.into_iter().map(|x| x / total).collect()
}

/// A candidate drawn from softmax(Q) with one uniform (inverse CDF over the weights).
fn sample_softmax<R: Rng>(q: &[f32], rng: &mut R) -> usize {
    let w = softmax_weights(q);
    let total: f64 = w.iter().sum();
    let mut u = rng.random::<f64>() * total;
    for (i, x) in w.iter().enumerate() {
        if u < *x {
            return i;
        }
        u -= x;
    }
    q.len() - 1
}
