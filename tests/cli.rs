//! The CLI contracts of DESIGN.md, driven through the real binary: `env list`, `env rollout`,
//! `dataset generate`, `dataset info`, and clear non-zero exits (never a panic) on bad input.

mod common;

use std::process::{Command, Output};

fn preflab(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_preflab")).args(args).output().expect("binary runs")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A failure must be exit 1 with an `error:` line, not a panic (exit 101).
fn assert_clean_failure(o: &Output, words: &[&str]) {
    let err = stderr(o);
    assert_eq!(o.status.code(), Some(1), "expected exit 1, got {:?}: {err}", o.status);
    assert!(err.starts_with("error: "), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    for w in words {
        assert!(err.contains(w), "stderr lacks {w:?}: {err}");
    }
}

#[test]
fn env_list_json_describes_every_builtin_env() {
    let o = preflab(&["env", "list", "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let specs: Vec<serde_json::Value> =
        stdout(&o).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(specs.len(), 8);
    let maze = specs.iter().find(|s| s["name"] == "point-maze-large").unwrap();
    assert_eq!(maze["max_episode_steps"], 800);
    assert_eq!(maze["action_space"]["high"], serde_json::json!([1.0, 1.0]));
}

#[test]
fn env_rollout_reproduces_a_gymnasium_trace() {
    let text = std::fs::read_to_string(common::fixtures().join("traces/pendulum.json")).unwrap();
    let trace: serde_json::Value = serde_json::from_str(&text).unwrap();
    for case in trace["cases"].as_array().unwrap().iter().take(2) {
        let dir = tempfile::tempdir().unwrap();
        let actions = dir.path().join("a.json");
        std::fs::write(&actions, case["actions"].to_string()).unwrap();
        let state =
            case["state"].as_array().unwrap().iter().map(|v| v.to_string()).collect::<Vec<_>>().join(",");
        let o = preflab(&[
            "env",
            "rollout",
            "--env",
            "pendulum",
            "--state",
            &state,
            "--actions",
            actions.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let lines: Vec<serde_json::Value> =
            stdout(&o).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
        let want = case["steps"].as_array().unwrap();
        assert_eq!(lines.len(), want.len());
        for (g, w) in lines.iter().zip(want) {
            // The printed numbers round-trip: the float32 observations match exactly.
            assert_eq!(g["obs"], w["obs"]);
            assert!((g["reward"].as_f64().unwrap() - w["reward"].as_f64().unwrap()).abs() < 1e-12);
            assert_eq!(g["terminated"], w["terminated"]);
            assert_eq!(g["truncated"], w["truncated"]);
        }
        assert_eq!(lines.last().unwrap()["truncated"], true, "200-step limit");
    }
}

#[test]
fn env_rollout_with_seed_and_frames() {
    let dir = tempfile::tempdir().unwrap();
    let actions = dir.path().join("a.json");
    std::fs::write(&actions, "[[0.5, -0.5], [1, 1], [0, 0]]").unwrap();
    let o = preflab(&[
        "env",
        "rollout",
        "--env",
        "point-maze-umaze",
        "--seed",
        "3",
        "--actions",
        actions.to_str().unwrap(),
        "--frames",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> =
        stdout(&o).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 3);
    assert_eq!(lines[0]["obs"].as_array().unwrap().len(), 4);
    let shapes = lines[0]["frame"]["shapes"].as_array().unwrap();
    assert!(shapes.iter().any(|s| s["kind"] == "circle"));
    // Mountain car accepts a flat list for its 1-D actions.
    std::fs::write(&actions, "[1.0, -1.0, 0.25]").unwrap();
    let o = preflab(&[
        "env",
        "rollout",
        "--env",
        "mountain-car",
        "--state",
        "-0.5,0",
        "--actions",
        actions.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(stdout(&o).lines().count(), 3);
}

#[test]
fn env_rollout_bad_input_fails_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let actions = dir.path().join("a.json");
    std::fs::write(&actions, "[[0.1], [0.2]]").unwrap();
    let a = actions.to_str().unwrap();
    assert_clean_failure(
        &preflab(&["env", "rollout", "--env", "cartpole", "--seed", "0", "--actions", a]),
        &["unknown environment \"cartpole\"", "pendulum"],
    );
    assert_clean_failure(
        &preflab(&["env", "rollout", "--env", "pendulum", "--state", "1,2,3", "--actions", a]),
        &["state has 3 values, expected 2 (theta,theta_dot)"],
    );
    assert_clean_failure(
        &preflab(&["env", "rollout", "--env", "point-maze-umaze", "--state", "0,0,0,0", "--actions", a]),
        &["overlaps a wall"],
    );
    assert_clean_failure(
        &preflab(&["env", "rollout", "--env", "point-maze-umaze", "--state", "1,1,0,0", "--actions", a]),
        &["action 0: has 1 values, expected 2"],
    );
    assert_clean_failure(
        &preflab(&["env", "rollout", "--env", "pendulum", "--actions", a]),
        &["--state theta,theta_dot or --seed"],
    );
    std::fs::write(&actions, "[[0.1], [\"x\"]]").unwrap();
    assert_clean_failure(
        &preflab(&["env", "rollout", "--env", "pendulum", "--seed", "1", "--actions", a]),
        &["action 1 is not an array of 1 numbers"],
    );
    std::fs::write(&actions, "{oops").unwrap();
    assert_clean_failure(
        &preflab(&["env", "rollout", "--env", "pendulum", "--seed", "1", "--actions", a]),
        &["not valid JSON"],
    );
    let missing = dir.path().join("missing.json");
    assert_clean_failure(
        &preflab(&[
            "env",
            "rollout",
            "--env",
            "pendulum",
            "--seed",
            "1",
            "--actions",
            missing.to_str().unwrap(),
        ]),
        &["missing.json"],
    );
}

#[test]
fn dataset_generate_then_info_reports_design_fields() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("maze.hdf5");
    let o = preflab(&[
        "dataset",
        "generate",
        "--env",
        "point-maze-umaze",
        "--policy",
        "medium",
        "--steps",
        "3000",
        "--seed",
        "5",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(summary["transitions"], 3000);
    let o = preflab(&["dataset", "info", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let info: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    for k in [
        "format",
        "episodes",
        "transitions",
        "qlearning_rows",
        "obs_dim",
        "act_dim",
        "return_min",
        "return_mean",
        "return_max",
    ] {
        assert!(!info[k].is_null(), "info lacks {k}");
    }
    assert_eq!(info["format"], "d4rl");
    assert_eq!(info["transitions"], 3000);
    assert_eq!(info["obs_dim"], 4);
    assert_eq!(info["act_dim"], 2);
    assert_eq!(info["episodes"], 10, "3000 rows of 300-step episodes");
    assert_eq!(info["qlearning_rows"], 3000 - 10, "timeout rows and the last row are dropped");
    assert_eq!(info["return_mean"], summary["return_mean"]);
    assert_eq!(info["score_task"], "point-maze-umaze");
    assert_eq!(info["normalized_score_mean"], summary["normalized_score_mean"]);
    assert!(info["normalized_score_mean"].as_f64().unwrap() > 10.0, "medium is well above random");
}

#[test]
fn dataset_bad_input_fails_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.hdf5");
    std::fs::write(&junk, b"\x89HDF\r\n\x1a\n but then nothing").unwrap();
    assert_clean_failure(&preflab(&["dataset", "info", junk.to_str().unwrap()]), &["junk.hdf5"]);
    let text = dir.path().join("text.hdf5");
    std::fs::write(&text, "hello").unwrap();
    assert_clean_failure(
        &preflab(&["dataset", "info", text.to_str().unwrap()]),
        &["text.hdf5", "not an HDF5 file"],
    );
    let out = dir.path().join("x.hdf5");
    let o = out.to_str().unwrap();
    assert_clean_failure(
        &preflab(&[
            "dataset", "generate", "--env", "nope", "--policy", "random", "--steps", "10", "--out", o,
        ]),
        &["unknown environment"],
    );
    assert_clean_failure(
        &preflab(&[
            "dataset", "generate", "--env", "pendulum", "--policy", "random", "--steps", "0", "--out", o,
        ]),
        &["--steps must be at least 1"],
    );
    let o2 = dir.path().join("no/such/dir/x.hdf5");
    assert_clean_failure(
        &preflab(&[
            "dataset",
            "generate",
            "--env",
            "pendulum",
            "--policy",
            "random",
            "--steps",
            "10",
            "--out",
            o2.to_str().unwrap(),
        ]),
        &["x.hdf5"],
    );
}

/// `dataset generate --help` names every behaviour policy it takes (issue 25: `waypoints` was
/// missing from it).
#[test]
fn generate_help_names_every_policy() {
    let out = preflab(&["dataset", "generate", "--help"]);
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for p in preflab::data::generate::PolicyKind::ALL {
        assert!(help.contains(p.name()), "--help does not name {}: {help}", p.name());
    }
}
