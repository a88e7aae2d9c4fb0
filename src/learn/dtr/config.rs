//! DTR's hyperparameters: [`DtrConfig`] with the authors' defaults, the options where their
//! code differs from the paper (dtr-spec.md §14), the presets, and the floor on the target
//! networks' horizons for short runs.

use crate::learn::trajectories::Segmentation;
use crate::learn::{Error, Result};
use crate::nn::Backend;
use crate::nn::critic::Activation;
use crate::nn::dt::DtConfig;
use serde::{Deserialize, Serialize};

/// How the Q term's scale is estimated (§14.11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum QNormalization {
    /// The other head's mean |Q| at the policy's actions, heads chosen at random (the code).
    OtherHeadAtPolicy,
    /// The same head's mean |Q(s, a)| at the dataset's actions (the paper's E|Q(s, a)|).
    DatasetActions,
}

/// The network the critic bootstraps its action from (§14.6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ActorTarget {
    /// EMA with `ema_decay`, every `ema_every` steps, after `ema_start` (the code).
    Ema,
    /// Polyak θ' ← τθ + (1 − τ)θ' every step with the critics' τ (the paper).
    Polyak,
}

/// How the coefficient of the Q term grows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EtaSchedule {
    /// η = η_max · step / max_step (the paper's dynamic coefficient).
    Linear,
    /// η = η_max from the first step (the "constant η" ablation).
    Constant,
}

/// How a target multiplier c becomes a return-to-go target (§11, Eq. 11).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum RtgRule {
    /// c · R_max, the authors' rule. With a negative R_max (pendulum, any all-negative reward)
    /// it inverts: 0.5 · R_max is then the most optimistic target.
    Multiple,
    /// R_max + (c − 1) · |R_max|: c · R_max when R_max ≥ 0 (the authors' targets), and still
    /// higher for a larger c when R_max < 0.
    #[default]
    Signed,
}

impl RtgRule {
    /// The target of multiplier `c` on the largest path return `r_max`.
    pub fn target(self, c: f64, r_max: f64) -> f64 {
        match self {
            RtgRule::Multiple => c * r_max,
            RtgRule::Signed => r_max + (c - 1.0) * r_max.abs(),
        }
    }
}

/// How an action is chosen among the candidates (§11, §14.5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Selection {
    /// One candidate per target, the max-Q one taken (the paper).
    Argmax,
    /// `copies` per target, N(0, σ²) on the current return-to-go token of all rows but the
    /// first `targets`, one sampled from softmax(Q) (the code: 5 × 10 = 50).
    Softmax,
}

/// Every hyperparameter of DTR and Pb-DT, with the authors' defaults (dtr-spec.md §13).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DtrConfig {
    /// Train the twin critics and the Q term (DTR). `false`: Pb-DT, behaviour cloning only.
    pub critic: bool,
    /// Paths: the code's fixed `chunks` or real `episodes` (§6).
    pub segmentation: Segmentation,
    /// Rows per chunk under `chunks`. Code: 1000.
    pub chunk_len: usize,
    /// Actions are clipped to ±this (also the training targets, §14.17). Code: 0.999.
    pub action_clip: f64,
    /// Returns-to-go are divided by this. Code: 10 for MuJoCo (§14.12).
    pub rtg_scale: f64,
    /// Rows of the timestep table; timesteps are clipped below it. Code: 1000.
    pub max_ep_len: usize,
    /// Context length H (the authors' `K`). Paper Table D3: 20 (5 for halfcheetah-m/m-r).
    pub context_len: usize,
    /// Token width. Code: 256.
    pub embed_dim: usize,
    /// GPT blocks. Code: 4.
    pub n_layer: usize,
    /// Attention heads. Code: 4.
    pub n_head: usize,
    /// MLP inner width. Code: 4 · embed_dim.
    pub n_inner: usize,
    /// Dropout (embedding, attention, residual). Code: 0.1.
    pub dropout: f64,
    /// Add the paper's ‖ŝ_{t+1} − s_{t+1}‖² loss (§14.1; off in the code).
    pub state_aux_loss: bool,
    /// Critic hidden width. Code: 256.
    pub critic_hidden: usize,
    /// Critic hidden layers. Code: 3 (TD3+BC: 2, §14.10).
    pub critic_depth: usize,
    /// Critic nonlinearity. Code: Mish.
    pub critic_activation: Activation,
    /// Windows per batch. Code: 256.
    pub batch_size: usize,
    /// Gradient steps; also `max_step` of η's ramp. Code: 50 × 1000.
    pub steps: usize,
    /// Actor learning rate. Code: 3e-4.
    pub lr: f64,
    /// Critic learning rate. Code: 3e-4 (hard-coded).
    pub critic_lr: f64,
    /// Actor coupled L2 weight decay (torch Adam). Code: 1e-4.
    pub weight_decay: f64,
    /// Critic weight decay. Code: 0.
    pub critic_weight_decay: f64,
    /// Global gradient-norm clip of both networks. Code: 9.0 (§14.14).
    pub grad_norm: f64,
    /// Cosine LR decay to `lr_min` (`--lr_decay`).
    pub lr_decay: bool,
    /// The cosine schedule moves in this many stages over `steps` (the code steps it once per
    /// 1000-step iteration: 50).
    pub lr_stages: usize,
    /// Final LR of the cosine. Code: 0.
    pub lr_min: f64,
    /// γ. Code: 0.99.
    pub discount: f64,
    /// Polyak rate of the critic targets. Code: 0.005. The `episodes` preset raises it only for
    /// runs too short to forget the start ([`DtrConfig::floor_target_horizons`]).
    pub tau: f64,
    /// η_max (`--eta`). Paper Table D3: 1.0 for hopper-m, 3.0 for hopper-m-r, …
    pub eta_max: f64,
    /// BC weight η₂. Code: 1.0.
    pub eta2: f64,
    /// How η grows. Paper: linear.
    pub eta_schedule: EtaSchedule,
    /// Denominator of the Q term (§14.11).
    pub q_normalization: QNormalization,
    /// The bootstrap actor (§14.6).
    pub actor_target: ActorTarget,
    /// EMA decay β. Code: 0.995. The `episodes` preset changes it, `ema_every` and
    /// `ema_start` only for runs too short to forget the start ([`DtrConfig::floor_target_horizons`]).
    pub ema_decay: f64,
    /// EMA every this many steps. Code: 5.
    pub ema_every: usize,
    /// EMA starts after this step. Code: 1000.
    pub ema_start: usize,
    /// The bootstrap actor runs with dropout on, as the code's never-`eval()`ed EMA copy.
    pub ema_dropout: bool,
    /// When the window's last row is terminal, drop its reward (the code, §14.8); `false`
    /// adds it and stops the bootstrap there.
    pub drop_last_reward_on_terminal: bool,
    /// Inference targets as multiples of the largest path return. Code: 0.5, 0.75, 1, 1.5, 2.
    pub rtg_multipliers: Vec<f64>,
    /// How a multiplier becomes a target: `signed` (default; the authors' c · R_max for
    /// R_max ≥ 0, and ordered by c for R_max < 0) or `multiple` (c · R_max always, the code).
    pub rtg_rule: RtgRule,
    /// Candidate selection.
    pub selection: Selection,
    /// Copies per target under `softmax`. Code: 10.
    pub copies_per_target: usize,
    /// σ of the return-to-go noise under `softmax`. Code: 0.1.
    pub rtg_noise: f64,
    /// Each step lowers a target by R0 / this. Code: 1000 (max_ep_len).
    pub rtg_decrement_steps: usize,
    /// Seed of initialization, batches, dropout and inference.
    pub seed: u64,
    /// Compute device.
    pub device: Backend,
}

impl Default for DtrConfig {
    fn default() -> Self {
        DtrConfig {
            critic: true,
            segmentation: Segmentation::Chunks,
            chunk_len: 1000,
            action_clip: 0.999,
            rtg_scale: 10.0,
            max_ep_len: 1000,
            context_len: 20,
            embed_dim: 256,
            n_layer: 4,
            n_head: 4,
            n_inner: 1024,
            dropout: 0.1,
            state_aux_loss: false,
            critic_hidden: 256,
            critic_depth: 3,
            critic_activation: Activation::Mish,
            batch_size: 256,
            steps: 50_000,
            lr: 3e-4,
            critic_lr: 3e-4,
            weight_decay: 1e-4,
            critic_weight_decay: 0.0,
            grad_norm: 9.0,
            lr_decay: true,
            lr_stages: 50,
            lr_min: 0.0,
            discount: 0.99,
            tau: 0.005,
            eta_max: 1.0,
            eta2: 1.0,
            eta_schedule: EtaSchedule::Linear,
            q_normalization: QNormalization::OtherHeadAtPolicy,
            actor_target: ActorTarget::Ema,
            ema_decay: 0.995,
            ema_every: 5,
            ema_start: 1000,
            ema_dropout: true,
            drop_last_reward_on_terminal: true,
            rtg_multipliers: vec![0.5, 0.75, 1.0, 1.5, 2.0],
            rtg_rule: RtgRule::Signed,
            selection: Selection::Softmax,
            copies_per_target: 10,
            rtg_noise: 0.1,
            rtg_decrement_steps: 1000,
            seed: 0,
            device: Backend::Flex,
        }
    }
}

/// Named starting points for [`DtrConfig`].
pub const PRESETS: [&str; 3] = ["d4rl-paper", "episodes", "cpu"];

/// ln of the largest share of its initial weights a target network may keep at the end of a
/// preset's training ([`DtrConfig::floor_target_horizons`]): e^-4 ≈ 1.8%.
pub const TARGET_MEMORY_FLOOR_LN: f64 = -4.0;

/// The gradient steps a preset trains for when none are asked for.
pub fn preset_steps(name: &str) -> usize {
    if name == "cpu" { 10_000 } else { 50_000 }
}

impl DtrConfig {
    /// `d4rl-paper`: the authors' settings as released (1000-row chunks, schedules over 50k
    /// steps). `episodes`: real episode boundaries, the timestep table and the return-to-go
    /// decrement sized to the environment's episode limit, the LR and η schedules over `steps`,
    /// the authors' target constants unless `steps` is too short for them
    /// ([`DtrConfig::floor_target_horizons`]).
    /// `cpu` (the default for the built-in environments on a CPU): `episodes` with a network
    /// sized for two cores (embed 64, 2 layers, 2 heads, K 10, batch 64, critics 128 wide),
    /// about 0.1 s a step where the paper's takes ~10 s, and 10k steps by default.
    pub fn preset(name: &str, steps: usize, max_episode_steps: usize) -> Result<DtrConfig> {
        let mut c = DtrConfig::default();
        match name {
            "d4rl-paper" => {}
            "episodes" | "cpu" => {
                if name == "cpu" {
                    (c.embed_dim, c.n_layer, c.n_head, c.n_inner) = (64, 2, 2, 256);
                    (c.context_len, c.batch_size, c.critic_hidden) = (10, 64, 128);
                }
                c.segmentation = Segmentation::Episodes;
                c.steps = steps;
                c.max_ep_len = max_episode_steps.max(1);
                c.rtg_decrement_steps = max_episode_steps.max(1);
                c.floor_target_horizons();
            }
            _ => {
                return Err(Error::Invalid(format!(
                    "unknown preset {name:?}; one of {}",
                    PRESETS.join(", ")
                )));
            }
        }
        Ok(c)
    }

    /// EMA updates of the bootstrap actor over `steps`, by the training loop's rule: at every
    /// step s (0-based) past `ema_start` that `ema_every` divides.
    pub fn ema_updates(&self) -> usize {
        let last = self.steps.saturating_sub(1);
        if self.steps == 0 || last <= self.ema_start {
            return 0;
        }
        last / self.ema_every - self.ema_start / self.ema_every
    }

    /// ln of the share of their initial weights the targets still hold at the end of
    /// training: `(bootstrap actor, critics)`. The authors' run: ln(0.995) · 9799 ≈ −49.1
    /// (1e-22) and ln(0.995) · 50000 ≈ −250.6.
    pub fn target_memory_ln(&self) -> (f64, f64) {
        let polyak = self.steps as f64 * (1.0 - self.tau).ln();
        let actor = match self.actor_target {
            ActorTarget::Ema => self.ema_updates() as f64 * self.ema_decay.ln(),
            ActorTarget::Polyak => polyak,
        };
        (actor, polyak)
    }

    /// Keeps the authors' target constants (τ 0.005; EMA β 0.995 every 5 steps after step 1000)
    /// wherever they let the targets forget their initialization: at the end of training each
    /// target must keep at most e^[`TARGET_MEMORY_FLOOR_LN`] (1.8%) of its initial weights. The
    /// authors' 50k-step run keeps e^-49 (EMA actor) and e^-250 (critics); at 5k steps their
    /// EMA keeps e^-4.0, at 600 steps it never updates. Where a target misses the floor, its
    /// schedule is sized to `steps` (EMA from 2% of training, every 5 per 50k steps) and its
    /// rate solved to reach the floor exactly, so short runs get the slowest targets that
    /// still learn. (The earlier rule solved every length for the authors' e^-49/e^-250: at 5k
    /// steps τ 0.049 and β 0.990 every step; the defaults sweep found it no better than the
    /// authors' constants on umaze and the stitching maze and 4 points worse on pendulum.)
    pub fn floor_target_horizons(&mut self) {
        let steps = self.steps.max(1);
        if self.target_memory_ln().0 > TARGET_MEMORY_FLOOR_LN {
            let authors = DtrConfig::default();
            self.ema_start = steps / 50;
            self.ema_every =
                ((authors.ema_every * steps) as f64 / authors.steps as f64).round().max(1.0) as usize;
            self.ema_decay = (TARGET_MEMORY_FLOOR_LN / self.ema_updates().max(1) as f64).exp();
        }
        if self.target_memory_ln().1 > TARGET_MEMORY_FLOOR_LN {
            self.tau = 1.0 - (TARGET_MEMORY_FLOOR_LN / steps as f64).exp();
        }
    }

    /// The settings that neither training nor inference reads under this config (with the
    /// critic off, Pb-DT: the critics', the target networks', η's and the candidate
    /// selection's), by their serialized names. Two configs that differ only there train the
    /// same network (tested), so the bench's records leave them out of a run's identity.
    pub fn unread_settings(&self) -> &'static [&'static str] {
        if self.critic {
            return &[];
        }
        &[
            "actor_target",
            "copies_per_target",
            "critic_activation",
            "critic_depth",
            "critic_hidden",
            "critic_lr",
            "critic_weight_decay",
            "discount",
            "drop_last_reward_on_terminal",
            "ema_decay",
            "ema_dropout",
            "ema_every",
            "ema_start",
            "eta_max",
            "eta_schedule",
            "q_normalization",
            "rtg_noise",
            "selection",
            "tau",
        ]
    }

    /// Pb-DT on top of a preset: no critic, one return-to-go target (the largest return).
    pub fn as_plain_dt(mut self) -> DtrConfig {
        self.critic = false;
        self.rtg_multipliers = vec![1.0];
        self.selection = Selection::Argmax;
        self
    }

    /// Refuses settings that cannot train.
    pub fn validate(&self) -> Result<()> {
        self.dt_config(1, 1).validate()?;
        let positive = |x: f64| x > 0.0 && x.is_finite();
        if self.context_len == 0 || self.batch_size == 0 || self.steps == 0 {
            return Err(Error::invalid("context_len, batch_size and steps must be at least 1"));
        }
        if !positive(self.rtg_scale) || !positive(self.action_clip) {
            return Err(Error::invalid("rtg_scale and action_clip must be positive"));
        }
        if !positive(self.lr) || !positive(self.critic_lr) || !positive(self.grad_norm) {
            return Err(Error::invalid("lr, critic_lr and grad_norm must be positive"));
        }
        if !(0.0..=1.0).contains(&self.discount) || !(0.0..=1.0).contains(&self.tau) {
            return Err(Error::invalid("discount and tau must be in [0, 1]"));
        }
        if !(0.0..=1.0).contains(&self.ema_decay) || self.ema_every == 0 {
            return Err(Error::invalid("ema_decay must be in [0, 1] and ema_every at least 1"));
        }
        if self.rtg_multipliers.is_empty() || self.rtg_multipliers.iter().any(|m| !m.is_finite()) {
            return Err(Error::invalid("rtg_multipliers must hold at least one finite value"));
        }
        if self.copies_per_target == 0 || self.rtg_decrement_steps == 0 || self.lr_stages == 0 {
            return Err(Error::invalid(
                "copies_per_target, rtg_decrement_steps and lr_stages must be at least 1",
            ));
        }
        if !self.eta_max.is_finite() || !self.eta2.is_finite() || self.lr_min < 0.0 {
            return Err(Error::invalid("eta_max and eta2 must be finite, lr_min non-negative"));
        }
        let what = format!(
            "this DTR config (embed_dim {}, n_layer {}, n_inner {}, context_len {}, batch_size {}, \
             critic_hidden {}, critic_depth {})",
            self.embed_dim,
            self.n_layer,
            self.n_inner,
            self.context_len,
            self.batch_size,
            self.critic_hidden,
            self.critic_depth
        );
        crate::learn::check_training_memory(self.training_bytes(), &what)
    }

    /// Estimated bytes of a training run: the transformer's weights (5 floats each: value,
    /// gradient, two Adam moments, the EMA copy), one step's activations kept for backward
    /// (each of the `3K` tokens of each row: about 12 floats per embedding unit and 2 per MLP
    /// unit per block, plus the `H · 3K × 3K` attention scores, weights and their dropout
    /// mask; doubled for the EMA bootstrap pass), and the twin critics.
    pub fn training_bytes(&self) -> f64 {
        let (d, l, inner) = (self.embed_dim as f64, self.n_layer as f64, self.n_inner as f64);
        let tokens = 3.0 * self.context_len as f64;
        let rows = self.batch_size as f64;
        let weights = l * (4.0 * d * d + 2.0 * d * inner) + self.max_ep_len as f64 * d;
        let per_row = l * tokens * (12.0 * d + 2.0 * inner + 3.0 * self.n_head as f64 * tokens);
        let critics = crate::learn::mlp_training_bytes(
            self.critic_hidden,
            self.critic_depth,
            self.batch_size * self.context_len,
            2,
        );
        4.0 * (5.0 * weights + 2.0 * rows * per_row) + critics
    }

    /// The policy network's shape.
    pub fn dt_config(&self, obs_dim: usize, act_dim: usize) -> DtConfig {
        DtConfig {
            obs_dim,
            act_dim,
            embed_dim: self.embed_dim,
            n_layer: self.n_layer,
            n_head: self.n_head,
            n_inner: self.n_inner,
            max_ep_len: self.max_ep_len,
            dropout: self.dropout,
            layer_norm_eps: 1e-5,
            state_head: self.state_aux_loss,
        }
    }

    /// The learning rate at `step`: cosine annealing stepped `lr_stages` times over training,
    /// lr_k = lr_min + (lr − lr_min)(1 + cos(πk/stages))/2 (torch's CosineAnnealingLR), with
    /// stage k = ⌊step · stages / steps⌋ ≤ stages, so the rate never rises again, whatever
    /// `steps % lr_stages` (the code's stages are 1000 steps of 50k).
    pub fn lr_at(&self, base: f64, step: usize) -> f64 {
        if !self.lr_decay {
            return base;
        }
        let k = ((step as u128 * self.lr_stages as u128 / self.steps.max(1) as u128) as usize)
            .min(self.lr_stages) as f64;
        self.lr_min
            + (base - self.lr_min) * (1.0 + (std::f64::consts::PI * k / self.lr_stages as f64).cos()) / 2.0
    }

    /// η at `step` (before the step's increment).
    pub fn eta_at(&self, step: usize) -> f64 {
        match self.eta_schedule {
            EtaSchedule::Linear => self.eta_max * step as f64 / self.steps as f64,
            EtaSchedule::Constant => self.eta_max,
        }
    }
}
