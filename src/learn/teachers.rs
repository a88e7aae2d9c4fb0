//! Scripted teachers, the B-Pref family (Lee et al. 2021, "B-Pref: Benchmarking
//! Preference-Based Reinforcement Learning"), that label pairs from ground-truth rewards:
//! simulated annotators for tests and benchmarks.
//!
//! With R(σ) the segment return:
//! - `oracle`: y = 1 if R(b) > R(a) + δ, 0 if R(a) > R(b) + δ, else 0.5; Clean-Offline-RLHF's
//!   fake labels are this with δ = 10 on MuJoCo (dtr-spec.md §2.3); default δ = 0.
//! - `stochastic`: y ~ Bernoulli(σ(β (R(b) − R(a)))), Bradley-Terry with rationality β.
//! - `myopic`: the oracle on discounted returns Σ_t γ^{L−1−t} r_t (late steps weigh more).
//! - `mistake`: the oracle, then y flipped (1 − y) with probability ε.
//! - `skip`: the oracle, but skips when both returns are below a threshold.
//! - `equal`: the oracle with a wider equivalence band δ (answers "equal" more often).

use crate::data::{
    Dataset,
    labels::{Label, Segment},
};
use crate::learn::{Error, Result};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Revision of the teachers, for the results' records (`bench paper`): raise it when a change
/// alters which pairs are drawn or how they are answered.
pub const REVISION: u32 = 1;

/// Which teacher.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TeacherKind {
    /// Perfect up to the equivalence band.
    Oracle,
    /// Bradley-Terry sampling.
    Stochastic,
    /// Discounted returns.
    Myopic,
    /// Random flips.
    Mistake,
    /// Skips pairs where both segments are poor.
    Skip,
    /// A wide "equally good" band.
    Equal,
}

impl std::str::FromStr for TeacherKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| {
            Error::Invalid(format!(
                "unknown teacher {s:?}; one of oracle, stochastic, myopic, mistake, skip, equal"
            ))
        })
    }
}

/// A teacher and its parameters (defaults as in B-Pref where it fixes one).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TeacherConfig {
    /// Which teacher.
    pub kind: TeacherKind,
    /// δ: returns closer than this are "equally good" (oracle, myopic, mistake, skip, equal).
    pub equal_threshold: f64,
    /// β of the stochastic teacher. B-Pref: 1.
    pub beta: f64,
    /// γ of the myopic teacher. B-Pref: 0.9.
    pub gamma: f64,
    /// ε of the mistake teacher. B-Pref: 0.1.
    pub mistake_rate: f64,
    /// The skip teacher skips when max(R(a), R(b)) is below this.
    pub skip_threshold: f64,
}

impl TeacherConfig {
    /// Defaults for `kind`; `equal` gets δ = 10% of `return_spread` (the spread of segment
    /// returns in the data), the others δ = 0.
    pub fn new(kind: TeacherKind, return_spread: f64) -> Self {
        TeacherConfig {
            kind,
            equal_threshold: if kind == TeacherKind::Equal { 0.1 * return_spread } else { 0.0 },
            beta: 1.0,
            gamma: 0.9,
            mistake_rate: 0.1,
            skip_threshold: f64::NEG_INFINITY,
        }
    }

    /// The teacher's name in label files.
    pub fn name(&self) -> &'static str {
        match self.kind {
            TeacherKind::Oracle => "oracle",
            TeacherKind::Stochastic => "stochastic",
            TeacherKind::Myopic => "myopic",
            TeacherKind::Mistake => "mistake",
            TeacherKind::Skip => "skip",
            TeacherKind::Equal => "equal",
        }
    }
}

/// Return of a segment under ground-truth rewards, discounted toward its end by `gamma`
/// (`gamma = 1` for the plain return).
pub fn segment_return(rewards: &[f32], seg: Segment, gamma: f64) -> f64 {
    let r = &rewards[seg.start..seg.end()];
    let mut w = 1.0;
    let mut total = 0.0;
    for &x in r.iter().rev() {
        total += w * f64::from(x);
        w *= gamma;
    }
    total
}

fn threshold_label(ra: f64, rb: f64, delta: f64) -> f64 {
    if (rb - ra).abs() <= delta {
        0.5
    } else if rb > ra {
        1.0
    } else {
        0.0
    }
}

/// Labels the pair `(a, b)`: `Some(y)`, or `None` for a skip. Needs ground-truth rewards.
pub fn label(
    cfg: &TeacherConfig,
    rewards: &[f32],
    a: Segment,
    b: Segment,
    rng: &mut impl Rng,
) -> Option<f64> {
    let (ra, rb) = (segment_return(rewards, a, 1.0), segment_return(rewards, b, 1.0));
    Some(match cfg.kind {
        TeacherKind::Oracle | TeacherKind::Equal => threshold_label(ra, rb, cfg.equal_threshold),
        TeacherKind::Stochastic => {
            let p = 1.0 / (1.0 + (-cfg.beta * (rb - ra)).exp());
            if rng.random::<f64>() < p { 1.0 } else { 0.0 }
        }
        TeacherKind::Myopic => {
            let (ma, mb) = (segment_return(rewards, a, cfg.gamma), segment_return(rewards, b, cfg.gamma));
            threshold_label(ma, mb, cfg.equal_threshold)
        }
        TeacherKind::Mistake => {
            let y = threshold_label(ra, rb, cfg.equal_threshold);
            if rng.random::<f64>() < cfg.mistake_rate { 1.0 - y } else { y }
        }
        TeacherKind::Skip => {
            if ra.max(rb) < cfg.skip_threshold {
                return None;
            }
            threshold_label(ra, rb, cfg.equal_threshold)
        }
    })
}

/// What a caller of [`teach`] may fix; the rest is set from the returns of the pairs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeachSettings {
    /// δ (default: 0; `equal`: 10% of the spread of the pairs' segment returns).
    pub equal_threshold: Option<f64>,
    /// β of the stochastic teacher.
    pub beta: f64,
    /// γ of the myopic teacher.
    pub gamma: f64,
    /// ε of the mistake teacher.
    pub mistake_rate: f64,
    /// The skip teacher's threshold (default: the lowest segment return of the pairs + 10%
    /// of their spread).
    pub skip_threshold: Option<f64>,
}

impl TeachSettings {
    /// B-Pref's defaults, δ and the skip threshold from the pairs.
    pub fn defaults() -> TeachSettings {
        let d = TeacherConfig::new(TeacherKind::Oracle, 0.0);
        TeachSettings {
            equal_threshold: None,
            beta: d.beta,
            gamma: d.gamma,
            mistake_rate: d.mistake_rate,
            skip_threshold: None,
        }
    }
}

/// The teacher `kind` for labeling `pairs`: its thresholds scaled to the spread of the pairs'
/// segment returns unless `settings` fixes them.
pub fn teacher_for(
    kind: TeacherKind,
    rewards: &[f32],
    pairs: &[(Segment, Segment)],
    settings: &TeachSettings,
) -> TeacherConfig {
    let returns: Vec<f64> =
        pairs.iter().flat_map(|(a, b)| [*a, *b]).map(|s| segment_return(rewards, s, 1.0)).collect();
    let lowest = returns.iter().copied().fold(f64::INFINITY, f64::min);
    let spread = returns.iter().copied().fold(f64::NEG_INFINITY, f64::max) - lowest;
    let mut cfg = TeacherConfig::new(kind, spread);
    if let Some(d) = settings.equal_threshold {
        cfg.equal_threshold = d;
    }
    cfg.beta = settings.beta;
    cfg.gamma = settings.gamma;
    cfg.mistake_rate = settings.mistake_rate;
    cfg.skip_threshold = settings.skip_threshold.unwrap_or(lowest + 0.1 * spread);
    cfg
}

/// Labels every pair with `cfg`'s teacher (a skip is a label too, with no y).
pub fn teach(
    cfg: &TeacherConfig,
    rewards: &[f32],
    pairs: &[(Segment, Segment)],
    rng: &mut impl Rng,
) -> Vec<Label> {
    pairs.iter().map(|&(a, b)| Label::by_teacher(a, b, label(cfg, rewards, a, b, rng), cfg.name())).collect()
}

/// The ground-truth rewards a teacher needs, or a message saying they are missing.
pub fn rewards_of(ds: &Dataset) -> Result<&[f32]> {
    ds.rewards
        .as_deref()
        .ok_or_else(|| Error::invalid("the dataset has no ground-truth rewards to teach from"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn seg(start: usize) -> Segment {
        Segment { start, len: 3 }
    }

    #[test]
    fn teachers_follow_their_rules() {
        // Returns: a = 0+1+2 = 3, b = 3+4+5 = 12; discounted (γ = 0.5): a = 2 + 0.5 + 0 = 2.5,
        // b = 5 + 2 + 0.75 = 7.75.
        let r: Vec<f32> = (0..6).map(|i| i as f32).collect();
        let (a, b) = (seg(0), seg(3));
        assert_eq!(segment_return(&r, b, 0.5), 7.75);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut cfg = TeacherConfig::new(TeacherKind::Oracle, 0.0);
        assert_eq!(label(&cfg, &r, a, b, &mut rng), Some(1.0));
        assert_eq!(label(&cfg, &r, b, a, &mut rng), Some(0.0));
        cfg.equal_threshold = 9.0;
        assert_eq!(label(&cfg, &r, a, b, &mut rng), Some(0.5), "|12 - 3| <= 9 is equal");
        cfg = TeacherConfig { skip_threshold: 20.0, ..TeacherConfig::new(TeacherKind::Skip, 0.0) };
        assert_eq!(label(&cfg, &r, a, b, &mut rng), None);
        cfg = TeacherConfig { mistake_rate: 1.0, ..TeacherConfig::new(TeacherKind::Mistake, 0.0) };
        assert_eq!(label(&cfg, &r, a, b, &mut rng), Some(0.0), "always flipped");
        // Stochastic with β = 0.1: P(b) = σ(0.9) = 0.711.
        cfg = TeacherConfig { beta: 0.1, ..TeacherConfig::new(TeacherKind::Stochastic, 0.0) };
        let n = 20_000;
        let ones = (0..n).filter(|_| label(&cfg, &r, a, b, &mut rng) == Some(1.0)).count();
        let p = ones as f64 / n as f64;
        assert!((p - 0.7109).abs() < 0.015, "{p}");
    }

    #[test]
    fn a_teacher_for_pairs_takes_its_thresholds_from_their_returns() {
        // Segment returns 3, 12 and 21 (spread 18, lowest 3).
        let r: Vec<f32> = (0..9).map(|i| i as f32).collect();
        let pairs = [(seg(0), seg(3)), (seg(6), seg(0))];
        let d = TeachSettings::defaults();
        let equal = teacher_for(TeacherKind::Equal, &r, &pairs, &d);
        assert!((equal.equal_threshold - 1.8).abs() < 1e-12, "{}", equal.equal_threshold);
        let skip = teacher_for(TeacherKind::Skip, &r, &pairs, &d);
        assert!((skip.skip_threshold - 4.8).abs() < 1e-12, "{}", skip.skip_threshold);
        let fixed = TeachSettings { equal_threshold: Some(9.0), skip_threshold: Some(15.0), ..d };
        let skip = teacher_for(TeacherKind::Skip, &r, &pairs, &fixed);
        assert_eq!((skip.equal_threshold, skip.skip_threshold), (9.0, 15.0));
        // (3 vs 12) is below 15 on both sides: skipped; (21 vs 3) is not: a (y = 0).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let labels = teach(&skip, &r, &pairs, &mut rng);
        assert_eq!(labels.iter().map(|l| l.y).collect::<Vec<_>>(), [None, Some(0.0)]);
    }
}
