//! `preflab reward train | eval` and `preflab relabel`: flags turned into the pipeline's
//! [`RewardSpec`] and [`RelabelSpec`] (the app's jobs run the same specs).

use super::{print_json, progress_bar};
use crate::data::{self, labels};
use crate::learn::pipeline::{self, FineTuneSpec, RelabelSpec, RewardSpec};
use crate::learn::relabel::Normalization;
use crate::learn::reward::{self, RewardEnsemble};
use crate::nn::Backend;
use anyhow::{Context, bail};
use clap::Subcommand;
use std::path::PathBuf;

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
        /// With --init: stop, as training from scratch does, once a pass over the new labels
        /// has a training accuracy above the model's stop_accuracy (--steps is then the most).
        #[arg(long)]
        early_stop: bool,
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
            early_stop,
            json,
        } => {
            let spec = RewardSpec {
                dataset,
                labels: lpath,
                out: out.clone(),
                config: config.as_deref().map(pipeline::read_fields).transpose()?.unwrap_or_default(),
                sets,
                fine_tune: init.map(|init| FineTuneSpec { init, steps, replay, replay_labels, early_stop }),
            };
            let unit = if spec.fine_tune.is_some() { "steps" } else { "epochs" };
            let bar = progress_bar(0, unit);
            let outcome = pipeline::fit_reward(
                &spec,
                &mut |p| {
                    bar.set_length(p.total as u64);
                    bar.set_position(p.done as u64);
                    bar.set_message(format!("acc {:.3} loss {:.3}", p.accuracy, p.loss));
                },
                &|| false,
            )?;
            bar.finish_and_clear();
            let report = outcome.report;
            if json {
                return print_json(
                    &serde_json::json!({"out": out, "report": report, "config": outcome.config}),
                );
            }
            eprintln!(
                "trained {} members for {} {unit} in {:.1}s: train accuracy {:.3}, validation accuracy {}",
                outcome.config.members,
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
    let spec = RelabelSpec {
        dataset: args.dataset,
        reward: args.reward,
        norm: args.norm,
        out: args.out.clone(),
        device: args.device,
        metadata: Default::default(),
    };
    let report = pipeline::relabel(&spec, &|| false)?;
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
