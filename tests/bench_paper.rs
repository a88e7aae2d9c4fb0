//! `preflab bench paper --suite d4rl`: the paper's Table 1 from D4RL files and Uni-RLHF label
//! triples found by name. Here on stand-ins (`--generate`: a Hopper dataset generated through
//! Gymnasium in D4RL's layout under D4RL's file name, oracle labels written as a Uni-RLHF
//! triple), end to end and resumed; and the errors of a data folder that lacks what a task
//! needs; and the built-in suite through the same driver. Under `CI=true` a missing gymnasium
//! or mujoco fails the tests that need them.

mod common;

use serde_json::Value;
use std::path::Path;
use std::process::Command;

fn preflab(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_preflab")).args(args).output().expect("binary runs")
}

/// `bench paper --suite d4rl --data-dir DIR` with `extra`, which must fail: its stderr.
fn d4rl_error(dir: &str, extra: &[&str]) -> String {
    let mut args = vec!["bench", "paper", "--suite", "d4rl", "--data-dir", dir];
    args.extend_from_slice(extra);
    stderr_of(&args)
}

fn stderr_of(args: &[&str]) -> String {
    let out = preflab(args);
    assert!(!out.status.success(), "preflab {args:?} should fail");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn d4rl_suite_quick_runs_end_to_end_on_stand_ins_and_resumes() {
    if !common::python_has(&["gymnasium", "mujoco", "numpy"], "d4rl_suite_quick") {
        return;
    }
    let root = std::env::temp_dir().join(format!("preflab-bench-d4rl-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (data, out) = (root.join("d4rl"), root.join("bench"));
    let (data_s, out_s) = (data.to_str().unwrap(), out.to_str().unwrap());
    let args =
        ["bench", "paper", "--suite", "d4rl", "--quick", "--generate", "--data-dir", data_s, "--out", out_s];
    let mut with_json = args.to_vec();
    with_json.push("--json");
    let v: Value = serde_json::from_str(&common::preflab_ok(&with_json)).unwrap();

    // The stand-ins are laid out as the real downloads are.
    assert!(data.join("hopper_medium_replay-v2.hdf5").is_file());
    let labels = data.join("hopper-medium-replay-v2_human_labels");
    let mut names: Vec<String> = std::fs::read_dir(&labels)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names.len(), 3, "{names:?}");
    for (name, kind) in names.iter().zip(["human_label_", "indices_1_", "indices_2_"]) {
        assert!(
            name.starts_with(&format!("{kind}domain_mujoco_env_hopper-medium-replay-v2_num_200_len_25_")),
            "{name}"
        );
    }
    // The labels went through the Uni-RLHF importer into the reward.
    let imported =
        std::fs::read_to_string(out.join("hopper-medium-replay-v2/pipeline-d0-l0-r0/labels.jsonl")).unwrap();
    assert_eq!(imported.lines().count(), 200);
    assert!(out.join("hopper-medium-replay-v2/pipeline-d0-l0-r0/reward/config.json").is_file());

    // The four methods the paper reports, evaluated on gym:Hopper-v4, beside its numbers.
    let cells = v["cells"].as_array().unwrap();
    let methods: Vec<&str> = cells.iter().map(|c| c["method"].as_str().unwrap()).collect();
    assert_eq!(methods, ["Pb-IQL", "Pb-TD3BC", "Pb-DT", "DTR"]);
    for c in cells {
        assert_eq!(c["dataset"], "hopper-medium-replay-v2");
        let last = c["last"][0].as_f64().unwrap();
        // Hopper's normalized score: −20.27 → 0, so anything a policy can do lies above −1.
        assert!(last.is_finite() && last > -1.0 && last < 150.0, "{c}");
        assert_eq!(c["curves"][0].as_array().unwrap().len(), 2, "two evaluations: {c}");
    }
    assert_eq!(
        v["stand_ins"],
        serde_json::json!(["hopper-medium-replay-v2"]),
        "generated files are marked as such"
    );
    assert_eq!(v["paper"][0]["dataset"], "hopper-medium-replay-v2");
    assert_eq!(v["paper"][0]["scores"]["DTR"], 92.5);
    assert_eq!(v["paper"][0]["scores"]["Pb-IQL"], 87.1);
    let run: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("hopper-medium-replay-v2/test/steps/dtr-seed0/run.json")).unwrap(),
    )
    .unwrap();
    // Table D3's settings for hopper-medium-replay (η_max 3), under the quick network.
    assert_eq!(run["config"]["eta_max"], 3.0);
    assert_eq!(run["config"]["context_len"], 5);

    // A second run resumes: nothing is trained again, the table is the same.
    let t0 = std::time::Instant::now();
    let table = common::preflab_ok(&args);
    assert!(t0.elapsed().as_secs() < 30, "resuming took {:?}", t0.elapsed());
    let row = table.lines().find(|l| l.starts_with("hopper-medium-replay-v2")).expect(&table);
    assert!(row.contains("( 92.5)") && row.contains("( 87.1)"), "{row}");
    let dtr_last = cells[3]["last"][0].as_f64().unwrap();
    assert!(row.contains(&format!("{dtr_last:>6.1} ±")), "{row} vs {dtr_last}");
    assert!(table.contains("a smoke test, not a measurement"), "{table}");

    // An ablation's own setting wins over the task's: η_max = 0, not Table D3's 3.
    let mut ablation = args.to_vec();
    ablation.extend(["--methods", "DTR eta=0"]);
    common::preflab_ok(&ablation);
    let run: Value = serde_json::from_str(
        &std::fs::read_to_string(out.join("hopper-medium-replay-v2/test/steps/dtr-eta-0-seed0/run.json"))
            .unwrap(),
    )
    .unwrap();
    assert_eq!(run["config"]["eta_max"], 0.0);
    // Another budget in the same folder is refused, not reported as this one's.
    let full: Vec<&str> = args.iter().copied().filter(|x| *x != "--quick").collect();
    let err = String::from_utf8_lossy(&preflab(&full).stderr).into_owned();
    assert!(err.contains("was prepared from another dataset, label set or budget"), "{err}");
    // --generate keeps its labels beside its stand-ins, and never pairs a stand-in with labels
    // that index a real download.
    let err = String::from_utf8_lossy(&preflab(&[&args[..], &["--labels-dir", data_s]].concat()).stderr)
        .into_owned();
    assert!(err.contains("leave out --labels-dir"), "{err}");
    let lonely = root.join("lonely");
    let labels_only = lonely.join("hopper-medium-replay-v2_human_labels");
    std::fs::create_dir_all(&labels_only).unwrap();
    for e in std::fs::read_dir(&labels).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), labels_only.join(e.file_name())).unwrap();
    }
    let lonely_s = lonely.to_str().unwrap();
    let err = String::from_utf8_lossy(
        &preflab(&[
            "bench",
            "paper",
            "--suite",
            "d4rl",
            "--quick",
            "--generate",
            "--data-dir",
            lonely_s,
            "--out",
            out_s,
        ])
        .stderr,
    )
    .into_owned();
    assert!(err.contains("holds labels for hopper-medium-replay-v2 but not its dataset"), "{err}");

    // Another file under the same name is not resumed onto the old one's runs.
    let file = data.join("hopper_medium_replay-v2.hdf5");
    let mut bytes = std::fs::read(&file).unwrap();
    bytes.push(0);
    std::fs::write(&file, bytes).unwrap();
    let err = String::from_utf8_lossy(&preflab(&args).stderr).into_owned();
    assert!(err.contains("was prepared from another dataset, label set or budget"), "{err}");
    let _ = std::fs::remove_dir_all(&root);
}

#[test]
fn d4rl_suite_names_what_a_data_folder_lacks() {
    let root = std::env::temp_dir().join(format!("preflab-bench-d4rl-err-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let dir = root.to_str().unwrap();
    let err = stderr_of(&["bench", "paper", "--suite", "d4rl"]);
    assert!(err.contains("--suite d4rl needs --data-dir"), "{err}");
    let err = d4rl_error(dir, &[]);
    assert!(
        err.contains("no paper dataset with labels in") && err.contains("hopper_medium_replay-v2.hdf5"),
        "{err}"
    );
    let err = d4rl_error(dir, &["--datasets", "hopper-medium-v2"]);
    assert!(
        err.contains("hopper-medium-v2: no dataset in") && err.contains("hopper_medium-v2.hdf5"),
        "{err}"
    );
    let err = d4rl_error(dir, &["--datasets", "hopper-tiny-v2"]);
    assert!(err.contains("--datasets hopper-tiny-v2: one of walker2d-medium-v2"), "{err}");
    let err = stderr_of(&["bench", "paper", "--suite", "builtin", "--data-dir", dir]);
    assert!(err.contains("belong to --suite d4rl"), "{err}");
    // A file without its labels: named, with where they were looked for. (An empty file is
    // enough: the labels are looked for before anything reads it.)
    std::fs::write(root.join("hopper_medium-v2.hdf5"), b"").unwrap();
    let err = d4rl_error(dir, &["--datasets", "hopper-medium-v2"]);
    assert!(
        err.contains("hopper-medium-v2: no Uni-RLHF labels in")
            && err.contains(
                "hopper-medium-v2_human_labels/human_label_domain_mujoco_env_hopper-medium-v2_num_*"
            ),
        "{err}"
    );
    // The real Uni-RLHF labels next to a file that is not their dataset (a short pendulum
    // file under hopper's name): the importer's reason.
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/uni-rlhf-labels");
    assert!(shared.is_dir() || !common::under_ci(), "CI=true but {} is missing", shared.display());
    if shared.is_dir() {
        let fake = root.join("hopper_medium-v2.hdf5");
        std::fs::remove_file(&fake).unwrap();
        common::preflab_ok(&[
            "dataset",
            "generate",
            "--env",
            "pendulum",
            "--policy",
            "random",
            "--steps",
            "2000",
            "--out",
            fake.to_str().unwrap(),
        ]);
        let labels = shared.to_str().unwrap();
        let out = root.join("out");
        let err = d4rl_error(
            dir,
            &["--labels-dir", labels, "--datasets", "hopper-medium-v2", "--out", out.to_str().unwrap()],
        );
        assert!(
            err.contains("preparing hopper-medium-v2")
                && err.contains("run past the q-learning view's 1990 rows"),
            "{err}"
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}

/// The built-in suite through the same driver: both protocols, the wall-clock one giving a
/// method DTR's time at its own pace (so a faster method takes more steps).
#[test]
fn builtin_suite_quick_runs_both_protocols() {
    let out = std::env::temp_dir().join(format!("preflab-bench-builtin-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let text = common::preflab_ok(&[
        "bench",
        "paper",
        "--quick",
        "--datasets",
        "pendulum-replay",
        "--methods",
        "Pb-IQL,DTR",
        "--seeds",
        "1",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    let v: Value = serde_json::from_str(&text).unwrap();
    let cells = v["cells"].as_array().unwrap();
    let keys: Vec<(String, String)> = cells
        .iter()
        .map(|c| (c["protocol"].as_str().unwrap().into(), c["method"].as_str().unwrap().into()))
        .collect();
    let want: Vec<(String, String)> =
        [("steps", "Pb-IQL"), ("steps", "DTR"), ("wallclock", "Pb-IQL"), ("wallclock", "DTR")]
            .iter()
            .map(|(p, m)| (p.to_string(), m.to_string()))
            .collect();
    assert_eq!(keys, want);
    assert!(v["paper"].as_array().unwrap().is_empty(), "no paper numbers for built-in datasets");
    // The MLP is faster than DTR, so DTR's wall time buys it more than DTR's 60 steps.
    let iql_wall = &cells[2]["curves"][0];
    let last_step = iql_wall.as_array().unwrap().last().unwrap()[0].as_u64().unwrap();
    assert!(last_step > 60, "{iql_wall}");
    let _ = std::fs::remove_dir_all(&out);
}
