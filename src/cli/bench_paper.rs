//! `preflab bench paper`: the paper's Table 1, reproduced. For each dataset: get its labels,
//! train the reward ensemble, relabel (with and without ensemble normalization); then train
//! every method over several seeds and print normalized scores (mean ± std and the 95%
//! t-interval over seeds) at the last and at the best evaluation, with an average row, each
//! method's learning curve (the mean score at every evaluation) and the wall time.
//!
//! Two suites (`--suite`): `builtin` generates datasets for the built-in environments and labels
//! them with the oracle teacher; `d4rl` ([`super::bench_paper_d4rl`]) takes the paper's own D4RL
//! files and Uni-RLHF crowd labels from `--data-dir`, runs the paper's protocol (50k steps, an
//! evaluation of 10 episodes every 1000, 5 seeds, the last checkpoint's score, Table D3's H and
//! η_max per task, the paper's network) and prints the paper's numbers beside preflab's.
//!
//! Two protocols, side by side (`--protocol`): `steps` gives every method the same gradient
//! steps (`--steps`, 10k by default; the DT-based ones on the small network); `wallclock` gives
//! every method the wall time the DTR run took under `steps` on the same dataset and seed, as
//! steps at the method's own measured pace there (so it runs after `steps`).
//!
//! Every step is a `preflab` subcommand run as a child process into a folder under `--out`, and
//! a step whose output exists is skipped, so an interrupted bench resumes where it stopped (a
//! half-trained run resumes from its checkpoint).

use super::bench_paper_d4rl::{self as d4rl, PAPER_METHODS, PaperTask};
use super::print_json;
use super::results::{self, CurvePoint, FinalEval, RunRecord, slug};
use anyhow::{Context, bail};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// Arguments of `preflab bench paper`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Dataset suite: `builtin` (generated datasets, oracle labels) or `d4rl` (the paper's D4RL
    /// files and Uni-RLHF labels, from --data-dir).
    #[arg(long, default_value = "builtin")]
    suite: String,
    /// d4rl: the folder of the D4RL files (`hopper_medium_replay-v2.hdf5`, ...).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// d4rl: the folder of the Uni-RLHF label triples, one `<task>_human_labels/` folder each
    /// (default: --data-dir).
    #[arg(long)]
    labels_dir: Option<PathBuf>,
    /// d4rl: write stand-ins for the selected datasets missing from --data-dir (generated
    /// through Gymnasium in D4RL's layout, oracle labels as Uni-RLHF triples): the pipeline
    /// end to end without the downloads, not a measurement. Default datasets: hopper-medium-replay-v2.
    #[arg(long)]
    generate: bool,
    /// Seeds per method (default: 3; d4rl: the paper's 5; --quick: 1 on d4rl).
    #[arg(long)]
    seeds: Option<u64>,
    /// A run of minutes: smaller datasets, networks and budgets (a smoke test of the whole
    /// pipeline, not a measurement).
    #[arg(long)]
    quick: bool,
    /// Only these datasets (names as in the table; default: all).
    #[arg(long, value_delimiter = ',')]
    datasets: Vec<String>,
    /// Only these methods (names as in the table, e.g. `DTR,Pb-DT`; default: all).
    #[arg(long, value_delimiter = ',')]
    methods: Vec<String>,
    /// `steps` (equal gradient steps), `wallclock` (equal time, after `steps`), or both
    /// (default: both; d4rl: `steps`, the paper's).
    #[arg(long, value_delimiter = ',')]
    protocol: Vec<String>,
    /// Gradient steps of every method under the `steps` protocol (default 10000; d4rl: the
    /// paper's 50000; --quick 60).
    #[arg(long)]
    steps: Option<usize>,
    /// Gradient steps of Pb-IQL and Pb-TD3BC under `steps` (default: --steps; d4rl without
    /// --steps: Uni-RLHF's 1M, the budget behind the paper's numbers for them). They are
    /// evaluated as many times as DTR, whatever their steps.
    #[arg(long)]
    baseline_steps: Option<usize>,
    /// Evaluate every this many steps of a --steps run (default: a tenth of the run; d4rl:
    /// the paper's 1000); a run of other length is evaluated as many times.
    #[arg(long)]
    eval_every: Option<usize>,
    /// Episodes per evaluation during training (default: the paper's 10; --quick 2).
    #[arg(long)]
    episodes: Option<usize>,
    /// Episodes of the final evaluation of each run's last policy, on seeds none of the
    /// evaluations during training used: the number the table reports (default 50, so its
    /// standard error is a seventh of the episodes' spread; --quick 4).
    #[arg(long)]
    final_episodes: Option<usize>,
    /// The results folder: each finished run writes its record there, and a run whose
    /// record exists is not trained again (default `results`; --quick: none).
    #[arg(long)]
    results: Option<PathBuf>,
    /// Device of every run: flex or ndarray (CPU), wgpu or cuda (GPU, in a build with that
    /// cargo feature). Default: each command's own (flex).
    #[arg(long)]
    device: Option<crate::nn::Backend>,
    /// Working folder (resumable; default `bench-paper-<suite>`, `-quick` added under --quick).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Print one JSON object instead of tables.
    #[arg(long)]
    json: bool,
}

/// A built-in dataset: what to generate.
struct DatasetSpec {
    name: &'static str,
    env: &'static str,
    policy: &'static str,
    steps: usize,
}

/// One row of the table: where its data and labels come from and how its runs are set.
struct Task {
    name: String,
    /// Environment of evaluation.
    env: String,
    /// Working folder (under --out).
    dir: PathBuf,
    data: TaskData,
    /// Settings of this row's DT-based runs (Table D3's H and η_max for d4rl).
    dt_sets: Vec<String>,
    /// Settings of this row's IQL runs (Clean-Offline-RLHF's per-task configs for d4rl).
    iql_sets: Vec<String>,
    /// The paper's row, for d4rl.
    paper: Option<&'static PaperTask>,
    /// A d4rl file preflab generated (`--generate`), not a download.
    stand_in: bool,
}

enum TaskData {
    /// Generate the dataset and label it with the oracle teacher.
    Generate(&'static DatasetSpec),
    /// A D4RL file and the folder of its Uni-RLHF label triple.
    D4rl { file: PathBuf, labels: PathBuf },
}

impl Task {
    /// The unlabeled dataset.
    fn dataset(&self) -> PathBuf {
        match &self.data {
            TaskData::Generate(_) => self.dir.join("dataset.hdf5"),
            TaskData::D4rl { file, .. } => file.clone(),
        }
    }
}

const BUILTIN: [DatasetSpec; 8] = [
    DatasetSpec {
        name: "maze-medium-replay",
        env: "point-maze-medium-dense",
        policy: "medium-replay",
        steps: 100_000,
    },
    DatasetSpec {
        name: "maze-large-replay",
        env: "point-maze-large-dense",
        policy: "medium-replay",
        steps: 100_000,
    },
    DatasetSpec {
        name: "maze-medium-expert",
        env: "point-maze-medium-dense",
        policy: "medium-expert",
        steps: 100_000,
    },
    DatasetSpec {
        name: "umaze-replay",
        env: "point-maze-umaze-dense",
        policy: "medium-replay",
        steps: 30_000,
    },
    DatasetSpec { name: "pendulum-replay", env: "pendulum", policy: "medium-replay", steps: 50_000 },
    DatasetSpec { name: "mountain-car-replay", env: "mountain-car", policy: "medium-replay", steps: 50_000 },
    // D4RL maze2d's own generation: legs between random non-goal cells, so reaching the goal
    // needs stitching.
    DatasetSpec {
        name: "maze-medium-stitch",
        env: "point-maze-medium-dense",
        policy: "waypoints",
        steps: 100_000,
    },
    // Gymnasium's Hopper through the worker (needs the Python packages), from its ARS
    // controller's medium-replay mix.
    DatasetSpec {
        name: "hopper-medium-replay",
        env: "gym:Hopper-v4",
        policy: "medium-replay",
        steps: 50_000,
    },
];

/// The methods, in table order: (name, algo, reward file, extra settings). `Pb-IQL` and
/// `Pb-TD3BC` are what Uni-RLHF ran for the papers' baseline numbers (Clean-Offline-RLHF): the
/// plain mean of the reward members (`relabeled-raw`), not rescaled; `… EN` are preflab's
/// earlier choice, the ensemble-normalized reward (and CORL's `modify_reward` for IQL). `DTR`
/// selects by argmax (the paper), `DTR softmax` samples softmax(Q) over noisy candidates (the
/// code).
const METHODS: [(&str, &str, &str, &[&str]); 11] = [
    ("Pb-IQL", "iql", "relabeled-raw", &["normalize_reward=none"]),
    ("Pb-TD3BC", "td3bc", "relabeled-raw", &["normalize_reward=false"]),
    ("Pb-IQL EN", "iql", "relabeled", &["normalize_reward=corl"]),
    ("Pb-TD3BC EN", "td3bc", "relabeled", &[]),
    ("Pb-DT", "dt", "relabeled", &[]),
    ("DTR", "dtr", "relabeled", &["selection=argmax"]),
    ("DTR softmax", "dtr", "relabeled", &["selection=softmax"]),
    ("DTR eta=0", "dtr", "relabeled", &["eta_max=0", "selection=argmax"]),
    ("DTR const eta", "dtr", "relabeled", &["eta_schedule=constant", "selection=argmax"]),
    ("DTR w/o EN", "dtr", "relabeled-raw", &["selection=argmax"]),
    ("DTR oracle r", "dtr", "ground-truth", &["selection=argmax"]),
];

/// A column of the table: one of [`METHODS`], or a variant of one (`--methods
/// 'DTR+tau=0.005+ema_decay=0.995'`: the base method with more config settings, applied last).
#[derive(Debug, Clone)]
struct Method {
    name: String,
    algo: &'static str,
    reward: &'static str,
    sets: Vec<String>,
}

impl Method {
    fn of(m: &(&'static str, &'static str, &'static str, &'static [&'static str])) -> Method {
        Method { name: m.0.into(), algo: m.1, reward: m.2, sets: m.3.iter().map(|x| x.to_string()).collect() }
    }

    /// A `--methods` entry: a method's name, optionally followed by `+NAME=VALUE` settings.
    fn parse(text: &str) -> anyhow::Result<Method> {
        let mut parts = text.split('+');
        let base = parts.next().unwrap_or_default();
        let Some(m) = METHODS.iter().find(|x| x.0 == base) else {
            bail!(
                "--methods {text}: one of {} (optionally with +NAME=VALUE settings)",
                METHODS.iter().map(|x| x.0).collect::<Vec<_>>().join(", ")
            );
        };
        let mut method = Method::of(m);
        for set in parts {
            if !set.contains('=') || set.starts_with('=') {
                bail!("--methods {text}: {set:?} is not NAME=VALUE");
            }
            method.sets.push(set.to_string());
        }
        method.name = text.to_string();
        Ok(method)
    }

    /// Pb-IQL and Pb-TD3BC (trained for --baseline-steps).
    fn is_baseline(&self) -> bool {
        self.algo == "iql" || self.algo == "td3bc"
    }
}

/// Sizes of one bench: datasets, labels, training and evaluation.
struct Budget {
    dataset_scale: f64,
    queries: usize,
    segment: usize,
    /// Reward epochs (`None`: the reward config's own, the authors' 50).
    reward_epochs: Option<usize>,
    steps: usize,
    baseline_steps: usize,
    eval_every: Option<usize>,
    evals: usize,
    episodes: usize,
    final_episodes: usize,
    seeds: u64,
    /// DTR/DT preset (`None`: the train command's default for the environment).
    preset: Option<&'static str>,
    /// Network settings of the DT-based runs, after the task's own.
    dt_sets: Vec<&'static str>,
    /// Settings of the MLP methods.
    mlp_sets: Vec<&'static str>,
    /// Device of every run, as the commands spell it.
    device: Option<String>,
}

const TINY_DT: [&str; 7] = [
    "embed_dim=64",
    "n_layer=1",
    "n_head=2",
    "n_inner=256",
    "context_len=5",
    "batch_size=32",
    "critic_hidden=64",
];

impl Budget {
    fn new(a: &Args) -> Budget {
        let d4rl = a.suite == "d4rl";
        let quick = Budget {
            dataset_scale: 0.2,
            queries: 200,
            segment: 25,
            reward_epochs: Some(5),
            steps: 60,
            baseline_steps: 60,
            eval_every: None,
            evals: 2,
            episodes: 2,
            final_episodes: 4,
            seeds: 3,
            preset: None,
            dt_sets: TINY_DT.to_vec(),
            mlp_sets: vec!["hidden=64"],
            device: None,
        };
        let mut b = match (d4rl, a.quick) {
            (false, true) => quick,
            (false, false) => Budget {
                dataset_scale: 1.0,
                queries: 500,
                segment: 50,
                reward_epochs: Some(50),
                steps: 10_000,
                baseline_steps: 10_000,
                eval_every: None,
                evals: 10,
                episodes: 10,
                final_episodes: 50,
                seeds: 3,
                preset: None,
                dt_sets: vec![
                    "embed_dim=128",
                    "n_layer=2",
                    "n_head=4",
                    "n_inner=512",
                    "context_len=10",
                    "batch_size=64",
                    "critic_hidden=128",
                ],
                mlp_sets: vec![],
                device: None,
            },
            // Stand-ins (--generate) of 20 000 rows, 200 oracle queries of 25 steps; one seed,
            // and the CPU preset (the paper's schedules need 50k steps).
            (true, true) => Budget { dataset_scale: 1.0, seeds: 1, preset: Some("cpu"), ..quick },
            // The paper's protocol (Table D3, §12 of the spec): 50 iterations of 1000 steps,
            // 10 episodes after each, 5 seeds, the released network.
            (true, false) => Budget {
                dataset_scale: 1.0,
                queries: 2000,
                segment: 200,
                reward_epochs: None,
                steps: 50_000,
                // Uni-RLHF's budget for its IQL and TD3BC runs (Clean-Offline-RLHF's configs).
                baseline_steps: 1_000_000,
                eval_every: Some(1000),
                evals: 50,
                episodes: 10,
                final_episodes: 50,
                seeds: 5,
                preset: Some("d4rl-paper"),
                dt_sets: vec![],
                mlp_sets: vec![],
                device: None,
            },
        };
        if let Some(steps) = a.steps {
            b.steps = steps;
            b.baseline_steps = steps;
        }
        b.baseline_steps = a.baseline_steps.unwrap_or(b.baseline_steps);
        b.eval_every = a.eval_every.or(b.eval_every);
        b.episodes = a.episodes.unwrap_or(b.episodes);
        b.final_episodes = a.final_episodes.unwrap_or(b.final_episodes);
        b.seeds = a.seeds.unwrap_or(b.seeds);
        b.device = a.device.map(|d| {
            serde_json::to_value(d).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default()
        });
        b
    }

    /// The rows generated for built-in dataset `ds`.
    fn rows(&self, ds: &DatasetSpec) -> usize {
        ((ds.steps as f64 * self.dataset_scale) as usize).max(5000)
    }

    /// The evaluation interval of a run of `steps`: every method gets the same number of
    /// evaluations (`--eval-every` sets it for a run of `--steps`), whatever its own steps, so
    /// a longer baseline is not given more chances at its best evaluation.
    fn eval_every(&self, steps: usize) -> usize {
        let evals = match self.eval_every {
            Some(every) => (self.steps / every.max(1)).max(1),
            None => self.evals,
        };
        (steps / evals).clamp(1, steps.max(1))
    }
}

fn preflab(args: &[String]) -> anyhow::Result<String> {
    let mut exe = std::env::current_exe().context("locating the preflab binary")?;
    // Rebuilt while the bench runs: Linux reports the old inode as "PATH (deleted)"; the new
    // binary at PATH takes over (the CLI it drives is the same).
    if !exe.exists()
        && let Some(live) = exe.to_str().and_then(|p| p.strip_suffix(" (deleted)"))
    {
        exe = PathBuf::from(live);
    }
    let out = Command::new(&exe)
        .args(args)
        .output()
        .with_context(|| format!("running preflab {}", args.join(" ")))?;
    if !out.status.success() {
        bail!("preflab {} failed: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim());
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

fn s(x: impl ToString) -> String {
    x.to_string()
}

/// Student-t 97.5% quantiles for 1..=10 degrees of freedom (then the normal 1.96 as a floor).
fn t975(df: usize) -> f64 {
    const T: [f64; 10] = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228];
    if df == 0 { f64::NAN } else { T.get(df - 1).copied().unwrap_or(1.96) }
}

/// Mean, sample std and 95% half-width.
fn stats(x: &[f64]) -> (f64, f64, f64) {
    let n = x.len();
    let mean = x.iter().sum::<f64>() / n.max(1) as f64;
    if n < 2 {
        return (mean, f64::NAN, f64::NAN);
    }
    let sd = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt();
    (mean, sd, t975(n - 1) * sd / (n as f64).sqrt())
}

/// Stand-ins' size: enough rows and pairs for every method to run, segments short enough for
/// random behaviour's short episodes.
const STAND_IN_ROWS: usize = 20_000;
const STAND_IN_QUERIES: usize = 200;
const STAND_IN_SEGMENT: usize = 25;

/// Writes a stand-in for a d4rl task whose dataset is missing from `data` (`--generate`): a
/// dataset in D4RL's layout under D4RL's file name, generated through the Gymnasium worker,
/// and oracle labels written as a Uni-RLHF triple in `data/<task>_human_labels/`. A task whose
/// dataset is there is left alone; labels without their dataset are refused (a stand-in would
/// not be what they index).
fn generate_stand_in(t: &PaperTask, data: &Path, work: &Path) -> anyhow::Result<()> {
    if t.find_dataset(data).is_some() {
        return Ok(());
    }
    if let Some(found) = t.find_labels(data) {
        bail!(
            "{} holds labels for {} but not its dataset: a generated stand-in would not be what they index \
             (put the download there, or use another --data-dir)",
            found.display(),
            t.name
        );
    }
    std::fs::create_dir_all(data)?;
    std::fs::create_dir_all(work)?;
    let file = data.join(&t.file_names()[0]);
    let p = |f: &Path| f.display().to_string();
    preflab(&[
        s("dataset"),
        s("generate"),
        s("--env"),
        s(t.env),
        s("--policy"),
        s(t.stand_in),
        s("--steps"),
        s(STAND_IN_ROWS),
        s("--seed"),
        s(0),
        s("--out"),
        p(&file),
    ])?;
    let oracle = work.join("stand-in-labels.jsonl");
    preflab(&[
        s("labels"),
        s("teach"),
        s("--dataset"),
        p(&file),
        s("--teacher"),
        s("oracle"),
        s("--queries"),
        s(STAND_IN_QUERIES),
        s("--len"),
        s(STAND_IN_SEGMENT),
        s("--out"),
        p(&oracle),
    ])?;
    preflab(&[
        s("labels"),
        s("export"),
        s("--format"),
        s("uni-rlhf"),
        s("--labels"),
        p(&oracle),
        s("--dataset"),
        p(&file),
        s("--domain"),
        s(t.domain()),
        s("--env"),
        s(t.name),
        s("--out"),
        p(&data.join(t.labels_folder())),
    ])?;
    Ok(())
}

/// Whether a d4rl file is one preflab generated (its `generator` attribute), not a download.
fn is_stand_in(file: &Path) -> anyhow::Result<bool> {
    let info: Value =
        serde_json::from_str(&preflab(&[s("dataset"), s("info"), file.display().to_string(), s("--json")])?)?;
    Ok(info["metadata"]["generator"].as_str().is_some_and(|g| g.starts_with("preflab")))
}

/// The rows of a run: the built-in datasets, or the d4rl tasks found in the data folder (all
/// of them, or those asked for, each of which must be there).
fn tasks(a: &Args, out_dir: &Path) -> anyhow::Result<Vec<Task>> {
    if a.suite == "builtin" {
        for d in &a.datasets {
            if !BUILTIN.iter().any(|x| x.name == d) {
                bail!(
                    "--datasets {d}: one of {}",
                    BUILTIN.iter().map(|x| x.name).collect::<Vec<_>>().join(", ")
                );
            }
        }
        if a.data_dir.is_some() || a.labels_dir.is_some() || a.generate {
            bail!("--data-dir, --labels-dir and --generate belong to --suite d4rl");
        }
        return Ok(BUILTIN
            .iter()
            .filter(|d| a.datasets.is_empty() || a.datasets.iter().any(|x| x == d.name))
            .map(|d| Task {
                name: d.name.into(),
                env: d.env.into(),
                dir: out_dir.join(d.name),
                data: TaskData::Generate(d),
                dt_sets: vec![],
                iql_sets: vec![],
                paper: None,
                stand_in: false,
            })
            .collect());
    }
    if a.suite != "d4rl" {
        bail!("--suite {}: builtin or d4rl", a.suite);
    }
    let Some(data) = &a.data_dir else {
        bail!(
            "--suite d4rl needs --data-dir, the folder of the D4RL files (or --generate stand-ins into it)"
        );
    };
    let labels = a.labels_dir.clone().unwrap_or_else(|| data.clone());
    for d in &a.datasets {
        if PaperTask::named(d).is_none() {
            bail!(
                "--datasets {d}: one of {}",
                d4rl::TASKS.iter().map(|t| t.name).collect::<Vec<_>>().join(", ")
            );
        }
    }
    let mut wanted: Vec<&PaperTask> =
        d4rl::TASKS.iter().filter(|t| a.datasets.iter().any(|x| x == t.name)).collect();
    if a.generate {
        if wanted.is_empty() {
            wanted.push(PaperTask::named("hopper-medium-replay-v2").expect("a task"));
        }
        if a.labels_dir.is_some() {
            bail!(
                "--generate writes its stand-ins' labels next to them in --data-dir: leave out --labels-dir"
            );
        }
        for t in &wanted {
            generate_stand_in(t, data, &out_dir.join(t.name))
                .with_context(|| format!("writing a stand-in for {}", t.name))?;
        }
    }
    let explicit = !wanted.is_empty();
    let mut out = Vec::new();
    for t in d4rl::TASKS.iter() {
        if explicit && !wanted.iter().any(|w| w.name == t.name) {
            continue;
        }
        let (file, folder) = (t.find_dataset(data), t.find_labels(&labels));
        match (file, folder) {
            (Some(file), Some(folder)) => out.push(Task {
                name: t.name.into(),
                env: t.env.into(),
                dir: out_dir.join(t.name),
                stand_in: is_stand_in(&file)?,
                data: TaskData::D4rl { file, labels: folder },
                dt_sets: t.dt_sets(),
                iql_sets: t.iql_sets(),
                paper: Some(t),
            }),
            (None, _) if explicit => bail!(
                "{}: no dataset in {} (looked for {})",
                t.name,
                data.display(),
                t.file_names().join(", ")
            ),
            (Some(_), None) if explicit => bail!(
                "{}: no Uni-RLHF labels in {} (looked for {}/human_label_domain_{}_env_{}_num_*_len_*_*.pkl)",
                t.name,
                labels.display(),
                t.labels_folder(),
                t.domain(),
                t.name
            ),
            (Some(file), None) => {
                eprintln!("skipping {}: {} has no labels in {}", t.name, file.display(), labels.display())
            }
            (None, _) => {}
        }
    }
    if out.is_empty() {
        bail!(
            "no paper dataset with labels in {} (D4RL names such as hopper_medium_replay-v2.hdf5; labels in {}/<task>_human_labels/); \
             --generate writes stand-ins",
            data.display(),
            labels.display()
        );
    }
    Ok(out)
}

/// What a task's folder was prepared from: for d4rl the SHA-256 of the dataset file and of
/// the task's label triple, for built-in datasets what was generated; and the labels' and the
/// reward's sizes.
fn preparation(t: &Task, b: &Budget) -> anyhow::Result<Value> {
    let mut record = serde_json::Map::new();
    match &t.data {
        TaskData::Generate(ds) => {
            record.insert("env".into(), s(ds.env).into());
            record.insert("policy".into(), s(ds.policy).into());
            // Revision 1 is left out, so that records made before revisions were counted keep
            // their hashes.
            let revision = ds.policy.parse::<crate::data::generate::PolicyKind>().map_or(1, |p| p.revision());
            if revision > 1 {
                record.insert("generator_revision".into(), revision.into());
            }
            record.insert("rows".into(), b.rows(ds).into());
            record.insert("queries".into(), b.queries.into());
            record.insert("segment".into(), b.segment.into());
        }
        TaskData::D4rl { file, labels } => {
            record.insert("dataset".into(), crate::data::sha256_file(file)?.into());
            let paper = t.paper.expect("d4rl tasks have a paper row");
            let mut pickles: Vec<PathBuf> = std::fs::read_dir(labels)?
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.file_name().is_some_and(|n| paper.names_this_task(&n.to_string_lossy())))
                .collect();
            pickles.sort();
            for p in &pickles {
                let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                record.insert(name, crate::data::sha256_file(p)?.into());
            }
        }
    }
    record.insert("reward_epochs".into(), b.reward_epochs.into());
    Ok(Value::Object(record))
}

/// A task's folder holds what was made from one source with one budget: the record is written
/// on first use, and a folder made otherwise is refused (resuming would mix the two).
fn check_prepared(dir: &Path, now: &Value) -> anyhow::Result<()> {
    let record = dir.join("source.json");
    match std::fs::read_to_string(&record) {
        Ok(text) => {
            let before: Value =
                serde_json::from_str(&text).with_context(|| format!("{}", record.display()))?;
            if &before != now {
                bail!(
                    "{} was prepared from another dataset, label set or budget (its source.json: {before}; now: {now}): \
                     give another --out, or remove that folder to start over",
                    dir.display()
                );
            }
        }
        Err(_) => std::fs::write(&record, serde_json::to_string_pretty(now)?)?,
    }
    Ok(())
}

/// Labels, reward and relabeled datasets of one task (each skipped when it exists).
fn prepare(t: &Task, b: &Budget, prep: &Value) -> anyhow::Result<()> {
    let dir = &t.dir;
    std::fs::create_dir_all(dir)?;
    check_prepared(dir, prep)?;
    let p = |f: &str| dir.join(f).display().to_string();
    let dataset = t.dataset().display().to_string();
    match &t.data {
        TaskData::Generate(ds) => {
            if !dir.join("dataset.hdf5").exists() {
                let steps = b.rows(ds);
                preflab(&[
                    s("dataset"),
                    s("generate"),
                    s("--env"),
                    s(ds.env),
                    s("--policy"),
                    s(ds.policy),
                    s("--steps"),
                    s(steps),
                    s("--seed"),
                    s(0),
                    s("--out"),
                    p("dataset.hdf5"),
                ])?;
            }
            if !dir.join("labels.jsonl").exists() {
                preflab(&[
                    s("labels"),
                    s("teach"),
                    s("--dataset"),
                    dataset.clone(),
                    s("--teacher"),
                    s("oracle"),
                    s("--queries"),
                    s(b.queries),
                    s("--len"),
                    s(b.segment),
                    s("--out"),
                    p("labels.jsonl"),
                ])?;
            }
        }
        TaskData::D4rl { labels, .. } => {
            if !dir.join("labels.jsonl").exists() {
                preflab(&[
                    s("labels"),
                    s("import"),
                    s("--format"),
                    s("uni-rlhf"),
                    s("--dir"),
                    labels.display().to_string(),
                    s("--dataset"),
                    dataset.clone(),
                    s("--env"),
                    t.name.clone(),
                    s("--out"),
                    p("labels.jsonl"),
                ])?;
            }
        }
    }
    if !dir.join("reward/config.json").exists() {
        let mut a = vec![
            s("reward"),
            s("train"),
            s("--dataset"),
            dataset.clone(),
            s("--labels"),
            p("labels.jsonl"),
            s("--out"),
            p("reward"),
        ];
        if let Some(epochs) = b.reward_epochs {
            a.extend([s("--set"), format!("max_epochs={epochs}")]);
        }
        if let Some(d) = &b.device {
            a.extend([s("--set"), format!("device={d}")]);
        }
        preflab(&a)?;
    }
    for (file, norm) in [("relabeled.hdf5", "ensemble"), ("relabeled-raw.hdf5", "none")] {
        if !dir.join(file).exists() {
            let mut a = vec![
                s("relabel"),
                s("--dataset"),
                dataset.clone(),
                s("--reward"),
                p("reward"),
                s("--norm"),
                s(norm),
                s("--out"),
                p(file),
            ];
            if let Some(d) = &b.device {
                a.extend([s("--device"), d.clone()]);
            }
            preflab(&a)?;
        }
    }
    Ok(())
}

/// The final evaluation's first seed: past every seed an evaluation during training uses
/// (`train --eval-seed` is 1 000 000, and an evaluation runs at most 1000 episodes).
const FINAL_SEED: u64 = 2_000_000;

/// The evaluations of a finished run, from its metrics log.
fn curve(out: &Path) -> Vec<CurvePoint> {
    std::fs::read_to_string(out.join("metrics.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| v["kind"] == "eval")
        .filter_map(|v| {
            Some(CurvePoint {
                step: v["step"].as_u64()? as usize,
                score: v["normalized_score_mean"].as_f64()?,
                se: v["normalized_score_se"].as_f64(),
            })
        })
        .collect()
}

/// A command with the paths under the task's folder reduced to their file names and `--out`
/// left out, so that its hash does not depend on where the bench works.
fn portable(args: &[String], dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut it = args.iter();
    while let Some(x) = it.next() {
        if x == "--out" {
            it.next();
            continue;
        }
        let p = Path::new(x);
        out.push(match (p.starts_with(dir), p.file_name()) {
            (true, Some(name)) => name.to_string_lossy().into_owned(),
            _ => x.clone(),
        });
    }
    out
}

/// Where a bench writes and finds its run records.
struct Recorder<'a> {
    suite: &'a str,
    results: Option<PathBuf>,
}

/// Trains one method on one task and seed for `steps` into `dir/protocol/slug-seedN`, then
/// evaluates its last policy on `final_episodes` fresh episodes, and records both. A run
/// whose record exists (same inputs) is taken from it; a half-trained one resumes.
#[allow(clippy::too_many_arguments)]
fn run_method(
    t: &Task,
    prep: &Value,
    method: &Method,
    seed: u64,
    b: &Budget,
    protocol: &str,
    steps: usize,
    rec: &Recorder<'_>,
) -> anyhow::Result<RunRecord> {
    let (name, algo, reward, sets) = (method.name.as_str(), method.algo, method.reward, &method.sets);
    let out = t.dir.join(protocol).join(format!("{}-seed{seed}", slug(name)));
    let file = if reward == "relabeled-raw" { "relabeled-raw.hdf5" } else { "relabeled.hdf5" };
    let dt_like = algo == "dt" || algo == "dtr";
    let mut a = vec![
        s("train"),
        s("--algo"),
        s(algo),
        s("--dataset"),
        t.dir.join(file).display().to_string(),
        s("--env"),
        t.env.clone(),
    ];
    a.extend([s("--steps"), s(steps), s("--seed"), s(seed), s("--out"), out.display().to_string()]);
    a.extend([
        s("--eval-every"),
        s(b.eval_every(steps)),
        s("--eval-episodes"),
        s(b.episodes),
        s("--log-every"),
        s(50),
        s("--json"),
    ]);
    if reward == "ground-truth" {
        a.extend([s("--reward"), s("ground-truth")]);
    }
    if dt_like && let Some(preset) = b.preset {
        a.extend([s("--preset"), s(preset)]);
    }
    // Later wins: the task's settings (Table D3), the budget's network (--quick's context
    // over the task's), then the method's own (an ablation's η_max = 0 over the task's).
    let mut all_sets: Vec<String> = Vec::new();
    if dt_like {
        all_sets.extend(t.dt_sets.iter().cloned());
        all_sets.extend(b.dt_sets.iter().map(|x| x.to_string()));
    } else {
        if algo == "iql" {
            all_sets.extend(t.iql_sets.iter().cloned());
        }
        all_sets.extend(b.mlp_sets.iter().map(|x| x.to_string()));
    }
    all_sets.extend(sets.iter().cloned());
    for x in all_sets {
        a.extend([s("--set"), x]);
    }
    // What decides the outcome, hashed: the record of a run with the same inputs is the run.
    let mut print = a.clone();
    print.push(s("--print-config"));
    let config: Value = serde_json::from_str(preflab(&print)?.trim()).context("train --print-config")?;
    let inputs = serde_json::json!({
        "suite": rec.suite, "dataset": t.name, "preparation": prep, "method": name, "protocol": protocol,
        "command": portable(&a, &t.dir), "config": config, "table_steps": b.steps,
        "final_eval": {"episodes": b.final_episodes, "seed": FINAL_SEED},
    });
    let hash = results::hash_inputs(&results::identity(&inputs));
    let record_path =
        rec.results.as_ref().map(|r| results::record_path(r, rec.suite, &t.name, name, seed, &hash));
    if let Some(root) = &rec.results
        && let Some(r) = results::find_record(root, rec.suite, &t.name, name, seed, &inputs)?
    {
        return Ok(r);
    }
    prepare(t, b, prep).with_context(|| format!("preparing {}", t.name))?;
    let finished = std::fs::read_to_string(out.join("run.json"))
        .ok()
        .and_then(|text| serde_json::from_str::<Value>(&text).ok())
        .filter(|v| v["summary"].is_object())
        .map(|v| v["summary"].clone());
    // A finished run is reused only for the command that made it (on whichever device: the
    // device is added after the record is taken).
    let asked = serde_json::json!(a);
    let command_file = out.join("bench-command.json");
    let summary = match finished {
        Some(done) => {
            let before = std::fs::read_to_string(&command_file)
                .ok()
                .and_then(|t| serde_json::from_str::<Value>(&t).ok());
            if before.as_ref() != Some(&asked) {
                bail!(
                    "{} was trained by another command than this bench's (its bench-command.json: {}): \
                     give another --out, or remove that folder to train it again",
                    out.display(),
                    before.map_or("missing".into(), |v| v.to_string())
                );
            }
            done
        }
        None => {
            std::fs::create_dir_all(&out)?;
            std::fs::write(&command_file, asked.to_string())?;
            let mut a = a.clone();
            if let Some(d) = &b.device {
                a.extend([s("--device"), d.clone()]);
            }
            let text = preflab(&a)?;
            serde_json::from_str(text.trim()).with_context(|| format!("train printed no JSON: {text}"))?
        }
    };
    let final_eval = final_evaluation(t, &out, b)?;
    let r = RunRecord {
        suite: rec.suite.to_string(),
        dataset: t.name.clone(),
        method: name.to_string(),
        seed,
        steps,
        protocol: protocol.to_string(),
        config_hash: hash,
        inputs,
        commit: env!("PREFLAB_COMMIT").to_string(),
        preflab_version: env!("CARGO_PKG_VERSION").to_string(),
        curve: curve(&out),
        final_eval,
        train_seconds: summary["train_seconds"].as_f64().unwrap_or(f64::NAN),
        eval_seconds: summary["eval_seconds"].as_f64().unwrap_or(f64::NAN),
        machine: results::machine(),
        finished_unix: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs()),
    };
    if let Some(path) = &record_path {
        results::write_record(path, &r)?;
    }
    Ok(r)
}

/// The last policy of the run in `out` on `final_episodes` episodes from [`FINAL_SEED`]
/// (kept in `out/final-eval.json`, reused when it was made with the same episodes).
fn final_evaluation(t: &Task, out: &Path, b: &Budget) -> anyhow::Result<FinalEval> {
    let kept = out.join("final-eval.json");
    let report: Value =
        match std::fs::read_to_string(&kept).ok().and_then(|x| serde_json::from_str::<Value>(&x).ok()) {
            Some(v) if v["episodes"] == b.final_episodes && v["seed"] == FINAL_SEED => v,
            _ => {
                let mut a = vec![
                    s("eval"),
                    s("--policy"),
                    out.display().to_string(),
                    s("--env"),
                    t.env.clone(),
                    s("--episodes"),
                    s(b.final_episodes),
                    s("--seed"),
                    s(FINAL_SEED),
                    s("--json"),
                ];
                if let Some(d) = &b.device {
                    a.extend([s("--device"), d.clone()]);
                }
                let text = preflab(&a)?;
                let v: Value = serde_json::from_str(text.trim())
                    .with_context(|| format!("eval printed no JSON: {text}"))?;
                std::fs::write(&kept, v.to_string())?;
                v
            }
        };
    Ok(FinalEval {
        episodes: b.final_episodes,
        seed: FINAL_SEED,
        score: report["normalized_score_mean"].as_f64().unwrap_or(f64::NAN),
        se: report["normalized_score_se"].as_f64(),
        return_mean: report["return_mean"].as_f64().unwrap_or(f64::NAN),
        seconds: report["seconds"].as_f64().unwrap_or(f64::NAN),
    })
}

/// Runs the benchmark.
pub fn run(a: Args) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let b = Budget::new(&a);
    if b.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    let asked_methods = a.methods.iter().map(|m| Method::parse(m)).collect::<anyhow::Result<Vec<_>>>()?;
    for p in &a.protocol {
        if p != "steps" && p != "wallclock" {
            bail!("--protocol {p}: steps or wallclock");
        }
    }
    let out_dir = a.out.clone().unwrap_or_else(|| {
        PathBuf::from(format!("bench-paper-{}{}", a.suite, if a.quick { "-quick" } else { "" }))
    });
    let tasks = tasks(&a, &out_dir)?;
    // d4rl defaults to the methods the paper reports.
    let default_methods: &[&str] = if a.suite == "d4rl" { &PAPER_METHODS[..4] } else { &[] };
    // Table order: the known methods first, then the variants as asked.
    let methods: Vec<Method> = if asked_methods.is_empty() {
        METHODS
            .iter()
            .filter(|m| default_methods.is_empty() || default_methods.contains(&m.0))
            .map(Method::of)
            .collect()
    } else {
        let known = METHODS.iter().filter(|m| a.methods.iter().any(|x| x == m.0)).map(Method::of);
        known.chain(asked_methods.into_iter().filter(|m| m.name.contains('+'))).collect()
    };
    let dtr = Method::of(METHODS.iter().find(|m| m.0 == "DTR").expect("DTR is a method"));
    let dtr = &dtr;
    let steps_of = |m: &Method| if m.is_baseline() { b.baseline_steps } else { b.steps };
    let mut cells = Vec::new();
    // `steps` first: the wall-clock budgets come from its runs.
    let asked: Vec<String> = match (a.protocol.is_empty(), a.suite.as_str()) {
        (false, _) => a.protocol.clone(),
        (true, "d4rl") => vec!["steps".into()],
        (true, _) => vec!["steps".into(), "wallclock".into()],
    };
    let protocols: Vec<&str> =
        ["steps", "wallclock"].into_iter().filter(|p| asked.iter().any(|x| x == p)).collect();
    let results = match (&a.results, a.quick) {
        (Some(r), _) => Some(r.clone()),
        (None, false) => Some(PathBuf::from("results")),
        (None, true) => None,
    };
    let rec = Recorder { suite: &a.suite, results };
    for protocol in protocols.iter().copied() {
        for t in &tasks {
            let prep = preparation(t, &b)?;
            for m in &methods {
                let (mut last, mut last_se, mut best, mut curves) =
                    (Vec::new(), Vec::new(), Vec::new(), Vec::new());
                for seed in 0..b.seeds {
                    let budget = if protocol == "steps" {
                        steps_of(m)
                    } else {
                        // DTR's training time under `steps`, at this method's own training
                        // pace under `steps` (evaluations left out of both).
                        let reference = run_method(t, &prep, dtr, seed, &b, "steps", b.steps, &rec)?;
                        let own = run_method(t, &prep, m, seed, &b, "steps", steps_of(m), &rec)?;
                        let pace = own.steps as f64 / own.train_seconds;
                        ((reference.train_seconds * pace).round() as usize).clamp(10, 1_000_000)
                    };
                    // DTR under `wallclock` is its own `steps` run.
                    let as_run = if m.name == dtr.name { "steps" } else { protocol };
                    let r = run_method(t, &prep, m, seed, &b, as_run, budget, &rec)
                        .with_context(|| format!("{} on {} seed {seed} ({protocol})", m.name, t.name))?;
                    let best_in_training = r.curve.iter().map(|p| p.score).fold(f64::NAN, f64::max);
                    last.push(r.final_eval.score);
                    last_se.push(r.final_eval.se);
                    best.push(best_in_training);
                    curves.push(serde_json::json!(
                        r.curve.iter().map(|p| (p.step, p.score)).collect::<Vec<_>>()
                    ));
                    eprintln!(
                        "{protocol:<9} {:<28} {:<14} seed {seed}: {budget} steps, {:.0}s training, final {:.1} ± {:.1} ({} episodes), best during training {:.1} ({:.0}s elapsed)",
                        t.name,
                        m.name,
                        r.train_seconds,
                        r.final_eval.score,
                        r.final_eval.se.unwrap_or(f64::NAN),
                        r.final_eval.episodes,
                        best_in_training,
                        t0.elapsed().as_secs_f64()
                    );
                }
                cells.push(serde_json::json!({"protocol": protocol, "dataset": t.name, "method": m.name,
                    "last": last, "last_se": last_se, "best": best, "curves": curves}));
            }
        }
    }
    let seconds = t0.elapsed().as_secs_f64();
    let stand_ins = tasks.iter().any(|t| t.stand_in);
    if a.json {
        let paper: Vec<Value> = tasks
            .iter()
            .filter_map(|t| t.paper)
            .map(|p| {
                let scores: serde_json::Map<String, Value> = PAPER_METHODS
                    .iter()
                    .filter_map(|m| Some((m.to_string(), serde_json::json!(p.paper_score(m)?))))
                    .collect();
                serde_json::json!({"dataset": p.name, "scores": scores})
            })
            .collect();
        let stand_in_names: Vec<&str> =
            tasks.iter().filter(|t| t.stand_in).map(|t| t.name.as_str()).collect();
        return print_json(
            &serde_json::json!({"suite": a.suite, "quick": a.quick, "stand_ins": stand_in_names, "seeds": b.seeds,
            "steps": b.steps, "baseline_steps": b.baseline_steps, "episodes": b.episodes,
            "final_episodes": b.final_episodes,
            "cells": cells, "paper": paper, "seconds": seconds}),
        );
    }
    print_tables(&tasks, &methods, &cells, &protocols, &b);
    println!(
        "\nwall time: {seconds:.0} s{}",
        if a.quick || stand_ins {
            " (--quick, or generated stand-ins for the D4RL files: a smoke test, not a measurement)"
        } else {
            ""
        }
    );
    Ok(())
}

/// The paper's score for a method column (`DTR` at the last checkpoint is the paper's "DTR
/// (Ours)", at the best evaluation its "DTR (Best)"; the others report the last only).
fn paper_cell(t: &Task, method: &str, which: &str) -> Option<f64> {
    let p = t.paper?;
    match (method, which) {
        ("DTR", "best") => p.paper_score("DTR (best)"),
        (_, "last") => p.paper_score(method),
        _ => None,
    }
}

fn print_tables(tasks: &[Task], methods: &[Method], cells: &[Value], protocols: &[&str], b: &Budget) {
    let with_paper = tasks.iter().any(|t| t.paper.is_some());
    for protocol in protocols.iter().copied() {
        let what = if protocol == "steps" {
            if b.baseline_steps == b.steps {
                format!("{} gradient steps for every method", b.steps)
            } else {
                format!("{} gradient steps ({} for Pb-IQL and Pb-TD3BC)", b.steps, b.baseline_steps)
            }
        } else {
            "the wall time of DTR's run for every method".into()
        };
        for which in ["last", "best"] {
            println!(
                "\n[{protocol}: {what}] normalized score {}: mean ± std [95% interval] over {} seeds{}",
                if which == "last" {
                    format!("of the last policy on {} fresh episodes", b.final_episodes)
                } else {
                    format!("at the best evaluation during training ({} episodes each)", b.episodes)
                },
                b.seeds,
                if with_paper { "; (the paper's)" } else { "" }
            );
            // A cell is 27 characters, 35 with the paper's number.
            let width = if with_paper { 35 } else { 27 };
            print!("{:<28}", "dataset");
            for m in methods {
                print!(" | {:^width$}", m.name);
            }
            println!();
            let mut sums = vec![Vec::new(); methods.len()];
            let mut paper_sums = vec![Vec::new(); methods.len()];
            for t in tasks {
                print!("{:<28}", t.name);
                for (j, m) in methods.iter().enumerate() {
                    let cell = cells
                        .iter()
                        .find(|c| {
                            c["protocol"] == protocol && c["dataset"] == t.name && c["method"] == m.name
                        })
                        .expect("every cell ran");
                    let xs: Vec<f64> =
                        cell[which].as_array().unwrap().iter().filter_map(Value::as_f64).collect();
                    let (mean, sd, hw) = stats(&xs);
                    sums[j].push(mean);
                    print!(" | {:>6.1} ± {:<4.1} [{:>5.1},{:>5.1}]", mean, sd, mean - hw, mean + hw);
                    if with_paper {
                        match paper_cell(t, &m.name, which) {
                            Some(p) => {
                                paper_sums[j].push(p);
                                print!(" ({p:>5.1})");
                            }
                            None => print!("{:8}", ""),
                        }
                    }
                }
                println!();
            }
            print!("{:<28}", "average");
            for (j, col) in sums.iter().enumerate() {
                print!(" | {:>6.1}{:21}", col.iter().sum::<f64>() / col.len() as f64, "");
                if with_paper {
                    // The paper's average over the same rows, when it reports all of them.
                    let p = &paper_sums[j];
                    if p.len() == col.len() && !p.is_empty() {
                        print!(" ({:>5.1})", p.iter().sum::<f64>() / p.len() as f64);
                    } else {
                        print!("{:8}", "");
                    }
                }
            }
            println!();
        }
        println!("\n[{protocol}] learning curves: mean normalized score at each evaluation (step: score)");
        for cell in cells.iter().filter(|c| c["protocol"] == protocol) {
            let curves: Vec<&Vec<Value>> =
                cell["curves"].as_array().unwrap().iter().filter_map(Value::as_array).collect();
            let points = curves.iter().map(|c| c.len()).min().unwrap_or(0);
            let text: Vec<String> = (0..points)
                .map(|i| {
                    let step = curves[0][i][0].as_u64().unwrap_or(0);
                    let mean = curves.iter().filter_map(|c| c[i][1].as_f64()).sum::<f64>()
                        / curves.len().max(1) as f64;
                    format!("{step}: {mean:.1}")
                })
                .collect();
            println!(
                "{:<28} {:<14} {}",
                cell["dataset"].as_str().unwrap_or(""),
                cell["method"].as_str().unwrap_or(""),
                text.join(", ")
            );
        }
    }
}
