//! Uni-RLHF / Clean-Offline-RLHF label triples (dtr-spec.md §2): three pickled NumPy arrays,
//! `human_label_*` (0 = first better, 1 = second better, -1 = equal; COR's scripted
//! `fake_label_*` hold (N, 2) soft targets instead), `indices_1_*` and `indices_2_*` (segment
//! starts in D4RL's q-learning view), all named
//! `<kind>_domain_<domain>_env_<env>_num_<num>_len_<len>_<uuid>.pkl`.
//! Import maps view rows to raw rows; export maps back and writes what NumPy wrote.

use super::labels::{EpisodeIndex, Label, Segment};
use super::pickle;
use super::{Dataset, Error, Result};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The three files of one label set and what their names say.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TripleFiles {
    /// `human_label_*` or `fake_label_*`.
    pub labels: PathBuf,
    /// `indices_1_*`.
    pub indices_1: PathBuf,
    /// `indices_2_*`.
    pub indices_2: PathBuf,
    /// `mujoco`, `adroit`, ...
    pub domain: String,
    /// The D4RL task, e.g. `hopper-medium-replay-v2`.
    pub env: String,
    /// Number of queries the name claims.
    pub num: usize,
    /// Segment length.
    pub len: usize,
}

const KINDS: [&str; 4] = ["human_label_", "fake_label_", "indices_1_", "indices_2_"];

/// Splits `domain_<d>_env_<e>_num_<n>_len_<l>_<uuid>.pkl`.
fn parse_rest(rest: &str) -> Option<(String, String, usize, usize)> {
    let rest = rest.strip_suffix(".pkl")?.strip_prefix("domain_")?;
    let (domain, rest) = rest.split_once("_env_")?;
    let (env, rest) = rest.rsplit_once("_num_")?;
    let (num, rest) = rest.split_once("_len_")?;
    let (len, _uuid) = rest.split_once('_')?;
    let len: usize = len.parse().ok().filter(|l| *l > 0)?;
    Some((domain.into(), env.into(), num.parse().ok()?, len))
}

/// Finds the one label triple in `dir` (or the one for `env` when several are there).
pub fn find(dir: &Path, env: Option<&str>) -> Result<TripleFiles> {
    let entries = std::fs::read_dir(dir).map_err(|source| Error::Io { path: dir.into(), source })?;
    let mut files = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|source| Error::Io { path: dir.into(), source })?;
        files.push((entry.file_name().to_string_lossy().into_owned(), entry.path()));
    }
    choose(files, dir, env)
}

/// The triple that the files `names` (as Uni-RLHF named them, e.g. uploaded ones) make up;
/// its paths are the names.
pub fn triple_named(names: &[&str]) -> Result<TripleFiles> {
    let files = names.iter().map(|n| (n.to_string(), PathBuf::from(n))).collect();
    choose(files, Path::new("the uploaded files"), None)
}

/// The one label set among `files` (`(file name, path)`), or the one for `env`; `origin` names
/// where they are in errors.
fn choose(files: Vec<(String, PathBuf)>, origin: &Path, env: Option<&str>) -> Result<TripleFiles> {
    let dir = origin;
    // Group files by everything after the kind prefix.
    let mut groups: BTreeMap<String, BTreeMap<&'static str, PathBuf>> = BTreeMap::new();
    for (name, path) in files {
        for kind in KINDS {
            if let Some(rest) = name.strip_prefix(kind) {
                groups.entry(rest.to_string()).or_default().insert(kind, path.clone());
            }
        }
    }
    let mut candidates: Vec<TripleFiles> = Vec::new();
    for (rest, files) in &groups {
        let Some((domain, e, num, len)) = parse_rest(rest) else { continue };
        if env.is_some_and(|want| want != e) {
            continue;
        }
        let labels = files.get("human_label_").or(files.get("fake_label_"));
        let (Some(labels), Some(i1), Some(i2)) = (labels, files.get("indices_1_"), files.get("indices_2_"))
        else {
            return Err(Error::Invalid {
                path: dir.into(),
                problem: format!(
                    "label set {rest}: needs human_label_/fake_label_, indices_1_ and indices_2_ files"
                ),
            });
        };
        candidates.push(TripleFiles {
            labels: labels.clone(),
            indices_1: i1.clone(),
            indices_2: i2.clone(),
            domain,
            env: e,
            num,
            len,
        });
    }
    match candidates.len() {
        1 => Ok(candidates.remove(0)),
        0 => Err(Error::Invalid {
            path: dir.into(),
            problem: match env {
                Some(e) => format!(
                    "no Uni-RLHF label files for env {e:?} (human_label_domain_*_env_{e}_num_*_len_*_*.pkl)"
                ),
                None => "no Uni-RLHF label files (human_label_domain_*_env_*_num_*_len_*_*.pkl)".into(),
            },
        }),
        _ => Err(Error::Invalid {
            path: dir.into(),
            problem: format!(
                "holds several label sets ({}); choose one with --env",
                candidates.iter().map(|c| c.env.as_str()).collect::<Vec<_>>().join(", ")
            ),
        }),
    }
}

fn read_array(path: &Path, bytes: &[u8]) -> Result<pickle::NdArray> {
    pickle::read_ndarray(bytes)
        .map_err(|e| Error::Invalid { path: path.into(), problem: format!("not a NumPy array pickle: {e}") })
}

/// Reads a triple and maps it onto `ds`'s raw rows. Errors name the query and the reason: a
/// start outside the view, a segment that crosses a timeout (so its view rows are not
/// consecutive raw rows) or an episode end, or a label value other than 0, 1, -1.
pub fn import(files: &TripleFiles, ds: &Dataset) -> Result<Vec<Label>> {
    let read = |path: &Path| std::fs::read(path).map_err(|source| Error::Io { path: path.into(), source });
    let (l, i1, i2) = (read(&files.labels)?, read(&files.indices_1)?, read(&files.indices_2)?);
    import_bytes(files, [&l, &i1, &i2], ds)
}

/// [`import`] of a triple already in memory: the labels, indices_1 and indices_2 pickles.
pub fn import_bytes(files: &TripleFiles, bytes: [&[u8]; 3], ds: &Dataset) -> Result<Vec<Label>> {
    let bad = |path: &Path, problem: String| Error::Invalid { path: path.into(), problem };
    let labels = read_array(&files.labels, bytes[0])?;
    let ys: Vec<f64> = match labels.shape.as_slice() {
        [_] => labels
            .to_i64()
            .map_err(|e| bad(&files.labels, e.0))?
            .into_iter()
            .enumerate()
            .map(|(q, v)| match v {
                0 => Ok(0.0),
                1 => Ok(1.0),
                -1 => Ok(0.5),
                other => Err(bad(&files.labels, format!("query {q}: label {other} is not 0, 1 or -1"))),
            })
            .collect::<Result<_>>()?,
        // COR's scripted labels: rows [P(first), P(second)].
        [_, 2] => labels
            .to_f64()
            .chunks_exact(2)
            .enumerate()
            .map(|(q, r)| {
                if (0.0..=1.0).contains(&r[1]) {
                    Ok(r[1])
                } else {
                    Err(bad(&files.labels, format!("query {q}: target {} is outside [0, 1]", r[1])))
                }
            })
            .collect::<Result<_>>()?,
        s => return Err(bad(&files.labels, format!("expected shape (N,) or (N, 2), got {s:?}"))),
    };
    let i1 = read_array(&files.indices_1, bytes[1])?.to_i64().map_err(|e| bad(&files.indices_1, e.0))?;
    let i2 = read_array(&files.indices_2, bytes[2])?.to_i64().map_err(|e| bad(&files.indices_2, e.0))?;
    if i1.len() != ys.len() || i2.len() != ys.len() {
        return Err(bad(
            &files.labels,
            format!("{} labels but {} and {} indices", ys.len(), i1.len(), i2.len()),
        ));
    }
    let view = ds.qlearning_view();
    let episodes = EpisodeIndex::new(ds);
    let len = files.len;
    let to_raw = |q: usize, start: i64, path: &Path| -> Result<Segment> {
        let fail = |why: String| bad(path, format!("query {q}: start {start}: {why}"));
        let s = usize::try_from(start).map_err(|_| fail("is negative".into()))?;
        if s.saturating_add(len) > view.len() {
            return Err(fail(format!(
                "rows [{s}, {}) run past the q-learning view's {} rows (is this the right dataset?)",
                s + len,
                view.len()
            )));
        }
        let first = view.to_raw(s).expect("checked against the view's length");
        let last = view.to_raw(s + len - 1).expect("checked against the view's length");
        if last - first != len - 1 {
            return Err(fail(format!(
                "the segment crosses the timeout row(s) between raw rows {first} and {last}"
            )));
        }
        let seg = Segment { start: first, len };
        episodes.check(seg).map_err(fail)?;
        Ok(seg)
    };
    (0..ys.len())
        .map(|q| {
            let a = to_raw(q, i1[q], &files.indices_1)?;
            let b = to_raw(q, i2[q], &files.indices_2)?;
            let mut l = Label::by_teacher(a, b, Some(ys[q]), "uni-rlhf");
            l.teacher =
                Some(if files.labels.file_name().is_some_and(|n| n.to_string_lossy().starts_with("fake")) {
                    "uni-rlhf-fake".into()
                } else {
                    "uni-rlhf".into()
                });
            Ok(l)
        })
        .collect()
}

/// What an export wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ExportSummary {
    /// The label file written.
    pub labels: PathBuf,
    /// The first indices file.
    pub indices_1: PathBuf,
    /// The second indices file.
    pub indices_2: PathBuf,
    /// Queries written.
    pub queries: usize,
    /// Skipped labels left out (the format has no skip).
    pub skips_left_out: usize,
}

/// Writes `labels` as a Uni-RLHF triple for `ds` into `dir`. Every segment must have one
/// length and lie in the q-learning view; y must be 0, 0.5 or 1 (the format has no soft
/// targets). Skips are left out. The uuid in the names is a hash of the contents.
pub fn export(labels: &[Label], ds: &Dataset, dir: &Path, domain: &str, env: &str) -> Result<ExportSummary> {
    let bad = |problem: String| Error::Invalid { path: dir.into(), problem };
    let view = ds.qlearning_view();
    let episodes = EpisodeIndex::new(ds);
    let kept: Vec<(usize, &Label)> = labels.iter().enumerate().filter(|(_, l)| l.y.is_some()).collect();
    let Some((_, first)) = kept.first() else { return Err(bad("no labels to export (all skipped?)".into())) };
    let len = first.a.len;
    let (mut v, mut i1, mut i2) = (Vec::new(), Vec::new(), Vec::new());
    for (i, l) in &kept {
        let line = i + 1;
        let y = l.y.expect("kept labels have y");
        v.push(match y {
            0.0 => 0,
            1.0 => 1,
            0.5 => -1,
            y => {
                return Err(bad(format!(
                    "label {line}: y = {y}; the Uni-RLHF format holds only 0, 0.5 and 1"
                )));
            }
        });
        for (seg, out) in [(l.a, &mut i1), (l.b, &mut i2)] {
            if seg.len != len {
                return Err(bad(format!(
                    "label {line}: segment length {} differs from {len}; the format has one",
                    seg.len
                )));
            }
            episodes.check(seg).map_err(|p| bad(format!("label {line}: {p}")))?;
            let q = view.q_row_of(seg.start).ok_or_else(|| {
                bad(format!("label {line}: row {} is not in the q-learning view", seg.start))
            })?;
            out.push(q as i64);
        }
    }
    std::fs::create_dir_all(dir).map_err(|source| Error::Io { path: dir.into(), source })?;
    let (pv, p1, p2) =
        (pickle::write_i64_array(&v), pickle::write_i64_array(&i1), pickle::write_i64_array(&i2));
    let mut h = Sha256::new();
    for p in [&pv, &p1, &p2] {
        h.update(p);
    }
    let uuid = hex::encode(&h.finalize()[..16]);
    let name = |kind: &str| {
        dir.join(format!("{kind}domain_{domain}_env_{env}_num_{}_len_{len}_{uuid}.pkl", v.len()))
    };
    let out = ExportSummary {
        labels: name("human_label_"),
        indices_1: name("indices_1_"),
        indices_2: name("indices_2_"),
        queries: v.len(),
        skips_left_out: labels.len() - kept.len(),
    };
    for (path, bytes) in [(&out.labels, pv), (&out.indices_1, p1), (&out.indices_2, p2)] {
        std::fs::write(path, bytes).map_err(|source| Error::Io { path: path.clone(), source })?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_names_parse() {
        let (d, e, n, l) = parse_rest(
            "domain_mujoco_env_hopper-medium-replay-v2_num_2000_len_200_dac88b98e362447ca003697ebbb5e848.pkl",
        )
        .unwrap();
        assert_eq!((d.as_str(), e.as_str(), n, l), ("mujoco", "hopper-medium-replay-v2", 2000, 200));
        assert!(parse_rest("domain_x_env_y.pkl").is_none());
    }
}
