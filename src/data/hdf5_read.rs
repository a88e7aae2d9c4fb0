//! Typed reads over `hdf5-pure` that turn every failure into a [`data::Error`](super::Error)
//! naming the file and the key. hdf5-pure converts numeric types silently (`read_f32` narrows
//! float64), so the dtype is checked here before each read (reference/hdf5.md, "Pitfalls").

use super::{Error, Result};
use hdf5_pure::{DType, Dataset, File};
use std::path::Path;

/// Opens an HDF5 file for on-demand reads, with a clear error for non-HDF5 files.
pub fn open(path: &Path) -> Result<File> {
    let meta = std::fs::metadata(path).map_err(|source| Error::Io { path: path.into(), source })?;
    if meta.is_dir() {
        return Err(Error::Invalid { path: path.into(), problem: "is a directory".into() });
    }
    match hdf5_pure::is_hdf5(path) {
        Ok(true) => {}
        Ok(false) => return Err(Error::NotHdf5 { path: path.into() }),
        Err(source) => {
            return Err(Error::Io { path: path.into(), source });
        }
    }
    File::open_streaming(path).map_err(|e| hdf5_err(path, None, e))
}

/// Wraps an hdf5-pure error.
pub fn hdf5_err(path: &Path, key: Option<&str>, e: hdf5_pure::Error) -> Error {
    Error::Hdf5 { path: path.into(), key: key.map(str::to_string), detail: e.to_string() }
}

/// A dataset's key, shape and dtype, read once.
pub struct Column {
    /// The HDF5 dataset.
    pub ds: Dataset,
    /// Its path in the file.
    pub key: String,
    /// Its shape.
    pub shape: Vec<u64>,
    /// Its element type.
    pub dtype: DType,
}

/// Looks up `key`; `Ok(None)` when absent.
pub fn column(file: &File, path: &Path, key: &str) -> Result<Option<Column>> {
    described(file.dataset(key), path, key)
}

/// Looks up member `name` of `group` (`key`: its path in the file, for messages); `Ok(None)`
/// when absent. A lookup from the root walks the root's links, which a file of many episode
/// groups makes a linear scan; from the episode's own group it is a few links.
pub fn member(group: &hdf5_pure::Group, path: &Path, key: &str, name: &str) -> Result<Option<Column>> {
    described(group.dataset(name), path, key)
}

fn described(
    found: std::result::Result<Dataset, hdf5_pure::Error>,
    path: &Path,
    key: &str,
) -> Result<Option<Column>> {
    check_cancelled(path)?;
    let ds = match found {
        Ok(ds) => ds,
        Err(hdf5_pure::Error::Format(hdf5_pure::FormatError::PathNotFound(_))) => return Ok(None),
        Err(e) => return Err(hdf5_err(path, Some(key), e)),
    };
    let shape = ds.shape().map_err(|e| hdf5_err(path, Some(key), e))?;
    let dtype = ds.dtype().map_err(|e| hdf5_err(path, Some(key), e))?;
    check_declared(path, key, &shape, &dtype)?;
    Ok(Some(Column { ds, key: key.to_string(), shape, dtype }))
}

/// The most rows an array may declare (D4RL's largest files have 2M).
pub const MAX_ROWS: u64 = 10_000_000;
/// The most values an array may declare (1 GiB as float32).
pub const MAX_VALUES: u64 = 1 << 28;
/// What deflate can compress at best (~1032:1), rounded up: an array cannot hold more bytes
/// than this many times the file's size (unwritten chunks read as zeros from nothing).
pub const MAX_EXPANSION: u64 = 1100;

/// The most bytes (as float32 in memory) one load may declare across all its arrays, unless
/// the caller sets another budget ([`with_total_budget`]).
pub const MAX_TOTAL_BYTES: u64 = 4 << 30;

thread_local! {
    /// This thread's current load: (bytes left, its whole budget). Every array a reader looks
    /// up is charged before it is read (the per-array limits alone let many arrays add up).
    static BUDGET: std::cell::Cell<Option<(u64, u64)>> = const { std::cell::Cell::new(None) };
}

/// Runs `read` (a whole load on this thread) with `bytes` as the total its arrays may
/// declare; a nested call keeps the outer budget.
pub fn with_total_budget<T>(bytes: u64, read: impl FnOnce() -> T) -> T {
    if BUDGET.with(|b| b.get()).is_some() {
        return read();
    }
    BUDGET.with(|b| b.set(Some((bytes, bytes))));
    struct Reset;
    impl Drop for Reset {
        fn drop(&mut self) {
            BUDGET.with(|b| b.set(None));
        }
    }
    let _reset = Reset;
    read()
}

thread_local! {
    /// This thread's current load's stop flag ([`with_stop`]).
    static STOP: std::cell::RefCell<Option<std::sync::Arc<std::sync::atomic::AtomicBool>>> =
        const { std::cell::RefCell::new(None) };
}

/// Runs `read` (a whole load on this thread) so that it stops, with [`Error::Cancelled`], at
/// the next array it looks up (or the next 64 episodes of a Minari file) once `stop` is set.
pub fn with_stop<T>(stop: std::sync::Arc<std::sync::atomic::AtomicBool>, read: impl FnOnce() -> T) -> T {
    STOP.with(|s| *s.borrow_mut() = Some(stop));
    struct Reset;
    impl Drop for Reset {
        fn drop(&mut self) {
            STOP.with(|s| *s.borrow_mut() = None);
        }
    }
    let _reset = Reset;
    read()
}

/// `Err(Cancelled)` once the current load's stop flag is set.
pub fn check_cancelled(path: &Path) -> Result<()> {
    let stopped =
        STOP.with(|s| s.borrow().as_ref().is_some_and(|f| f.load(std::sync::atomic::Ordering::Relaxed)));
    if stopped { Err(Error::Cancelled { path: path.into() }) } else { Ok(()) }
}

/// Charges `bytes` to the current load's budget.
fn charge(path: &Path, key: &str, bytes: u64) -> Result<()> {
    BUDGET.with(|b| {
        let Some((left, total)) = b.get() else { return Ok(()) };
        if bytes > left {
            return Err(Error::BadKey {
                path: path.into(),
                key: key.to_string(),
                problem: format!(
                    "takes the file's arrays past the {} MiB one dataset may take in memory",
                    total >> 20
                ),
            });
        }
        b.set(Some((left - bytes, total)));
        Ok(())
    })
}

/// Refuses, before anything is allocated, an array whose declared shape asks for more than
/// preflab reads or than the file can hold: a reader never trusts a size it is told.
fn check_declared(path: &Path, key: &str, shape: &[u64], dtype: &DType) -> Result<()> {
    let bad = |problem: String| Error::BadKey { path: path.into(), key: key.to_string(), problem };
    let shown = fmt_shape(shape);
    let values = shape
        .iter()
        .try_fold(1u64, |acc, d| acc.checked_mul(*d))
        .ok_or_else(|| bad(format!("shape {shown} overflows")))?;
    if shape.first().is_some_and(|&n| n > MAX_ROWS) {
        return Err(bad(format!("declares shape {shown}: more than the {MAX_ROWS} rows preflab reads")));
    }
    if values > MAX_VALUES {
        return Err(bad(format!(
            "declares shape {shown}: more than the {MAX_VALUES} values preflab reads per array"
        )));
    }
    let size = match dtype {
        DType::I8 | DType::U8 | DType::Enum(_) => 1,
        DType::I16 | DType::U16 => 2,
        DType::F32 | DType::I32 | DType::U32 => 4,
        _ => 8,
    };
    let file_len = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let room = file_len.saturating_mul(MAX_EXPANSION).saturating_add(1 << 16);
    if values.saturating_mul(size) > room {
        return Err(bad(format!(
            "declares shape {shown} ({} bytes), more than a {file_len}-byte file can hold even compressed",
            values.saturating_mul(size)
        )));
    }
    // Read as float32 (flags as one byte, but charged the same: an upper bound).
    charge(path, key, values.saturating_mul(4))
}

impl Column {
    fn bad(&self, path: &Path, problem: String) -> Error {
        Error::BadKey { path: path.into(), key: self.key.clone(), problem }
    }

    /// Rows and columns of a numeric array shaped `(N,)` (one column) or `(N, C)`.
    pub fn rows_cols(&self, path: &Path) -> Result<(usize, usize)> {
        match self.shape.as_slice() {
            [n] => Ok((*n as usize, 1)),
            [n, c] => Ok((*n as usize, *c as usize)),
            s => Err(self.bad(path, format!("expected shape (N,) or (N, C), got {}", fmt_shape(s)))),
        }
    }

    /// Reads a float array as f32 (float32 as is, float64 narrowed, integers converted).
    /// Refuses NaN and infinite values, naming the first row that holds one.
    pub fn read_f32(&self, path: &Path) -> Result<Vec<f32>> {
        let err = |e| hdf5_err(path, Some(&self.key), e);
        let data: Vec<f32> = match &self.dtype {
            DType::F32 => self.ds.read_f32().map_err(err)?,
            DType::F64 => self.ds.read_f64().map_err(err)?.into_iter().map(|v| v as f32).collect(),
            DType::I8
            | DType::I16
            | DType::I32
            | DType::I64
            | DType::U8
            | DType::U16
            | DType::U32
            | DType::U64 => self.ds.read_f64().map_err(err)?.into_iter().map(|v| v as f32).collect(),
            other => {
                return Err(self.bad(path, format!("expected a float array, got dtype {other}")));
            }
        };
        self.check_len(path, data.len())?;
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            let cols = self.rows_cols(path).map(|(_, c)| c).unwrap_or(1).max(1);
            let what = if data[i].is_nan() { "NaN" } else { "an infinite value" };
            return Err(self.bad(path, format!("row {} holds {what}", i / cols)));
        }
        Ok(data)
    }

    /// Reads a flag array (h5py bool enums, integers or floats) as bools.
    pub fn read_bool(&self, path: &Path) -> Result<Vec<bool>> {
        let err = |e| hdf5_err(path, Some(&self.key), e);
        let data: Vec<bool> = match &self.dtype {
            DType::Enum(_) | DType::U8 => {
                self.ds.read_u8().map_err(err)?.into_iter().map(|v| v != 0).collect()
            }
            DType::I8 => self.ds.read_i8().map_err(err)?.into_iter().map(|v| v != 0).collect(),
            DType::F32
            | DType::F64
            | DType::I16
            | DType::I32
            | DType::I64
            | DType::U16
            | DType::U32
            | DType::U64 => {
                let v = self.ds.read_f64().map_err(err)?;
                if let Some(i) = v.iter().position(|x| *x != 0.0 && *x != 1.0) {
                    return Err(self.bad(path, format!("row {i} holds {}, expected 0 or 1", v[i])));
                }
                v.into_iter().map(|x| x != 0.0).collect()
            }
            other => {
                return Err(self.bad(path, format!("expected a bool array, got dtype {other}")));
            }
        };
        self.check_len(path, data.len())?;
        Ok(data)
    }

    fn check_len(&self, path: &Path, got: usize) -> Result<()> {
        let want: u64 = self.shape.iter().product();
        if got as u64 != want {
            return Err(
                self.bad(path, format!("read {got} values, shape {} holds {want}", fmt_shape(&self.shape)))
            );
        }
        Ok(())
    }
}

/// `(a, b)` formatting of a shape.
pub fn fmt_shape(s: &[u64]) -> String {
    match s {
        [n] => format!("({n},)"),
        _ => format!("({})", s.iter().map(u64::to_string).collect::<Vec<_>>().join(", ")),
    }
}
