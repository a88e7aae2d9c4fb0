//! Normalized scores: `100 · (R − R_random) / (R_expert − R_random)`, D4RL's convention.
//!
//! D4RL's references are read from `d4rl/infos.py` (reference/envs-data.md §1.4; v1/v2 reuse
//! the v0 values). The built-in environments' references are measured: the mean return of
//! preflab's `random` and `expert` behaviour policies over 100 episodes each (seeds 0..100),
//! recomputed by `preflab dataset reference-scores` and pinned by the test
//! `reference_scores_match_measurement`.

/// Reference returns of one task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScoreRef {
    /// Return of a random policy (score 0).
    pub random: f64,
    /// Return of an expert policy (score 100).
    pub expert: f64,
}

impl ScoreRef {
    /// The normalized score of `ret`, in percent.
    pub fn normalize(&self, ret: f64) -> f64 {
        100.0 * (ret - self.random) / (self.expert - self.random)
    }
}

/// Measured references of the built-in environments, by env name.
pub const BUILTIN_REFS: [(&str, ScoreRef); 8] = [
    ("pendulum", ScoreRef { random: -1306.49, expert: -163.72 }),
    ("mountain-car", ScoreRef { random: -33.38, expert: 90.17 }),
    ("point-maze-umaze", ScoreRef { random: 28.98, expert: 235.21 }),
    ("point-maze-medium", ScoreRef { random: 14.91, expert: 486.20 }),
    ("point-maze-large", ScoreRef { random: 11.23, expert: 625.19 }),
    ("point-maze-umaze-dense", ScoreRef { random: 76.12, expert: 243.78 }),
    ("point-maze-medium-dense", ScoreRef { random: 40.01, expert: 494.88 }),
    ("point-maze-large-dense", ScoreRef { random: 43.10, expert: 638.04 }),
];

/// D4RL's references (REF_MIN_SCORE, REF_MAX_SCORE), by task prefix: `d4rl/infos.py` for
/// the locomotion and Adroit tasks, `d4rl/pointmaze/__init__.py` for maze2d (v1).
pub const D4RL_REFS: [(&str, ScoreRef); 13] = [
    ("hopper", ScoreRef { random: -20.272305, expert: 3234.3 }),
    ("walker2d", ScoreRef { random: 1.629008, expert: 4592.3 }),
    ("halfcheetah", ScoreRef { random: -280.178953, expert: 12135.0 }),
    ("pen", ScoreRef { random: 96.262799, expert: 3076.8331017826877 }),
    ("door", ScoreRef { random: -56.512833, expert: 2880.5693087298737 }),
    ("hammer", ScoreRef { random: -274.856578, expert: 12794.134825156867 }),
    ("relocate", ScoreRef { random: -6.425911, expert: 4233.877797728884 }),
    ("maze2d-umaze", ScoreRef { random: 23.85, expert: 161.86 }),
    ("maze2d-medium", ScoreRef { random: 13.13, expert: 277.39 }),
    ("maze2d-large", ScoreRef { random: 6.7, expert: 273.99 }),
    ("maze2d-umaze-dense", ScoreRef { random: 68.537689, expert: 193.66285642381482 }),
    ("maze2d-medium-dense", ScoreRef { random: 44.264742, expert: 297.4552547777125 }),
    ("maze2d-large-dense", ScoreRef { random: 30.569041, expert: 303.4857382709002 }),
];

/// The reference for a built-in env name, a D4RL task id (`hopper-medium-v2`,
/// `door-human-v1`, `maze2d-large-dense-v1`) or the Gymnasium environment of a D4RL task
/// (`gym:Hopper-v4`, `gym:AdroitHandPen-v1`): the longest D4RL prefix that matches whole
/// words, so `maze2d-umaze-dense-v1` is not taken for `maze2d-umaze`.
pub fn reference(task: &str) -> Option<ScoreRef> {
    if let Some((_, r)) = BUILTIN_REFS.iter().find(|(n, _)| *n == task) {
        return Some(*r);
    }
    let mut task = task.to_ascii_lowercase().replace('_', "-");
    if let Some(id) = task.strip_prefix(crate::envs::gym::PREFIX) {
        task = id.strip_prefix("adroithand").unwrap_or(id).to_string();
    }
    D4RL_REFS
        .iter()
        .filter(|(prefix, _)| {
            task.strip_prefix(prefix).is_some_and(|rest| {
                // "-v1", "-medium-v2", or the end: a whole word, but not "-dense" unless asked.
                rest.is_empty() || (rest.starts_with('-') && !rest.starts_with("-dense"))
            })
        })
        .max_by_key(|(prefix, _)| prefix.len())
        .map(|(_, r)| *r)
}

/// The reference for a dataset: Minari's own `ref_min_score`/`ref_max_score` metadata if
/// present, else the task the loader recorded (a built-in env, a D4RL id, or a Minari id such
/// as `D4RL/door/human-v2`, read as `door-human-v2`). Returns the task name used.
pub fn for_dataset(ds: &super::Dataset) -> Option<(String, ScoreRef)> {
    use super::MetaValue;
    let num = |k: &str| match ds.metadata.get(k) {
        Some(MetaValue::Float(x)) => Some(*x),
        Some(MetaValue::Int(i)) => Some(*i as f64),
        _ => None,
    };
    let task = ds.task.clone();
    if let (Some(random), Some(expert)) = (num("ref_min_score"), num("ref_max_score")) {
        return Some((task.unwrap_or_else(|| "minari metadata".into()), ScoreRef { random, expert }));
    }
    let task = task?;
    let lookup =
        task.strip_prefix("D4RL/").map(|rest| rest.replace('/', "-")).unwrap_or_else(|| task.clone());
    reference(&lookup).map(|r| (task, r))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn d4rl_hopper_expert_is_100() {
        let r = reference("hopper-medium-v2").unwrap();
        assert!((r.normalize(3234.3) - 100.0).abs() < 1e-9);
        assert!(r.normalize(-20.272305).abs() < 1e-9);
        assert!(reference("door-human-v1").is_some());
        assert!(reference("ant-medium-v2").is_none());
        assert!(reference("hopperx-medium").is_none());
        assert_eq!(reference("maze2d-umaze-v1").unwrap().random, 23.85);
        assert_eq!(reference("maze2d-umaze-dense-v1").unwrap().random, 68.537689);
        assert_eq!(reference("maze2d-large-dense-v1").unwrap().expert, 303.4857382709002);
        assert_eq!(reference("walker2d_medium_replay-v2").unwrap().random, 1.629008);
        assert_eq!(reference("door-human-v2").unwrap().random, -56.512833);
        assert_eq!(reference("gym:Hopper-v4").unwrap().expert, 3234.3);
        assert_eq!(reference("gym:HalfCheetah-v5").unwrap().random, -280.178953);
        assert_eq!(reference("gym:AdroitHandPen-v1").unwrap().random, 96.262799);
        assert!(reference("gym:Ant-v4").is_none());
    }
}
