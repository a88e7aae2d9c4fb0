//! The D4RL HDF5 layout (reference/envs-data.md §1.1): flat datasets `observations`,
//! `next_observations`, `actions`, `rewards` ((N,) or (N,1)), `terminals`, `timeouts` (h5py
//! bools), groups `infos/*` (qpos, qvel, goal, ...) and `metadata/*` scalars; float32, or
//! float64 in the medium-replay files. Written gzip-chunked the way h5py reads it back.

use super::hdf5_read::{self, Column, column, fmt_shape};
use super::{Dataset, Error, Matrix, MetaValue, Result, SourceFormat};
use hdf5_pure::{DType, EnumTypeBuilder, File, FileBuilder, make_i8_type};
use std::collections::BTreeMap;
use std::path::Path;

/// Rows per HDF5 chunk when writing. Row-shaped chunks keep a window of rows in few chunks
/// (h5py's automatic chunks are column-shaped, reference/hdf5.md).
const CHUNK_ROWS: usize = 8192;
/// gzip level; D4RL used h5py's default, 4.
const GZIP_LEVEL: u32 = 4;

/// Reads a D4RL-layout file.
pub fn read(path: &Path) -> Result<Dataset> {
    let file = hdf5_read::open(path)?;
    let required = |key: &str, hint: Option<&str>| -> Result<Column> {
        column(&file, path, key)?.ok_or_else(|| Error::MissingKey {
            path: path.into(),
            key: key.into(),
            hint: hint.map(str::to_string),
        })
    };
    // Every array is looked up (and charged to the load's memory budget) before any is read,
    // so that a file declaring too much in all is refused before it costs anything.
    let obs_col = required("observations", Some("is this a D4RL dataset?"))?;
    let (n, obs_dim) = matrix_shape(&obs_col, path)?;
    let act_col = required("actions", None)?;
    let term_col = required("terminals", None)?;
    let timeouts_col = column(&file, path, "timeouts")?;
    let rewards_col = column(&file, path, "rewards")?;
    let next_col = column(&file, path, "next_observations")?;
    let info_cols = infos_columns(&file, path, n)?;
    let float64 = obs_col.dtype == DType::F64;
    let observations = read_matrix(&obs_col, path, n)?;
    let actions = read_matrix(&act_col, path, n)?;
    let terminals = read_flags(&term_col, path, n)?;
    let no_timeouts = timeouts_col.is_none();
    let timeouts = match timeouts_col {
        Some(c) => read_flags(&c, path, n)?,
        // D4RL v0 files have no timeouts; episodes then only end at terminals.
        None => {
            tracing::warn!(
                "{}: no \"timeouts\" key (a D4RL v0 file?): episodes end only at terminals",
                path.display()
            );
            vec![false; n]
        }
    };
    let rewards = match rewards_col {
        Some(c) => Some(read_rewards(&c, path, n)?),
        None => None,
    };
    let next_observations = match next_col {
        Some(c) => {
            let m = read_matrix(&c, path, n)?;
            if m.cols != obs_dim {
                return Err(bad(&c, path, format!("has {} columns, observations has {obs_dim}", m.cols)));
            }
            Some(m)
        }
        None => None,
    };
    let mut infos = BTreeMap::new();
    for (name, c) in info_cols {
        let (_, cols) = c.rows_cols(path)?;
        infos.insert(name, Matrix::new(cols.max(1), c.read_f32(path)?));
    }
    let qpos = infos.remove("qpos");
    let qvel = infos.remove("qvel");
    let mut metadata = read_metadata(&file, path)?;
    if no_timeouts {
        metadata.insert(super::NO_TIMEOUTS.into(), MetaValue::Int(1));
    }
    let metadata_env = match metadata.get("env") {
        Some(MetaValue::Text(env)) => Some(env.clone()),
        _ => None,
    };
    let ds = Dataset {
        observations,
        actions,
        next_observations,
        rewards,
        terminals,
        timeouts,
        qpos,
        qvel,
        infos,
        metadata,
        source: SourceFormat::D4rl { float64 },
        // Files written by preflab name their env; D4RL's own are named for their task.
        task: match metadata_env {
            Some(env) => Some(env),
            None => path.file_stem().map(|s| s.to_string_lossy().into_owned()),
        },
    };
    ds.validate(path)?;
    Ok(ds)
}

fn bad(c: &Column, path: &Path, problem: String) -> Error {
    Error::BadKey { path: path.into(), key: c.key.clone(), problem }
}

fn matrix_shape(c: &Column, path: &Path) -> Result<(usize, usize)> {
    match c.shape.as_slice() {
        [n, d] if *d > 0 => Ok((*n as usize, *d as usize)),
        s => Err(bad(c, path, format!("expected shape (N, dim), got {}", fmt_shape(s)))),
    }
}

fn read_matrix(c: &Column, path: &Path, n: usize) -> Result<Matrix> {
    let (rows, cols) = matrix_shape(c, path)?;
    if rows != n {
        return Err(bad(c, path, format!("has {rows} rows, observations has {n}")));
    }
    Ok(Matrix::new(cols, c.read_f32(path)?))
}

fn read_rewards(c: &Column, path: &Path, n: usize) -> Result<Vec<f32>> {
    let ok = match c.shape.as_slice() {
        [r] => *r as usize == n,
        [r, 1] => *r as usize == n,
        _ => false,
    };
    if !ok {
        return Err(bad(c, path, format!("expected shape ({n},) or ({n}, 1), got {}", fmt_shape(&c.shape))));
    }
    c.read_f32(path)
}

fn read_flags(c: &Column, path: &Path, n: usize) -> Result<Vec<bool>> {
    let ok = match c.shape.as_slice() {
        [r] | [r, 1] => *r as usize == n,
        _ => false,
    };
    if !ok {
        return Err(bad(c, path, format!("expected shape ({n},), got {}", fmt_shape(&c.shape))));
    }
    c.read_bool(path)
}

/// The most datasets `infos` or `metadata` may hold (D4RL's files have under 20 each): a
/// file with thousands takes the reader time for each, for nothing preflab uses.
pub const MAX_GROUP_DATASETS: usize = 256;

/// Refuses a group listing of more than [`MAX_GROUP_DATASETS`] datasets.
fn bounded(names: Vec<String>, path: &Path, group: &str) -> Result<Vec<String>> {
    if names.len() > MAX_GROUP_DATASETS {
        return Err(Error::BadKey {
            path: path.into(),
            key: group.into(),
            problem: format!(
                "holds {} datasets, more than the {MAX_GROUP_DATASETS} preflab reads",
                names.len()
            ),
        });
    }
    Ok(names)
}

/// Every numeric `infos/<name>` array with one row per raw row, looked up (not yet read).
fn infos_columns(file: &File, path: &Path, n: usize) -> Result<Vec<(String, Column)>> {
    let mut out = Vec::new();
    let names = match file.group("infos") {
        Ok(g) => g.datasets().map_err(|e| hdf5_read::hdf5_err(path, Some("infos"), e))?,
        Err(_) => return Ok(out),
    };
    for name in bounded(names, path, "infos")? {
        let key = format!("infos/{name}");
        let Some(c) = column(file, path, &key)? else {
            continue;
        };
        let numeric = matches!(c.dtype, DType::F32 | DType::F64 | DType::I32 | DType::I64);
        let per_row = matches!(c.shape.as_slice(), [r] | [r, _] if *r as usize == n);
        if name == "qpos" || name == "qvel" {
            if !per_row {
                return Err(bad(&c, path, format!("expected ({n}, dim) rows, got {}", fmt_shape(&c.shape))));
            }
        } else if !(numeric && per_row) {
            continue; // other infos (strings, per-episode data) are not needed
        }
        out.push((name, c));
    }
    Ok(out)
}

/// Scalars of `metadata/*` (D4RL stores the behaviour policy's weights there too; arrays and
/// subgroups are skipped).
fn read_metadata(file: &File, path: &Path) -> Result<BTreeMap<String, MetaValue>> {
    let mut out = BTreeMap::new();
    let Ok(g) = file.group("metadata") else {
        return Ok(out);
    };
    let names = g.datasets().map_err(|e| hdf5_read::hdf5_err(path, Some("metadata"), e))?;
    for name in bounded(names, path, "metadata")? {
        let key = format!("metadata/{name}");
        let Some(c) = column(file, path, &key)? else {
            continue;
        };
        if !c.shape.is_empty() && c.shape != [1] {
            continue;
        }
        let err = |e| hdf5_read::hdf5_err(path, Some(&key), e);
        let value = match c.dtype {
            DType::String | DType::VariableLengthString => {
                c.ds.read_string().map_err(err)?.into_iter().next().map(MetaValue::Text)
            }
            DType::I8 | DType::I16 | DType::I32 | DType::I64 | DType::U8 | DType::U16 | DType::U32 => {
                c.ds.read_i64().map_err(err)?.first().map(|v| MetaValue::Int(*v))
            }
            DType::F32 | DType::F64 => c.ds.read_f64().map_err(err)?.first().map(|v| MetaValue::Float(*v)),
            _ => None,
        };
        if let Some(v) = value {
            out.insert(name, v);
        }
    }
    Ok(out)
}

/// Float width of a written file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    /// float32, as most D4RL files.
    F32,
    /// float64, as D4RL's medium-replay files.
    F64,
}

/// Writes `ds` in the D4RL layout, gzip-compressed in row chunks. Writes to a temporary name
/// and renames, so a crash never leaves a half-written file under `path`.
pub fn write(ds: &Dataset, path: &Path, precision: Precision) -> Result<()> {
    ds.validate(path)?;
    let n = ds.len() as u64;
    let chunk = (CHUNK_ROWS as u64).min(n);
    let hdf = |e: hdf5_pure::Error| hdf5_read::hdf5_err(path, None, e);
    let fmt = |e: hdf5_pure::FormatError| hdf5_read::hdf5_err(path, None, e.into());
    // h5py's bool: an int8 enum {FALSE: 0, TRUE: 1}.
    let bool_type =
        EnumTypeBuilder::with_base(make_i8_type()).value("FALSE", 0).value("TRUE", 1).build().map_err(fmt)?;

    let mut b = FileBuilder::new();
    let floats = |b: &mut hdf5_pure::DatasetBuilder, data: &[f32], shape: &[u64]| {
        match precision {
            Precision::F32 => b.with_f32_data(data),
            Precision::F64 => {
                let wide: Vec<f64> = data.iter().map(|v| f64::from(*v)).collect();
                b.with_f64_data(&wide)
            }
        };
        let mut chunks = shape.to_vec();
        chunks[0] = chunk;
        b.with_shape(shape).with_chunks(&chunks).with_deflate(GZIP_LEVEL);
    };
    let mat = |m: &Matrix| [n, m.cols as u64];
    floats(b.create_dataset("observations"), &ds.observations.data, &mat(&ds.observations));
    if let Some(m) = &ds.next_observations {
        floats(b.create_dataset("next_observations"), &m.data, &mat(m));
    }
    floats(b.create_dataset("actions"), &ds.actions.data, &mat(&ds.actions));
    if let Some(r) = &ds.rewards {
        floats(b.create_dataset("rewards"), r, &[n]);
    }
    for (key, flags) in [("terminals", &ds.terminals), ("timeouts", &ds.timeouts)] {
        let bytes: Vec<u8> = flags.iter().map(|&f| u8::from(f)).collect();
        b.create_dataset(key)
            .with_enum_u8_data(bool_type.clone(), &bytes)
            .with_shape(&[n])
            .with_chunks(&[chunk])
            .with_deflate(GZIP_LEVEL);
    }
    let mut infos: Vec<(&str, &Matrix)> = ds.infos.iter().map(|(k, m)| (k.as_str(), m)).collect();
    if let Some(m) = &ds.qpos {
        infos.push(("qpos", m));
    }
    if let Some(m) = &ds.qvel {
        infos.push(("qvel", m));
    }
    if !infos.is_empty() {
        let mut g = b.create_group("infos");
        for (name, m) in infos {
            // One value a row is (N,), as D4RL stores its per-row scalars (rewards).
            if m.cols == 1 {
                floats(g.create_dataset(name), &m.data, &[n]);
            } else {
                floats(g.create_dataset(name), &m.data, &mat(m));
            }
        }
        b.add_group(g.finish());
    }
    if !ds.metadata.is_empty() {
        let mut g = b.create_group("metadata");
        for (name, v) in &ds.metadata {
            let d = g.create_dataset(name);
            match v {
                MetaValue::Text(s) => {
                    d.with_ascii_strings(&[s.as_str()]).map_err(fmt)?.with_shape(&[]);
                }
                MetaValue::Int(i) => {
                    d.with_i64_data(&[*i]).with_shape(&[]);
                }
                MetaValue::Float(x) => {
                    d.with_f64_data(&[*x]).with_shape(&[]);
                }
            }
        }
        b.add_group(g.finish());
    }

    let tmp = path.with_extension("hdf5.partial");
    let written = b
        .write(&tmp)
        .map_err(hdf)
        .and_then(|()| std::fs::rename(&tmp, path).map_err(|source| Error::Io { path: path.into(), source }));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}
