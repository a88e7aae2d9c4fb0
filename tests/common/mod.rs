//! Helpers shared by the integration tests: golden-trace replay, Python availability.
#![allow(dead_code)]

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
                env.reset(seed);
            }
            _ => panic!("case {ci} has neither state nor seed"),
        }
        assert_eq!(case.actions.len(), case.steps.len());
        for (t, (a, want)) in case.actions.iter().zip(&case.steps).enumerate() {
            if !want.free_space {
                break;
            }
            let got = env.step(a);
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
        assert!(!under_ci(), "{test}: CI=true but `{} -c \"{code}\"` fails; .ci/run must install it", python());
        eprintln!("SKIPPED {test}: Python lacks one of {modules:?} (pip install {})", modules.join(" "));
    }
    ok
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
