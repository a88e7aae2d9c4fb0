//! `preflab reward train | eval` and `preflab relabel`.

use super::{print_json, progress_bar};
use crate::data::{self, d4rl, labels};
use crate::learn::relabel::{self, Normalization};
use crate::learn::reward::{self, RewardConfig, RewardEnsemble, RewardTrainer};
use crate::nn::Backend;
use anyhow::{Context, bail};
use clap::Subcommand;
use std::path::{Path, PathBuf};

/// `preflab reward ...`
#[derive(Debug, Subcommand)]
pub enum RewardCommand {
    /// Train the reward ensemble on labels (from scratch, or continuing a saved one).
    Train {
        /// The dataset the labels refer to.
        #[arg(long)]
        dataset: PathBuf,
        /// preflab JSON Lines labels.
        #[arg(long)]
        labels: PathBuf,
        /// Output folder (config.json + members.safetensors).
        #[arg(long)]
        out: PathBuf,
        /// A JSON file of config fields (see `RewardConfig`).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Override one config field, NAME=VALUE (repeatable), e.g. `--set max_epochs=100`.
        #[arg(long = "set", value_name = "NAME=VALUE")]
        sets: Vec<String>,
        /// Continue from this saved model instead of fresh weights (incremental retraining). The
        /// saved model's config is kept; --config/--set then only choose the seed.
        #[arg(long)]
        init: Option<PathBuf>,
        /// With --init: minibatch steps per member (instead of epochs).
        #[arg(long, default_value_t = 500)]
        steps: usize,
        /// With --init: labels already learned, replayed alongside the new ones.
        #[arg(long)]
        replay_labels: Option<PathBuf>,
        /// With --init: share of each batch drawn from the replayed labels.
        #[arg(long, default_value_t = 0.5)]
        replay: f64,
        /// Print a JSON report.
        #[arg(long)]
        json: bool,
    },
    /// Accuracy of a saved ensemble on a label file.
    Eval {
        /// The saved model folder.
        #[arg(long)]
        reward: PathBuf,
        /// The dataset.
        #[arg(long)]
        dataset: PathBuf,
        /// Labels to score.
        #[arg(long)]
        labels: PathBuf,
        /// Device (default: the one it was trained on).
        #[arg(long)]
        device: Option<Backend>,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
}

/// `preflab relabel`: the dataset with the learned reward.
#[derive(Debug, clap::Args)]
pub struct RelabelArgs {
    /// The dataset to relabel.
    #[arg(long)]
    dataset: PathBuf,
    /// The saved reward model.
    #[arg(long)]
    reward: PathBuf,
    /// ensemble (Eq. 10), none, mean-then-normalize or min-max.
    #[arg(long, default_value = "ensemble")]
    norm: Normalization,
    /// Output D4RL file.
    #[arg(long)]
    out: PathBuf,
    /// Device (default: the one it was trained on).
    #[arg(long)]
    device: Option<Backend>,
    /// Print JSON.
    #[arg(long)]
    json: bool,
}

/// `config` with `NAME=VALUE` overrides applied; names are the struct's field names.
pub fn apply_sets<T: serde::Serialize + serde::de::DeserializeOwned>(
    config: T,
    sets: &[String],
) -> anyhow::Result<T> {
    let mut v = serde_json::to_value(config)?;
    for s in sets {
        let Some((name, value)) = s.split_once('=') else { bail!("--set {s:?}: expected NAME=VALUE") };
        let obj = v.as_object_mut().context("configs are JSON objects")?;
        if !obj.contains_key(name) {
            let names: Vec<&String> = obj.keys().collect();
            bail!(
                "--set {name}: no such field; fields: {}",
                names.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
            );
        }
        let parsed =
            serde_json::from_str(value).unwrap_or_else(|_| serde_json::Value::String(value.to_string()));
        obj.insert(name.to_string(), parsed);
    }
    serde_json::from_value(v).context("applying --set")
}

fn load_config(path: Option<&Path>, sets: &[String]) -> anyhow::Result<RewardConfig> {
    let base = match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).with_context(|| format!("config {}", p.display()))?;
            serde_json::from_str(&text).with_context(|| format!("config {}", p.display()))?
        }
        None => RewardConfig::default(),
    };
    apply_sets(base, sets)
}

/// Runs a `reward` subcommand.
pub fn run(cmd: RewardCommand) -> anyhow::Result<()> {
    match cmd {
        RewardCommand::Train {
            dataset,
            labels: lpath,
            out,
            config,
            sets,
            init,
            steps,
            replay_labels,
            replay,
            json,
        } => {
            let ds = data::load(&dataset).with_context(|| format!("loading {}", dataset.display()))?;
            let all = labels::read_jsonl(&lpath)?;
            labels::check_against(&all, &ds, &lpath)?;
            let cancel = || false;
            let (ensemble, report) = match init {
                None => {
                    let cfg = load_config(config.as_deref(), &sets)?;
                    let bar = progress_bar(cfg.max_epochs as u64, "epochs");
                    let r = reward::train(
                        &cfg,
                        &ds,
                        &all,
                        &mut |p| {
                            bar.set_position(p.done as u64);
                            bar.set_message(format!("acc {:.3} loss {:.3}", p.accuracy, p.loss));
                        },
                        &cancel,
                    )?;
                    bar.finish_and_clear();
                    r
                }
                Some(dir) => {
                    let t0 = std::time::Instant::now();
                    let prev = RewardEnsemble::load(&dir, None)?;
                    let seed = load_config(config.as_deref(), &sets)?.seed;
                    let mut trainer = RewardTrainer::from_ensemble(&prev, seed)?;
                    let old = match &replay_labels {
                        Some(p) => reward::pairs_of(&labels::read_jsonl(p)?),
                        None => Vec::new(),
                    };
                    let new = reward::pairs_of(&all);
                    let bar = progress_bar(steps as u64, "steps");
                    let (loss, acc) = trainer.fine_tune(
                        &ds,
                        &new,
                        &old,
                        reward::FineTune { steps, replay },
                        &mut |p| {
                            bar.set_position(p.done as u64);
                        },
                        &cancel,
                    )?;
                    bar.finish_and_clear();
                    let e = trainer.ensemble()?;
                    let report = reward::TrainReport {
                        epochs: steps,
                        stopped_early: false,
                        train_accuracy: acc,
                        train_loss: loss,
                        validation_accuracy: None,
                        train_pairs: new.len() + old.len(),
                        validation_pairs: 0,
                        seconds: t0.elapsed().as_secs_f64(),
                    };
                    (e, report)
                }
            };
            ensemble.save(&out, Some(&report))?;
            if json {
                return print_json(
                    &serde_json::json!({"out": out, "report": report, "config": ensemble.config}),
                );
            }
            eprintln!(
                "trained {} members for {} epochs in {:.1}s: train accuracy {:.3}, validation accuracy {}",
                ensemble.config.members,
                report.epochs,
                report.seconds,
                report.train_accuracy,
                report.validation_accuracy.map_or("n/a".into(), |a| format!("{a:.3}"))
            );
            Ok(())
        }
        RewardCommand::Eval { reward: dir, dataset, labels: lpath, device, json } => {
            let ds = data::load(&dataset).with_context(|| format!("loading {}", dataset.display()))?;
            let all = labels::read_jsonl(&lpath)?;
            labels::check_against(&all, &ds, &lpath)?;
            let model = RewardEnsemble::load(&dir, device)?;
            let pairs = reward::pairs_of(&all);
            if pairs.is_empty() {
                bail!("{}: no labeled pairs (all skipped?)", lpath.display());
            }
            let p = model.predict(&ds, &pairs)?;
            let acc = reward::accuracy(&p, &pairs);
            let ties = pairs.iter().filter(|p| p.y == 0.5).count();
            let out = serde_json::json!({
                "accuracy": acc, "pairs": pairs.len(), "ties": ties,
                "tie_rule": "a tie (y = 0.5) counts as right when P(b > a) is within 0.1 of 0.5",
            });
            if json {
                return print_json(&out);
            }
            println!("accuracy {acc:.4} on {} pairs ({ties} ties)", pairs.len());
            Ok(())
        }
    }
}

/// Runs `preflab relabel`.
pub fn relabel(args: RelabelArgs) -> anyhow::Result<()> {
    let mut ds = data::load(&args.dataset).with_context(|| format!("loading {}", args.dataset.display()))?;
    let model = RewardEnsemble::load(&args.reward, args.device)?;
    let report = relabel::relabel(&mut ds, &model, args.norm)?;
    let precision = if matches!(ds.source, data::SourceFormat::D4rl { float64: true }) {
        d4rl::Precision::F64
    } else {
        d4rl::Precision::F32
    };
    d4rl::write(&ds, &args.out, precision)?;
    if args.json {
        return print_json(&serde_json::json!({"out": args.out, "report": report}));
    }
    eprintln!(
        "relabeled {} rows ({:?}) in {:.2}s; Pearson with ground truth: {}",
        report.rows,
        report.normalization,
        report.predict_seconds,
        report.pearson_with_ground_truth.map_or("n/a".into(), |r| format!("{r:.3}"))
    );
    Ok(())
}
