//! `preflab labels teach | import | export`.

use super::print_json;
use crate::data::labels::{self, Label, LabelCounts};
use crate::data::{self, uni_rlhf};
use crate::learn::samplers::{self, SamplerConfig, SamplerKind};
use crate::learn::teachers::{self, TeachSettings, TeacherKind};
use anyhow::{Context, bail};
use clap::{Subcommand, ValueEnum};
use rand::SeedableRng;
use std::path::PathBuf;

/// Label file formats other than preflab's own.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Format {
    /// Uni-RLHF / Clean-Offline-RLHF pickle triples.
    UniRlhf,
}

/// `preflab labels ...`
#[derive(Debug, Subcommand)]
pub enum LabelsCommand {
    /// Label sampled pairs with a scripted teacher (needs ground-truth rewards).
    Teach {
        /// The dataset (D4RL file or Minari dataset).
        #[arg(long)]
        dataset: PathBuf,
        /// oracle, stochastic, myopic, mistake, skip or equal.
        #[arg(long)]
        teacher: TeacherKind,
        /// Number of pairs.
        #[arg(long)]
        queries: usize,
        /// Segment length.
        #[arg(long)]
        len: usize,
        /// Seed of the sampler and the teacher.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// uniform, kcenter, or (with --reward) disagreement or entropy.
        #[arg(long, default_value = "uniform")]
        sampler: SamplerKind,
        /// A saved reward ensemble for the disagreement and entropy samplers.
        #[arg(long)]
        reward: Option<PathBuf>,
        /// Pair only segments with nearby start states.
        #[arg(long)]
        comparable: bool,
        /// δ: returns this close are "equally good" (default 0; `equal`: 10% of the spread).
        #[arg(long)]
        equal_threshold: Option<f64>,
        /// β of the stochastic teacher.
        #[arg(long, default_value_t = 1.0)]
        beta: f64,
        /// γ of the myopic teacher.
        #[arg(long, default_value_t = 0.9)]
        gamma: f64,
        /// ε of the mistake teacher.
        #[arg(long, default_value_t = 0.1)]
        mistake_rate: f64,
        /// The skip teacher skips pairs whose better return is below this (default: the lowest
        /// sampled segment return + 10% of the spread).
        #[arg(long, allow_hyphen_values = true)]
        skip_threshold: Option<f64>,
        /// Output JSON Lines file.
        #[arg(long)]
        out: PathBuf,
        /// Print a JSON summary.
        #[arg(long)]
        json: bool,
    },
    /// Convert a label set in another format to preflab's JSON Lines.
    Import {
        /// The source format.
        #[arg(long, value_enum)]
        format: Format,
        /// Folder holding the three pickles.
        #[arg(long)]
        dir: PathBuf,
        /// The dataset the labels index (its q-learning view).
        #[arg(long)]
        dataset: PathBuf,
        /// Which label set, when the folder holds several (the `env` of the file names).
        #[arg(long)]
        env: Option<String>,
        /// Output JSON Lines file.
        #[arg(long)]
        out: PathBuf,
        /// Print a JSON summary.
        #[arg(long)]
        json: bool,
    },
    /// Write preflab labels in another format.
    Export {
        /// The target format.
        #[arg(long, value_enum)]
        format: Format,
        /// preflab JSON Lines labels.
        #[arg(long)]
        labels: PathBuf,
        /// The dataset they label.
        #[arg(long)]
        dataset: PathBuf,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// `domain` in the file names.
        #[arg(long, default_value = "mujoco")]
        domain: String,
        /// `env` in the file names (default: the dataset's task or file name).
        #[arg(long)]
        env: Option<String>,
        /// Print a JSON summary.
        #[arg(long)]
        json: bool,
    },
}

fn summary(out: &PathBuf, labels: &[Label], json: bool) -> anyhow::Result<()> {
    let c = LabelCounts::of(labels);
    if json {
        return print_json(&serde_json::json!({
            "out": out, "labels": labels.len(), "y0": c.y0, "y_half": c.y_half, "y1": c.y1,
            "y_soft": c.y_soft, "skips": c.skips,
        }));
    }
    eprintln!(
        "wrote {} labels to {} (y=0: {}, y=0.5: {}, y=1: {}, skips: {})",
        labels.len(),
        out.display(),
        c.y0,
        c.y_half,
        c.y1,
        c.skips
    );
    Ok(())
}

/// Runs a `labels` subcommand.
pub fn run(cmd: LabelsCommand) -> anyhow::Result<()> {
    match cmd {
        LabelsCommand::Teach {
            dataset,
            teacher,
            queries,
            len,
            seed,
            sampler,
            reward,
            comparable,
            equal_threshold,
            beta,
            gamma,
            mistake_rate,
            skip_threshold,
            out,
            json,
        } => {
            if queries == 0 || len == 0 {
                bail!("--queries and --len must be at least 1");
            }
            let ds = data::load(&dataset).with_context(|| format!("loading {}", dataset.display()))?;
            let rewards =
                teachers::rewards_of(&ds).map_err(|e| anyhow::anyhow!("{}: {e}", dataset.display()))?;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let cfg = SamplerConfig { kind: sampler, len, pool_factor: 10, comparable };
            let model =
                reward.map(|dir| crate::learn::reward::RewardEnsemble::load(&dir, None)).transpose()?;
            let model_ref = model.as_ref().map(|m| m as &dyn samplers::PreferenceModel);
            let pairs = samplers::sample_pairs(&ds, queries, &cfg, model_ref, &mut rng)
                .map_err(|e| anyhow::anyhow!("{}: {e}", dataset.display()))?;
            let settings = TeachSettings { equal_threshold, beta, gamma, mistake_rate, skip_threshold };
            let tcfg = teachers::teacher_for(teacher, rewards, &pairs, &settings);
            let out_labels = teachers::teach(&tcfg, rewards, &pairs, &mut rng);
            labels::write_jsonl(&out, &out_labels)?;
            summary(&out, &out_labels, json)
        }
        LabelsCommand::Import { format: Format::UniRlhf, dir, dataset, env, out, json } => {
            let ds = data::load(&dataset).with_context(|| format!("loading {}", dataset.display()))?;
            let files = uni_rlhf::find(&dir, env.as_deref())?;
            let imported = uni_rlhf::import(&files, &ds)?;
            labels::write_jsonl(&out, &imported)?;
            summary(&out, &imported, json)
        }
        LabelsCommand::Export { format: Format::UniRlhf, labels: path, dataset, out, domain, env, json } => {
            let ds = data::load(&dataset).with_context(|| format!("loading {}", dataset.display()))?;
            let all = labels::read_jsonl(&path)?;
            labels::check_against(&all, &ds, &path)?;
            let env = env.or_else(|| ds.task.clone()).unwrap_or_else(|| "dataset".into());
            let s = uni_rlhf::export(&all, &ds, &out, &domain, &env)?;
            if json {
                let c = LabelCounts::of(&all);
                return print_json(&serde_json::json!({
                    "files": s, "y0": c.y0, "y_half": c.y_half, "y1": c.y1, "skips": c.skips,
                }));
            }
            eprintln!(
                "wrote {} queries to {} ({} skips left out)",
                s.queries,
                out.display(),
                s.skips_left_out
            );
            Ok(())
        }
    }
}
