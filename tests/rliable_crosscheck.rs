//! The results' statistics against the `rliable` package (Agarwal et al. 2021) and scipy, on
//! the committed records (stale ones included: the estimators, not the records, are checked):
//! each method's IQM over the datasets, IQM(DTR) − IQM(X) and P(DTR > X) with their 95%
//! stratified bootstrap intervals, DTR's per-cell intervals, Welch's p of DTR against each
//! baseline and which verdicts survive Holm's correction. Points agree to 1e-9. Interval ends
//! come from different random streams, preflab's of 50 000 replicates and rliable's of 4000
//! (its P(improvement) runs scipy's Mann-Whitney per replicate: 50 000 take 8 minutes), whose
//! Monte Carlo error is about 1.3% of an interval's width: they agree within 6% of the width
//! plus 0.01 (0.02 for a probability, whose replicates move in steps of 1/54 here). Under
//! `CI=true` a missing rliable fails the test.

mod common;

use serde_json::Value;
use std::io::Write;
use std::process::{Command, Stdio};

fn close(what: &str, ours: &Value, theirs: &Value, width_tol: f64, floor: f64) {
    let f = |v: &Value, k: &str| v[k].as_f64().unwrap_or_else(|| panic!("{what}: no {k} in {v}"));
    let (p, q) = (f(ours, "point"), f(theirs, "point"));
    assert!((p - q).abs() < 1e-9, "{what}: point {p} against rliable's {q}");
    let width = f(theirs, "hi") - f(theirs, "lo");
    for end in ["lo", "hi"] {
        let (a, b) = (f(ours, end), f(theirs, end));
        assert!(
            (a - b).abs() <= width_tol * width + floor,
            "{what}: {end} {a} against rliable's {b} (width {width})"
        );
    }
}

#[test]
fn the_reports_statistics_are_rliables_on_the_committed_records() {
    if !common::python_has(
        &["rliable", "scipy", "numpy"],
        "the_reports_statistics_are_rliables_on_the_committed_records",
    ) {
        return;
    }
    let results = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("results");
    let report = common::preflab_ok(&[
        "bench",
        "report",
        "--json",
        "--include-stale",
        "--results",
        results.to_str().unwrap(),
    ]);
    let ours: Value = serde_json::from_str(&report).unwrap();
    let aggregates = ours["aggregates"].as_array().unwrap();
    assert!(!aggregates.is_empty(), "the committed records make no aggregate");
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/rliable_check.py");
    let mut child = Command::new(common::python())
        .arg(&script)
        .args(["--reps", "4000"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(report.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "rliable_check.py: {}", String::from_utf8_lossy(&out.stderr));
    let theirs: Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut checked = 0;
    for (a, t) in aggregates.iter().zip(theirs["aggregates"].as_array().unwrap()) {
        let steps = &a["steps"];
        for row in a["aggregate"]["methods"].as_array().unwrap() {
            let m = row[0].as_str().unwrap();
            close(&format!("{steps} steps: IQM of {m}"), &row[1], &t["iqm"][m], 0.06, 0.01);
            if m != "DTR" {
                close(&format!("{steps} steps: IQM(DTR) − IQM({m})"), &row[2], &t["diff"][m], 0.06, 0.01);
                close(&format!("{steps} steps: P(DTR > {m})"), &row[3], &t["p_improvement"][m], 0.06, 0.02);
            }
            checked += 1;
        }
        for (c, s) in a["comparisons"].as_array().unwrap().iter().zip(t["comparisons"].as_array().unwrap()) {
            let (p, q) = (c["welch"]["p"].as_f64().unwrap(), s["p"].as_f64().unwrap());
            assert!((p - q).abs() < 1e-9 * q.max(1e-300) + 1e-12, "{c}: Welch p {p} against scipy's {q}");
            let holds = c["verdict"] == "above" || c["verdict"] == "below";
            assert_eq!(holds, s["holds"].as_bool().unwrap(), "{c}: Holm's verdict against {s}");
            checked += 1;
        }
    }
    for t in theirs["cells"].as_array().unwrap() {
        let c = ours["cells"]
            .as_array()
            .unwrap()
            .iter()
            .find(|c| {
                ["dataset", "method", "steps", "split", "protocol", "suite"].iter().all(|k| c[*k] == t[*k])
            })
            .unwrap();
        let runs: Vec<f64> = c["scores"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let spread =
            runs.iter().cloned().fold(f64::MIN, f64::max) - runs.iter().cloned().fold(f64::MAX, f64::min);
        // A few seeds' bootstrap means are few values: allow 6% of the runs' spread.
        let (ci, rl) = (&c["interval"], &t["interval"]);
        for end in ["lo", "hi"] {
            let (a, b) = (ci[end].as_f64().unwrap(), rl[end].as_f64().unwrap());
            assert!(
                (a - b).abs() <= 0.03 * spread + 0.01,
                "{} {}: {end} {a} against rliable's {b}",
                t["dataset"],
                t["method"]
            );
        }
        checked += 1;
    }
    assert!(checked >= 20, "only {checked} numbers checked");
}
