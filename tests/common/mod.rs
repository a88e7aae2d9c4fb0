//! Helpers shared by the integration tests: golden-trace replay, Python availability.
#![allow(dead_code)]

pub mod app;
pub mod http;

use preflab::envs;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::process::Command;

/// One recorded step.
#[derive(Deserialize)]
pub struct TraceStep {
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    /// Point maze: the reference ball was clear of every wall after this step.
    #[serde(default = "yes")]
    pub free_space: bool,
}

fn yes() -> bool {
    true
}

/// One recorded episode.
#[derive(Deserialize)]
pub struct TraceCase {
    pub state: Option<Vec<f64>>,
    pub seed: Option<u64>,
    pub actions: Vec<Vec<f64>>,
    pub steps: Vec<TraceStep>,
}

/// A trace file of `scripts/golden_traces.py`.
#[derive(Deserialize)]
pub struct Trace {
    pub env: String,
    pub reference: String,
    pub cases: Vec<TraceCase>,
}

/// What a replay found.
#[derive(Debug, Default)]
pub struct Replay {
    pub steps_compared: usize,
    pub max_err: f64,
    /// Steps at which the reference reported `terminated`.
    pub terminations: usize,
}

/// Replays every case of `path` in preflab's env; panics on the first mismatch beyond `tol`.
/// Point-maze steps are compared until the reference ball first comes near a wall.
pub fn replay(path: &Path, tol: f64) -> Replay {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let trace: Trace = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut out = Replay::default();
    for (ci, case) in trace.cases.iter().enumerate() {
        let mut env = envs::make(&trace.env).unwrap();
        match (&case.state, case.seed) {
            (Some(s), _) => {
                env.reset_to(s).unwrap();
            }
            (None, Some(seed)) => {
                env.reset(seed).unwrap();
            }
            _ => panic!("case {ci} has neither state nor seed"),
        }
        assert_eq!(case.actions.len(), case.steps.len());
        for (t, (a, want)) in case.actions.iter().zip(&case.steps).enumerate() {
            if !want.free_space {
                break;
            }
            let got = env.step(a).unwrap();
            let at = || format!("{} ({}) case {ci} step {t}", trace.env, trace.reference);
            assert_eq!(got.obs.len(), want.obs.len(), "{}", at());
            for (g, w) in got.obs.iter().zip(&want.obs) {
                let e = (g - w).abs();
                out.max_err = out.max_err.max(e);
                assert!(e <= tol, "{}: obs {:?} vs reference {:?}", at(), got.obs, want.obs);
            }
            let e = (got.reward - want.reward).abs();
            out.max_err = out.max_err.max(e);
            assert!(e <= tol, "{}: reward {} vs reference {}", at(), got.reward, want.reward);
            assert_eq!(got.terminated, want.terminated, "{}: terminated", at());
            assert_eq!(got.truncated, want.truncated, "{}: truncated", at());
            out.steps_compared += 1;
            out.terminations += usize::from(want.terminated);
        }
    }
    out
}

/// The committed fixtures folder.
pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

/// Whether CI asked for every test to run (`CI=true`).
pub fn under_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true" || v == "1")
}

/// The Python interpreter to use (`PREFLAB_PYTHON`, else `python3`).
pub fn python() -> String {
    std::env::var("PREFLAB_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// Whether Python can import all `modules`. Under CI a missing module fails the test instead
/// of skipping it; elsewhere the test prints why it skipped and passes.
pub fn python_has(modules: &[&str], test: &str) -> bool {
    let code = format!("import {}", modules.join(", "));
    let ok = Command::new(python()).args(["-c", &code]).output().is_ok_and(|o| o.status.success());
    if !ok {
        assert!(
            !under_ci(),
            "{test}: CI=true but `{} -c \"{code}\"` fails; .ci/run must install it",
            python()
        );
        eprintln!("SKIPPED {test}: Python lacks one of {modules:?} (pip install {})", modules.join(" "));
    }
    ok
}

/// Runs the preflab binary; panics with its stderr unless it succeeds; returns its stdout.
pub fn preflab_ok(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_preflab")).args(args).output().expect("binary runs");
    assert!(out.status.success(), "preflab {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).expect("UTF-8 output")
}

/// Runs a Python script from `scripts/`, panicking with its stderr on failure.
pub fn run_script(script: &str, args: &[&str]) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts").join(script);
    let out = Command::new(python()).arg(&path).args(args).output().expect("python runs");
    assert!(
        out.status.success(),
        "{script} {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Checks a dataset loaded by preflab against one entry of `make_fixtures.py`'s manifest.
pub fn check_against_manifest(dir: &Path, entry: &serde_json::Value) {
    let path = dir.join(entry["path"].as_str().unwrap());
    let ds = preflab::data::load(&path).unwrap_or_else(|e| panic!("{e}"));
    let info = ds.info();
    let want = |k: &str| entry[k].as_u64().unwrap_or_else(|| panic!("manifest lacks {k}")) as usize;
    let name = path.display().to_string();
    assert_eq!(info.transitions, want("transitions"), "{name}: transitions");
    assert_eq!(info.episodes, want("episodes"), "{name}: episodes");
    assert_eq!(info.qlearning_rows, want("qlearning_rows"), "{name}: qlearning rows");
    assert_eq!(info.obs_dim, want("obs_dim"), "{name}: obs_dim");
    assert_eq!(info.act_dim, want("act_dim"), "{name}: act_dim");
    for k in ["return_min", "return_mean", "return_max"] {
        let got = match k {
            "return_min" => info.return_min,
            "return_mean" => info.return_mean,
            _ => info.return_max,
        }
        .unwrap();
        let w = entry[k].as_f64().unwrap();
        assert!((got - w).abs() <= 1e-4 * w.abs().max(1.0), "{name}: {k} {got} vs {w}");
    }
    if let Some(t) = entry.get("terminal_episodes") {
        assert_eq!(info.terminal_episodes as u64, t.as_u64().unwrap(), "{name}: terminal episodes");
        assert_eq!(info.timeout_episodes as u64, entry["timeout_episodes"].as_u64().unwrap());
    }
    if let Some(f) = entry.get("float64") {
        assert_eq!(info.float64, f.as_bool().unwrap(), "{name}: float64");
        assert!(info.has_qpos, "{name}: infos/qpos and infos/qvel");
    }
    if let Some(first) = entry.get("first_obs") {
        for (g, w) in ds.observations.row(0).iter().zip(first.as_array().unwrap()) {
            assert!((f64::from(*g) - w.as_f64().unwrap()).abs() < 1e-6, "{name}: first observation");
        }
        let sum: f64 = ds.observations.data.iter().map(|v| f64::from(*v)).sum();
        let w = entry["obs_sum"].as_f64().unwrap();
        assert!((sum - w).abs() < 1e-3, "{name}: observation sum {sum} vs {w}");
    }
}

/// Chromium for the browser tests (`CHROMIUM`, else Debian's), with node and
/// web/node_modules; under CI their absence fails the test, elsewhere it skips.
pub fn chromium() -> Option<String> {
    let path = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    let web = Path::new(env!("CARGO_MANIFEST_DIR")).join("web/node_modules/playwright-core");
    let node = Command::new("node").arg("--version").output().is_ok_and(|o| o.status.success());
    let ok = Path::new(&path).exists() && web.exists() && node;
    if !ok {
        let why = format!("needs node, {path} and web/node_modules (cd web && npm ci)");
        if std::env::var("CI").as_deref() == Ok("true") {
            panic!("the browser test {why}");
        }
        eprintln!("SKIPPED the browser test: it {why}");
        return None;
    }
    Some(path)
}
