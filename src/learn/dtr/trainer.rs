//! DTR's training step (paper Eq. (7)-(9), the authors' `Trainer.train_step`): the n-step
//! critic update, the actor's BC + dynamic-coefficient Q loss, the target networks, and the
//! checkpointed state.

use super::config::*;
use crate::learn::Result;
use crate::learn::checkpoint::{CheckpointReader, CheckpointWriter};
use crate::learn::optim::{Adam, AdamSettings, soft_update, tensor_values};
use crate::learn::trajectories::{Batch, Trajectories};
use crate::nn::critic::TwinQ;
use crate::nn::dropout::{Dropout, splitmix64};
use crate::nn::dt::{DecisionTransformer, DtInput, attention_bias};
use burn::prelude::*;
use burn::tensor::TensorData;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
/// The losses of one step.
pub struct StepLosses {
    /// The step these came from (0-based).
    pub step: usize,
    /// Behaviour-cloning MSE.
    pub bc: f64,
    /// The normalized Q term (before η); 0 without a critic.
    pub q: f64,
    /// The critic's TD loss; 0 without a critic.
    pub critic: f64,
    /// The auxiliary state loss, when on.
    pub state: f64,
    /// The actor's total loss.
    pub actor: f64,
    /// η · (schedule) this step.
    pub eta: f64,
    /// Actor gradient norm before clipping.
    pub actor_grad_norm: f64,
}

/// Everything a run trains, on an autodiff device.
pub struct DtrTrainer {
    /// The resolved configuration.
    pub config: DtrConfig,
    /// The training data.
    pub data: Trajectories,
    /// The online actor.
    pub actor: DecisionTransformer,
    /// The bootstrap actor (EMA or Polyak copy), no autodiff.
    pub actor_target: DecisionTransformer,
    /// The online critics, when `config.critic`.
    pub critic: Option<TwinQ>,
    /// Their Polyak targets.
    pub critic_target: Option<TwinQ>,
    /// The actor's optimizer.
    pub actor_optim: Adam,
    /// The critics' optimizer.
    pub critic_optim: Adam,
    /// Steps taken.
    pub step: usize,
    device: Device,
}

/// A per-purpose stream of the run's randomness: everything a step draws depends only on
/// (seed, step, purpose), which is what makes a resumed run continue exactly.
pub(super) fn stream(seed: u64, step: usize, purpose: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ purpose.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    rng.set_stream(step as u64);
    rng
}

const BATCH: u64 = 1;
const DROPOUT_ACTOR: u64 = 2;
const DROPOUT_TARGET: u64 = 3;

/// The dropout seeds of step `step`: `(online actor, bootstrap actor)`. Public so that the
/// parity fixtures can hand them to the PyTorch port, which draws preflab's masks from them.
pub fn dropout_seeds(seed: u64, step: usize) -> (u64, u64) {
    (stream(seed, step, DROPOUT_ACTOR).random(), stream(seed, step, DROPOUT_TARGET).random())
}

/// The code's coin flip for the Q term's head (u > 0.5 → Q1 over |Q2|), as a documented hash
/// of (seed, step) so that a port (scripts/dtr_torch.py) can make the same draw.
pub fn q_head_first(seed: u64, step: usize) -> bool {
    let mut s = seed ^ (step as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    splitmix64(&mut s) >> 63 == 1
}

impl DtrTrainer {
    /// Fresh networks for `data`.
    pub fn new(config: DtrConfig, data: Trajectories) -> Result<DtrTrainer> {
        config.validate()?;
        let device = config.device.device()?.autodiff();
        let (actor, critic) = crate::nn::seeded_init(&device, config.seed, || {
            let actor = config.dt_config(data.obs_dim, data.act_dim).init(&device);
            let critic = config.critic.then(|| {
                TwinQ::new(
                    data.obs_dim,
                    data.act_dim,
                    config.critic_hidden,
                    config.critic_depth,
                    config.critic_activation,
                    &device,
                )
            });
            crate::nn::materialize(&actor);
            if let Some(c) = &critic {
                crate::nn::materialize(c);
            }
            (actor, critic)
        });
        let actor_optim = Adam::new(AdamSettings {
            weight_decay: config.weight_decay,
            max_grad_norm: Some(config.grad_norm),
            ..Default::default()
        });
        let critic_optim = Adam::new(AdamSettings {
            weight_decay: config.critic_weight_decay,
            max_grad_norm: Some(config.grad_norm),
            ..Default::default()
        });
        Ok(DtrTrainer {
            actor_target: actor.valid(),
            critic_target: critic.as_ref().map(|c| c.valid()),
            actor,
            critic,
            actor_optim,
            critic_optim,
            step: 0,
            config,
            data,
            device,
        })
    }

    /// The autodiff device the networks live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The batch of step `step` (a pure function of seed and step).
    pub fn batch_for(&self, step: usize) -> Batch {
        let c = &self.config;
        let mut rng = stream(c.seed, step, BATCH);
        self.data.sample(&mut rng, c.batch_size, c.context_len, c.rtg_scale as f32, c.max_ep_len)
    }

    /// The (path, offset) draws behind [`DtrTrainer::batch_for`] at `step`.
    pub fn starts_for(&self, step: usize) -> Vec<(usize, usize)> {
        let c = &self.config;
        self.data.draw_starts(&mut stream(c.seed, step, BATCH), c.batch_size)
    }

    /// One training step on the batch of the current step.
    pub fn train_step(&mut self) -> StepLosses {
        let batch = self.batch_for(self.step);
        self.train_step_on(&batch)
    }

    /// One training step on a given batch (the parity test feeds a fixed one).
    pub fn train_step_on(&mut self, batch: &Batch) -> StepLosses {
        let c = self.config.clone();
        let s = self.step;
        let (b, k, o, a) = (batch.batch, batch.k, batch.obs_dim, batch.act_dim);
        let base = self.device.clone().inner();
        let input = dt_input(batch, &base);
        let states = input.states.clone();
        let mut out = StepLosses { step: s, eta: c.eta_at(s), ..Default::default() };

        // The critic update (§10.1) and the actor's forward pass do not depend on each other:
        // run them on two threads (each op is too small to fill both cores by itself).
        let mut drop = Dropout::new(c.dropout, dropout_seeds(c.seed, s).0);
        let ad_input = DtInput {
            returns_to_go: Tensor::from_inner(input.returns_to_go.clone()),
            states: Tensor::from_inner(input.states.clone()),
            actions: Tensor::from_inner(input.actions.clone()),
            timesteps: Tensor::from_inner(input.timesteps.clone()),
            bias: Tensor::from_inner(input.bias.clone()),
        };
        let critic = self.critic.take();
        let (critic_result, pred) = std::thread::scope(|scope| {
            let handle = match (critic, self.critic_target.as_ref()) {
                (Some(critic), Some(critic_target)) => {
                    let (actor_target, optim, cfg, input, base) =
                        (&self.actor_target, &mut self.critic_optim, &c, &input, &base);
                    Some(scope.spawn(move || {
                        critic_update(cfg, s, critic, critic_target, actor_target, optim, batch, input, base)
                    }))
                }
                _ => None,
            };
            let pred = self.actor.forward(ad_input, &mut drop);
            (handle.map(|h| h.join().expect("the critic thread does not panic")), pred)
        });
        let mut denominator_data = None;
        if let Some((critic, loss, denominators)) = critic_result {
            self.critic = Some(critic);
            out.critic = loss;
            denominator_data = denominators;
        }

        // Actor update (§10.2).
        let real: f32 = batch.mask.iter().sum();
        let mask3 = Tensor::<3>::from_inner(t3(batch.mask.clone(), [b, k, 1], &base));
        let target = Tensor::<3>::from_inner(input.actions.clone());
        let bc = ((pred.actions.clone() - target).square() * mask3.clone()).sum() / (real as f64 * a as f64);
        out.bc = scalar(&bc);
        let mut loss = bc.mul_scalar(c.eta2);
        if let (true, Some(states_pred)) = (c.state_aux_loss, pred.states.clone()) {
            // ŝ_i (from the action token) predicts s_{i+1}, for i ≤ T−2 with both steps real.
            let mut m = vec![0f32; b * (k - 1)];
            for bi in 0..b {
                for i in 0..k - 1 {
                    m[bi * (k - 1) + i] = batch.mask[bi * k + i] * batch.mask[bi * k + i + 1];
                }
            }
            let n: f32 = m.iter().sum();
            if n > 0.0 && k > 1 {
                let next = Tensor::<3>::from_inner(states.clone().narrow(1, 1, k - 1));
                let mt = Tensor::<3>::from_inner(t3(m, [b, k - 1, 1], &base));
                let l =
                    ((states_pred.narrow(1, 0, k - 1) - next).square() * mt).sum() / (n as f64 * o as f64);
                out.state = scalar(&l);
                loss = loss + l;
            }
        }
        if let Some(critic) = self.critic.as_ref()
            && out.eta != 0.0
        {
            let sa = Tensor::cat(vec![Tensor::from_inner(states.clone()), pred.actions.clone()], 2)
                .reshape([b * k, o + a]);
            let (q1, q2) = critic.forward(sa);
            let m = Tensor::<2>::from_inner(t2(batch.mask.clone(), [b * k, 1], &base));
            let mean = |q: Tensor<2>| (q * m.clone()).sum() / real as f64;
            let first = q_head_first(c.seed, s);
            let (qx, qy) = if first { (q1, q2) } else { (q2, q1) };
            let denom = match (c.q_normalization, &denominator_data) {
                (QNormalization::OtherHeadAtPolicy, _) | (QNormalization::DatasetActions, None) => {
                    scalar(&mean(qy.abs()).detach())
                }
                (QNormalization::DatasetActions, Some((d1, d2))) => {
                    let d = if first { d1.clone() } else { d2.clone() }.reshape([b * k, 1]);
                    let mut cm = batch.mask.clone();
                    for bi in 0..b {
                        cm[bi * k + k - 1] = 0.0;
                    }
                    let cnt: f32 = cm.iter().sum();
                    scalar(&((d.abs() * t2(cm, [b * k, 1], &base)).sum() / cnt as f64))
                }
            };
            let q_loss = mean(qx).neg() / denom.max(1e-12);
            out.q = scalar(&q_loss);
            let weight = if crate::learn::mutations::active(crate::learn::mutations::Mutation::DoubleQWeight)
            {
                2.0 * out.eta
            } else {
                out.eta
            };
            loss = loss + q_loss.mul_scalar(weight);
        }
        out.actor = scalar(&loss);
        let actor = self.actor.clone();
        let (actor, info) = self.actor_optim.step(actor, loss, c.lr_at(c.lr, s));
        self.actor = actor;
        out.actor_grad_norm = info.grad_norm;

        // Targets (§10.3).
        let target = self.actor_target.clone();
        self.actor_target = match c.actor_target {
            ActorTarget::Ema if s > c.ema_start && s.is_multiple_of(c.ema_every) => {
                soft_update(target, &self.actor, 1.0 - c.ema_decay)
            }
            ActorTarget::Ema => target,
            ActorTarget::Polyak => soft_update(target, &self.actor, c.tau),
        };
        if let (Some(critic), Some(ct)) = (self.critic.as_ref(), self.critic_target.take()) {
            self.critic_target = Some(soft_update(ct, critic, c.tau));
        }
        self.step += 1;
        out
    }

    /// The n-step targets y `[B × K]` of §10.1 (host values).
    pub fn nstep_targets(&self, batch: &Batch, input: &DtInput, critic_target: &TwinQ) -> Vec<f32> {
        nstep_targets(&self.config, self.step, &self.actor_target, critic_target, batch, input)
    }
}

/// The n-step targets y `[B × K]` of §10.1 at step `step`: the bootstrap actor's action at the
/// last position (dropout on when `ema_dropout`), min of the target critics there.
pub(super) fn nstep_targets(
    c: &DtrConfig,
    step: usize,
    actor_target: &DecisionTransformer,
    critic_target: &TwinQ,
    batch: &Batch,
    input: &DtInput,
) -> Vec<f32> {
    let (b, k, o) = (batch.batch, batch.k, batch.obs_dim);
    let mut drop =
        if c.ema_dropout { Dropout::new(c.dropout, dropout_seeds(c.seed, step).1) } else { Dropout::off() };
    let last_action = actor_target.last_actions(input.clone(), &mut drop);
    let last_state = input.states.clone().narrow(1, k - 1, 1).reshape([b, o]);
    let q_next = tensor_values(&critic_target.min(Tensor::cat(vec![last_state, last_action], 1)));
    nstep_values(batch, &q_next, c.discount, c.drop_last_reward_on_terminal)
}

/// The critic update of §10.1: L_Q over the real positions before the last, one Adam step.
/// Returns the new critics, the loss, and Q1, Q2 at the dataset actions (for the paper's
/// E|Q(s, a)| normalization).
#[allow(clippy::too_many_arguments, clippy::type_complexity)]
pub(super) fn critic_update(
    c: &DtrConfig,
    s: usize,
    critic: TwinQ,
    critic_target: &TwinQ,
    actor_target: &DecisionTransformer,
    optim: &mut Adam,
    batch: &Batch,
    input: &DtInput,
    base: &Device,
) -> (TwinQ, f64, Option<(Tensor<2>, Tensor<2>)>) {
    let (b, k, o, a) = (batch.batch, batch.k, batch.obs_dim, batch.act_dim);
    let y = nstep_targets(c, s, actor_target, critic_target, batch, input);
    let sa = Tensor::cat(vec![input.states.clone(), input.actions.clone()], 2).reshape([b * k, o + a]);
    let (q1, q2) = critic.forward(Tensor::from_inner(sa));
    let (q1, q2) = (q1.reshape([b, k]), q2.reshape([b, k]));
    // Positions 0..T−2 that are real (the last position has no target of its own).
    let mut cmask = batch.mask.clone();
    for bi in 0..b {
        cmask[bi * k + k - 1] = 0.0;
    }
    let count: f32 = cmask.iter().sum();
    if count == 0.0 {
        return (critic, 0.0, None);
    }
    let denominators = Some((q1.clone().inner(), q2.clone().inner()));
    let m = Tensor::<2>::from_inner(t2(cmask, [b, k], base));
    let y = Tensor::<2>::from_inner(t2(y, [b, k], base));
    let l1 = ((q1 - y.clone()).square() * m.clone()).sum() / count as f64;
    let l2 = ((q2 - y).square() * m).sum() / count as f64;
    let loss = l1 + l2;
    let value = scalar(&loss);
    let (critic, _) = optim.step(critic, loss, c.lr_at(c.critic_lr, s));
    (critic, value, denominators)
}

/// What a checkpoint's `state.json` holds besides the tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Steps taken when it was written.
    pub step: usize,
    /// The run's configuration.
    pub config: DtrConfig,
    /// Free-form facts the run loop keeps with it (scores, wall time).
    #[serde(default)]
    pub extra: serde_json::Value,
}

impl DtrTrainer {
    /// Replaces the four networks with the ones in `dir` (`actor`, `actor_target`, `critic`,
    /// `critic_target` `.safetensors`; the critics only when the run has them).
    pub fn load_weights(&mut self, dir: &std::path::Path) -> Result<()> {
        let r = CheckpointReader { dir: dir.to_path_buf() };
        self.load_networks(&r)
    }

    fn load_networks(&mut self, r: &CheckpointReader) -> Result<()> {
        self.actor = r.module("actor", self.actor.clone())?;
        self.actor_target = r.module("actor_target", self.actor_target.clone())?;
        if let (Some(c), Some(t)) = (self.critic.take(), self.critic_target.take()) {
            self.critic = Some(r.module("critic", c)?);
            self.critic_target = Some(r.module("critic_target", t)?);
        }
        Ok(())
    }

    /// Writes everything a resume needs into `dir`, atomically ([`CheckpointWriter`]).
    pub fn save_checkpoint(&self, dir: &std::path::Path, extra: serde_json::Value) -> Result<()> {
        let w = CheckpointWriter::begin(dir)?;
        w.module("actor", &self.actor)?;
        w.module("actor_target", &self.actor_target)?;
        if let (Some(c), Some(t)) = (&self.critic, &self.critic_target) {
            w.module("critic", c)?;
            w.module("critic_target", t)?;
        }
        w.optim("actor_optim", &self.actor_optim)?;
        w.optim("critic_optim", &self.critic_optim)?;
        w.finish(&CheckpointState { step: self.step, config: self.config.clone(), extra })
    }

    /// Restores a checkpoint written by [`DtrTrainer::save_checkpoint`] into this trainer
    /// (built from the same configuration and data); returns its state.
    pub fn load_checkpoint(&mut self, dir: &std::path::Path) -> Result<CheckpointState> {
        let r = CheckpointReader::open(dir)?;
        let state: CheckpointState = r.state()?;
        self.load_networks(&r)?;
        let base = self.device.clone().inner();
        self.actor_optim = r.optim("actor_optim", &self.actor_optim, &base)?;
        self.critic_optim = r.optim("critic_optim", &self.critic_optim, &base)?;
        self.step = state.step;
        Ok(state)
    }
}

/// y_i = Σ_{j=i}^{T−2} γ^{j−i} r_j + (1 − d_{T−1}) γ^{T−1−i} Q'_b (the code; with
/// `drop_last_reward_on_terminal = false`, a terminal last row adds γ^{T−1−i} r_{T−1} instead).
pub fn nstep_values(
    batch: &Batch,
    q_next: &[f32],
    gamma: f64,
    drop_last_reward_on_terminal: bool,
) -> Vec<f32> {
    let (b, k) = (batch.batch, batch.k);
    let mut y = vec![0f32; b * k];
    for bi in 0..b {
        let r = &batch.rewards[bi * k..(bi + 1) * k];
        let done = batch.dones[bi * k + k - 1] > 0.5;
        let mut tail = if done { 0.0 } else { f64::from(q_next[bi]) };
        if done && !drop_last_reward_on_terminal {
            tail = f64::from(r[k - 1]);
        }
        // Backwards: acc_i = r_i + γ acc_{i+1}, acc_{T−1} = tail.
        let mut acc = tail;
        y[bi * k + k - 1] = acc as f32;
        for i in (0..k - 1).rev() {
            acc = f64::from(r[i]) + gamma * acc;
            y[bi * k + i] = acc as f32;
        }
    }
    y
}

pub(super) fn scalar(t: &Tensor<1>) -> f64 {
    f64::from(t.clone().into_scalar::<f32>())
}

pub(super) fn t2(v: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

pub(super) fn t3(v: Vec<f32>, shape: [usize; 3], device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// The network input of a batch on `device` (the first K returns-to-go).
pub fn dt_input(batch: &Batch, device: &Device) -> DtInput {
    let (b, k, o, a) = (batch.batch, batch.k, batch.obs_dim, batch.act_dim);
    let rtg: Vec<f32> =
        (0..b).flat_map(|bi| batch.returns_to_go[bi * (k + 1)..bi * (k + 1) + k].to_vec()).collect();
    DtInput {
        returns_to_go: t3(rtg, [b, k, 1], device),
        states: t3(batch.states.clone(), [b, k, o], device),
        actions: t3(batch.actions.clone(), [b, k, a], device),
        timesteps: Tensor::from_data(TensorData::new(batch.timesteps.clone(), [b, k]), device),
        bias: attention_bias(&batch.mask, b, k, device),
    }
}
