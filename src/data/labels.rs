//! Preference labels: two segments of raw dataset rows and y, the probability that segment `b`
//! is preferred (paper Eq. 2: 0 = a better, 1 = b better, 0.5 = equally good), or a skip.
//! preflab's label file is JSON Lines, one label a line (DESIGN.md):
//! `{"a":{"start":S,"len":L},"b":{"start":S,"len":L},"y":0.5,"annotator":"w17","shown":"b_left","response_ms":2300}`.
//! Several labels of one pair (k annotators) aggregate into one soft target ([`aggregate`]).

use super::{Dataset, Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::io::{BufRead, Write};
use std::path::Path;

/// Raw dataset rows `[start, start + len)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Segment {
    /// First raw row.
    pub start: usize,
    /// Number of rows.
    pub len: usize,
}

impl Segment {
    /// One past the last row (saturating, so absurd values from a file stay checkable).
    pub fn end(&self) -> usize {
        self.start.saturating_add(self.len)
    }
}

/// Which segment the annotator saw on the left.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Shown {
    /// `a` left, `b` right.
    ALeft,
    /// `b` left, `a` right.
    BLeft,
}

impl Shown {
    /// The stored and serialized name: `a_left` or `b_left`.
    pub fn as_str(self) -> &'static str {
        match self {
            Shown::ALeft => "a_left",
            Shown::BLeft => "b_left",
        }
    }

    /// The order a stored name names.
    pub fn parse(s: &str) -> Option<Shown> {
        match s {
            "a_left" => Some(Shown::ALeft),
            "b_left" => Some(Shown::BLeft),
            _ => None,
        }
    }
}

impl TryFrom<String> for Shown {
    type Error = String;

    /// A stored name back (`a_left`, `b_left`); anything else is named in the error.
    fn try_from(s: String) -> Result<Shown, String> {
        Shown::parse(&s).ok_or_else(|| format!("stored shown order {s:?}"))
    }
}

/// What the annotator chose, in screen terms. The one place a screen answer becomes y and
/// back (DESIGN.md's label convention: y = P(b preferred)).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Choice {
    /// The left segment is better.
    Left,
    /// The right segment is better.
    Right,
    /// Equally good (y = 0.5).
    Equal,
    /// No label, with a reason.
    Skip,
}

impl Choice {
    /// y for this choice under the shown order; `None` for a skip.
    pub fn y(self, shown: Shown) -> Option<f64> {
        let b_left = shown == Shown::BLeft;
        match self {
            Choice::Left => Some(if b_left { 1.0 } else { 0.0 }),
            Choice::Right => Some(if b_left { 0.0 } else { 1.0 }),
            Choice::Equal => Some(0.5),
            Choice::Skip => None,
        }
    }

    /// The choice that gives `y` under the shown order (the inverse of [`Choice::y`]; a soft
    /// y counts for the side it leans to).
    pub fn of(y: Option<f64>, shown: Shown) -> Choice {
        let b_left = shown == Shown::BLeft;
        match y {
            None => Choice::Skip,
            Some(0.5) => Choice::Equal,
            Some(y) if (y > 0.5) == b_left => Choice::Left,
            Some(_) => Choice::Right,
        }
    }
}

/// One labeled (or skipped) pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Label {
    /// The first segment.
    pub a: Segment,
    /// The second segment.
    pub b: Segment,
    /// P(b preferred): 0, 0.5 or 1 from a person or teacher; any value in [0, 1] after
    /// aggregation. Absent for a skip.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y: Option<f64>,
    /// Why the pair was skipped (a skip has no `y` and never enters a loss or an export).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skip: Option<String>,
    /// Who labeled it: an annotator id.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub annotator: Option<String>,
    /// Or which scripted teacher (`oracle`, `stochastic`, ...), or `uni-rlhf` for imports.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher: Option<String>,
    /// The order shown on screen.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shown: Option<Shown>,
    /// Milliseconds from showing the pair to the answer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub response_ms: Option<u64>,
}

/// The longest skip reason a label may carry.
pub const MAX_REASON_CHARS: usize = 1000;
/// The longest annotator or teacher name a label may carry.
pub const MAX_NAME_CHARS: usize = 200;

impl Label {
    /// A label with `y` from `teacher`.
    pub fn by_teacher(a: Segment, b: Segment, y: Option<f64>, teacher: &str) -> Label {
        Label {
            a,
            b,
            y,
            skip: y.is_none().then(|| "teacher skipped".to_string()),
            annotator: None,
            teacher: Some(teacher.to_string()),
            shown: None,
            response_ms: None,
        }
    }

    /// Who gave it: the annotator id, else `teacher:<name>`, else `unknown`.
    pub fn source(&self) -> String {
        match (&self.annotator, &self.teacher) {
            (Some(a), _) => a.clone(),
            (None, Some(t)) => format!("teacher:{t}"),
            (None, None) => "unknown".into(),
        }
    }

    /// Checks the label on its own: y in [0, 1] xor a skip, non-empty segments, text fields
    /// of bounded length (a label file is stored as given, so a 60 MiB "reason" would be too).
    pub fn check(&self) -> std::result::Result<(), String> {
        for (field, text, most) in [
            ("skip", &self.skip, MAX_REASON_CHARS),
            ("annotator", &self.annotator, MAX_NAME_CHARS),
            ("teacher", &self.teacher, MAX_NAME_CHARS),
        ] {
            if let Some(t) = text
                && t.chars().count() > most
            {
                return Err(format!("{field} is {} characters long; at most {most}", t.chars().count()));
            }
        }
        match (self.y, &self.skip) {
            (Some(y), None) if (0.0..=1.0).contains(&y) => {}
            (Some(y), None) => return Err(format!("y = {y} is outside [0, 1]")),
            (None, Some(_)) => {}
            (Some(_), Some(_)) => return Err("has both y and skip".into()),
            (None, None) => return Err("has neither y nor skip".into()),
        }
        if self.a.len == 0 || self.b.len == 0 {
            return Err("a segment has length 0".into());
        }
        Ok(())
    }
}

/// Where each raw row's episode ends, to check segments against a dataset.
#[derive(Debug, Clone)]
pub struct EpisodeIndex {
    /// Episode id of each raw row.
    episode_of: Vec<u32>,
    timeouts: Vec<bool>,
}

impl EpisodeIndex {
    /// Indexes `ds`'s episodes.
    pub fn new(ds: &Dataset) -> Self {
        let mut episode_of = vec![0u32; ds.len()];
        for (id, e) in ds.episodes().iter().enumerate() {
            episode_of[e.start..e.end()].fill(id as u32);
        }
        EpisodeIndex { episode_of, timeouts: ds.timeouts.clone() }
    }

    /// Number of raw rows.
    pub fn rows(&self) -> usize {
        self.episode_of.len()
    }

    /// Whether `seg` lies inside one episode and holds no timeout row and not the final raw row
    /// (D4RL's q-learning view drops both, so such a segment has no Uni-RLHF form).
    pub fn check(&self, seg: Segment) -> std::result::Result<(), String> {
        let n = self.rows();
        if seg.len == 0 {
            return Err("segment has length 0".into());
        }
        if seg.end() >= n {
            return Err(format!(
                "rows [{}, {}) run past the dataset's {n} rows (the final row is not usable: it has no successor)",
                seg.start,
                seg.end()
            ));
        }
        if self.episode_of[seg.start] != self.episode_of[seg.end() - 1] {
            return Err(format!("rows [{}, {}) cross an episode end", seg.start, seg.end()));
        }
        if self.timeouts[seg.end() - 1] {
            return Err(format!(
                "rows [{}, {}) hold the timeout row {}",
                seg.start,
                seg.end(),
                seg.end() - 1
            ));
        }
        Ok(())
    }
}

/// Counts of a label set, for `--json` summaries.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct LabelCounts {
    /// Labels with y = 0 (a better).
    pub y0: usize,
    /// Labels with y = 0.5 (equal).
    pub y_half: usize,
    /// Labels with y = 1 (b better).
    pub y1: usize,
    /// Labels with another y (soft, from aggregation).
    pub y_soft: usize,
    /// Skips.
    pub skips: usize,
}

impl LabelCounts {
    /// Counts `labels`.
    pub fn of(labels: &[Label]) -> Self {
        let mut c = LabelCounts::default();
        for l in labels {
            match l.y {
                None => c.skips += 1,
                Some(0.0) => c.y0 += 1,
                Some(0.5) => c.y_half += 1,
                Some(1.0) => c.y1 += 1,
                Some(_) => c.y_soft += 1,
            }
        }
        c
    }
}

/// Reads a JSON Lines label file; each line is checked, and errors name the line.
pub fn read_jsonl(path: &Path) -> Result<Vec<Label>> {
    let file = std::fs::File::open(path).map_err(|source| Error::Io { path: path.into(), source })?;
    parse_jsonl(std::io::BufReader::new(file), path)
}

/// Parses JSON Lines labels from `input` (a file, an upload's bytes); `origin` names it in
/// errors, which also name the line.
pub fn parse_jsonl(input: impl BufRead, origin: &Path) -> Result<Vec<Label>> {
    let mut out = Vec::new();
    for (i, line) in input.lines().enumerate() {
        let line = line.map_err(|source| Error::Io { path: origin.into(), source })?;
        if line.trim().is_empty() {
            continue;
        }
        let bad = |problem: String| Error::Invalid {
            path: origin.into(),
            problem: format!("line {}: {problem}", i + 1),
        };
        let label: Label = serde_json::from_str(&line).map_err(|e| bad(e.to_string()))?;
        label.check().map_err(bad)?;
        out.push(label);
    }
    Ok(out)
}

/// Writes labels as JSON Lines (via a temporary file and a rename).
pub fn write_jsonl(path: &Path, labels: &[Label]) -> Result<()> {
    let io = |source| Error::Io { path: path.into(), source };
    let tmp = path.with_extension("jsonl.partial");
    let mut w = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(io)?);
    for l in labels {
        serde_json::to_writer(&mut w, l).expect("labels serialize: plain numbers and strings");
        w.write_all(b"\n").map_err(io)?;
    }
    w.into_inner().map_err(|e| io(e.into_error()))?.sync_all().map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// The most labels one file may give one pair (either order): a crowd labels a pair a few
/// times; thousands of answers to one pair outweigh every other pair in training.
pub const MAX_LABELS_PER_PAIR: usize = 100;

/// Checks every label's segments against `ds`, and that no pair has more than
/// [`MAX_LABELS_PER_PAIR`] labels, naming the first bad line.
pub fn check_against(labels: &[Label], ds: &Dataset, path: &Path) -> Result<()> {
    let idx = EpisodeIndex::new(ds);
    let mut per_pair: HashMap<(Segment, Segment), usize> = HashMap::new();
    for (i, l) in labels.iter().enumerate() {
        for (which, seg) in [("a", l.a), ("b", l.b)] {
            idx.check(seg).map_err(|p| Error::Invalid {
                path: path.into(),
                problem: format!("label {}: segment {which}: {p}", i + 1),
            })?;
        }
        let key = if l.a <= l.b { (l.a, l.b) } else { (l.b, l.a) };
        let n = per_pair.entry(key).or_default();
        *n += 1;
        if *n > MAX_LABELS_PER_PAIR {
            return Err(Error::Invalid {
                path: path.into(),
                problem: format!(
                    "label {}: segments {}+{} and {}+{} have more than {MAX_LABELS_PER_PAIR} labels in this file",
                    i + 1,
                    l.a.start,
                    l.a.len,
                    l.b.start,
                    l.b.len
                ),
            });
        }
    }
    Ok(())
}

/// How several labels of one pair become one target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Aggregation {
    /// Mean of y (a soft target; 2 × "b" and 1 × "equal" give 0.833).
    #[default]
    Mean,
    /// The most frequent of {0, 0.5, 1}; a tie between the top answers gives 0.5.
    Majority,
    /// Mean of y weighted by each annotator's accuracy on gold pairs (annotators without gold
    /// answers weigh the mean accuracy of those with; all 1 if nobody has any).
    ReliabilityWeighted,
}

/// Each annotator's answers on gold pairs: `(correct, answered)`.
pub type GoldScores = BTreeMap<String, (usize, usize)>;

/// Scores every annotator on the gold pairs (pairs with a known answer). An answer is correct
/// when it equals the gold y (so "equal" is only right when the gold says equal). Skips are
/// not scored.
pub fn gold_scores(labels: &[Label], gold: &[Label]) -> GoldScores {
    let truth: HashMap<(Segment, Segment), f64> =
        gold.iter().filter_map(|g| g.y.map(|y| ((g.a, g.b), y))).collect();
    let mut out = GoldScores::new();
    for l in labels {
        let Some(y) = l.y else { continue };
        let t = match (truth.get(&(l.a, l.b)), truth.get(&(l.b, l.a))) {
            (Some(t), _) => *t,
            (None, Some(t)) => 1.0 - t,
            (None, None) => continue,
        };
        let e = out.entry(l.source()).or_insert((0, 0));
        e.0 += usize::from((y - t).abs() < 1e-9);
        e.1 += 1;
    }
    out
}

/// One pair's aggregated target.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AggregatedPair {
    /// The pair as first seen.
    pub a: Segment,
    /// The other segment.
    pub b: Segment,
    /// The target P(b preferred).
    pub y: f64,
    /// How many labels went into it.
    pub n: usize,
}

/// Aggregates labels per pair (`(a, b)` and `(b, a)` are one pair, y flipped), leaving out
/// skips and, when `min_gold_accuracy` is set, every annotator whose gold accuracy is below it
/// (annotators with no gold answers are kept). Pairs come out in first-seen order.
pub fn aggregate(
    labels: &[Label],
    method: Aggregation,
    gold: &GoldScores,
    min_gold_accuracy: Option<f64>,
) -> Vec<AggregatedPair> {
    let acc = |who: &str| gold.get(who).filter(|(_, n)| *n > 0).map(|(c, n)| *c as f64 / *n as f64);
    let known: Vec<f64> = gold.keys().filter_map(|k| acc(k)).collect();
    let default_weight = if known.is_empty() { 1.0 } else { known.iter().sum::<f64>() / known.len() as f64 };
    let mut order: Vec<(Segment, Segment)> = Vec::new();
    let mut groups: HashMap<(Segment, Segment), Vec<(f64, f64)>> = HashMap::new();
    for l in labels {
        let Some(y) = l.y else { continue };
        let who = l.source();
        if let (Some(min), Some(a)) = (min_gold_accuracy, acc(&who))
            && a < min
        {
            continue;
        }
        let w = acc(&who).unwrap_or(default_weight);
        let (key, y) = if groups.contains_key(&(l.b, l.a)) { ((l.b, l.a), 1.0 - y) } else { ((l.a, l.b), y) };
        groups.entry(key).or_insert_with(|| {
            order.push(key);
            Vec::new()
        });
        groups.get_mut(&key).expect("just inserted").push((y, w));
    }
    order
        .into_iter()
        .map(|(a, b)| {
            let ys = &groups[&(a, b)];
            let y = match method {
                Aggregation::Mean => ys.iter().map(|(y, _)| y).sum::<f64>() / ys.len() as f64,
                Aggregation::ReliabilityWeighted => {
                    let wsum: f64 = ys.iter().map(|(_, w)| w).sum();
                    if wsum > 0.0 {
                        ys.iter().map(|(y, w)| y * w).sum::<f64>() / wsum
                    } else {
                        ys.iter().map(|(y, _)| y).sum::<f64>() / ys.len() as f64
                    }
                }
                Aggregation::Majority => {
                    let count = |v: f64| ys.iter().filter(|(y, _)| (y - v).abs() < 1e-9).count();
                    let c = [(0.0, count(0.0)), (0.5, count(0.5)), (1.0, count(1.0))];
                    let top = c.iter().map(|(_, n)| *n).max().unwrap_or(0);
                    let winners: Vec<f64> = c.iter().filter(|(_, n)| *n == top).map(|(v, _)| *v).collect();
                    if winners.len() == 1 { winners[0] } else { 0.5 }
                }
            };
            AggregatedPair { a, b, y, n: ys.len() }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn seg(start: usize) -> Segment {
        Segment { start, len: 10 }
    }

    fn by(who: &str, a: usize, b: usize, y: f64) -> Label {
        Label { annotator: Some(who.into()), ..Label::by_teacher(seg(a), seg(b), Some(y), "x") }
    }

    #[test]
    fn mean_majority_and_reliability_weighting() {
        // Pair (0, 100): u1 says b, u2 says b, u3 says equal; u3 labels (100, 0) reversed too.
        let labels = vec![
            by("u1", 0, 100, 1.0),
            by("u2", 0, 100, 1.0),
            by("u3", 100, 0, 0.5),
            by("u3", 200, 300, 0.0),
        ];
        let none = GoldScores::new();
        let mean = aggregate(&labels, Aggregation::Mean, &none, None);
        assert_eq!(mean.len(), 2);
        assert!((mean[0].y - 2.5 / 3.0).abs() < 1e-12 && mean[0].n == 3);
        assert_eq!(aggregate(&labels, Aggregation::Majority, &none, None)[0].y, 1.0);
        // u1 got 1/4 gold pairs right, u2 4/4, u3 has none (weighs the mean, 0.625).
        let gold: GoldScores = [("u1".to_string(), (1, 4)), ("u2".to_string(), (4, 4))].into();
        let w = aggregate(&labels, Aggregation::ReliabilityWeighted, &gold, None);
        let want = (1.0 * 0.25 + 1.0 * 1.0 + 0.5 * 0.625) / (0.25 + 1.0 + 0.625);
        assert!((w[0].y - want).abs() < 1e-12, "{} vs {want}", w[0].y);
        // Leaving out annotators under 50% gold accuracy drops u1.
        let kept = aggregate(&labels, Aggregation::Mean, &gold, Some(0.5));
        assert_eq!(kept[0].n, 2);
        assert!((kept[0].y - 0.75).abs() < 1e-12);
    }

    #[test]
    fn majority_tie_is_equal_and_skips_are_left_out() {
        let mut labels = vec![by("u1", 0, 100, 1.0), by("u2", 0, 100, 0.0)];
        labels.push(Label { y: None, skip: Some("unclear".into()), ..by("u3", 0, 100, 0.0) });
        let agg = aggregate(&labels, Aggregation::Majority, &GoldScores::new(), None);
        assert_eq!((agg[0].y, agg[0].n), (0.5, 2));
    }

    #[test]
    fn gold_scores_count_reversed_pairs() {
        let gold = vec![Label::by_teacher(seg(0), seg(100), Some(1.0), "oracle")];
        let labels =
            vec![by("u1", 0, 100, 1.0), by("u1", 100, 0, 0.0), by("u2", 100, 0, 1.0), by("u2", 5, 6, 1.0)];
        let s = gold_scores(&labels, &gold);
        assert_eq!(s["u1"], (2, 2));
        assert_eq!(s["u2"], (0, 1));
    }

    #[test]
    fn label_checks() {
        assert!(Label::by_teacher(seg(0), seg(1), Some(0.5), "t").check().is_ok());
        assert!(Label::by_teacher(seg(0), seg(1), Some(1.5), "t").check().is_err());
        assert!(Label { skip: None, ..Label::by_teacher(seg(0), seg(1), None, "t") }.check().is_err());
        // Issue 23: text fields are bounded.
        let long = Label {
            skip: Some("x".repeat(MAX_REASON_CHARS + 1)),
            ..Label::by_teacher(seg(0), seg(1), None, "t")
        };
        assert!(long.check().unwrap_err().contains("skip is 1001 characters long; at most 1000"));
        let named = Label {
            annotator: Some("é".repeat(MAX_NAME_CHARS)),
            ..Label::by_teacher(seg(0), seg(1), Some(1.0), "t")
        };
        assert!(named.check().is_ok());
        let named = Label { annotator: Some("é".repeat(MAX_NAME_CHARS + 1)), ..named };
        assert!(named.check().unwrap_err().contains("annotator is 201 characters"));
    }

    #[test]
    fn a_file_gives_one_pair_at_most_a_hundred_labels() {
        use crate::data::Matrix;
        let ds = Dataset::from_rows(Matrix::new(1, vec![0.0; 500]), Matrix::new(1, vec![0.0; 500]));
        let path = Path::new("x.jsonl");
        // Both orders count for the pair.
        let mut labels: Vec<Label> = (0..MAX_LABELS_PER_PAIR)
            .map(|i| by("u", if i % 2 == 0 { 0 } else { 100 }, if i % 2 == 0 { 100 } else { 0 }, 1.0))
            .collect();
        labels.push(by("u", 200, 300, 0.0));
        assert!(check_against(&labels, &ds, path).is_ok());
        labels.push(by("u", 100, 0, 0.0));
        let e = check_against(&labels, &ds, path).unwrap_err().to_string();
        assert!(e.contains("label 102: segments 100+10 and 0+10 have more than 100 labels"), "{e}");
    }
}
