//! Pb-TD3BC: TD3+BC (Fujimoto & Gu 2021) on the learned reward, CORL's `td3_bc.py` settings.
//!
//! - Critic: y = r + γ(1 − d) min_k Q'_k(s', clip(π'(s') + clip(ε, −c, c), −1, 1)),
//!   ε ~ N(0, σ²); L_Q = Σ_k mean (Q_k(s, a) − y)².
//! - Actor, every `policy_freq` steps: L_π = −λ · mean Q_1(s, π(s)) + mean ‖π(s) − a‖²,
//!   λ = α / mean |Q_1(s, π(s))| (detached); then Polyak updates of π' and Q'.
//! - States are z-scored (std + 1e-3); actions live in [−1, 1] (the env's box mapped).

use super::checkpoint::{CheckpointReader, CheckpointWriter};
use super::dtr::Decision;
use super::evaluate::Policy;
use super::optim::{Adam, AdamSettings, soft_update, tensor_values};
use super::trajectories::ActionScale;
use super::transitions::{StateNorm, TransitionBatch, Transitions};
use crate::learn::{Error, Result};
use crate::nn::Backend;
use crate::nn::critic::{Activation, Mlp, MlpConfig, TwinQ};
use burn::prelude::*;
use burn::tensor::TensorData;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

/// Revision of Pb-TD3BC, for the results' records: raise it when a change alters what a run
/// learns.
pub const REVISION: u32 = 1;

/// TD3+BC's hyperparameters; defaults: CORL `td3_bc.py`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Td3BcConfig {
    /// Gradient steps. CORL: 1e6.
    pub steps: usize,
    /// Transitions per batch. CORL: 256.
    pub batch_size: usize,
    /// γ. 0.99.
    pub discount: f64,
    /// Polyak rate. 0.005.
    pub tau: f64,
    /// Target policy noise σ. 0.2.
    pub policy_noise: f64,
    /// Noise clip c. 0.5.
    pub noise_clip: f64,
    /// Actor (and target) update period. 2.
    pub policy_freq: usize,
    /// α of the BC trade-off. 2.5.
    pub alpha: f64,
    /// Actor learning rate. 3e-4.
    pub actor_lr: f64,
    /// Critic learning rate. 3e-4.
    pub critic_lr: f64,
    /// Hidden width of all networks. 256.
    pub hidden: usize,
    /// Hidden layers. 2.
    pub depth: usize,
    /// Rescale rewards by 1000 / (max − min episode return) (CORL's `normalize_reward`; off
    /// for TD3+BC by default).
    pub normalize_reward: bool,
    /// Actions are clipped to ±this.
    pub action_clip: f64,
    /// Seed.
    pub seed: u64,
    /// Device.
    pub device: Backend,
}

impl Default for Td3BcConfig {
    fn default() -> Self {
        Td3BcConfig {
            steps: 1_000_000,
            batch_size: 256,
            discount: 0.99,
            tau: 0.005,
            policy_noise: 0.2,
            noise_clip: 0.5,
            policy_freq: 2,
            alpha: 2.5,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            hidden: 256,
            depth: 2,
            normalize_reward: false,
            action_clip: 1.0,
            seed: 0,
            device: Backend::Flex,
        }
    }
}

impl Td3BcConfig {
    /// Refuses settings that cannot train.
    pub fn validate(&self) -> Result<()> {
        if self.steps == 0 || self.batch_size == 0 || self.hidden == 0 || self.policy_freq == 0 {
            return Err(Error::invalid("steps, batch_size, hidden and policy_freq must be at least 1"));
        }
        if !(self.actor_lr > 0.0 && self.critic_lr > 0.0 && (0.0..=1.0).contains(&self.discount)) {
            return Err(Error::invalid("learning rates must be positive and discount in [0, 1]"));
        }
        // Actor, twin critics (and IQL's value net), each with a target copy counted in.
        super::check_training_memory(
            super::mlp_training_bytes(self.hidden, self.depth, self.batch_size, 3),
            &format!(
                "this TD3+BC config (hidden {}, depth {}, batch_size {})",
                self.hidden, self.depth, self.batch_size
            ),
        )
    }

    fn actor_shape(&self, obs: usize, act: usize) -> MlpConfig {
        MlpConfig {
            input: obs,
            output: act,
            hidden: self.hidden,
            depth: self.depth,
            activation: Activation::Relu,
            tanh_out: true,
        }
    }
}

/// The losses of one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Td3BcLosses {
    /// Step (0-based).
    pub step: usize,
    /// Critic TD loss.
    pub critic: f64,
    /// Actor loss (last actor update).
    pub actor: f64,
    /// BC part of it.
    pub bc: f64,
}

/// TD3+BC's networks and optimizers.
pub struct Td3Bc {
    /// Configuration.
    pub config: Td3BcConfig,
    /// Data.
    pub data: Transitions,
    /// π.
    pub actor: Mlp,
    /// π'.
    pub actor_target: Mlp,
    /// Q1, Q2.
    pub critic: TwinQ,
    /// Q'.
    pub critic_target: TwinQ,
    actor_optim: Adam,
    critic_optim: Adam,
    /// Steps done.
    pub step: usize,
    last_actor: (f64, f64),
    device: Device,
}

fn rng(seed: u64, step: usize) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed ^ 0x7D3B_C000);
    r.set_stream(step as u64);
    r
}

impl Td3Bc {
    /// Fresh networks.
    pub fn new(config: Td3BcConfig, mut data: Transitions, episode_returns: &[f64]) -> Result<Td3Bc> {
        config.validate()?;
        if config.normalize_reward {
            data.scale_rewards(episode_returns);
        }
        let device = config.device.device()?.autodiff();
        let (o, a) = (data.obs_dim, data.act_dim);
        let (actor, critic) = crate::nn::seeded_init(&device, config.seed, || {
            let actor = config.actor_shape(o, a).init(&device);
            let critic = TwinQ::new(o, a, config.hidden, config.depth, Activation::Relu, &device);
            crate::nn::materialize(&actor);
            crate::nn::materialize(&critic);
            (actor, critic)
        });
        Ok(Td3Bc {
            actor_target: actor.valid(),
            critic_target: critic.valid(),
            actor,
            critic,
            actor_optim: Adam::new(AdamSettings::default()),
            critic_optim: Adam::new(AdamSettings::default()),
            step: 0,
            last_actor: (0.0, 0.0),
            config,
            data,
            device,
        })
    }

    /// One step on the batch of the current step.
    pub fn train_step(&mut self) -> Td3BcLosses {
        let mut r = rng(self.config.seed, self.step);
        let batch = self.data.sample(&mut r, self.config.batch_size);
        self.train_step_on(&batch, &mut r)
    }

    /// One step on `batch`; `r` draws the target-policy noise.
    pub fn train_step_on(&mut self, batch: &TransitionBatch, r: &mut ChaCha8Rng) -> Td3BcLosses {
        let c = self.config.clone();
        let (b, o, a) = (batch.batch, self.data.obs_dim, self.data.act_dim);
        let base = self.device.clone().inner();
        let m = |v: &[f32], w: usize| Tensor::<2>::from_data(TensorData::new(v.to_vec(), [b, w]), &base);
        let (s, act, rew, s2, done) = (
            m(&batch.states, o),
            m(&batch.actions, a),
            m(&batch.rewards, 1),
            m(&batch.next_states, o),
            m(&batch.dones, 1),
        );
        // Target: clipped noise on the target policy's action.
        let normal = Normal::new(0.0, c.policy_noise.max(1e-12)).expect("finite σ");
        let noise: Vec<f32> = (0..b * a)
            .map(|_| (normal.sample(r) as f32).clamp(-c.noise_clip as f32, c.noise_clip as f32))
            .collect();
        let next_a = (self.actor_target.forward(s2.clone()) + m(&noise, a)).clamp(-1.0, 1.0);
        let tq = self.critic_target.min(Tensor::cat(vec![s2, next_a], 1));
        let y = rew + (done.neg() + 1.0) * tq.mul_scalar(c.discount);
        let sa = Tensor::<2>::from_inner(Tensor::cat(vec![s.clone(), act.clone()], 1));
        let (q1, q2) = self.critic.forward(sa);
        let y = Tensor::<2>::from_inner(y);
        let critic_loss = (q1 - y.clone()).square().mean() + (q2 - y).square().mean();
        let critic_value = f64::from(critic_loss.clone().into_scalar::<f32>());
        let critic = self.critic.clone();
        self.critic = self.critic_optim.step(critic, critic_loss, c.critic_lr).0;
        if self.step.is_multiple_of(c.policy_freq) {
            let s_ad = Tensor::<2>::from_inner(s);
            let pi = self.actor.forward(s_ad.clone());
            let (q, _) = self.critic.forward(Tensor::cat(vec![s_ad, pi.clone()], 1));
            let lambda = c.alpha / f64::from(q.clone().abs().mean().into_scalar::<f32>()).max(1e-12);
            let bc = (pi - Tensor::from_inner(act)).square().mean();
            let bc_value = f64::from(bc.clone().into_scalar::<f32>());
            let loss = q.mean().mul_scalar(-lambda) + bc;
            self.last_actor = (f64::from(loss.clone().into_scalar::<f32>()), bc_value);
            let actor = self.actor.clone();
            self.actor = self.actor_optim.step(actor, loss, c.actor_lr).0;
            self.actor_target = soft_update(self.actor_target.clone(), &self.actor, c.tau);
            self.critic_target = soft_update(self.critic_target.clone(), &self.critic, c.tau);
        }
        let out = Td3BcLosses {
            step: self.step,
            critic: critic_value,
            actor: self.last_actor.0,
            bc: self.last_actor.1,
        };
        self.step += 1;
        out
    }

    /// The deterministic policy π (with Q1 reported per action).
    pub fn policy(&self) -> MlpPolicy {
        MlpPolicy {
            actor: self.actor.valid(),
            critic: Some(self.critic.valid()),
            norm: self.data.norm.clone(),
            action_scale: self.data.action_scale.clone(),
            device: self.device.clone().inner(),
        }
    }

    /// Writes a resumable checkpoint.
    pub fn save_checkpoint(&self, dir: &std::path::Path, extra: serde_json::Value) -> Result<()> {
        let w = CheckpointWriter::begin(dir)?;
        w.module("actor", &self.actor)?;
        w.module("actor_target", &self.actor_target)?;
        w.module("critic", &self.critic)?;
        w.module("critic_target", &self.critic_target)?;
        w.optim("actor_optim", &self.actor_optim)?;
        w.optim("critic_optim", &self.critic_optim)?;
        w.finish(&serde_json::json!({ "step": self.step, "config": self.config, "last_actor": self.last_actor, "extra": extra }))
    }

    /// Restores a checkpoint; returns its `extra`.
    pub fn load_checkpoint(&mut self, dir: &std::path::Path) -> Result<serde_json::Value> {
        let r = CheckpointReader::open(dir)?;
        let state: serde_json::Value = r.state()?;
        self.actor = r.module("actor", self.actor.clone())?;
        self.actor_target = r.module("actor_target", self.actor_target.clone())?;
        self.critic = r.module("critic", self.critic.clone())?;
        self.critic_target = r.module("critic_target", self.critic_target.clone())?;
        let base = self.device.clone().inner();
        self.actor_optim = r.optim("actor_optim", &self.actor_optim, &base)?;
        self.critic_optim = r.optim("critic_optim", &self.critic_optim, &base)?;
        self.step = r.step_of(&state)?;
        self.last_actor = serde_json::from_value(state["last_actor"].clone()).unwrap_or_default();
        Ok(state["extra"].clone())
    }
}

/// A deterministic MLP policy (TD3+BC's π, IQL's mean action) on normalized states.
pub struct MlpPolicy {
    /// π, no autodiff.
    pub actor: Mlp,
    /// A critic whose Q1 is reported with each action.
    pub critic: Option<TwinQ>,
    /// State normalization.
    pub norm: StateNorm,
    /// Map back to the environment's action box.
    pub action_scale: Option<ActionScale>,
    /// The device.
    pub device: Device,
}

impl Policy for MlpPolicy {
    fn reset_batch(&mut self, _seeds: &[u64]) {}

    /// Every episode's action in one forward pass: the policy is deterministic and has no
    /// memory, so the episode numbers only order the answers.
    fn act_batch(&mut self, episodes: &[usize], obs: &[&[f32]]) -> Vec<Decision> {
        assert_eq!(episodes.len(), obs.len(), "one observation per episode");
        let n = obs.len();
        let dim = obs.first().map_or(0, |o| o.len());
        let mut s: Vec<f32> = Vec::with_capacity(n * dim);
        for o in obs {
            let mut row = o.to_vec();
            self.norm.apply(&mut row);
            s.extend(row);
        }
        let st = Tensor::<2>::from_data(TensorData::new(s, [n, dim]), &self.device);
        let pi = self.actor.forward(st.clone());
        let q =
            self.critic.as_ref().map(|c| tensor_values(&c.forward(Tensor::cat(vec![st, pi.clone()], 1)).0));
        let actions = tensor_values(&pi);
        let a = actions.len() / n.max(1);
        (0..n)
            .map(|i| {
                let mut action = actions[i * a..(i + 1) * a].to_vec();
                if let Some(sc) = &self.action_scale {
                    sc.from_unit(&mut action);
                }
                let q = q.as_ref().map(|q| q[i]);
                Decision {
                    action,
                    q,
                    rtg: None,
                    candidates: 1,
                    candidate_rtgs: Vec::new(),
                    scores: q.into_iter().collect(),
                    chosen: 0,
                    probabilities: Vec::new(),
                }
            })
            .collect()
    }
}
