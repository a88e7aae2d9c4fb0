//! Preference labels against the real Uni-RLHF crowd labels (`../shared/data/uni-rlhf-labels`):
//! import onto a dataset whose q-learning view differs from its raw rows, export back to equal
//! pickles, the importer's refusals, scripted teachers and their determinism.

mod common;

use preflab::data::labels::{self, LabelCounts, Segment};
use preflab::data::{Dataset, Matrix, pickle, uni_rlhf};
use std::path::{Path, PathBuf};

/// The project's shared folder sits beside the checkout (as on CI); `PREFLAB_SHARED` overrides.
fn real_labels() -> PathBuf {
    let shared = std::env::var("PREFLAB_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|_| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"));
    let p = shared.join("data/uni-rlhf-labels");
    assert!(
        p.is_dir(),
        "{} is missing: the real Uni-RLHF labels ship in the project's shared folder",
        p.display()
    );
    p
}

fn read_i64(path: &Path) -> Vec<i64> {
    pickle::read_ndarray(&std::fs::read(path).unwrap()).unwrap().to_i64().unwrap()
}

/// A dataset whose q-learning view has `q_rows` rows, with episode ends (alternately a timeout
/// row, which the view drops, and a terminal, which it keeps) only where no labeled window
/// `[s, s + len)` of `starts` spans them, about every `spacing` rows.
fn dataset_for(starts: &[i64], len: usize, q_rows: usize, spacing: usize) -> (Dataset, usize) {
    let reach = starts.iter().map(|s| *s as usize + len).max().unwrap_or(0);
    let mut forbidden = vec![0i32; q_rows.max(reach) + 2];
    for &s in starts {
        let s = s as usize;
        forbidden[s + 1] += 1;
        forbidden[s + len] -= 1;
    }
    let mut boundaries = Vec::new();
    let (mut run, mut last) = (0, 0);
    for (p, f) in forbidden.iter().enumerate().take(q_rows).skip(1) {
        run += f;
        if run == 0 && p - last >= spacing {
            boundaries.push(p);
            last = p;
        }
    }
    let (mut obs, mut term, mut tout) = (Vec::new(), Vec::new(), Vec::new());
    let mut timeouts = 0;
    let mut next_b = boundaries.iter().peekable();
    for q in 0..q_rows {
        if next_b.peek() == Some(&&q) {
            let k = next_b.next().unwrap();
            if k % 2 == 0 || timeouts == 0 {
                // A timeout row ends the previous episode; the q-learning view drops it.
                obs.push(-1.0);
                term.push(false);
                tout.push(true);
                timeouts += 1;
            } else {
                *term.last_mut().unwrap() = true;
            }
        }
        obs.push(q as f32);
        term.push(false);
        tout.push(false);
    }
    obs.push(-2.0); // the final raw row, which the view never uses
    term.push(false);
    tout.push(true);
    let n = obs.len();
    let ds = Dataset {
        terminals: term,
        timeouts: tout,
        task: Some("hopper-medium-replay-v2".into()),
        ..Dataset::from_rows(Matrix::new(1, obs), Matrix::new(1, vec![0.0; n]))
    };
    assert_eq!(ds.qlearning_view().len(), q_rows);
    (ds, timeouts)
}

#[test]
fn real_hopper_medium_replay_labels_import_and_export_back() {
    let dir = real_labels().join("hopper-medium-replay-v2_human_labels");
    let files = uni_rlhf::find(&dir, None).unwrap();
    assert_eq!((files.env.as_str(), files.num, files.len), ("hopper-medium-replay-v2", 2000, 200));
    let (i1, i2) = (read_i64(&files.indices_1), read_i64(&files.indices_2));
    let max = i1.iter().chain(&i2).max().unwrap();
    let (ds, timeouts) = dataset_for(&[i1.clone(), i2.clone()].concat(), 200, *max as usize + 200 + 50, 2000);
    assert!(timeouts > 50, "the fixture has timeout rows between labeled segments ({timeouts})");

    let imported = uni_rlhf::import(&files, &ds).unwrap();
    let c = LabelCounts::of(&imported);
    assert_eq!((c.y_half, c.y0, c.y1, c.skips), (292, 875, 833, 0));
    // Raw rows differ from view rows after the first timeout, and hold the same observations.
    let view = ds.qlearning_view();
    let shifted = imported.iter().zip(&i1).filter(|(l, q)| l.a.start != **q as usize).count();
    assert!(shifted > 1000, "most segments sit after a timeout row, so raw != view rows ({shifted})");
    for (q, l) in imported.iter().enumerate() {
        assert_eq!(l.a, Segment { start: view.to_raw(i1[q] as usize).unwrap(), len: 200 });
        assert_eq!(
            ds.observations.row(l.a.start)[0],
            i1[q] as f32,
            "query {q}: raw row holds view row {}",
            i1[q]
        );
        assert_eq!(ds.observations.row(l.b.end() - 1)[0], (i2[q] + 199) as f32);
    }

    let out = tempfile::tempdir().unwrap();
    let s = uni_rlhf::export(&imported, &ds, out.path(), "mujoco", "hopper-medium-replay-v2").unwrap();
    assert_eq!(s.queries, 2000);
    assert_eq!(read_i64(&s.labels), read_i64(&files.labels));
    assert_eq!(read_i64(&s.indices_1), i1);
    assert_eq!(read_i64(&s.indices_2), i2);
    // Byte for byte what NumPy wrote (numpy.core.multiarray, protocol 4).
    assert_eq!(std::fs::read(&s.labels).unwrap(), std::fs::read(&files.labels).unwrap());
}

#[test]
fn all_fifteen_real_label_sets_parse_with_the_published_counts() {
    // (task, -1, 0, 1) from dtr-spec.md §2.3.
    let want = [
        ("hopper-medium-v2", 232, 876, 892),
        ("hopper-medium-replay-v2", 292, 875, 833),
        ("hopper-medium-expert-v2", 197, 917, 886),
        ("walker2d-medium-v2", 241, 902, 857),
        ("walker2d-medium-replay-v2", 175, 960, 865),
        ("walker2d-medium-expert-v2", 245, 925, 830),
        ("halfcheetah-medium-v2", 41, 1018, 941),
        ("halfcheetah-medium-replay-v2", 193, 908, 899),
        ("halfcheetah-medium-expert-v2", 159, 967, 874),
        ("pen-human-v1", 317, 854, 829),
        ("pen-cloned-v1", 500, 741, 759),
        ("door-human-v1", 152, 921, 927),
        ("door-cloned-v1", 225, 886, 889),
        ("hammer-human-v1", 336, 816, 848),
        ("hammer-cloned-v1", 421, 815, 764),
    ];
    for (task, eq, zero, one) in want {
        let files = uni_rlhf::find(&real_labels().join(format!("{task}_human_labels")), Some(task)).unwrap();
        let v = read_i64(&files.labels);
        let count = |x: i64| v.iter().filter(|&&y| y == x).count();
        assert_eq!((count(-1), count(0), count(1)), (eq, zero, one), "{task}");
        assert_eq!(files.len, if task.ends_with("-v1") { 50 } else { 200 });
    }
}

fn copy_triple(to: &Path) -> uni_rlhf::TripleFiles {
    let from = real_labels().join("door-human-v1_human_labels");
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
    uni_rlhf::find(to, None).unwrap()
}

#[test]
fn importer_refuses_bad_label_sets_naming_the_query() {
    let tmp = tempfile::tempdir().unwrap();
    let files = copy_triple(tmp.path());
    let (i1, i2) = (read_i64(&files.indices_1), read_i64(&files.indices_2));
    let starts = [i1.clone(), i2.clone()].concat();
    let max = *starts.iter().max().unwrap() as usize;

    // Too short a dataset: the query whose segment runs past the end is named.
    let (short, _) = dataset_for(&starts, 50, max + 10, 10_000);
    let e = uni_rlhf::import(&files, &short).unwrap_err().to_string();
    assert!(e.contains("query ") && e.contains("run past the q-learning view's"), "{e}");

    // A timeout row inside query 0's first segment.
    let (mut ds, _) = dataset_for(&starts, 50, max + 60, 10_000);
    let raw = ds.qlearning_view().to_raw(i1[0] as usize + 10).unwrap();
    let insert = |ds: &mut Dataset, at: usize, timeout: bool| {
        ds.observations.data.insert(at, -1.0);
        ds.actions.data.insert(at, 0.0);
        ds.terminals.insert(at, !timeout);
        ds.timeouts.insert(at, timeout);
    };
    insert(&mut ds, raw, true);
    let e = uni_rlhf::import(&files, &ds).unwrap_err().to_string();
    assert!(e.contains("query 0: start") && e.contains("crosses the timeout row"), "{e}");

    // A terminal inside a segment: the segment crosses an episode end.
    let (mut ds, _) = dataset_for(&starts, 50, max + 60, 10_000);
    let raw = ds.qlearning_view().to_raw(i2[0] as usize + 5).unwrap();
    ds.terminals[raw] = true;
    let e = uni_rlhf::import(&files, &ds).unwrap_err().to_string();
    assert!(e.contains("query 0") && e.contains("cross an episode end"), "{e}");

    // A label value outside {0, 1, -1}.
    let mut v = read_i64(&files.labels);
    v[7] = 3;
    std::fs::write(&files.labels, pickle::write_i64_array(&v)).unwrap();
    let e = uni_rlhf::import(&files, &ds).unwrap_err().to_string();
    assert!(e.contains("query 7: label 3 is not 0, 1 or -1"), "{e}");
    v[7] = 1;
    std::fs::write(&files.labels, pickle::write_i64_array(&v)).unwrap();

    // A damaged pickle and an unpickler trick.
    std::fs::write(&files.indices_1, b"\x80\x04garbage").unwrap();
    let e = uni_rlhf::import(&files, &ds).unwrap_err().to_string();
    assert!(e.contains("indices_1_") && e.contains("not a NumPy array pickle"), "{e}");
    std::fs::write(&files.indices_1, b"cos\nsystem\n(S'echo pwned'\ntR.").unwrap();
    let e = uni_rlhf::import(&files, &ds).unwrap_err().to_string();
    assert!(e.contains("refusing global os.system"), "{e}");

    // Lengths that disagree.
    std::fs::write(&files.indices_1, pickle::write_i64_array(&i1[..10])).unwrap();
    let e = uni_rlhf::import(&files, &ds).unwrap_err().to_string();
    assert!(e.contains("2000 labels but 10 and 2000 indices"), "{e}");

    // A folder without label files.
    let empty = tempfile::tempdir().unwrap();
    assert!(uni_rlhf::find(empty.path(), None).unwrap_err().to_string().contains("no Uni-RLHF label files"));
}

#[test]
fn export_refuses_soft_targets_and_mixed_lengths() {
    let (ds, _) = dataset_for(&[0, 500], 50, 1000, 300);
    let mut l = labels::Label::by_teacher(
        Segment { start: 0, len: 50 },
        Segment { start: 500, len: 50 },
        Some(0.25),
        "t",
    );
    let out = tempfile::tempdir().unwrap();
    let e =
        uni_rlhf::export(std::slice::from_ref(&l), &ds, out.path(), "mujoco", "x").unwrap_err().to_string();
    assert!(e.contains("label 1: y = 0.25"), "{e}");
    l.y = Some(1.0);
    let mut l2 = l.clone();
    l2.b.len = 40;
    let e = uni_rlhf::export(&[l, l2], &ds, out.path(), "mujoco", "x").unwrap_err().to_string();
    assert!(e.contains("label 2: segment length 40 differs from 50"), "{e}");
}

fn preflab(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_preflab")).args(args).output().unwrap()
}

#[test]
fn cli_import_export_and_teach_round_trip() {
    let tmp = tempfile::tempdir().unwrap();
    let files = copy_triple(tmp.path());
    let starts = [read_i64(&files.indices_1), read_i64(&files.indices_2)].concat();
    let max = *starts.iter().max().unwrap() as usize;
    let (mut ds, _) = dataset_for(&starts, 50, max + 80, 500);
    ds.rewards = Some((0..ds.len()).map(|i| ((i * 7919) % 13) as f32).collect());
    let h5 = tmp.path().join("door.hdf5");
    preflab::data::d4rl::write(&ds, &h5, preflab::data::d4rl::Precision::F32).unwrap();
    let p = |x: &Path| x.to_str().unwrap().to_string();
    let jsonl = tmp.path().join("door.jsonl");
    let o = preflab(&[
        "labels",
        "import",
        "--format",
        "uni-rlhf",
        "--dir",
        &p(tmp.path()),
        "--dataset",
        &p(&h5),
        "--out",
        &p(&jsonl),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((s["y_half"].as_u64(), s["y0"].as_u64(), s["y1"].as_u64()), (Some(152), Some(921), Some(927)));
    let out = tmp.path().join("export");
    let o = preflab(&[
        "labels",
        "export",
        "--format",
        "uni-rlhf",
        "--labels",
        &p(&jsonl),
        "--dataset",
        &p(&h5),
        "--out",
        &p(&out),
        "--domain",
        "adroit",
        "--env",
        "door-human-v1",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let back = uni_rlhf::find(&out, Some("door-human-v1")).unwrap();
    assert_eq!(back.domain, "adroit");
    for (a, b) in [
        (&back.labels, &files.labels),
        (&back.indices_1, &files.indices_1),
        (&back.indices_2, &files.indices_2),
    ] {
        assert_eq!(read_i64(a), read_i64(b));
    }

    // Teaching is deterministic under a seed, and the oracle agrees with the returns.
    let teach = |seed: &str, out: &Path| {
        let o = preflab(&[
            "labels",
            "teach",
            "--dataset",
            &p(&h5),
            "--teacher",
            "oracle",
            "--queries",
            "200",
            "--len",
            "30",
            "--seed",
            seed,
            "--out",
            &p(out),
            "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::read_to_string(out).unwrap()
    };
    let (t1, t2, t3) =
        (tmp.path().join("t1.jsonl"), tmp.path().join("t2.jsonl"), tmp.path().join("t3.jsonl"));
    assert_eq!(teach("5", &t1), teach("5", &t2));
    assert_ne!(teach("5", &t1), teach("6", &t3));
    let labels = labels::read_jsonl(&t1).unwrap();
    let r = ds.rewards.as_ref().unwrap();
    for l in &labels {
        let (ra, rb) = (
            preflab::learn::teachers::segment_return(r, l.a, 1.0),
            preflab::learn::teachers::segment_return(r, l.b, 1.0),
        );
        let want = if ra == rb {
            0.5
        } else if rb > ra {
            1.0
        } else {
            0.0
        };
        assert_eq!(l.y, Some(want));
        assert_eq!(l.teacher.as_deref(), Some("oracle"));
    }
    // Bad input: an unknown teacher, and a dataset without rewards.
    let o = preflab(&[
        "labels",
        "teach",
        "--dataset",
        &p(&h5),
        "--teacher",
        "psychic",
        "--queries",
        "2",
        "--len",
        "3",
        "--out",
        &p(&t3),
    ]);
    assert_eq!(o.status.code(), Some(2), "clap refuses the value");
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown teacher \"psychic\""));
}
