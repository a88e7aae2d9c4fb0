//! The D4RL suite of `preflab bench paper` (`--suite d4rl`): the paper's own tasks, its Table 1
//! (Gym-MuJoCo locomotion, 9 datasets) and Table 2 (Adroit, 6), each a D4RL file the user
//! downloaded and the Uni-RLHF crowd labels published for it, with the per-task settings of the
//! paper's Table D3 and the scores the paper reports, printed beside preflab's.
//!
//! Files are found by name in `--data-dir`, as D4RL names its downloads
//! (`hopper_medium_replay-v2.hdf5`) or with dashes (`hopper-medium-replay-v2.hdf5`); label
//! triples in `<labels-dir>/<task>_human_labels/` (Uni-RLHF's `crowdsource_human_labels/`
//! layout) or directly in `<labels-dir>`. `--generate` writes stand-ins for missing files:
//! datasets generated through the Gymnasium worker in D4RL's layout and oracle labels written as
//! Uni-RLHF triples, so the whole pipeline runs where the real downloads are absent (a smoke
//! test of it, never a measurement).

use std::path::{Path, PathBuf};

/// One of the paper's datasets.
pub struct PaperTask {
    /// D4RL's name, e.g. `hopper-medium-replay-v2`.
    pub name: &'static str,
    /// The Gymnasium environment its policies are evaluated on (D4RL v2 ↔ Gymnasium v4, the
    /// same MuJoCo models; Adroit v1 ↔ gymnasium-robotics' `AdroitHand*-v1`).
    pub env: &'static str,
    /// Context length H (Table D3).
    pub context_len: usize,
    /// η_max (Table D3).
    pub eta_max: f64,
    /// RTG scale: the authors' 10 for MuJoCo; DTR's code has no Adroit, so QT's (1000 for pen
    /// and hammer, 100 for door), whose Adroit η values the paper uses.
    pub rtg_scale: f64,
    /// Query length of the Uni-RLHF labels (200 MuJoCo, 50 Adroit).
    pub segment: usize,
    /// Behaviour family of a `--generate` stand-in (`random` where preflab has no controller).
    pub stand_in: &'static str,
    /// The paper's scores: Pb-IQL, Pb-TD3BC, Pb-DT, DTR (last checkpoint, 5 seeds), DTR (best).
    pub paper: [Option<f64>; 5],
}

/// The methods the paper reports, in the order of [`PaperTask::paper`].
pub const PAPER_METHODS: [&str; 5] = ["Pb-IQL", "Pb-TD3BC", "Pb-DT", "DTR", "DTR (best)"];

const fn mujoco(
    name: &'static str,
    env: &'static str,
    context_len: usize,
    eta_max: f64,
    stand_in: &'static str,
    p: [f64; 5],
) -> PaperTask {
    PaperTask {
        name,
        env,
        context_len,
        eta_max,
        rtg_scale: 10.0,
        segment: 200,
        stand_in,
        paper: [Some(p[0]), Some(p[1]), Some(p[2]), Some(p[3]), Some(p[4])],
    }
}

const fn adroit(
    name: &'static str,
    env: &'static str,
    eta_max: f64,
    rtg_scale: f64,
    p: [f64; 3],
) -> PaperTask {
    PaperTask {
        name,
        env,
        context_len: 20,
        eta_max,
        rtg_scale,
        segment: 50,
        stand_in: "random",
        paper: [Some(p[0]), None, Some(p[1]), Some(p[2]), None],
    }
}

/// Table 1 then Table 2, in the paper's row order.
pub const TASKS: [PaperTask; 15] = [
    mujoco("walker2d-medium-v2", "gym:Walker2d-v4", 20, 2.0, "random", [78.4, 26.3, 71.4, 86.6, 88.3]),
    mujoco("walker2d-medium-replay-v2", "gym:Walker2d-v4", 20, 2.0, "random", [67.3, 47.2, 51.1, 80.8, 84.4]),
    mujoco(
        "walker2d-medium-expert-v2",
        "gym:Walker2d-v4",
        20,
        2.0,
        "random",
        [109.4, 74.5, 108.0, 109.7, 111.1],
    ),
    mujoco("hopper-medium-v2", "gym:Hopper-v4", 20, 1.0, "medium", [50.8, 48.0, 49.8, 90.7, 94.5]),
    mujoco(
        "hopper-medium-replay-v2",
        "gym:Hopper-v4",
        20,
        3.0,
        "medium-replay",
        [87.1, 25.8, 67.0, 92.5, 96.0],
    ),
    mujoco(
        "hopper-medium-expert-v2",
        "gym:Hopper-v4",
        20,
        1.0,
        "medium-expert",
        [94.3, 97.4, 111.3, 109.5, 112.3],
    ),
    mujoco("halfcheetah-medium-v2", "gym:HalfCheetah-v4", 5, 1.0, "random", [43.3, 34.8, 42.5, 43.6, 44.2]),
    mujoco(
        "halfcheetah-medium-replay-v2",
        "gym:HalfCheetah-v4",
        5,
        1.0,
        "random",
        [38.0, 38.9, 37.6, 40.6, 41.6],
    ),
    mujoco(
        "halfcheetah-medium-expert-v2",
        "gym:HalfCheetah-v4",
        20,
        0.1,
        "random",
        [91.0, 73.8, 68.7, 91.9, 93.5],
    ),
    adroit("pen-human-v1", "gym:AdroitHandPen-v1", 0.1, 1000.0, [99.8, 115.3, 114.0]),
    adroit("pen-cloned-v1", "gym:AdroitHandPen-v1", 0.1, 1000.0, [93.7, 104.6, 86.6]),
    adroit("door-human-v1", "gym:AdroitHandDoor-v1", 0.005, 100.0, [9.7, 14.2, 33.3]),
    adroit("door-cloned-v1", "gym:AdroitHandDoor-v1", 0.001, 100.0, [2.2, 7.7, 12.6]),
    adroit("hammer-human-v1", "gym:AdroitHandHammer-v1", 0.1, 1000.0, [11.8, 2.0, 21.5]),
    adroit("hammer-cloned-v1", "gym:AdroitHandHammer-v1", 0.01, 1000.0, [11.4, 4.0, 26.7]),
];

impl PaperTask {
    /// The task named `name`.
    pub fn named(name: &str) -> Option<&'static PaperTask> {
        TASKS.iter().find(|t| t.name == name)
    }

    /// The paper's score of `method` (one of [`PAPER_METHODS`]) on this task.
    pub fn paper_score(&self, method: &str) -> Option<f64> {
        PAPER_METHODS.iter().position(|m| *m == method).and_then(|i| self.paper[i])
    }

    /// The file names this task's dataset may have: D4RL's download name
    /// (`hopper_medium_replay-v2.hdf5`) and the dashed one.
    pub fn file_names(&self) -> Vec<String> {
        let (stem, version) = self.name.rsplit_once('-').expect("task names end in -vN");
        let mut names =
            vec![format!("{}-{version}.hdf5", stem.replace('-', "_")), format!("{}.hdf5", self.name)];
        names.dedup();
        names
    }

    /// The dataset file in `dir`, if there.
    pub fn find_dataset(&self, dir: &Path) -> Option<PathBuf> {
        self.file_names().into_iter().map(|f| dir.join(f)).find(|p| p.is_file())
    }

    /// The folder holding this task's label triple, if any: `<dir>/<name>_human_labels`, or
    /// `dir` itself when its pickles name this task.
    pub fn find_labels(&self, dir: &Path) -> Option<PathBuf> {
        let own = dir.join(self.labels_folder());
        let names_task = |d: &Path| {
            std::fs::read_dir(d).into_iter().flatten().flatten().any(|e| {
                let f = e.file_name().to_string_lossy().into_owned();
                (f.starts_with("human_label_") || f.starts_with("fake_label_")) && self.names_this_task(&f)
            })
        };
        [own, dir.to_path_buf()].into_iter().find(|d| names_task(d))
    }

    /// Whether a Uni-RLHF file name belongs to this task's triple.
    pub fn names_this_task(&self, file: &str) -> bool {
        file.ends_with(".pkl") && file.contains(&format!("_env_{}_num_", self.name))
    }

    /// Uni-RLHF's folder name for this task's labels.
    pub fn labels_folder(&self) -> String {
        format!("{}_human_labels", self.name)
    }

    /// The `domain` of Uni-RLHF's file names.
    pub fn domain(&self) -> &'static str {
        if self.segment == 50 { "adroit" } else { "mujoco" }
    }

    /// Pb-IQL's settings for this task in Clean-Offline-RLHF's configs
    /// (`configs/offline/iql/<domain>/<task>.yaml`, CORL's own but for `normalize_reward:
    /// false` on hopper-medium and -medium-replay; every MuJoCo and Adroit file has it false):
    /// hopper-medium and -medium-replay a deterministic actor and τ 0.001, hopper-medium-expert
    /// β 6 and expectile 0.5, Adroit expectile 0.8 (its `actor_dropout: 0.1` never reaches
    /// their Gaussian policy's network, so it is left out), the rest CORL's defaults.
    pub fn iql_sets(&self) -> Vec<String> {
        let n = self.name;
        let mut sets = vec!["normalize_reward=none".to_string()];
        if n == "hopper-medium-v2" || n == "hopper-medium-replay-v2" {
            sets.extend(["deterministic=true".into(), "tau=0.001".into()]);
        } else if n == "hopper-medium-expert-v2" {
            sets.extend(["beta=6".into(), "expectile=0.5".into()]);
        } else if ["pen", "door", "hammer", "relocate"].iter().any(|d| n.starts_with(d)) {
            sets.push("expectile=0.8".into());
        }
        sets
    }

    /// The DTR/DT settings of Table D3 for this task, as `--set` values.
    pub fn dt_sets(&self) -> Vec<String> {
        vec![
            format!("context_len={}", self.context_len),
            format!("eta_max={}", self.eta_max),
            format!("rtg_scale={}", self.rtg_scale),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pb_iql_takes_clean_offline_rlhfs_settings_per_task() {
        let sets = |n: &str| PaperTask::named(n).unwrap().iql_sets();
        assert_eq!(
            sets("hopper-medium-replay-v2"),
            ["normalize_reward=none", "deterministic=true", "tau=0.001"]
        );
        assert_eq!(sets("hopper-medium-v2"), ["normalize_reward=none", "deterministic=true", "tau=0.001"]);
        assert_eq!(sets("hopper-medium-expert-v2"), ["normalize_reward=none", "beta=6", "expectile=0.5"]);
        assert_eq!(sets("walker2d-medium-v2"), ["normalize_reward=none"]);
        assert_eq!(sets("pen-human-v1"), ["normalize_reward=none", "expectile=0.8"]);
        assert_eq!(sets("door-cloned-v1"), ["normalize_reward=none", "expectile=0.8"]);
    }

    #[test]
    fn file_names_are_d4rls_and_dashed() {
        let t = PaperTask::named("hopper-medium-replay-v2").unwrap();
        assert_eq!(t.file_names(), ["hopper_medium_replay-v2.hdf5", "hopper-medium-replay-v2.hdf5"]);
        let t = PaperTask::named("pen-human-v1").unwrap();
        assert_eq!(t.file_names(), ["pen_human-v1.hdf5", "pen-human-v1.hdf5"]);
    }

    #[test]
    fn paper_scores_and_averages_match_the_tables() {
        // Table 1's average row: Pb-IQL 73.29, Pb-TD3BC 51.86, Pb-DT 67.49, DTR 82.88, best 85.10.
        for (method, avg) in PAPER_METHODS.iter().zip([73.29, 51.86, 67.49, 82.88, 85.10]) {
            let xs: Vec<f64> = TASKS[..9].iter().filter_map(|t| t.paper_score(method)).collect();
            assert_eq!(xs.len(), 9, "{method}");
            let mean = xs.iter().sum::<f64>() / 9.0;
            assert!((mean - avg).abs() < 0.006, "{method}: {mean} vs the paper's {avg}");
        }
        // Table 2's: Pb-IQL 38.10, Pb-DT 41.29, DTR 49.11 (the paper averaged unrounded
        // scores: its rounded cells give 41.30).
        for (method, avg) in [("Pb-IQL", 38.10), ("Pb-DT", 41.29), ("DTR", 49.11)] {
            let xs: Vec<f64> = TASKS[9..].iter().filter_map(|t| t.paper_score(method)).collect();
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            assert!((mean - avg).abs() < 0.015, "{method}: {mean} vs the paper's {avg}");
        }
        assert!(TASKS[9..].iter().all(|t| t.paper_score("Pb-TD3BC").is_none()));
    }

    #[test]
    fn every_env_is_the_suggested_one() {
        for t in &TASKS {
            assert_eq!(crate::envs::suggest(t.name).as_deref(), Some(t.env), "{}", t.name);
        }
    }
}
