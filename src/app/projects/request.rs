//! What a researcher asks for when creating a project or changing its settings: the data's
//! source, the labeling settings and their checks. Plain data, shared by the pages, the API,
//! the project's preparation job (its payload holds the request) and the app.

use crate::app::{AppError, AppResult};
use crate::data::generate::PolicyKind;
use crate::learn::samplers::SamplerKind;
use serde::{Deserialize, Serialize};

/// Where a project's data comes from.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Source {
    /// Generate a behaviour dataset of a built-in environment.
    Generate {
        /// Behaviour family (`medium-replay`, ...).
        policy: String,
        /// Raw rows.
        steps: usize,
        /// Seed.
        seed: u64,
    },
    /// A file already streamed into the data dir (relative path).
    Upload {
        /// Path relative to the data dir.
        path: String,
        /// The name the researcher gave it.
        name: String,
    },
}

/// A project to create, as a form or the API sends it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CreateProject {
    /// Name.
    pub name: String,
    /// Built-in environment: generates the dataset, draws the segments.
    pub env: Option<String>,
    /// Data source.
    pub source: Source,
    /// Instructions shown to annotators.
    #[serde(default)]
    pub instructions: String,
    /// Rows per segment.
    #[serde(default = "default_len")]
    pub segment_len: usize,
    /// `uniform` (until a reward model exists) or another sampler.
    #[serde(default = "default_sampler")]
    pub sampler: String,
    /// k.
    #[serde(default = "default_k")]
    pub labels_per_pair: i64,
    /// Share of gold pairs.
    #[serde(default = "default_gold")]
    pub gold_share: f64,
    /// Share of repeats.
    #[serde(default = "default_repeat")]
    pub repeat_share: f64,
    /// Practice pairs.
    #[serde(default = "default_practice")]
    pub practice_pairs: i64,
    /// Lease length, seconds.
    #[serde(default = "default_lease")]
    pub lease_seconds: i64,
    /// Query pairs made at the start (more are added as they fill).
    #[serde(default = "default_pairs")]
    pub initial_pairs: usize,
    /// Gold pairs made at the start.
    #[serde(default = "default_gold_pairs")]
    pub gold_pairs: usize,
    /// Completion code shown at the end (empty: one is made up).
    #[serde(default)]
    pub completion_code: String,
    /// Retrain the reward every this many new crowd labels (0: only on demand).
    #[serde(default)]
    pub retrain_every: i64,
    /// How several labels of a pair become one target: `mean`, `majority` or
    /// `reliability-weighted` (by gold accuracy).
    #[serde(default = "default_aggregation")]
    pub aggregation: String,
}

fn default_aggregation() -> String {
    "mean".into()
}

/// The aggregation named `s`.
pub fn parse_aggregation(s: &str) -> AppResult<crate::data::labels::Aggregation> {
    serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| {
        AppError::Invalid(format!("aggregation {s:?}: one of mean, majority, reliability-weighted"))
    })
}

pub(super) fn check_retrain(retrain_every: i64) -> AppResult<()> {
    if !(0..=1_000_000).contains(&retrain_every) {
        return Err(AppError::Invalid(format!(
            "retrain every {retrain_every} labels: must be 0 (on demand) to 1000000"
        )));
    }
    Ok(())
}

fn default_len() -> usize {
    50
}
fn default_sampler() -> String {
    "uniform".into()
}
fn default_k() -> i64 {
    3
}
fn default_gold() -> f64 {
    0.1
}
fn default_repeat() -> f64 {
    0.05
}
fn default_practice() -> i64 {
    3
}
fn default_lease() -> i64 {
    120
}
fn default_pairs() -> usize {
    200
}
fn default_gold_pairs() -> usize {
    20
}

impl CreateProject {
    /// A project on `source` with default settings (the ones a form or the API leaves out);
    /// empty instructions become the environment's at creation.
    pub fn new(name: &str, env: Option<&str>, source: Source) -> CreateProject {
        serde_json::from_value(serde_json::json!({"name": name, "env": env, "source": source}))
            .expect("a name, an env and a source deserialize with the defaults")
    }

    /// A project on a generated medium-replay dataset of `env` with default settings.
    pub fn generated(name: &str, env: &str, steps: usize, seed: u64) -> CreateProject {
        let source = Source::Generate { policy: "medium-replay".into(), steps, seed };
        CreateProject::new(name, Some(env), source)
    }

    /// Checks every field; the message names the one at fault.
    pub fn validate(&self) -> AppResult<()> {
        let bad = |m: String| Err(AppError::Invalid(m));
        check_name(&self.name)?;
        if let Some(env) = &self.env
            && !crate::envs::is_env_name(env)
        {
            return bad(format!(
                "unknown environment {env:?}; one of {}, or gym:<Gymnasium id> (1 to 200 letters, digits and -_/:.)",
                crate::envs::ENV_NAMES.join(", ")
            ));
        }
        if let Source::Generate { policy, steps, .. } = &self.source {
            if self.env.is_none() {
                return bad("a generated dataset needs an environment".into());
            }
            policy.parse::<PolicyKind>().map_err(AppError::Invalid)?;
            if !(1_000..=2_000_000).contains(steps) {
                return bad(format!("steps = {steps}: must be 1000 to 2000000"));
            }
        }
        if !(2..=1000).contains(&self.segment_len) {
            return bad(format!("segment length {}: must be 2 to 1000 rows", self.segment_len));
        }
        self.sampler.parse::<SamplerKind>().map_err(AppError::from)?;
        parse_aggregation(&self.aggregation)?;
        check_retrain(self.retrain_every)?;
        check_crowd(self.labels_per_pair, self.gold_share, self.repeat_share, self.lease_seconds)?;
        if !(0..=20).contains(&self.practice_pairs) {
            return bad(format!("practice pairs {}: must be 0 to 20", self.practice_pairs));
        }
        if !(1..=20_000).contains(&self.initial_pairs) || self.gold_pairs > 1000 {
            return bad("initial pairs must be 1 to 20000 and gold pairs at most 1000".into());
        }
        Ok(())
    }
}

pub(super) fn check_name(name: &str) -> AppResult<()> {
    if name.trim().is_empty() || name.len() > 200 {
        return Err(AppError::Invalid("name must be 1 to 200 characters".into()));
    }
    Ok(())
}

/// The crowd settings checked at creation and on every change.
pub(super) fn check_crowd(k: i64, gold_share: f64, repeat_share: f64, lease_seconds: i64) -> AppResult<()> {
    let bad = |m: String| Err(AppError::Invalid(m));
    if !(1..=50).contains(&k) {
        return bad(format!("labels per pair {k}: must be 1 to 50"));
    }
    for (what, v) in [("gold share", gold_share), ("repeat share", repeat_share)] {
        if !(0.0..=0.5).contains(&v) {
            return bad(format!("{what} {v}: must be between 0 and 0.5"));
        }
    }
    if !(10..=3600).contains(&lease_seconds) {
        return bad(format!("lease {lease_seconds} s: must be 10 to 3600 seconds"));
    }
    Ok(())
}

/// The settings a researcher may change once a project exists (segments and data stay).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct UpdateSettings {
    /// Name.
    pub name: String,
    /// Instructions shown to annotators.
    pub instructions: String,
    /// k: labels wanted per query pair (raising it reopens complete pairs).
    pub labels_per_pair: i64,
    /// Share of gold pairs.
    pub gold_share: f64,
    /// Share of repeats.
    pub repeat_share: f64,
    /// Lease length, seconds.
    pub lease_seconds: i64,
    /// Completion code.
    pub completion_code: String,
    /// Query sampler for refills (`uniform`, `disagreement`, `entropy`, `kcenter`); absent:
    /// unchanged.
    #[serde(default)]
    pub sampler: Option<String>,
    /// Retrain every this many new labels (0: on demand); absent: unchanged.
    #[serde(default)]
    pub retrain_every: Option<i64>,
    /// Label aggregation; absent: unchanged.
    #[serde(default)]
    pub aggregation: Option<String>,
    /// The settings version this change was made from (the form's hidden field): a save
    /// against a newer one is refused with what changed; absent: no check.
    #[serde(default)]
    pub version: Option<i64>,
}

/// What annotators read when a project does not say otherwise: the task's goal, from the
/// environment's name (a Gymnasium id by its family: a pendulum is not told to run forward).
pub(super) fn default_instructions(env: &str) -> String {
    let gym = env.strip_prefix(crate::envs::gym::PREFIX);
    let id = gym.unwrap_or(env);
    let goal = if id.starts_with("point-maze") || id.starts_with("PointMaze") {
        "The ball (blue) should reach the goal (green) as directly as possible."
    } else if id == "pendulum" || id.starts_with("Pendulum") {
        "The pendulum should swing up and stay upright, using little force."
    } else if id.starts_with("Inverted") {
        "The pole should stay upright as long as possible."
    } else if id == "mountain-car" || id.starts_with("MountainCar") {
        "The car should reach the flag on the right hill."
    } else if id.starts_with("AdroitHandDoor") {
        "The hand should open the door."
    } else if id.starts_with("AdroitHandHammer") {
        "The hand should drive the nail in with the hammer."
    } else if id.starts_with("AdroitHandPen") {
        "The hand should turn the pen to the target orientation."
    } else if id.starts_with("AdroitHandRelocate") {
        "The hand should move the ball to the target."
    } else if ["Hopper", "Walker2d", "HalfCheetah", "Ant", "Humanoid", "Swimmer"]
        .iter()
        .any(|r| id.starts_with(r))
    {
        "The robot should move forward (to the right) as fast as it can without falling."
    } else {
        "The agent should do its task as well as it can."
    };
    format!(
        "Two clips of the same task play side by side. {goal} Pick the clip that does better, \
         or say they are equally good. If you cannot tell (for example both do nothing), skip \
         and say why."
    )
}

#[cfg(test)]
mod tests {
    use super::default_instructions;

    #[test]
    fn each_task_family_is_told_its_own_goal() {
        for (env, goal) in [
            ("pendulum", "swing up"),
            ("gym:Pendulum-v1", "swing up"),
            ("gym:MountainCarContinuous-v0", "flag"),
            ("mountain-car", "flag"),
            ("point-maze-umaze", "ball"),
            ("gym:Hopper-v4", "move forward"),
            ("gym:AdroitHandDoor-v1", "open the door"),
            ("gym:InvertedPendulum-v5", "pole"),
            ("gym:Reacher-v5", "its task"),
        ] {
            let text = default_instructions(env);
            assert!(text.contains(goal), "{env}: {text}");
        }
        assert!(!default_instructions("gym:Pendulum-v1").contains("forward"));
    }
}
