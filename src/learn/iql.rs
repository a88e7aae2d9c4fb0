//! Pb-IQL: Implicit Q-Learning (Kostrikov et al. 2022) on the learned reward, CORL's `iql.py`
//! settings (the offline PbRL baseline of Uni-RLHF and of the DTR paper's Table 1).
//!
//! - Value, expectile regression: L_V = mean |τ − 1(u < 0)| u², u = min_k Q'_k(s, a) − V(s).
//! - Critics: y = r + γ(1 − d) V(s'), with V(s') computed before this step's value update
//!   (CORL); L_Q = ½ Σ_k mean (Q_k(s, a) − y)²; Polyak Q'.
//! - Rewards: CORL's `modify_reward`: locomotion tasks (halfcheetah, hopper, walker2d) scaled by
//!   max_episode_steps / (max − min episode return), antmaze shifted by −1, others unchanged.
//! - Actor, advantage-weighted regression: L_π = mean min(exp(β u), 100) · (−log π(a|s)), a
//!   Gaussian with a tanh mean and a learned state-independent log σ (clamped to [−20, 2]);
//!   the actor's LR follows a cosine over training. Evaluation takes the mean action. With
//!   `deterministic` (CORL's `iql_deterministic`) the tanh network itself is the policy and
//!   −log π is replaced by ‖π(s) − a‖².

use super::checkpoint::{CheckpointReader, CheckpointWriter};
use super::optim::{Adam, AdamSettings, soft_update};
use super::td3bc::MlpPolicy;
use super::transitions::{TransitionBatch, Transitions};
use crate::learn::{Error, Result};
use crate::nn::Backend;
use crate::nn::critic::{Activation, Mlp, MlpConfig, TwinQ};
use burn::module::Param;
use burn::prelude::*;
use burn::tensor::TensorData;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

/// Revision of Pb-IQL, for the results' records: raise it when a change alters what a run learns.
pub const REVISION: u32 = 1;

/// IQL's hyperparameters; defaults: CORL `iql.py` (MuJoCo locomotion).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IqlConfig {
    /// Gradient steps. CORL: 1e6.
    pub steps: usize,
    /// Transitions per batch. 256.
    pub batch_size: usize,
    /// γ. 0.99.
    pub discount: f64,
    /// Polyak rate of Q'. 0.005.
    pub tau: f64,
    /// Expectile τ. 0.7.
    pub expectile: f64,
    /// Inverse temperature β. 3.0.
    pub beta: f64,
    /// Clamp of exp(β u). 100.
    pub exp_adv_max: f64,
    /// Learning rates (value, critics, actor). 3e-4.
    pub lr: f64,
    /// Hidden width. 256.
    pub hidden: usize,
    /// Hidden layers. 2.
    pub depth: usize,
    /// A deterministic actor (CORL's `iql_deterministic`: the tanh network regressed onto the
    /// dataset actions, weighted by exp(β u)) instead of the Gaussian. CORL: false; its
    /// hopper-medium and -medium-replay configs (and Clean-Offline-RLHF's): true.
    pub deterministic: bool,
    /// How rewards are rescaled before training: `corl` (CORL's `modify_reward`, by task
    /// name), `range` (× 1000 / (max − min episode return) on every task: preflab before
    /// matching CORL; `true` in older configs) or `none` (`false`).
    pub normalize_reward: RewardScaling,
    /// Bootstrap the critics from V(s') as it was before this step's value update (CORL's
    /// order); `false`: from the updated V.
    pub next_v_before_value_update: bool,
    /// Actions are clipped to ±this.
    pub action_clip: f64,
    /// Seed.
    pub seed: u64,
    /// Device.
    pub device: Backend,
}

impl Default for IqlConfig {
    fn default() -> Self {
        IqlConfig {
            steps: 1_000_000,
            batch_size: 256,
            discount: 0.99,
            tau: 0.005,
            expectile: 0.7,
            beta: 3.0,
            exp_adv_max: 100.0,
            lr: 3e-4,
            hidden: 256,
            depth: 2,
            deterministic: false,
            normalize_reward: RewardScaling::Corl,
            next_v_before_value_update: true,
            action_clip: 1.0,
            seed: 0,
            device: Backend::Flex,
        }
    }
}

impl IqlConfig {
    /// Refuses settings that cannot train.
    pub fn validate(&self) -> Result<()> {
        if self.steps == 0 || self.batch_size == 0 || self.hidden == 0 {
            return Err(Error::invalid("steps, batch_size and hidden must be at least 1"));
        }
        if !(0.0..1.0).contains(&self.expectile) || self.expectile <= 0.0 {
            return Err(Error::invalid("expectile must be in (0, 1)"));
        }
        if self.lr.is_nan() || self.lr <= 0.0 || !(0.0..=1.0).contains(&self.discount) {
            return Err(Error::invalid("lr must be positive and discount in [0, 1]"));
        }
        // Actor, twin critics (and IQL's value net), each with a target copy counted in.
        super::check_training_memory(
            super::mlp_training_bytes(self.hidden, self.depth, self.batch_size, 4),
            &format!(
                "this IQL config (hidden {}, depth {}, batch_size {})",
                self.hidden, self.depth, self.batch_size
            ),
        )
    }
}

/// How IQL rescales rewards.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RewardScaling {
    /// CORL's `modify_reward`: by the task's name.
    Corl,
    /// × 1000 / (max − min episode return), on every task.
    Range,
    /// Rewards as they are.
    None,
}

impl<'de> Deserialize<'de> for RewardScaling {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        // Configs written before the option was an enum hold a bool.
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Either {
            Flag(bool),
            Name(String),
        }
        match Either::deserialize(d)? {
            Either::Flag(true) => Ok(RewardScaling::Range),
            Either::Flag(false) => Ok(RewardScaling::None),
            Either::Name(n) => match n.as_str() {
                "corl" => Ok(RewardScaling::Corl),
                "range" => Ok(RewardScaling::Range),
                "none" => Ok(RewardScaling::None),
                other => Err(serde::de::Error::custom(format!(
                    "normalize_reward {other:?}: one of corl, range, none"
                ))),
            },
        }
    }
}

/// The task a dataset was made on, as CORL's reward rule reads it.
#[derive(Debug, Clone, Default)]
pub struct Task {
    /// Its name (`hopper-medium-replay-v2`, `pendulum`, ...), if known.
    pub name: Option<String>,
    /// Its episode limit (CORL: 1000).
    pub max_episode_steps: usize,
}

/// The factor and shift CORL's `modify_reward` applies for `task`, given the episode returns:
/// `r ← r · factor + shift`.
pub fn corl_reward_rule(task: &Task, episode_returns: &[f64]) -> (f64, f64) {
    let name = task.name.as_deref().unwrap_or("").to_ascii_lowercase();
    if ["halfcheetah", "hopper", "walker2d"].iter().any(|t| name.contains(t)) {
        let (lo, hi) = episode_returns
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), r| (l.min(*r), h.max(*r)));
        let span = hi - lo;
        let factor = if span.is_finite() && span > 0.0 { task.max_episode_steps as f64 / span } else { 1.0 };
        (factor, 0.0)
    } else if name.contains("antmaze") {
        (1.0, -1.0)
    } else {
        (1.0, 0.0)
    }
}

/// The Gaussian actor: a tanh mean network and a learned log σ per action dimension.
#[derive(Module, Debug)]
pub struct GaussianActor {
    /// The mean network.
    pub mean: Mlp,
    /// log σ.
    pub log_std: Param<Tensor<1>>,
}

/// The losses of one step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct IqlLosses {
    /// Step (0-based).
    pub step: usize,
    /// Expectile value loss.
    pub value: f64,
    /// Critic loss.
    pub critic: f64,
    /// Actor loss.
    pub actor: f64,
}

/// IQL's networks and optimizers.
pub struct Iql {
    /// Configuration.
    pub config: IqlConfig,
    /// Data.
    pub data: Transitions,
    /// V.
    pub value: Mlp,
    /// Q1, Q2.
    pub critic: TwinQ,
    /// Q'.
    pub critic_target: TwinQ,
    /// π.
    pub actor: GaussianActor,
    value_optim: Adam,
    critic_optim: Adam,
    actor_optim: Adam,
    /// Steps done.
    pub step: usize,
    device: Device,
}

impl Iql {
    /// Fresh networks.
    pub fn new(
        config: IqlConfig,
        mut data: Transitions,
        episode_returns: &[f64],
        task: &Task,
    ) -> Result<Iql> {
        config.validate()?;
        match config.normalize_reward {
            RewardScaling::Corl => {
                let (factor, shift) = corl_reward_rule(task, episode_returns);
                data.rewards.iter_mut().for_each(|r| *r = (f64::from(*r) * factor + shift) as f32);
            }
            RewardScaling::Range => {
                data.scale_rewards(episode_returns);
            }
            RewardScaling::None => {}
        }
        let device = config.device.device()?.autodiff();
        let (o, a) = (data.obs_dim, data.act_dim);
        let mlp = |i: usize, out: usize, tanh_out: bool| MlpConfig {
            input: i,
            output: out,
            hidden: config.hidden,
            depth: config.depth,
            activation: Activation::Relu,
            tanh_out,
        };
        let (value, critic, actor) = crate::nn::seeded_init(&device, config.seed, || {
            let nets = (
                mlp(o, 1, false).init(&device),
                TwinQ::new(o, a, config.hidden, config.depth, Activation::Relu, &device),
                GaussianActor {
                    mean: mlp(o, a, true).init(&device),
                    log_std: Param::from_tensor(Tensor::zeros([a], &device)),
                },
            );
            crate::nn::materialize(&nets.0);
            crate::nn::materialize(&nets.1);
            crate::nn::materialize(&nets.2);
            nets
        });
        Ok(Iql {
            critic_target: critic.valid(),
            value,
            critic,
            actor,
            value_optim: Adam::new(AdamSettings::default()),
            critic_optim: Adam::new(AdamSettings::default()),
            actor_optim: Adam::new(AdamSettings::default()),
            step: 0,
            config,
            data,
            device,
        })
    }

    /// One step on the batch of the current step.
    pub fn train_step(&mut self) -> IqlLosses {
        let mut r = ChaCha8Rng::seed_from_u64(self.config.seed ^ 0x1A1);
        r.set_stream(self.step as u64);
        let batch = self.data.sample(&mut r, self.config.batch_size);
        self.train_step_on(&batch)
    }

    /// One step on `batch`.
    pub fn train_step_on(&mut self, batch: &TransitionBatch) -> IqlLosses {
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
        let ad = Tensor::<2>::from_inner;
        // CORL computes V(s') first, so the critics bootstrap from the value before its update.
        let next_v_before = c.next_v_before_value_update.then(|| self.value.valid().forward(s2.clone()));
        let target_q = self.critic_target.min(Tensor::cat(vec![s.clone(), act.clone()], 1));
        // Value: expectile regression towards the target critics.
        let v = self.value.forward(ad(s.clone()));
        let adv = ad(target_q) - v;
        let weight = adv.clone().inner().lower_elem(0.0).float().neg().add_scalar(c.expectile).abs();
        let value_loss = (ad(weight) * adv.clone().square()).mean();
        let value_value = f64::from(value_loss.clone().into_scalar::<f32>());
        let adv_host = adv.inner();
        let value = self.value.clone();
        self.value = self.value_optim.step(value, value_loss, c.lr).0;
        // Critics towards r + γ(1 − d) V(s').
        let next_v = match next_v_before {
            Some(v) => v,
            None => self.value.valid().forward(s2),
        };
        let y = ad(rew + (done.neg() + 1.0) * next_v.mul_scalar(c.discount));
        let (q1, q2) = self.critic.forward(ad(Tensor::cat(vec![s.clone(), act.clone()], 1)));
        let critic_loss = ((q1 - y.clone()).square().mean() + (q2 - y).square().mean()).div_scalar(2.0);
        let critic_value = f64::from(critic_loss.clone().into_scalar::<f32>());
        let critic = self.critic.clone();
        self.critic = self.critic_optim.step(critic, critic_loss, c.lr).0;
        self.critic_target = soft_update(self.critic_target.clone(), &self.critic, c.tau);
        // Actor: advantage-weighted log-likelihood.
        let exp_adv = adv_host.mul_scalar(c.beta).exp().clamp_max(c.exp_adv_max);
        let mean = self.actor.mean.forward(ad(s));
        let nll = if c.deterministic {
            // CORL's DeterministicPolicy: Σ_j (π(s)_j − a_j)².
            (mean - ad(act)).square().sum_dim(1)
        } else {
            let log_std = self.actor.log_std.val().clamp(-20.0, 2.0);
            let inv_var = log_std.clone().mul_scalar(-2.0).exp().reshape([1, a]);
            let log_prob = ((mean - ad(act)).square() * inv_var).mul_scalar(-0.5)
                - log_std.reshape([1, a])
                - 0.5 * (2.0 * std::f64::consts::PI).ln();
            log_prob.sum_dim(1).neg()
        };
        let actor_loss = (ad(exp_adv) * nll).mean();
        let actor_value = f64::from(actor_loss.clone().into_scalar::<f32>());
        // CORL: CosineAnnealingLR(T_max = steps) on the actor, stepped every step.
        let lr = c.lr * (1.0 + (std::f64::consts::PI * self.step as f64 / c.steps as f64).cos()) / 2.0;
        let actor = self.actor.clone();
        self.actor = self.actor_optim.step(actor, actor_loss, lr).0;
        let out = IqlLosses { step: self.step, value: value_value, critic: critic_value, actor: actor_value };
        self.step += 1;
        out
    }

    /// The mean-action policy.
    pub fn policy(&self) -> MlpPolicy {
        MlpPolicy {
            actor: self.actor.mean.valid(),
            critic: Some(self.critic_target.clone()),
            norm: self.data.norm.clone(),
            action_scale: self.data.action_scale.clone(),
            device: self.device.clone().inner(),
        }
    }

    /// Writes a resumable checkpoint.
    pub fn save_checkpoint(&self, dir: &std::path::Path, extra: serde_json::Value) -> Result<()> {
        let w = CheckpointWriter::begin(dir)?;
        w.module("value", &self.value)?;
        w.module("critic", &self.critic)?;
        w.module("critic_target", &self.critic_target)?;
        w.module("actor", &self.actor)?;
        w.optim("value_optim", &self.value_optim)?;
        w.optim("critic_optim", &self.critic_optim)?;
        w.optim("actor_optim", &self.actor_optim)?;
        w.finish(&serde_json::json!({ "step": self.step, "config": self.config, "extra": extra }))
    }

    /// Restores a checkpoint; returns its `extra`.
    pub fn load_checkpoint(&mut self, dir: &std::path::Path) -> Result<serde_json::Value> {
        let r = CheckpointReader::open(dir)?;
        let state: serde_json::Value = r.state()?;
        self.value = r.module("value", self.value.clone())?;
        self.critic = r.module("critic", self.critic.clone())?;
        self.critic_target = r.module("critic_target", self.critic_target.clone())?;
        self.actor = r.module("actor", self.actor.clone())?;
        let base = self.device.clone().inner();
        self.value_optim = r.optim("value_optim", &self.value_optim, &base)?;
        self.critic_optim = r.optim("critic_optim", &self.critic_optim, &base)?;
        self.actor_optim = r.optim("actor_optim", &self.actor_optim, &base)?;
        self.step = r.step_of(&state)?;
        Ok(state["extra"].clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{Dataset, Matrix};

    #[test]
    fn rewards_are_rescaled_as_corl_does_by_task() {
        let returns = [100.0, 600.0, 350.0];
        let task = |name: &str| Task { name: Some(name.into()), max_episode_steps: 1000 };
        assert_eq!(corl_reward_rule(&task("hopper-medium-replay-v2"), &returns), (2.0, 0.0));
        assert_eq!(corl_reward_rule(&task("Walker2d-v4"), &returns), (2.0, 0.0));
        assert_eq!(corl_reward_rule(&task("antmaze-umaze-v2"), &returns), (1.0, -1.0));
        for other in ["pendulum", "point-maze-medium", "mountain-car"] {
            assert_eq!(corl_reward_rule(&task(other), &returns), (1.0, 0.0), "{other}");
        }
        assert_eq!(corl_reward_rule(&Task::default(), &returns), (1.0, 0.0));
        // Older configs hold a bool.
        let old: IqlConfig = serde_json::from_str(r#"{"normalize_reward": true}"#).unwrap();
        assert_eq!(old.normalize_reward, RewardScaling::Range);
        let named: IqlConfig = serde_json::from_str(r#"{"normalize_reward": "none"}"#).unwrap();
        assert_eq!(named.normalize_reward, RewardScaling::None);
        assert!(serde_json::from_str::<IqlConfig>(r#"{"normalize_reward": "max"}"#).is_err());
    }

    /// The critics' target uses V(s') from before the step's value update (CORL's order): the
    /// reported critic loss is the one computed by hand from the networks as they were.
    #[test]
    fn the_critics_bootstrap_from_the_value_before_its_update() {
        let n = 64;
        let obs: Vec<f32> = (0..n * 3).map(|i| ((i * 37 % 17) as f32 / 17.0) - 0.5).collect();
        let act: Vec<f32> = (0..n).map(|i| ((i * 11 % 7) as f32 / 7.0) - 0.5).collect();
        let mut ds = Dataset::from_rows(Matrix::new(3, obs), Matrix::new(1, act));
        ds.rewards = Some((0..n).map(|i| (i % 5) as f32).collect());
        for before in [true, false] {
            let data = Transitions::build(&ds, None, 1e-3, 1.0).unwrap();
            // A large value LR, so that V moves visibly in one step.
            let c = IqlConfig {
                steps: 10,
                batch_size: 32,
                hidden: 16,
                lr: 0.5,
                normalize_reward: RewardScaling::None,
                next_v_before_value_update: before,
                ..Default::default()
            };
            let mut iql = Iql::new(c.clone(), data, &[], &Task::default()).unwrap();
            let mut r = ChaCha8Rng::seed_from_u64(5);
            let batch = iql.data.sample(&mut r, 32);
            let base = iql.device.clone().inner();
            let m = |v: &[f32], w: usize| Tensor::<2>::from_data(TensorData::new(v.to_vec(), [32, w]), &base);
            let v0 = iql.value.valid().forward(m(&batch.next_states, 3));
            let y = m(&batch.rewards, 1) + (m(&batch.dones, 1).neg() + 1.0) * v0.mul_scalar(c.discount);
            let (q1, q2) =
                iql.critic.valid().forward(Tensor::cat(vec![m(&batch.states, 3), m(&batch.actions, 1)], 1));
            let by_hand = ((q1 - y.clone()).square().mean() + (q2 - y).square().mean()).div_scalar(2.0);
            let by_hand = f64::from(by_hand.into_scalar::<f32>());
            let got = iql.train_step_on(&batch).critic;
            let same = (got - by_hand).abs() <= 1e-5 * (1.0 + by_hand.abs());
            assert_eq!(same, before, "before = {before}: step {got} vs by hand {by_hand}");
        }
    }
}
