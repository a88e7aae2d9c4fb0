//! What `bench paper` runs: the built-in datasets, the methods and their variants, the budget
//! of each suite, and the tasks of a bench (built-in, D4RL files, or generated stand-ins).

use super::d4rl::{self, PaperTask};
use super::{Args, preflab, s};
use anyhow::{Context, bail};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// A built-in dataset: what to generate.
pub(super) struct DatasetSpec {
    pub(super) name: &'static str,
    pub(super) env: &'static str,
    pub(super) policy: &'static str,
    pub(super) steps: usize,
    /// Fixed settings of DTR's runs on this dataset (none today: η_max is tuned per dataset on
    /// the validation split, [`GRIDS`]).
    pub(super) dtr_sets: &'static [&'static str],
}

/// One row of the table: where its data and labels come from and how its runs are set.
pub(super) struct Task {
    pub(super) name: String,
    /// Environment of evaluation.
    pub(super) env: String,
    /// Working folder (under --out).
    pub(super) dir: PathBuf,
    pub(super) data: TaskData,
    /// Settings of this row's DT-based runs (Table D3's H and η_max for d4rl).
    pub(super) dt_sets: Vec<String>,
    /// Settings of this row's critic (DTR) runs only: Pb-DT reads none of them.
    pub(super) dtr_sets: Vec<String>,
    /// Settings of this row's IQL runs (Clean-Offline-RLHF's per-task configs for d4rl).
    pub(super) iql_sets: Vec<String>,
    /// The paper's row, for d4rl.
    pub(super) paper: Option<&'static PaperTask>,
    /// A d4rl file preflab generated (`--generate`), not a download.
    pub(super) stand_in: bool,
}

pub(super) enum TaskData {
    /// Generate the dataset and label it with the oracle teacher.
    Generate(&'static DatasetSpec),
    /// A D4RL file and the folder of its Uni-RLHF label triple.
    D4rl { file: PathBuf, labels: PathBuf },
}

pub(super) const BUILTIN: [DatasetSpec; 8] = [
    DatasetSpec {
        name: "maze-medium-replay",
        env: "point-maze-medium-dense",
        policy: "medium-replay",
        steps: 100_000,
        dtr_sets: &[],
    },
    DatasetSpec {
        name: "maze-large-replay",
        env: "point-maze-large-dense",
        policy: "medium-replay",
        steps: 100_000,
        dtr_sets: &[],
    },
    DatasetSpec {
        name: "maze-medium-expert",
        env: "point-maze-medium-dense",
        policy: "medium-expert",
        steps: 100_000,
        dtr_sets: &[],
    },
    DatasetSpec {
        name: "umaze-replay",
        env: "point-maze-umaze-dense",
        policy: "medium-replay",
        steps: 30_000,
        dtr_sets: &[],
    },
    DatasetSpec {
        name: "pendulum-replay",
        env: "pendulum",
        policy: "medium-replay",
        steps: 50_000,
        dtr_sets: &[],
    },
    DatasetSpec {
        name: "mountain-car-replay",
        env: "mountain-car",
        policy: "medium-replay",
        steps: 50_000,
        dtr_sets: &[],
    },
    // D4RL maze2d's own generation: legs between random non-goal cells, so reaching the goal
    // needs stitching.
    DatasetSpec {
        name: "maze-medium-stitch",
        env: "point-maze-medium-dense",
        policy: "waypoints",
        steps: 100_000,
        dtr_sets: &[],
    },
    // Gymnasium's Hopper through the worker (needs the Python packages), from its ARS
    // controller's medium-replay mix.
    DatasetSpec {
        name: "hopper-medium-replay",
        env: "gym:Hopper-v4",
        policy: "medium-replay",
        steps: 50_000,
        dtr_sets: &[],
    },
];

/// The methods, in table order: (name, algo, reward file, extra settings). `Pb-IQL` and
/// `Pb-TD3BC` are what Uni-RLHF ran for the papers' baseline numbers (Clean-Offline-RLHF): the
/// plain mean of the reward members (`relabeled-raw`), not rescaled; `… EN` are preflab's
/// earlier choice, the ensemble-normalized reward (and CORL's `modify_reward` for IQL). `DTR`
/// selects by argmax (the paper), `DTR softmax` samples softmax(Q) over noisy candidates (the
/// code).
pub(super) const METHODS: [(&str, &str, &str, &[&str]); 11] = [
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
pub(super) struct Method {
    pub(super) name: String,
    pub(super) algo: &'static str,
    pub(super) reward: &'static str,
    pub(super) sets: Vec<String>,
    /// `<name> default`: the method with its defaults where the test split would take the
    /// setting chosen on validation (the table shows both where they differ).
    pub(super) untuned: bool,
}

impl Method {
    pub(super) fn of(m: &(&'static str, &'static str, &'static str, &'static [&'static str])) -> Method {
        Method {
            name: m.0.into(),
            algo: m.1,
            reward: m.2,
            sets: m.3.iter().map(|x| x.to_string()).collect(),
            untuned: false,
        }
    }

    /// A `--methods` entry: a method's name, optionally followed by `+NAME=VALUE` settings, or
    /// `<name> default` (the method untuned).
    pub(super) fn parse(text: &str) -> anyhow::Result<Method> {
        let (text_base, untuned) = match text.strip_suffix(" default") {
            Some(base) if !base.contains('+') => (base, true),
            _ => (text, false),
        };
        let mut parts = text_base.split('+');
        let base = parts.next().unwrap_or_default();
        let Some(m) = METHODS.iter().find(|x| x.0 == base) else {
            bail!(
                "--methods {text}: one of {} (optionally with +NAME=VALUE settings, or ` default` after the name)",
                METHODS.iter().map(|x| x.0).collect::<Vec<_>>().join(", ")
            );
        };
        if untuned && grid(m.1).is_none() {
            bail!("--methods {text}: {base} has no tuned setting, so no default column");
        }
        let mut method = Method::of(m);
        method.untuned = untuned;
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
    pub(super) fn is_baseline(&self) -> bool {
        self.algo == "iql" || self.algo == "td3bc"
    }
}

/// Each learner's tuned setting and its grid, the values the validation split tries (the same
/// budget for every method: two values, the first its default). A test run takes the value
/// with the best mean final score on the validation runs of its dataset; ablations and `… EN`
/// columns take their learner's. DTR: η_max, the Q term's weight (the paper's Table D3 sets one
/// per task). Pb-DT: its return target as a multiple of the dataset's best return (the DT
/// setting the literature finds most sensitive). Pb-IQL: the AWR temperature β (IQL uses 3 on
/// locomotion, 10 on AntMaze). Pb-TD3BC: α, the Q term's weight (2.5 in TD3+BC's paper).
pub(super) const GRIDS: [(&str, &str, &str, [&str; 2]); 4] = [
    ("iql", "Pb-IQL", "beta", ["3.0", "10.0"]),
    ("td3bc", "Pb-TD3BC", "alpha", ["2.5", "10.0"]),
    ("dt", "Pb-DT", "rtg_multipliers", ["[1.0]", "[1.5]"]),
    ("dtr", "DTR", "eta_max", ["1.0", "0.25"]),
];

/// The grid of a learner: (the method whose validation runs tune it, its setting, values).
pub(super) fn grid(algo: &str) -> Option<(&'static str, &'static str, [&'static str; 2])> {
    GRIDS.iter().find(|g| g.0 == algo).map(|g| (g.1, g.2, g.3))
}

/// Which runs a bench makes: the table's (`test`) or the tuning sweep's (`validation`). Their
/// pipeline seeds and their evaluation episodes are disjoint, and each record says which.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Split {
    Test,
    Validation,
}

impl Split {
    pub(super) fn parse(text: &str) -> anyhow::Result<Split> {
        match text {
            "test" => Ok(Split::Test),
            "validation" => Ok(Split::Validation),
            _ => bail!("--split {text}: test or validation"),
        }
    }

    pub(super) fn name(self) -> &'static str {
        match self {
            Split::Test => "test",
            Split::Validation => "validation",
        }
    }

    /// The first pipeline seed (data, labels, reward and policy of seed i are drawn from
    /// `first_seed + i`).
    pub(super) fn first_seed(self) -> u64 {
        match self {
            Split::Test => 0,
            Split::Validation => 100,
        }
    }

    /// Episode 0's seed of the final evaluation, the number a record reports: past every seed
    /// an evaluation during training uses (an evaluation runs at most 1000 episodes).
    pub(super) fn final_seed(self) -> u64 {
        match self {
            Split::Test => 2_000_000,
            Split::Validation => 3_000_000,
        }
    }

    /// Episode 0's seed of the evaluations during training (`train --eval-seed`; the test
    /// split keeps train's default).
    pub(super) fn eval_seed(self) -> u64 {
        match self {
            Split::Test => 1_000_000,
            Split::Validation => 4_000_000,
        }
    }
}

/// The parts of the pipeline a run's seed draws (`--fix` holds some at the split's first
/// seed, for an ablation of what varies).
pub(super) const PARTS: [&str; 3] = ["data", "labels", "reward"];

/// Sizes of one bench: datasets, labels, training and evaluation.
pub(super) struct Budget {
    pub(super) dataset_scale: f64,
    pub(super) queries: usize,
    pub(super) segment: usize,
    /// Reward epochs (`None`: the reward config's own, the authors' 50).
    pub(super) reward_epochs: Option<usize>,
    pub(super) steps: usize,
    pub(super) baseline_steps: usize,
    pub(super) eval_every: Option<usize>,
    pub(super) evals: usize,
    pub(super) episodes: usize,
    pub(super) final_episodes: usize,
    pub(super) seeds: u64,
    /// DTR/DT preset (`None`: the train command's default for the environment).
    pub(super) preset: Option<&'static str>,
    /// Network settings of the DT-based runs, after the task's own.
    pub(super) dt_sets: Vec<&'static str>,
    /// Settings of the MLP methods.
    pub(super) mlp_sets: Vec<&'static str>,
    /// Device of every run, as the commands spell it.
    pub(super) device: Option<String>,
    /// The table's runs or the tuning sweep's.
    pub(super) split: Split,
    /// Parts of the pipeline held at the split's first seed ([`PARTS`]).
    pub(super) fix: Vec<String>,
}

pub(super) const TINY_DT: [&str; 7] = [
    "embed_dim=64",
    "n_layer=1",
    "n_head=2",
    "n_inner=256",
    "context_len=5",
    "batch_size=32",
    "critic_hidden=64",
];

impl Budget {
    pub(super) fn new(a: &Args) -> anyhow::Result<Budget> {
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
            split: Split::Test,
            fix: vec![],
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
                seeds: 5,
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
                split: Split::Test,
                fix: vec![],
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
                split: Split::Test,
                fix: vec![],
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
        b.split = Split::parse(&a.split)?;
        // The sweep: one pipeline seed per grid value unless asked (README "Results" says why).
        let split_seeds = if b.split == Split::Validation { 1 } else { b.seeds };
        b.seeds = a.seeds.unwrap_or(split_seeds);
        for part in &a.fix {
            if !PARTS.contains(&part.as_str()) {
                bail!("--fix {part}: any of {}", PARTS.join(", "));
            }
        }
        b.fix = a.fix.clone();
        b.device = a.device.map(|d| {
            serde_json::to_value(d).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default()
        });
        Ok(b)
    }

    /// The rows generated for built-in dataset `ds`.
    pub(super) fn rows(&self, ds: &DatasetSpec) -> usize {
        ((ds.steps as f64 * self.dataset_scale) as usize).max(5000)
    }

    /// The evaluation interval of a run of `steps`: every method gets the same number of
    /// evaluations (`--eval-every` sets it for a run of `--steps`), whatever its own steps, so
    /// a longer baseline is not given more chances at its best evaluation.
    pub(super) fn eval_every(&self, steps: usize) -> usize {
        let evals = match self.eval_every {
            Some(every) => (self.steps / every.max(1)).max(1),
            None => self.evals,
        };
        (steps / evals).clamp(1, steps.max(1))
    }
}

/// Stand-ins' size: enough rows and pairs for every method to run, segments short enough for
/// random behaviour's short episodes.
pub(super) const STAND_IN_ROWS: usize = 20_000;
pub(super) const STAND_IN_QUERIES: usize = 200;
pub(super) const STAND_IN_SEGMENT: usize = 25;

/// Writes a stand-in for a d4rl task whose dataset is missing from `data` (`--generate`): a
/// dataset in D4RL's layout under D4RL's file name, generated through the Gymnasium worker,
/// and oracle labels written as a Uni-RLHF triple in `data/<task>_human_labels/`. A task whose
/// dataset is there is left alone; labels without their dataset are refused (a stand-in would
/// not be what they index).
pub(super) fn generate_stand_in(t: &PaperTask, data: &Path, work: &Path) -> anyhow::Result<()> {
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
pub(super) fn is_stand_in(file: &Path) -> anyhow::Result<bool> {
    let info: Value =
        serde_json::from_str(&preflab(&[s("dataset"), s("info"), file.display().to_string(), s("--json")])?)?;
    Ok(info["metadata"]["generator"].as_str().is_some_and(|g| g.starts_with("preflab")))
}

/// The rows of a run: the built-in datasets, or the d4rl tasks found in the data folder (all
/// of them, or those asked for, each of which must be there).
pub(super) fn of(a: &Args, out_dir: &Path) -> anyhow::Result<Vec<Task>> {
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
                dtr_sets: d.dtr_sets.iter().map(|x| x.to_string()).collect(),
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
                dtr_sets: vec![],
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
