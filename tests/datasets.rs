//! Dataset formats against real peers (committed files written by h5py and minari, see
//! `scripts/make_fixtures.py`), D4RL write/read round trips, and bad input.

mod common;

use hdf5_pure::FileBuilder;
use preflab::data::generate::{self, GenerateConfig, PolicyKind};
use preflab::data::{self, MetaValue, d4rl};
use std::path::{Path, PathBuf};

fn manifest() -> (PathBuf, serde_json::Value) {
    let dir = common::fixtures().join("datasets");
    let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    (dir, serde_json::from_str(&text).unwrap())
}

#[test]
fn h5py_written_d4rl_float32_file_loads_with_the_right_counts() {
    let (dir, m) = manifest();
    common::check_against_manifest(&dir, &m["d4rl_f32"]);
    let ds = data::load(&dir.join("d4rl_f32.hdf5")).unwrap();
    assert_eq!(ds.metadata.get("algorithm"), Some(&MetaValue::Text("SAC".into())));
    assert_eq!(ds.metadata.get("iteration"), Some(&MetaValue::Int(1_000_000)));
    assert_eq!(ds.qpos.as_ref().unwrap().cols, 6);
}

#[test]
fn normalized_scores_follow_minari_metadata_or_the_task_name() {
    let (dir, _) = manifest();
    let mut ds = data::load(&dir.join("d4rl_f32.hdf5")).unwrap();
    assert_eq!(ds.task.as_deref(), Some("d4rl_f32"), "a D4RL file's task is its file stem");
    assert_eq!(ds.info().normalized_score_mean, None, "no reference for an unknown task");
    ds.task = Some("hopper_medium-v2".into());
    let r = ds.info().return_mean.unwrap();
    let want = 100.0 * (r + 20.272305) / (3234.3 + 20.272305);
    assert!((ds.info().normalized_score_mean.unwrap() - want).abs() < 1e-9);
    ds.task = Some("D4RL/door/human-v2".into());
    assert_eq!(ds.info().score_task.as_deref(), Some("D4RL/door/human-v2"));
    assert!(ds.info().normalized_score_mean.is_some());
    ds.metadata.insert("ref_min_score".into(), MetaValue::Float(0.0));
    ds.metadata.insert("ref_max_score".into(), MetaValue::Float(2.0 * r));
    assert!((ds.info().normalized_score_mean.unwrap() - 50.0).abs() < 1e-9, "Minari's own references win");
}

#[test]
fn h5py_written_d4rl_float64_file_with_2d_rewards_loads() {
    let (dir, m) = manifest();
    common::check_against_manifest(&dir, &m["d4rl_f64"]);
    let a = data::load(&dir.join("d4rl_f32.hdf5")).unwrap();
    let b = data::load(&dir.join("d4rl_f64.hdf5")).unwrap();
    assert_eq!(a.rewards, b.rewards, "same data in both precisions");
}

#[test]
fn minari_written_dataset_loads_with_the_right_counts() {
    let (dir, m) = manifest();
    common::check_against_manifest(&dir, &m["minari"]);
    let ds = data::load(&dir.join("minari/test/pendulum/random-v0")).unwrap();
    assert!(
        matches!(&ds.source, data::SourceFormat::Minari { dataset_id: Some(id) } if id == "test/pendulum/random-v0")
    );
    let entry = &m["minari"];
    // next_observations[t] is observations[t+1] inside an episode, and the episode's own final
    // observation (Minari's T+1-th row) at its last step, not the next episode's first.
    let nx = ds.next_observations.as_ref().unwrap();
    assert_eq!(nx.row(0), ds.observations.row(1));
    let last = entry["first_episode_len"].as_u64().unwrap() as usize - 1;
    let want: Vec<f32> = entry["first_episode_last_next_obs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    assert_eq!(nx.row(last), want.as_slice());
    assert_ne!(nx.row(last), ds.observations.row(last + 1));
    // Episodes come in id order (episode_10 after episode_9, not after episode_1).
    let firsts = entry["episode_first_obs"].as_array().unwrap();
    assert_eq!(ds.episodes().len(), firsts.len());
    for (e, want) in ds.episodes().iter().zip(firsts) {
        let want: Vec<f32> = want.as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
        assert_eq!(ds.observations.row(e.start), want.as_slice(), "episode starting at row {}", e.start);
    }
    let sum: f64 = nx.data.iter().map(|v| f64::from(*v)).sum();
    assert!((sum - entry["next_obs_sum"].as_f64().unwrap()).abs() < 1e-3, "next_observations sum {sum}");
}

#[test]
fn minari_dict_observations_are_flattened_in_gymnasium_order() {
    let (dir, m) = manifest();
    let entry = &m["minari_dict"];
    common::check_against_manifest(&dir, entry);
    let ds = data::load(&dir.join(entry["path"].as_str().unwrap())).unwrap();
    let want: Vec<f32> =
        entry["first_obs_flat"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap() as f32).collect();
    assert_eq!(ds.observations.row(0), want.as_slice());
    assert_eq!(
        ds.metadata.get("observation_keys"),
        Some(&MetaValue::Text(entry["observation_keys"].as_str().unwrap().into()))
    );
}

#[test]
fn d4rl_write_then_read_is_lossless_in_both_precisions() {
    let cfg =
        GenerateConfig { env: "point-maze-umaze".into(), policy: PolicyKind::Medium, steps: 1500, seed: 3 };
    let ds = generate::generate(&cfg, &mut |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (name, p) in [("f32.hdf5", d4rl::Precision::F32), ("f64.hdf5", d4rl::Precision::F64)] {
        let path = dir.path().join(name);
        d4rl::write(&ds, &path, p).unwrap();
        let back = d4rl::read(&path).unwrap();
        assert_eq!(back.observations, ds.observations);
        assert_eq!(back.next_observations, ds.next_observations);
        assert_eq!(back.actions, ds.actions);
        assert_eq!(back.rewards, ds.rewards);
        assert_eq!(back.terminals, ds.terminals);
        assert_eq!(back.timeouts, ds.timeouts);
        assert_eq!(back.qpos, ds.qpos);
        assert_eq!(back.qvel, ds.qvel);
        assert_eq!(back.infos, ds.infos);
        assert_eq!(back.metadata, ds.metadata);
        assert_eq!(back.info().float64, p == d4rl::Precision::F64);
    }
}

// ---- bad input: one clear error naming the file, the key and the problem; never a panic ----

fn err_of(path: &Path) -> String {
    match data::load(path) {
        Ok(_) => panic!("{} loaded but should not have", path.display()),
        Err(e) => e.to_string(),
    }
}

/// A D4RL-like file built with hdf5-pure, with one thing changed by `tweak`.
fn write_variant(path: &Path, tweak: &str) {
    let n = 10usize;
    let mut obs: Vec<f32> = (0..n * 3).map(|i| i as f32).collect();
    if tweak == "nan" {
        obs[3 * 7 + 1] = f32::NAN;
    }
    let mut b = FileBuilder::new();
    if tweak == "obs-1d" {
        b.create_dataset("observations").with_f32_data(&obs[..n]).with_shape(&[n as u64]);
    } else {
        b.create_dataset("observations").with_f32_data(&obs).with_shape(&[n as u64, 3]);
    }
    let act_rows = if tweak == "short-actions" { n - 2 } else { n };
    if tweak != "no-actions" {
        b.create_dataset("actions").with_f32_data(&vec![0.5; act_rows * 2]).with_shape(&[act_rows as u64, 2]);
    }
    let rshape: Vec<u64> = if tweak == "rewards-2col" { vec![n as u64 / 2, 2] } else { vec![n as u64] };
    b.create_dataset("rewards").with_f32_data(&vec![1.0; n]).with_shape(&rshape);
    b.create_dataset("terminals").with_f32_data(&vec![0.0; n]).with_shape(&[n as u64]);
    b.create_dataset("timeouts").with_f32_data(&vec![0.0; n]).with_shape(&[n as u64]);
    b.write(path).unwrap();
}

#[test]
fn well_formed_variant_loads() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ok.hdf5");
    write_variant(&p, "none");
    assert_eq!(data::load(&p).unwrap().len(), 10);
}

#[test]
fn nan_holding_file_is_refused_with_key_and_row() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("nan.hdf5");
    write_variant(&p, "nan");
    let e = err_of(&p);
    assert!(
        e.contains("nan.hdf5") && e.contains("\"observations\"") && e.contains("row 7") && e.contains("NaN"),
        "{e}"
    );
}

#[test]
fn wrong_shaped_files_are_refused_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    for (tweak, key, words) in [
        ("obs-1d", "observations", "expected shape (N, dim), got (10,)"),
        ("short-actions", "actions", "has 8 rows, observations has 10"),
        ("rewards-2col", "rewards", "expected shape (10,) or (10, 1), got (5, 2)"),
        ("no-actions", "actions", "missing key"),
    ] {
        let p = dir.path().join(format!("{tweak}.hdf5"));
        write_variant(&p, tweak);
        let e = err_of(&p);
        assert!(e.contains(&format!("{tweak}.hdf5")) && e.contains(key) && e.contains(words), "{tweak}: {e}");
    }
}

#[test]
fn truncated_file_is_refused() {
    let (dir, _) = manifest();
    let bytes = std::fs::read(dir.join("d4rl_f32.hdf5")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    for frac in [0.5, 0.9, 0.1] {
        let p = tmp.path().join(format!("cut{frac}.hdf5"));
        std::fs::write(&p, &bytes[..(bytes.len() as f64 * frac) as usize]).unwrap();
        let e = err_of(&p);
        assert!(e.contains(&format!("cut{frac}.hdf5")), "{e}");
    }
    // Cut inside the superblock: not even the signature survives intact.
    let p = tmp.path().join("cut4.hdf5");
    std::fs::write(&p, &bytes[..4]).unwrap();
    assert!(err_of(&p).contains("cut4.hdf5"));
}

#[test]
fn non_hdf5_file_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("notes.hdf5");
    std::fs::write(&p, "this is a text file, not HDF5\n").unwrap();
    let e = err_of(&p);
    assert!(e.contains("notes.hdf5") && e.contains("not an HDF5 file"), "{e}");
    let e = err_of(&tmp.path().join("absent.hdf5"));
    assert!(e.contains("absent.hdf5") && e.contains("No such file"), "{e}");
}

/// A one-episode Minari-style file with `terminations` and `actions` shaped as given.
fn write_minari_variant(dir: &Path, term_shape: &[u64], act_cols: u64) {
    let data = dir.join("data");
    std::fs::create_dir_all(&data).unwrap();
    let t = 5u64;
    let mut b = FileBuilder::new();
    let mut g = b.create_group("episode_0");
    g.create_dataset("observations").with_f64_data(&[0.5; 6 * 3]).with_shape(&[t + 1, 3]);
    g.create_dataset("actions").with_f32_data(&vec![0.1; (t * act_cols) as usize]).with_shape(&[t, act_cols]);
    g.create_dataset("rewards").with_f64_data(&[1.0; 5]).with_shape(&[t]);
    let n: u64 = term_shape.iter().product();
    g.create_dataset("terminations").with_f64_data(&vec![0.0; n as usize]).with_shape(term_shape);
    g.create_dataset("truncations").with_f64_data(&[0.0; 5]).with_shape(&[t]);
    b.add_group(g.finish());
    b.write(data.join("main_data.hdf5")).unwrap();
}

#[test]
fn malformed_minari_arrays_are_refused_not_panicked_on() {
    let tmp = tempfile::tempdir().unwrap();
    let ok = tmp.path().join("ok");
    write_minari_variant(&ok, &[5], 2);
    assert_eq!(data::load(&ok).unwrap().len(), 5);
    let zero_cols = tmp.path().join("flags");
    write_minari_variant(&zero_cols, &[5, 0], 2);
    let e = err_of(&zero_cols);
    assert!(e.contains("episode_0/terminations") && e.contains("expected shape (5,), got (5, 0)"), "{e}");
    let no_width = tmp.path().join("actions");
    write_minari_variant(&no_width, &[5], 0);
    let e = err_of(&no_width);
    assert!(e.contains("episode_0/actions") && e.contains("zero width"), "{e}");
}

#[test]
fn minari_directory_without_data_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let e = err_of(tmp.path());
    assert!(e.contains("main_data.hdf5"), "{e}");
}

/// Files that declare more than they hold (h5py writes them in a few KB): a (2^40, 4) array
/// with no chunk stored, and a gzip-chunked (150M, 4) array of zeros with no chunk written
/// (read back as its fill value). Each is refused by its declared shape, before anything is
/// allocated, naming the key and the limit; a 400-row file written the same way loads.
#[test]
fn files_that_declare_more_than_they_hold_are_refused_before_reading() {
    if !common::python_has(&["h5py", "numpy"], "declared-size bombs") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let code = r#"
import sys, h5py, numpy as np
out = sys.argv[1]
def common(f, n):
    f.create_dataset("actions", data=np.zeros((n, 2), "f4"))
    f.create_dataset("rewards", data=np.zeros(n, "f4"))
    f.create_dataset("terminals", data=np.zeros(n, bool))
    f.create_dataset("timeouts", data=np.zeros(n, bool))
with h5py.File(out + "/huge.hdf5", "w") as f:
    f.create_dataset("observations", shape=(2**40, 4), dtype="f4")
    common(f, 10)
with h5py.File(out + "/bomb.hdf5", "w") as f:
    f.create_dataset("observations", shape=(150_000_000, 4), dtype="f4", chunks=(65536, 4), compression="gzip")
    common(f, 10)
with h5py.File(out + "/ok.hdf5", "w") as f:
    f.create_dataset("observations", data=np.zeros((400, 4), "f4"), chunks=(64, 4), compression="gzip")
    common(f, 400)
"#;
    let st =
        std::process::Command::new(common::python()).args(["-c", code]).arg(dir.path()).status().unwrap();
    assert!(st.success());
    for (file, want) in [("huge.hdf5", "1099511627776"), ("bomb.hdf5", "150000000")] {
        let path = dir.path().join(file);
        assert!(std::fs::metadata(&path).unwrap().len() < 100_000, "{file} is small");
        let t = std::time::Instant::now();
        let e = err_of(&path);
        assert!(t.elapsed() < std::time::Duration::from_secs(2), "{file}: refused at once, not read");
        assert!(e.contains("observations") && e.contains(want), "{file}: {e}");
        assert!(e.contains("10000000 rows"), "the limit is named: {e}");
    }
    assert_eq!(data::load(&dir.path().join("ok.hdf5")).unwrap().len(), 400);
}

/// Issue 23: per-array limits did not bound the total (three (1M, 256) float32 arrays with no
/// chunk written, 1.1 MB on disk, took 3 GB), and an `infos` group of thousands of datasets
/// took minutes. Both are refused at once, naming the limit.
#[test]
fn the_total_a_file_declares_and_its_dataset_count_are_bounded() {
    if !common::python_has(&["h5py", "numpy"], "total-size and many-datasets files") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let code = r#"
import sys, h5py, numpy as np
out = sys.argv[1]
n = 1_000_000
with h5py.File(out + "/wide.hdf5", "w") as f:
    for k in ["observations", "next_observations", "infos/qpos"]:
        f.create_dataset(k, shape=(n, 256), dtype="f4", chunks=(1024, 256), compression="gzip")
    f.create_dataset("actions", shape=(n, 2), dtype="f4", chunks=(65536, 2), compression="gzip")
    for k in ["rewards", "terminals", "timeouts"]:
        f.create_dataset(k, shape=(n,), dtype="f4" if k == "rewards" else bool, chunks=(65536,), compression="gzip")
    # 1.2 MB of noise, so that each array alone passes the file-size check (as the issue's did).
    f.create_dataset("pad", data=np.random.default_rng(0).random(300_000, dtype="f4"))
with h5py.File(out + "/many.hdf5", "w") as f:
    f.create_dataset("observations", data=np.zeros((10, 4), "f4"))
    f.create_dataset("actions", data=np.zeros((10, 2), "f4"))
    f.create_dataset("rewards", data=np.zeros(10, "f4"))
    f.create_dataset("terminals", data=np.zeros(10, bool))
    f.create_dataset("timeouts", data=np.zeros(10, bool))
    for i in range(5000):
        f.create_dataset(f"infos/x{i}", data=np.zeros(10, "f4"))
"#;
    let st =
        std::process::Command::new(common::python()).args(["-c", code]).arg(dir.path()).status().unwrap();
    assert!(st.success());
    let wide = dir.path().join("wide.hdf5");
    assert!(std::fs::metadata(&wide).unwrap().len() < 5_000_000, "the file is small");
    let t = std::time::Instant::now();
    let e = data::load_within(&wide, 2 << 30).unwrap_err().to_string();
    assert!(t.elapsed() < std::time::Duration::from_secs(5), "refused at once, not read: {:?}", t.elapsed());
    assert!(e.contains("2048 MiB one dataset may take"), "{e}");
    let many = dir.path().join("many.hdf5");
    let t = std::time::Instant::now();
    let e = data::load(&many).unwrap_err().to_string();
    assert!(t.elapsed() < std::time::Duration::from_secs(10), "{:?}", t.elapsed());
    assert!(e.contains("infos") && e.contains("holds 5000 datasets, more than the 256"), "{e}");
}

/// Issue 37: a cancel or a shutdown during a read was acknowledged and ignored until the
/// read ended (50 s on a 2000-episode Minari file). A load whose stop flag is set stops at its
/// next array with a named error; the same load unstopped reads every episode.
#[test]
fn a_stopped_load_ends_with_a_named_error_and_an_unstopped_one_reads_all() {
    use std::sync::Arc;
    use std::sync::atomic::AtomicBool;
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("many/data");
    std::fs::create_dir_all(&data).unwrap();
    let mut b = FileBuilder::new();
    for e in 0..200 {
        let mut g = b.create_group(&format!("episode_{e}"));
        g.create_dataset("observations").with_f64_data(&[0.5; 2 * 3]).with_shape(&[2, 3]);
        g.create_dataset("actions").with_f32_data(&[0.1; 2]).with_shape(&[1, 2]);
        g.create_dataset("rewards").with_f64_data(&[1.0]).with_shape(&[1]);
        g.create_dataset("terminations").with_f64_data(&[0.0]).with_shape(&[1]);
        g.create_dataset("truncations").with_f64_data(&[1.0]).with_shape(&[1]);
        b.add_group(g.finish());
    }
    b.write(data.join("main_data.hdf5")).unwrap();
    let dir = tmp.path().join("many");
    let stopped = data::load_until(&dir, data::MAX_TOTAL_BYTES, Arc::new(AtomicBool::new(true)));
    let e = stopped.expect_err("a set stop flag stops the read").to_string();
    assert!(e.contains("main_data.hdf5") && e.contains("stopped before it finished"), "{e}");
    let ds = data::load_until(&dir, data::MAX_TOTAL_BYTES, Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!((ds.len(), ds.episodes().len()), (200, 200));
}
