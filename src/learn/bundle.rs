//! Policy bundles: a folder with `policy.json` (what the network is, how to run it, its
//! lineage) beside the weight files, written atomically from a learner and loaded back as a
//! [`Policy`] without the trainer. The downloadable artifact of a run, and what
//! `scripts/bundle_forward.py` reads.

use super::checkpoint::{CheckpointWriter, load_module, save_module};
use super::dtr::{DtrPolicy, InferenceSettings};
use super::evaluate::Policy;
use super::run::{Learner, Lineage, RunDir, RunOptions};
use super::td3bc::MlpPolicy;
use super::trajectories::ActionScale;
use super::transitions::{StateNorm, Transitions};
use crate::learn::{Error, Result};
use crate::nn::Backend;
use crate::nn::critic::{Activation, Mlp, MlpConfig, TwinQ};
use crate::nn::dt::DtConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The bundle's description file in a bundle folder.
pub const POLICY_FILE: &str = "policy.json";

/// The bundle files of an MLP actor (TD3+BC's π, IQL's mean) and the critics it reports Q with.
pub(super) fn mlp_weights(
    dir: &Path,
    actor: &Mlp,
    critic: &TwinQ,
    data: &Transitions,
    hidden: usize,
    depth: usize,
) -> Result<(PolicySpec, BundleWeights)> {
    save_module(actor, &dir.join("actor.safetensors"))?;
    save_module(critic, &dir.join("critic.safetensors"))?;
    let (input, output) = (data.obs_dim, data.act_dim);
    let spec = PolicySpec::Mlp {
        actor: MlpConfig { input, output, hidden, depth, activation: Activation::Relu, tanh_out: true },
        critic: Some(CriticShape { hidden, depth, activation: Activation::Relu }),
        state_norm: data.norm.clone(),
        action_scale: data.action_scale.clone(),
    };
    Ok((spec, BundleWeights::new(true)))
}

/// What a bundle's network is and how to run it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum PolicySpec {
    /// DTR / Pb-DT: the Decision Transformer, optionally its critics for candidate scoring.
    DecisionTransformer {
        /// The network's shape.
        architecture: DtConfig,
        /// The critics' shape, when candidates are scored.
        critic: Option<CriticShape>,
        /// Everything inference needs besides the weights.
        inference: InferenceSettings,
    },
    /// TD3+BC / IQL: a deterministic MLP actor on normalized states.
    Mlp {
        /// The actor's shape.
        actor: MlpConfig,
        /// The critics' shape (Q is reported per action).
        critic: Option<CriticShape>,
        /// State normalization.
        state_norm: StateNorm,
        /// Map back to the environment's action box.
        action_scale: Option<ActionScale>,
    },
}

/// A bundle's `policy.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct BundleFile {
    /// Always `preflab-policy`.
    pub format: String,
    /// Format version.
    pub version: u32,
    /// Algorithm that trained it.
    pub algo: String,
    /// Observation width.
    pub obs_dim: usize,
    /// Action width.
    pub act_dim: usize,
    /// Steps trained.
    pub steps: usize,
    /// Provenance.
    pub lineage: Lineage,
    /// The network.
    pub policy: PolicySpec,
    /// The weight files.
    pub weights: BundleWeights,
}

/// Shape of the critics in a bundle.
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct CriticShape {
    /// Hidden width.
    pub hidden: usize,
    /// Hidden layers.
    pub depth: usize,
    /// Nonlinearity.
    pub activation: Activation,
}

/// The weight files of a bundle.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct BundleWeights {
    /// The actor's safetensors file.
    pub actor: String,
    /// The critics' safetensors file (target critics for DTR and IQL).
    pub critic: Option<String>,
    /// The tensor layout, for readers outside preflab.
    pub layout: String,
}

impl BundleWeights {
    pub(super) fn new(critic: bool) -> BundleWeights {
        BundleWeights {
            actor: "actor.safetensors".into(),
            critic: critic.then(|| "critic.safetensors".into()),
            layout: "burn module paths; Linear weights are [in, out] (y = x @ W + b); LayerNorm gamma/beta; \
                     attention c_attn columns are q | k | v, each split into heads of embed_dim / n_head"
                .into(),
        }
    }
}

/// Writes the policy bundle of `learner` into `dir` (replaced whole).
pub fn write_bundle(learner: &dyn Learner, opts: &RunOptions, dir: &Path, steps: usize) -> Result<()> {
    let w = CheckpointWriter::begin(dir)?;
    let (policy, weights) = learner.write_weights(w.path())?;
    let (obs_dim, act_dim) = match &policy {
        PolicySpec::DecisionTransformer { architecture, .. } => (architecture.obs_dim, architecture.act_dim),
        PolicySpec::Mlp { actor, .. } => (actor.input, actor.output),
    };
    let file = BundleFile {
        format: "preflab-policy".into(),
        version: 1,
        algo: opts.algo.clone(),
        obs_dim,
        act_dim,
        steps,
        lineage: opts.lineage.clone(),
        policy,
        weights,
    };
    w.finish_as(POLICY_FILE, &file)
}

/// Loads a bundle folder, or a run folder's `policy/` (or `best-policy/` with `best`).
pub fn load_policy(path: &Path, best: bool, device: Backend) -> Result<(Box<dyn Policy>, BundleFile)> {
    let run = RunDir::new(path);
    let dir = if path.join(POLICY_FILE).exists() {
        path.to_path_buf()
    } else if run.run_json().exists() {
        run.policy(best)
    } else {
        return Err(Error::Invalid(format!(
            "{}: neither a policy bundle (policy.json) nor a run folder (run.json)",
            path.display()
        )));
    };
    let pj = dir.join(POLICY_FILE);
    let text = std::fs::read_to_string(&pj).map_err(|e| Error::file(&pj, e))?;
    let file: BundleFile = serde_json::from_str(&text).map_err(|e| Error::file(&pj, e))?;
    if file.format != "preflab-policy" {
        return Err(Error::Invalid(format!(
            "{}: format {:?} is not preflab-policy",
            pj.display(),
            file.format
        )));
    }
    let dev = device.device()?;
    let (o, a) = (file.obs_dim, file.act_dim);
    let critic = |shape: &Option<CriticShape>| -> Result<Option<TwinQ>> {
        match (shape, &file.weights.critic) {
            (Some(s), Some(name)) => Ok(Some(load_module(
                TwinQ::new(o, a, s.hidden, s.depth, s.activation, &dev),
                &dir.join(name),
            )?)),
            _ => Ok(None),
        }
    };
    let policy: Box<dyn Policy> = match &file.policy {
        PolicySpec::DecisionTransformer { architecture, critic: shape, inference } => {
            architecture.validate().map_err(|e| Error::file(&pj, e))?;
            if architecture.obs_dim != o
                || architecture.act_dim != a
                || inference.state_mean.len() != o
                || inference.state_std.len() != o
                || inference.context_len == 0
                || inference.rtg_multipliers.is_empty()
            {
                return Err(Error::Invalid(format!(
                    "{}: inference settings do not fit the architecture",
                    pj.display()
                )));
            }
            let actor = load_module(architecture.init(&dev), &dir.join(&file.weights.actor))?;
            Box::new(DtrPolicy::new(actor, critic(shape)?, inference.clone(), o, a, dev.clone()))
        }
        PolicySpec::Mlp { actor, critic: shape, state_norm, action_scale } => {
            if actor.input != o || actor.output != a || state_norm.mean.len() != o {
                return Err(Error::Invalid(format!(
                    "{}: the actor does not fit the declared dimensions",
                    pj.display()
                )));
            }
            let net = load_module(actor.init(&dev), &dir.join(&file.weights.actor))?;
            Box::new(MlpPolicy {
                actor: net,
                critic: critic(shape)?,
                norm: state_norm.clone(),
                action_scale: action_scale.clone(),
                device: dev.clone(),
            })
        }
    };
    Ok((policy, file))
}
