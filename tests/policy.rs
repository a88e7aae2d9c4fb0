//! Policy learning end to end through the CLI: a run killed with SIGKILL resumes and continues
//! the same loss curve; evaluation rollouts open in the `mcap` Python reader with the right
//! schemas, channels and counts; bundles load in the `safetensors` Python package and a NumPy
//! forward pass (scripts/bundle_forward.py) reproduces preflab's actions; bad input is refused.

mod common;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn preflab(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_preflab")).args(args).output().expect("binary runs")
}

fn ok(args: &[&str]) -> String {
    let out = preflab(args);
    assert!(out.status.success(), "preflab {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("preflab-policy-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small point-maze dataset with its ground-truth reward.
fn dataset(dir: &Path) -> String {
    let p = dir.join("ds.hdf5");
    let s = p.to_str().unwrap().to_string();
    ok(&[
        "dataset",
        "generate",
        "--env",
        "point-maze-umaze-dense",
        "--policy",
        "medium-replay",
        "--steps",
        "5000",
        "--seed",
        "0",
        "--out",
        &s,
    ]);
    s
}

const TINY: [&str; 16] = [
    "--set",
    "embed_dim=16",
    "--set",
    "n_layer=1",
    "--set",
    "n_head=2",
    "--set",
    "n_inner=32",
    "--set",
    "context_len=4",
    "--set",
    "batch_size=8",
    "--set",
    "critic_hidden=16",
    "--set",
    "critic_depth=2",
];

fn train_lines(run: &Path) -> Vec<Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|v| v["kind"] == "train")
        .collect()
}

#[test]
fn a_killed_run_resumes_on_the_same_loss_curve() {
    let dir = tmp("resume");
    let ds = dataset(&dir);
    let steps = "1500";
    let args = |out: &Path| -> Vec<String> {
        let mut a: Vec<String> =
            ["train", "--algo", "dtr", "--dataset", &ds, "--steps", steps, "--seed", "3"]
                .iter()
                .map(|s| s.to_string())
                .collect();
        a.extend(["--out".into(), out.display().to_string(), "--eval-every".into(), "0".into()]);
        a.extend(["--checkpoint-every".into(), "100".into(), "--log-every".into(), "1".into()]);
        a.extend(TINY.iter().map(|s| s.to_string()));
        a
    };
    let whole = dir.join("whole");
    let a = args(&whole);
    ok(&a.iter().map(String::as_str).collect::<Vec<_>>());

    let cut = dir.join("cut");
    let a = args(&cut);
    let mut child = Command::new(env!("CARGO_BIN_EXE_preflab")).args(&a).spawn().unwrap();
    let t0 = Instant::now();
    let state = cut.join("checkpoint/state.json");
    let killed_at = loop {
        let step = std::fs::read_to_string(&state)
            .ok()
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            .and_then(|v| v["step"].as_u64());
        if let Some(s) = step.filter(|s| *s >= 500) {
            child.kill().unwrap(); // SIGKILL on Unix
            child.wait().unwrap();
            break s;
        }
        assert!(child.try_wait().unwrap().is_none(), "the run finished before it could be killed");
        assert!(t0.elapsed() < Duration::from_secs(120), "no checkpoint after 2 minutes");
        std::thread::sleep(Duration::from_millis(5));
    };
    assert!(killed_at < 1500);
    let summary: Value =
        serde_json::from_str(&ok(
            &[a.iter().map(String::as_str).collect::<Vec<_>>(), vec!["--json"]].concat()
        ))
        .unwrap();
    let resumed = summary["resumed_from"].as_u64().expect("the second invocation resumed");
    assert!(resumed >= killed_at && resumed < 1500, "resumed from {resumed}, killed at {killed_at}");
    let (w, c) = (train_lines(&whole), train_lines(&cut));
    assert_eq!(w.len(), 1500);
    assert_eq!(c.len(), 1500, "every step logged once after the resume");
    for (x, y) in w.iter().zip(&c) {
        assert_eq!(x["step"], y["step"]);
        for k in ["bc", "q", "critic", "actor"] {
            let (a, b) = (x[k].as_f64().unwrap(), y[k].as_f64().unwrap());
            assert!((a - b).abs() <= 1e-6 * (1.0 + a.abs()), "step {}: {k} {a} vs {b}", x["step"]);
        }
    }
    // A different configuration on the same folder is refused, not mixed in.
    let mut other = a.clone();
    other.extend(["--set".into(), "lr=0.001".into()]);
    let out = preflab(&other.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("another configuration"));
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn mcap_rollouts_and_bundles_read_in_python() {
    let dir = tmp("mcap");
    let ds = dataset(&dir);
    let needs = ["mcap", "safetensors", "numpy"];
    if !common::python_has(&needs, "mcap_rollouts_and_bundles_read_in_python") {
        return;
    }
    // DTR twice: the paper's argmax, which the NumPy replay decides itself, and the code's
    // softmax draw, which it checks through the logged return-to-go token and Q.
    for (algo, selection) in [("dtr", "argmax"), ("dtr", "softmax"), ("td3bc", "")] {
        let run = dir.join(format!("run-{algo}{selection}"));
        let run_s = run.to_str().unwrap();
        let mut a = vec![
            "train",
            "--algo",
            algo,
            "--dataset",
            &ds,
            "--steps",
            "60",
            "--out",
            run_s,
            "--eval-every",
            "30",
            "--eval-episodes",
            "1",
        ];
        if algo == "dtr" {
            a.extend(TINY);
            a.extend(["--set", if selection == "argmax" { "selection=argmax" } else { "selection=softmax" }]);
        } else {
            a.extend(["--set", "hidden=32"]);
        }
        ok(&a);
        let mcap = dir.join(format!("mcap-{algo}{selection}"));
        let out: Value = serde_json::from_str(&ok(&[
            "eval",
            "--policy",
            run_s,
            "--env",
            "point-maze-umaze-dense",
            "--episodes",
            "2",
            "--seed",
            "5",
            "--mcap",
            mcap.to_str().unwrap(),
            "--json",
        ]))
        .unwrap();
        for k in ["return_mean", "return_std", "normalized_score_mean", "normalized_score_std"] {
            assert!(out[k].is_number(), "{k} in {out}");
        }
        assert_eq!(out["returns"].as_array().unwrap().len(), 2);
        assert_eq!(out["seeds"], serde_json::json!([5, 6]));
        let index: Value =
            serde_json::from_str(&std::fs::read_to_string(mcap.join("index.json")).unwrap()).unwrap();
        for ep in index["episodes"].as_array().unwrap() {
            let file = mcap.join(ep["file"].as_str().unwrap());
            let steps = ep["steps"].as_u64().unwrap();
            let code = format!(
                r#"
import json, sys
from mcap.reader import make_reader
with open({file:?}, "rb") as f:
    r = make_reader(f)
    summary = r.get_summary()
    schemas = sorted(s.name + ":" + s.encoding for s in summary.schemas.values())
    channels = sorted(c.topic + ":" + c.message_encoding for c in summary.channels.values())
    counts = {{summary.channels[k].topic: v for k, v in summary.statistics.channel_message_counts.items()}}
    meta = [dict(m.metadata) for m in r.iter_metadata()]
    times = [m.log_time for _, _, m in r.iter_messages()]
    steps = [json.loads(m.data) for _, _, m in r.iter_messages(topics=["/rollout/step"])]
print(json.dumps(dict(schemas=schemas, channels=channels, counts=counts, meta=meta, t0=min(times),
    ret=sum(s["reward"] for s in steps), keys=sorted(steps[0].keys()))))
"#
            );
            let out = Command::new(common::python()).args(["-c", &code]).output().unwrap();
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
            let got: Value = serde_json::from_slice(&out.stdout).unwrap();
            assert_eq!(
                got["schemas"],
                serde_json::json!(["preflab.Frame:jsonschema", "preflab.RolloutStep:jsonschema"])
            );
            assert_eq!(got["channels"], serde_json::json!(["/rollout/frame:json", "/rollout/step:json"]));
            assert_eq!(got["counts"]["/rollout/step"].as_u64().unwrap(), steps);
            assert_eq!(got["counts"]["/rollout/frame"].as_u64().unwrap(), steps + 1);
            assert_eq!(got["t0"], 0, "each episode's clock starts at 0");
            assert_eq!(got["meta"][0]["seed"], ep["seed"].to_string());
            assert_eq!(got["meta"][0]["episode"], ep["episode"].to_string());
            assert!((got["ret"].as_f64().unwrap() - ep["return"].as_f64().unwrap()).abs() < 1e-6);
            assert_eq!(
                got["keys"],
                serde_json::json!([
                    "action",
                    "observation",
                    "q",
                    "reward",
                    "rtg",
                    "t",
                    "terminated",
                    "truncated"
                ])
            );
        }
        // The bundle, outside preflab: safetensors + NumPy reproduce the logged actions.
        let first = mcap.join("episode-0000.mcap");
        let line = common::run_script(
            "bundle_forward.py",
            &["--bundle", &format!("{run_s}/policy"), "--mcap", first.to_str().unwrap()],
        );
        let r: Value = serde_json::from_str(line.trim()).unwrap();
        assert!(r["steps"].as_u64().unwrap() > 10, "{r}");
        assert!(
            r["max_abs_diff"].as_f64().unwrap() < 1e-5,
            "{algo} {selection}: NumPy and preflab disagree: {r}"
        );
    }
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn bad_training_input_gets_a_clear_error() {
    let dir = tmp("bad");
    let ds = dataset(&dir);
    let out = dir.join("run");
    let out_s = out.to_str().unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--set", "n_head=3"], "not a multiple of n_head"),
        (vec!["--set", "no_such_field=1"], "no such field"),
        (vec!["--set", "lr=-1"], "must be positive"),
        (vec!["--preset", "nope"], "unknown"),
        (vec!["--env", "pendulum"], "dimensions"),
    ];
    for (extra, want) in cases {
        let mut a = vec!["train", "--dataset", &ds, "--steps", "5", "--out", out_s];
        a.extend(extra.iter());
        let o = preflab(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{extra:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
    // Issue 23: sizes that each pass their own check but together ask for terabytes are
    // refused before anything is allocated, and a run whose losses blow up stops with an
    // error instead of finishing "done" on NaN.
    let huge: Vec<(&[&str], &str)> = vec![
        (&["--algo", "dtr", "--set", "batch_size=65536", "--set", "context_len=1000"], "GiB to train"),
        (&["--algo", "td3bc", "--set", "hidden=8192", "--set", "depth=32"], "GiB to train"),
        (
            &["--algo", "td3bc", "--set", "actor_lr=1e308", "--set", "critic_lr=1e308"],
            "training diverged at step",
        ),
    ];
    for (extra, want) in huge {
        let mut a = vec!["train", "--dataset", &ds, "--steps", "30", "--eval-every", "0", "--out", out_s];
        a.extend(extra.iter());
        let o = preflab(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{extra:?}: {err}");
        assert!(!err.contains("panicked"), "{err}");
        std::fs::remove_dir_all(&out).ok();
    }
    let o = preflab(&["eval", "--policy", dir.to_str().unwrap(), "--env", "pendulum"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("neither a policy bundle"));
    std::fs::remove_dir_all(dir).ok();
}

/// With no size flags, a run on a built-in environment on the CPU gets the `cpu` preset, and
/// the CLI says what will train and, after a few steps, how long it will take.
#[test]
fn the_default_network_is_cpu_sized_and_the_cli_says_how_long_it_will_take() {
    let dir = tmp("cpu-default");
    let ds = dataset(&dir);
    let run = dir.join("run");
    let out = preflab(&[
        "train",
        "--dataset",
        &ds,
        "--steps",
        "8",
        "--eval-every",
        "0",
        "--out",
        run.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("dtr: embed 64 x 2 layers, 2 heads, context 10, batch 64; 8 steps"), "{err}");
    assert!(err.contains("s a step here: 8 steps in all, about"), "{err}");
    let config: Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(config["config"]["embed_dim"], 64);
    assert_eq!(config["config"]["segmentation"], "episodes");
    // The paper's network is one flag away.
    let paper = dir.join("paper");
    let out = preflab(&[
        "train",
        "--dataset",
        &ds,
        "--steps",
        "1",
        "--eval-every",
        "0",
        "--preset",
        "episodes",
        "--out",
        paper.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("dtr: embed 256 x 4 layers"), "{err}");
    let _ = std::fs::remove_dir_all(dir);
}
