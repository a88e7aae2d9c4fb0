//! Cross-checks against the Python peers, run fresh: Gymnasium/MuJoCo traces with new random
//! states and actions, h5py- and minari-written files made now, and preflab-written files read
//! back by h5py. Needs `gymnasium mujoco h5py minari` (the `.ci/run` installs them); under
//! `CI=true` a missing package fails the test, elsewhere it prints SKIPPED and passes.

mod common;

use preflab::data::generate::{self, GenerateConfig, PolicyKind};
use preflab::data::{Dataset, d4rl};
use std::time::{SystemTime, UNIX_EPOCH};

/// A new seed each run (from the clock), or `PREFLAB_CROSSCHECK_SEED` to replay a failure:
/// the seed is printed either way.
fn fresh_seed() -> u64 {
    let s = match std::env::var("PREFLAB_CROSSCHECK_SEED") {
        Ok(v) => v.parse().expect("PREFLAB_CROSSCHECK_SEED: a whole number"),
        Err(_) => SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as u64 % 1_000_000,
    };
    eprintln!("fresh seed {s} (replay with PREFLAB_CROSSCHECK_SEED={s})");
    s
}

#[test]
fn fresh_gymnasium_and_mujoco_traces_match() {
    if !common::python_has(&["gymnasium", "mujoco", "numpy"], "fresh_gymnasium_and_mujoco_traces_match") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let seed = fresh_seed().to_string();
    common::run_script("golden_traces.py", &["--out", dir.path().to_str().unwrap(), "--seed", &seed]);
    for name in
        ["pendulum", "mountain-car", "point-maze-umaze", "point-maze-medium-dense", "point-maze-large"]
    {
        let r = common::replay(&dir.path().join(format!("{name}.json")), 1e-12);
        eprintln!("{name}: {} steps, max error {:.3e}", r.steps_compared, r.max_err);
        assert!(r.steps_compared > 20, "{name}: too few steps compared");
    }
}

#[test]
fn fresh_h5py_and_minari_files_load_with_the_right_counts() {
    if !common::python_has(
        &["gymnasium", "gymnasium_robotics", "mujoco", "h5py", "minari"],
        "fresh_h5py_and_minari_files_load",
    ) {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let seed = fresh_seed().to_string();
    common::run_script("make_fixtures.py", &["--out", dir.path().to_str().unwrap(), "--seed", &seed]);
    let text = std::fs::read_to_string(dir.path().join("manifest.json")).unwrap();
    let m: serde_json::Value = serde_json::from_str(&text).unwrap();
    for key in ["d4rl_f32", "d4rl_f64", "minari", "minari_dict"] {
        common::check_against_manifest(dir.path(), &m[key]);
    }
}

fn sum(v: &[f32]) -> f64 {
    v.iter().map(|x| f64::from(*x)).sum()
}

/// Every array preflab wrote, as h5py sees it: shape, gzip, row chunks, sum; flags as bools.
fn check_dump(ds: &Dataset, dump: &serde_json::Value, float_dtype: &str) {
    let n = ds.len() as u64;
    let check = |key: &str, cols: Option<usize>, s: Option<f64>| {
        let e = &dump[key];
        assert!(!e.is_null(), "h5py does not see {key}");
        let shape: Vec<u64> = e["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        let (want, chunks): (Vec<u64>, Vec<u64>) = match cols {
            Some(c) => (vec![n, c as u64], vec![n.min(8192), c as u64]),
            None => (vec![n], vec![n.min(8192)]),
        };
        assert_eq!(shape, want, "{key}: shape");
        assert_eq!(e["compression"], "gzip", "{key}: compression");
        assert_eq!(e["chunks"], serde_json::json!(chunks), "{key}: chunks");
        if let Some(s) = s {
            let got = e["sum"].as_f64().unwrap();
            assert!((got - s).abs() <= 1e-6 * s.abs().max(1.0), "{key}: h5py sum {got} vs {s}");
        }
    };
    let m = |x: &preflab::data::Matrix| (Some(x.cols), sum(&x.data));
    let mut arrays = vec![
        ("observations", m(&ds.observations)),
        ("next_observations", m(ds.next_observations.as_ref().unwrap())),
        ("actions", m(&ds.actions)),
        ("rewards", (None, sum(ds.rewards.as_ref().unwrap()))),
        ("infos/qpos", m(ds.qpos.as_ref().unwrap())),
        ("infos/qvel", m(ds.qvel.as_ref().unwrap())),
    ];
    for (k, x) in &ds.infos {
        arrays.push((Box::leak(format!("infos/{k}").into_boxed_str()), m(x)));
    }
    assert!(ds.infos.contains_key("goal"), "maze data carries infos/goal");
    for (key, (cols, s)) in arrays {
        check(key, cols, Some(s));
        assert_eq!(dump[key]["dtype"], float_dtype, "{key}: dtype");
    }
    for (key, flags) in [("terminals", &ds.terminals), ("timeouts", &ds.timeouts)] {
        check(key, None, None);
        assert_eq!(dump[key]["dtype"], "bool", "{key} must read as h5py bool");
        assert_eq!(dump[key]["sum"].as_u64().unwrap(), flags.iter().filter(|f| **f).count() as u64);
    }
    assert_eq!(dump["metadata/env"]["value"], "point-maze-medium");
    assert_eq!(dump["metadata/policy"]["value"], "medium-replay");
    assert_eq!(dump["metadata/seed"]["value"], 11);
}

#[test]
fn preflab_written_files_read_in_h5py() {
    if !common::python_has(&["h5py", "numpy"], "preflab_written_files_read_in_h5py") {
        return;
    }
    let cfg = GenerateConfig {
        env: "point-maze-medium".into(),
        policy: PolicyKind::MediumReplay,
        steps: 20_000,
        seed: 11,
    };
    let ds = generate::generate(&cfg, &mut |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for (name, p, dtype) in
        [("f32.hdf5", d4rl::Precision::F32, "float32"), ("f64.hdf5", d4rl::Precision::F64, "float64")]
    {
        let path = dir.path().join(name);
        d4rl::write(&ds, &path, p).unwrap();
        let out = common::run_script("h5_dump.py", &[path.to_str().unwrap()]);
        let dump: serde_json::Value = serde_json::from_str(&out).unwrap();
        check_dump(&ds, &dump, dtype);
    }
}

/// The benchmarks stay runnable: tiny sizes, a ratio against the Python reference printed.
#[test]
fn bench_commands_print_ratios_against_python() {
    if !common::python_has(&["gymnasium", "gymnasium_robotics", "h5py"], "bench_commands_print_ratios") {
        return;
    }
    let bin = env!("CARGO_BIN_EXE_preflab");
    let run = |args: &[&str]| -> serde_json::Value {
        let o = std::process::Command::new(bin).args(args).output().unwrap();
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let rows = run(&["bench", "envs", "--steps", "2000", "--python-steps", "300", "--json"]);
    assert_eq!(rows.as_array().unwrap().len(), 8);
    for r in rows.as_array().unwrap() {
        assert!(r["speedup"].as_f64().unwrap() > 0.0, "{r}");
    }
    let d = run(&["bench", "dataset", "--steps", "3000", "--repeat", "1", "--json"]);
    assert_eq!(d["transitions"], 3000);
    assert!(d["load_ratio_vs_h5py"].as_f64().unwrap() > 0.0);
}

/// preflab's exported Uni-RLHF pickles load in Python as the int64 arrays they hold, and a
/// pickle NumPy 2 writes (`numpy._core.multiarray`) reads in preflab.
#[test]
fn uni_rlhf_pickles_cross_numpy_both_ways() {
    if !common::python_has(&["numpy"], "uni_rlhf_pickles_cross_numpy_both_ways") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let values: Vec<i64> = (0..3000).map(|i| (i * 37 % 11) - 1).collect();
    let ours = dir.path().join("ours.pkl");
    std::fs::write(&ours, preflab::data::pickle::write_i64_array(&values)).unwrap();
    let theirs = dir.path().join("theirs.pkl");
    let code = format!(
        "import pickle, numpy as np\n\
         a = pickle.load(open({ours:?}, 'rb'))\n\
         assert a.dtype == np.int64 and a.shape == (3000,), (a.dtype, a.shape)\n\
         pickle.dump(np.asarray(a * 2, dtype=np.int64), open({theirs:?}, 'wb'), protocol=4)\n\
         print(int(a.sum()))",
        ours = ours.to_str().unwrap(),
        theirs = theirs.to_str().unwrap()
    );
    let out = std::process::Command::new(common::python()).args(["-c", &code]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let sum: i64 = String::from_utf8_lossy(&out.stdout).trim().parse().unwrap();
    assert_eq!(sum, values.iter().sum::<i64>());
    let bytes = std::fs::read(&theirs).unwrap();
    assert!(bytes.windows(22).any(|w| w == b"numpy._core.multiarray"), "NumPy 2 writes numpy._core");
    let back = preflab::data::pickle::read_ndarray(&bytes).unwrap().to_i64().unwrap();
    assert_eq!(back, values.iter().map(|v| v * 2).collect::<Vec<_>>());
}
