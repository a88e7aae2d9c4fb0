//! The pipeline both front ends run: fit or fine-tune a reward ensemble, relabel a dataset,
//! train a policy, evaluate it. Each step is a serde spec (the CLI builds one from its flags,
//! an app job reads one from its payload), takes a progress sink and a cancel check, and
//! returns a typed [`Error`] (`Cancelled` included), so the CLI and the job worker share one
//! path from files to results.

mod eval;
mod train;

pub use eval::{EvalSpec, MAX_EVAL_EPISODES, evaluate};
pub use train::{
    Algo, RewardSource, TrainSpec, config_choices, default_preset, default_steps, resolve_config,
    resolved_config, train_policy,
};

use super::relabel::{self, Normalization, RelabelReport};
use super::reward::{self, RewardConfig, RewardEnsemble, TrainReport};
use crate::data::{self, Dataset, MetaValue, d4rl, labels};
use crate::learn::{Error, Result};
use crate::nn::Backend;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::path::{Path, PathBuf};

/// Config fields over `base`: first `fields` (a JSON object: a `--config` file, a form), then
/// `sets` (`NAME=VALUE`, the value read as JSON, else as a string). A name the config does
/// not have is refused with the list of those it has. The one overlay of every config.
pub fn overlay<T: Serialize + DeserializeOwned>(
    base: T,
    fields: &Map<String, Value>,
    sets: &[String],
) -> Result<T> {
    let mut v = serde_json::to_value(base).map_err(|e| Error::Invalid(format!("config: {e}")))?;
    let obj = v.as_object_mut().ok_or_else(|| Error::invalid("configs are JSON objects"))?;
    let unknown = |what: String, obj: &Map<String, Value>| {
        let names: Vec<&str> = obj.keys().map(|s| s.as_str()).collect();
        Error::Invalid(format!("{what}: no such field; fields: {}", names.join(", ")))
    };
    for (name, value) in fields {
        if !obj.contains_key(name) {
            return Err(unknown(format!("config field {name:?}"), obj));
        }
        obj.insert(name.clone(), value.clone());
    }
    for s in sets {
        let Some((name, value)) = s.split_once('=') else {
            return Err(Error::Invalid(format!("--set {s:?}: expected NAME=VALUE")));
        };
        if !obj.contains_key(name) {
            return Err(unknown(format!("--set {name}"), obj));
        }
        let parsed = serde_json::from_str(value).unwrap_or_else(|_| Value::String(value.to_string()));
        obj.insert(name.to_string(), parsed);
    }
    serde_json::from_value(v).map_err(|e| Error::Invalid(format!("config: {e}")))
}

/// A JSON file of config fields, for [`overlay`].
pub fn read_fields(path: &Path) -> Result<Map<String, Value>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Error::Invalid(format!("config {}: {e}", path.display())))?;
    match serde_json::from_str(&text) {
        Ok(Value::Object(m)) => Ok(m),
        Ok(_) => Err(Error::Invalid(format!("config {}: a config file is a JSON object", path.display()))),
        Err(e) => Err(Error::Invalid(format!("config {}: {e}", path.display()))),
    }
}

pub(super) fn load_dataset(path: &Path) -> Result<Dataset> {
    Ok(data::load(path)?)
}

// ---------------------------------------------------------------------------------------------
// Reward

/// Fit a reward ensemble from scratch, or fine-tune a saved one (incremental retraining).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RewardSpec {
    /// The dataset the labels refer to.
    pub dataset: PathBuf,
    /// preflab JSON Lines labels (skips are left out).
    pub labels: PathBuf,
    /// Output folder (`config.json` + `members.safetensors`).
    pub out: PathBuf,
    /// Config fields over [`RewardConfig`]'s defaults (a fine-tune keeps the saved model's
    /// architecture; only `seed` and `validation_fraction` apply).
    #[serde(default)]
    pub config: Map<String, Value>,
    /// `NAME=VALUE` overrides after `config`.
    #[serde(default)]
    pub sets: Vec<String>,
    /// Continue a saved model instead of fresh weights.
    #[serde(default)]
    pub fine_tune: Option<FineTuneSpec>,
}

/// How a fine-tune runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FineTuneSpec {
    /// The saved model to continue.
    pub init: PathBuf,
    /// Minibatch steps per member.
    pub steps: usize,
    /// Share of each minibatch replayed from `replay_labels`.
    pub replay: f64,
    /// Labels the saved model already learned (replayed so they are not forgotten); `labels`
    /// are then only the new ones.
    pub replay_labels: Option<PathBuf>,
    /// Stop early, as training from scratch does, once a pass over the new pairs has a mean
    /// training accuracy above the model's `stop_accuracy`; `steps` is then the most.
    #[serde(default)]
    pub early_stop: bool,
}

/// What [`fit_reward`] made.
#[derive(Debug, Clone, Serialize)]
pub struct RewardOutcome {
    /// The training report (held-out accuracy included).
    pub report: TrainReport,
    /// The config the model has.
    pub config: RewardConfig,
    /// Labels read (skips included).
    pub labels: usize,
}

/// Fits or fine-tunes the ensemble of `spec` and saves it in `spec.out`. Held-out pairs are
/// chosen by [`reward::holdout`], a split that depends only on each pair, so a fine-tune
/// never trains on a pair an earlier version was scored on.
pub fn fit_reward(
    spec: &RewardSpec,
    progress: &mut dyn FnMut(&reward::Progress),
    cancel: &dyn Fn() -> bool,
) -> Result<RewardOutcome> {
    let ds = load_dataset(&spec.dataset)?;
    let all = labels::read_jsonl(&spec.labels)?;
    labels::check_against(&all, &ds, &spec.labels)?;
    let cfg = overlay(RewardConfig::default(), &spec.config, &spec.sets)?;
    let (ensemble, report) = match &spec.fine_tune {
        None => reward::train(&cfg, &ds, &all, &mut |p| progress(&p), cancel)?,
        Some(ft) => {
            let prev = RewardEnsemble::load(&ft.init, None)?;
            let old = match &ft.replay_labels {
                Some(p) => {
                    let l = labels::read_jsonl(p)?;
                    labels::check_against(&l, &ds, p)?;
                    l
                }
                None => Vec::new(),
            };
            let run = reward::Retrain { steps: ft.steps, replay: ft.replay, early_stop: ft.early_stop };
            reward::fine_tune(
                &prev,
                cfg.seed,
                cfg.validation_fraction,
                &ds,
                &all,
                &old,
                run,
                &mut |p| progress(&p),
                cancel,
            )?
        }
    };
    if cancel() {
        return Err(Error::Cancelled);
    }
    ensemble.save(&spec.out, Some(&report))?;
    Ok(RewardOutcome { report, config: ensemble.config.clone(), labels: all.len() })
}

// ---------------------------------------------------------------------------------------------
// Relabel

/// Relabel a dataset with a saved ensemble and write it as D4RL HDF5.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RelabelSpec {
    /// The dataset to relabel.
    pub dataset: PathBuf,
    /// The saved reward model.
    pub reward: PathBuf,
    /// Eq. (10) ensemble normalization, or one of the alternatives.
    pub norm: Normalization,
    /// The D4RL file to write (replaced whole, atomically).
    pub out: PathBuf,
    /// Device (default: the one the model was trained on).
    #[serde(default)]
    pub device: Option<Backend>,
    /// Text written into the file's `metadata/` group (a lineage card, say).
    #[serde(default)]
    pub metadata: std::collections::BTreeMap<String, String>,
}

/// Relabels `spec.dataset` into `spec.out`.
pub fn relabel(spec: &RelabelSpec, cancel: &dyn Fn() -> bool) -> Result<RelabelReport> {
    let mut ds = load_dataset(&spec.dataset)?;
    let model = RewardEnsemble::load(&spec.reward, spec.device)?;
    let report = relabel::relabel(&mut ds, &model, spec.norm)?;
    for (k, v) in &spec.metadata {
        ds.metadata.insert(k.clone(), MetaValue::Text(v.clone()));
    }
    if cancel() {
        return Err(Error::Cancelled);
    }
    let precision = if matches!(ds.source, data::SourceFormat::D4rl { float64: true }) {
        d4rl::Precision::F64
    } else {
        d4rl::Precision::F32
    };
    let tmp = spec.out.with_extension("hdf5.tmp");
    d4rl::write(&ds, &tmp, precision)?;
    std::fs::rename(&tmp, &spec.out).map_err(|e| Error::file(&spec.out, e))?;
    Ok(report)
}

mod docs {
    include!(concat!(env!("OUT_DIR"), "/config_docs.rs"));
}

/// What each config field of `algo`'s learner is: the field's doc comment, extracted at build
/// time, so a form explains a field in the words of the struct that defines it.
pub fn config_docs(algo: Algo) -> &'static [(&'static str, &'static str)] {
    match algo {
        Algo::Dtr | Algo::Dt => docs::DTR_DOCS,
        Algo::Td3bc => docs::TD3BC_DOCS,
        Algo::Iql => docs::IQL_DOCS,
    }
}

/// What each field of [`RewardConfig`] is.
pub fn reward_config_docs() -> &'static [(&'static str, &'static str)] {
    docs::REWARD_DOCS
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_enum_fields_name_their_choices_and_free_text_ones_none() {
        let spec = TrainSpec::new(Algo::Dtr, "d.hdf5".into(), "out".into());
        let choices: std::collections::BTreeMap<String, Vec<String>> =
            config_choices(&spec, Some("pendulum")).into_iter().collect();
        assert_eq!(choices["selection"], ["argmax", "softmax"]);
        assert_eq!(choices["eta_schedule"], ["linear", "constant"]);
        assert_eq!(choices["device"], ["flex", "ndarray", "wgpu", "cuda"]);
        assert!(choices.contains_key("actor_target") && choices.contains_key("rtg_rule"), "{choices:?}");
        assert!(!choices.contains_key("embed_dim") && !choices.contains_key("eta_max"), "{choices:?}");
        let td3bc = TrainSpec::new(Algo::Td3bc, "d.hdf5".into(), "out".into());
        let choices: Vec<String> =
            config_choices(&td3bc, Some("pendulum")).into_iter().map(|c| c.0).collect();
        assert_eq!(choices, ["device"]);
    }

    #[test]
    fn overlay_applies_fields_then_sets_and_names_unknown_fields() {
        let base = RewardConfig::default();
        let mut fields = Map::new();
        fields.insert("members".into(), 5.into());
        let c = overlay(base.clone(), &fields, &["hidden=32".into(), "members=2".into()]).unwrap();
        assert_eq!((c.members, c.hidden), (2, 32));
        let mut bad = Map::new();
        bad.insert("memberz".into(), 5.into());
        let e = overlay(base.clone(), &bad, &[]).unwrap_err().to_string();
        assert!(e.contains("\"memberz\"") && e.contains("members"), "{e}");
        let e = overlay(base.clone(), &Map::new(), &["hidden".into()]).unwrap_err().to_string();
        assert!(e.contains("NAME=VALUE"), "{e}");
        let e = overlay(base, &Map::new(), &["hidden=wide".into()]).unwrap_err().to_string();
        assert!(e.contains("config:"), "{e}");
    }

    #[test]
    fn every_config_field_has_its_doc() {
        for algo in Algo::ALL {
            let spec = TrainSpec::new(algo, PathBuf::new(), PathBuf::new());
            let config = resolve_config(&spec, None).unwrap();
            let docs = config_docs(algo);
            for field in config.as_object().unwrap().keys() {
                let doc = docs.iter().find(|(f, _)| f == field).map(|(_, d)| *d);
                assert!(doc.is_some_and(|d| !d.is_empty()), "{algo:?}: field {field} has no doc");
            }
        }
        assert!(reward_config_docs().iter().any(|(f, d)| *f == "members" && d.contains("Ensemble")));
    }

    #[test]
    fn algo_names_round_trip() {
        for a in Algo::ALL {
            assert_eq!(a.name().parse::<Algo>().unwrap(), a);
            assert_eq!(serde_json::to_value(a).unwrap(), a.name());
        }
        assert!("ppo".parse::<Algo>().unwrap_err().to_string().contains("dtr"));
    }
}
