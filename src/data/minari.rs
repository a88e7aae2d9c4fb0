//! Minari datasets (reference/envs-data.md §2): `<dataset>/data/main_data.hdf5` with one group
//! per episode (`episode_<id>`: `observations` with T+1 rows, `actions`, `rewards`,
//! `terminations`, `truncations` with T rows) and `<dataset>/data/metadata.json`.
//!
//! Read into D4RL-style raw rows: row t of an episode is `(obs[t], act[t], r[t])` with
//! `next_observations[t] = obs[t+1]`, `terminals = terminations`, `timeouts = truncations`. An
//! episode whose last step carries neither flag is marked as a timeout there, so episodes stay
//! apart in the flat layout. Dict observation spaces (one array per key) are flattened in
//! sorted key order, as Gymnasium's `flatten` does; `metadata["observation_keys"]` lists them.

use super::hdf5_read::{self, fmt_shape, member};
use super::{Dataset, Error, Matrix, MetaValue, Result, SourceFormat};
use hdf5_pure::AttrValue;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Finds `main_data.hdf5` and `metadata.json` from a dataset dir, its `data/` dir or the file.
fn locate(path: &Path) -> (PathBuf, Option<PathBuf>) {
    let data_dir = if path.is_dir() {
        if path.join("data").is_dir() { path.join("data") } else { path.to_path_buf() }
    } else {
        return (path.to_path_buf(), path.parent().map(|p| p.join("metadata.json")));
    };
    (data_dir.join("main_data.hdf5"), Some(data_dir.join("metadata.json")))
}

/// Reads a Minari dataset (HDF5 storage).
pub fn read(path: &Path) -> Result<Dataset> {
    let (h5, meta_path) = locate(path);
    if !h5.exists() {
        let arrow = h5.parent().is_some_and(|d| d.join("episode_0").is_dir());
        return Err(Error::MissingKey {
            path: path.into(),
            key: "data/main_data.hdf5".into(),
            hint: Some(if arrow {
                "this Minari dataset uses Arrow storage; only HDF5 storage is supported".into()
            } else {
                "expected a Minari dataset directory".into()
            }),
        });
    }
    let mut metadata = BTreeMap::new();
    let mut dataset_id = None;
    if let Some(mp) = meta_path.filter(|p| p.exists()) {
        let text = std::fs::read_to_string(&mp).map_err(|source| Error::Io { path: mp.clone(), source })?;
        let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::Invalid {
            path: mp.clone(),
            problem: format!("metadata.json is not JSON: {e}"),
        })?;
        if let Some(obj) = json.as_object() {
            for (k, v) in obj {
                let mv = match v {
                    serde_json::Value::String(s) => MetaValue::Text(s.clone()),
                    serde_json::Value::Number(x) if x.is_i64() => MetaValue::Int(x.as_i64().unwrap_or(0)),
                    serde_json::Value::Number(x) => MetaValue::Float(x.as_f64().unwrap_or(f64::NAN)),
                    _ => continue,
                };
                metadata.insert(k.clone(), mv);
            }
            dataset_id = obj.get("dataset_id").and_then(|v| v.as_str()).map(str::to_string);
        }
    }

    let file = hdf5_read::open(&h5)?;
    let h5p = h5.as_path();
    // Every episode group in one walk of the root's links, each with its handle: looking each
    // up by name walks those links again, which made a read quadratic in episodes (issue 37:
    // 2000 one-step episodes took 50 s). Listing is in name order (episode_10 before
    // episode_2): sort by the number.
    let groups = file.root().iter_groups().map_err(|e| hdf5_read::hdf5_err(h5p, None, e))?;
    let mut episodes: Vec<(u64, String, hdf5_pure::Group)> = groups
        .into_iter()
        .filter_map(|(g, group)| {
            g.strip_prefix("episode_").and_then(|s| s.parse().ok()).map(|id| (id, g.clone(), group))
        })
        .collect();
    episodes.sort_by_key(|e| e.0);
    if episodes.is_empty() {
        return Err(Error::Invalid { path: h5.clone(), problem: "no episode_* groups".into() });
    }

    let mut obs = Vec::new();
    let mut next = Vec::new();
    let mut act = Vec::new();
    let mut rew = Vec::new();
    let mut term = Vec::new();
    let mut trunc = Vec::new();
    // Widths of the first episode; every later one must match.
    let mut widths: Option<(usize, usize)> = None;
    let dict_keys = dict_observation_keys(&episodes[0].2, h5p, &episodes[0].1)?;
    for (n, (_, g, group)) in episodes.iter().enumerate() {
        if n % 64 == 0 {
            hdf5_read::check_cancelled(h5p)?;
        }
        let req = |k: &str| {
            let key = format!("{g}/{k}");
            member(group, h5p, &key, k)?.ok_or_else(|| {
                let nested = group.group(k).is_ok();
                Error::MissingKey {
                    path: h5.clone(),
                    key: key.clone(),
                    hint: nested.then(|| "Dict/Tuple action spaces are not supported".into()),
                }
            })
        };
        let bad = |key: String, problem: String| Error::BadKey { path: h5.clone(), key, problem };
        let a = req("actions")?;
        let (t, ad) = a.rows_cols(h5p)?;
        if ad == 0 {
            return Err(bad(a.key.clone(), format!("has zero width: shape {}", fmt_shape(&a.shape))));
        }
        let (ov, od) = read_observations(group, h5p, g, t)?;
        match widths {
            None => widths = Some((od, ad)),
            Some(w) if w != (od, ad) => {
                return Err(bad(
                    format!("{g}/observations"),
                    format!("episode widths ({od}, {ad}) differ from the first episode's {w:?}"),
                ));
            }
            Some(_) => {}
        }
        obs.extend_from_slice(&ov[..t * od]);
        next.extend_from_slice(&ov[od..]);
        act.extend(a.read_f32(h5p)?);
        let r = req("rewards")?;
        let te = req("terminations")?;
        let tr = req("truncations")?;
        for c in [&r, &te, &tr] {
            // (T,) or (T, 1), as D4RL's per-row arrays.
            if !matches!(c.shape.as_slice(), [n] | [n, 1] if *n as usize == t) {
                return Err(bad(
                    c.key.clone(),
                    format!("expected shape ({t},), got {}", fmt_shape(&c.shape)),
                ));
            }
        }
        rew.extend(r.read_f32(h5p)?);
        let te = te.read_bool(h5p)?;
        let mut tr = tr.read_bool(h5p)?;
        if t > 0 && !te[t - 1] && !tr[t - 1] {
            tr[t - 1] = true;
        }
        term.extend(te);
        trunc.extend(tr);
        // Episode attributes: keep the seed of the first episode as a hint only.
        if let Ok(attrs) = group.attrs()
            && let Some(AttrValue::I64(seed)) = attrs.get("seed")
            && !metadata.contains_key("first_episode_seed")
        {
            metadata.insert("first_episode_seed".into(), MetaValue::Int(*seed));
        }
    }
    let (obs_dim, act_dim) = widths.expect("episodes is not empty, so the first set the widths");
    if let Some(keys) = dict_keys {
        metadata.insert("observation_keys".into(), MetaValue::Text(keys));
    }
    let ds = Dataset {
        observations: Matrix::new(obs_dim, obs),
        actions: Matrix::new(act_dim, act),
        next_observations: Some(Matrix::new(obs_dim, next)),
        rewards: Some(rew),
        terminals: term,
        timeouts: trunc,
        qpos: None,
        qvel: None,
        infos: BTreeMap::new(),
        metadata,
        task: dataset_id.clone(),
        source: SourceFormat::Minari { dataset_id },
    };
    ds.validate(&h5)?;
    Ok(ds)
}

/// For Dict observation spaces (a group of arrays per episode, e.g. Minari's
/// `D4RL/pointmaze`): the member names in the order they are concatenated, which is
/// Gymnasium's `flatten` order (a `Dict` space sorts its keys). `None` for plain arrays.
fn dict_observation_keys(group: &hdf5_pure::Group, path: &Path, episode: &str) -> Result<Option<String>> {
    let key = format!("{episode}/observations");
    match group.group("observations") {
        Ok(g) => {
            let mut names = g.datasets().map_err(|e| hdf5_read::hdf5_err(path, Some(&key), e))?;
            names.sort(); // hdf5-pure lists links in storage order, not necessarily sorted
            Ok(Some(names.join(",")))
        }
        Err(_) => Ok(None),
    }
}

/// An episode's observations as `(values, width)` with `t + 1` rows: the array itself, or the
/// members of a Dict space concatenated column-wise in sorted key order.
fn read_observations(
    episode_group: &hdf5_pure::Group,
    path: &Path,
    episode: &str,
    t: usize,
) -> Result<(Vec<f32>, usize)> {
    let key = format!("{episode}/observations");
    let bad = |key: &str, problem: String| Error::BadKey { path: path.into(), key: key.into(), problem };
    let check_rows = |c: &hdf5_read::Column| -> Result<usize> {
        let (rows, cols) = c.rows_cols(path)?;
        if rows != t + 1 {
            return Err(bad(&c.key, format!("has {rows} rows, expected actions' {t} + 1")));
        }
        if cols == 0 {
            return Err(bad(&c.key, format!("has zero width: shape {}", hdf5_read::fmt_shape(&c.shape))));
        }
        Ok(cols)
    };
    let Ok(group) = episode_group.group("observations") else {
        let c = member(episode_group, path, &key, "observations")?.ok_or_else(|| Error::MissingKey {
            path: path.into(),
            key: key.clone(),
            hint: None,
        })?;
        let cols = check_rows(&c)?;
        return Ok((c.read_f32(path)?, cols));
    };
    if !group.groups().map_err(|e| hdf5_read::hdf5_err(path, Some(&key), e))?.is_empty() {
        return Err(bad(&key, "nested Dict/Tuple observation spaces are not supported".into()));
    }
    let mut names = group.datasets().map_err(|e| hdf5_read::hdf5_err(path, Some(&key), e))?;
    names.sort();
    let mut parts = Vec::new();
    for name in names {
        let full = format!("{key}/{name}");
        let c = member(&group, path, &full, &name)?.ok_or_else(|| bad(&full, "unreadable".into()))?;
        let cols = check_rows(&c)?;
        parts.push((c.read_f32(path)?, cols));
    }
    let width: usize = parts.iter().map(|(_, c)| c).sum();
    if width == 0 {
        return Err(bad(&key, "holds no arrays".into()));
    }
    let mut out = Vec::with_capacity((t + 1) * width);
    for row in 0..=t {
        for (data, cols) in &parts {
            out.extend_from_slice(&data[row * cols..(row + 1) * cols]);
        }
    }
    Ok((out, width))
}
