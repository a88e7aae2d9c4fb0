//! Reward learning learns: oracle labels on a generated maze become a reward model that ranks
//! held-out pairs and correlates with the ground truth; training is deterministic under a
//! seed; saved models load back; incremental retraining improves on new labels; samplers
//! respect episodes and use the ensemble.

use preflab::data::Dataset;
use preflab::data::generate::{self, GenerateConfig, PolicyKind};
use preflab::data::labels::{EpisodeIndex, Label};
use preflab::learn::relabel::{self, Normalization};
use preflab::learn::reward::{self, RewardConfig, RewardEnsemble, RewardTrainer};
use preflab::learn::samplers::{self, SamplerConfig, SamplerKind};
use preflab::learn::teachers::{self, TeacherConfig, TeacherKind};
use rand::SeedableRng;

fn maze(steps: usize) -> Dataset {
    let cfg = GenerateConfig {
        env: "point-maze-medium-dense".into(),
        policy: PolicyKind::MediumReplay,
        steps,
        seed: 4,
    };
    generate::generate(&cfg, &mut |_| {}).unwrap()
}

fn oracle_labels(ds: &Dataset, n: usize, len: usize, seed: u64) -> Vec<Label> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let pairs = samplers::sample_pairs(ds, n, &SamplerConfig::uniform(len), None, &mut rng).unwrap();
    let t = TeacherConfig::new(TeacherKind::Oracle, 0.0);
    let r = ds.rewards.as_ref().unwrap();
    pairs
        .into_iter()
        .map(|(a, b)| Label::by_teacher(a, b, teachers::label(&t, r, a, b, &mut rng), "oracle"))
        .collect()
}

/// A smaller network than the authors' so the test takes seconds; the full size is measured by
/// `preflab reward train` (see the README).
fn small() -> RewardConfig {
    RewardConfig {
        hidden: 64,
        depth: 2,
        max_epochs: 30,
        validation_fraction: 0.0,
        seed: 7,
        ..RewardConfig::default()
    }
}

#[test]
fn oracle_labels_train_a_reward_that_ranks_held_out_pairs_and_tracks_the_truth() {
    let mut ds = maze(30_000);
    let train_labels = oracle_labels(&ds, 500, 25, 1);
    let test_labels = oracle_labels(&ds, 500, 25, 2);
    let mut losses = Vec::new();
    let (model, report) =
        reward::train(&small(), &ds, &train_labels, &mut |p| losses.push(p.loss), &|| false).unwrap();
    assert!(losses.last().unwrap() < &(losses[0] * 0.7), "loss falls: {losses:?}");
    let test = reward::pairs_of(&test_labels);
    let acc = reward::accuracy(&model.predict(&ds, &test).unwrap(), &test);
    eprintln!("epochs {} train acc {:.3} held-out acc {acc:.3}", report.epochs, report.train_accuracy);
    assert!(acc >= 0.85, "held-out accuracy {acc}");
    let r = relabel::relabel(&mut ds, &model, Normalization::Ensemble).unwrap();
    let rho = r.pearson_with_ground_truth.unwrap();
    eprintln!("Pearson with ground truth {rho:.3}");
    assert!(rho > 0.6, "Pearson {rho}");
    assert!(ds.infos.contains_key("ground_truth_rewards") && ds.infos["reward_members"].cols == 3);
    // Ensemble normalization: each member z-scored over the q-learning view's rows (as the
    // authors relabel that view), so the mean reward over those rows is 0.
    let rows = ds.qlearning_view().raw_rows().to_vec();
    let r = ds.rewards.as_ref().unwrap();
    let mean: f64 = rows.iter().map(|&i| f64::from(r[i])).sum::<f64>() / rows.len() as f64;
    assert!(mean.abs() < 1e-4, "{mean}");
}

#[test]
fn training_is_deterministic_and_saved_models_load_back() {
    let ds = maze(6_000);
    let labels = oracle_labels(&ds, 120, 20, 3);
    let cfg = RewardConfig { max_epochs: 3, ..small() };
    let (m1, _) = reward::train(&cfg, &ds, &labels, &mut |_| {}, &|| false).unwrap();
    let (m2, _) = reward::train(&cfg, &ds, &labels, &mut |_| {}, &|| false).unwrap();
    let (r1, r2) = (m1.rewards(&ds, 1000).unwrap(), m2.rewards(&ds, 1000).unwrap());
    assert_eq!(r1, r2, "same seed, same rewards");
    let dir = tempfile::tempdir().unwrap();
    m1.save(dir.path(), None).unwrap();
    let back = RewardEnsemble::load(dir.path(), None).unwrap();
    assert_eq!(back.rewards(&ds, 1000).unwrap(), r1);
    let other = RewardConfig { seed: 8, ..cfg };
    let (m3, _) = reward::train(&other, &ds, &labels, &mut |_| {}, &|| false).unwrap();
    assert_ne!(m3.rewards(&ds, 1000).unwrap(), r1, "another seed, other weights");
}

#[test]
fn early_stopping_ends_training_once_accuracy_passes_the_bar() {
    let ds = maze(6_000);
    let labels = oracle_labels(&ds, 100, 20, 3);
    let cfg = RewardConfig { stop_accuracy: 0.0, ..small() };
    let (_, report) = reward::train(&cfg, &ds, &labels, &mut |_| {}, &|| false).unwrap();
    assert_eq!((report.epochs, report.stopped_early), (1, true));
    let cfg = RewardConfig { stop_accuracy: 1.1, max_epochs: 3, ..small() };
    let (_, report) = reward::train(&cfg, &ds, &labels, &mut |_| {}, &|| false).unwrap();
    assert_eq!((report.epochs, report.stopped_early), (3, false));
    let cfg = RewardConfig { action_clip: -1.0, ..small() };
    let e = reward::train(&cfg, &ds, &labels, &mut |_| {}, &|| false).unwrap_err().to_string();
    assert!(e.contains("action_clip must be positive"), "{e}");
}

#[test]
fn incremental_retraining_learns_the_new_labels() {
    let ds = maze(20_000);
    let old = reward::pairs_of(&oracle_labels(&ds, 100, 25, 5));
    let new = reward::pairs_of(&oracle_labels(&ds, 300, 25, 6));
    let test = reward::pairs_of(&oracle_labels(&ds, 300, 25, 9));
    let mut trainer = RewardTrainer::new(RewardConfig { max_epochs: 10, ..small() }, &ds).unwrap();
    trainer.train_epochs(&ds, &old, &mut |_| {}, &|| false).unwrap();
    let before = reward::accuracy(&trainer.ensemble().unwrap().predict(&ds, &test).unwrap(), &test);
    trainer.fine_tune(&ds, &new, &old, reward::FineTune::fixed(150, 0.5), &mut |_| {}, &|| false).unwrap();
    let after = reward::accuracy(&trainer.ensemble().unwrap().predict(&ds, &test).unwrap(), &test);
    eprintln!("held-out accuracy {before:.3} -> {after:.3}");
    assert!(after > before, "{before} -> {after}");

    // The same from a saved model (the CLI's `reward train --init`): weights load, gradients
    // flow again, and the new labels are learned.
    let mut first = RewardTrainer::new(RewardConfig { max_epochs: 10, ..small() }, &ds).unwrap();
    first.train_epochs(&ds, &old, &mut |_| {}, &|| false).unwrap();
    let dir = tempfile::tempdir().unwrap();
    first.ensemble().unwrap().save(dir.path(), None).unwrap();
    let saved = RewardEnsemble::load(dir.path(), None).unwrap();
    let mut again = RewardTrainer::from_ensemble(&saved, 3).unwrap();
    let fine = reward::FineTune::fixed(150, 0.5);
    again.fine_tune(&ds, &new, &old, fine, &mut |_| {}, &|| false).unwrap();
    let resumed = reward::accuracy(&again.ensemble().unwrap().predict(&ds, &test).unwrap(), &test);
    assert!(resumed > before, "{before} -> {resumed}");

    // With the authors' stopping rule a fine-tune stops once a pass over the new pairs is
    // learned, well before its step limit, and has still learned them.
    let mut early = RewardTrainer::from_ensemble(&saved, 3).unwrap();
    let schedule =
        reward::FineTune { stop_accuracy: Some(0.9), check_every: 10, ..reward::FineTune::fixed(3000, 0.5) };
    let (_, _, steps) = early.fine_tune(&ds, &new, &old, schedule, &mut |_| {}, &|| false).unwrap();
    let stopped = reward::accuracy(&early.ensemble().unwrap().predict(&ds, &test).unwrap(), &test);
    eprintln!("early stop after {steps} of 3000 steps: held-out accuracy {stopped:.3}");
    assert!(steps < 3000 && steps % 10 == 0, "{steps}");
    assert!(stopped > before, "{before} -> {stopped}");
}

/// A fine-tune asked for after a few new labels can find every new pair in the held-out share
/// (the split is per pair, so versions are scored on nested sets): it says so and trains
/// nothing, and the same for new labels that are all skips.
#[test]
fn a_fine_tune_with_nothing_new_to_train_on_says_why() {
    let ds = maze(20_000);
    let old = oracle_labels(&ds, 100, 25, 5);
    let config = RewardConfig { max_epochs: 5, ..small() };
    let mut trainer = RewardTrainer::new(config.clone(), &ds).unwrap();
    trainer.train_epochs(&ds, &reward::pairs_of(&old), &mut |_| {}, &|| false).unwrap();
    let prev = trainer.ensemble().unwrap();
    let run = reward::Retrain { steps: 20, replay: 0.5, early_stop: false };
    let fine = |new: &[Label]| {
        reward::fine_tune(&prev, 3, 0.2, &ds, new, &old, run, &mut |_| {}, &|| false).map(|_| ()).unwrap_err()
    };
    let candidates = oracle_labels(&ds, 200, 25, 6);
    let held_out = |l: &Label| {
        !reward::holdout(&reward::pairs_of(std::slice::from_ref(l)), 0.2, config.seed).0.is_empty()
    };
    let held: Vec<Label> = candidates.iter().filter(|l| held_out(l)).take(2).cloned().collect();
    assert_eq!(held.len(), 2, "a fifth of 200 pairs is held out");
    let e = fine(&held[..1]).to_string();
    assert!(e.contains("no new labels to train on: the 1 new pair is held out for validation"), "{e}");
    let e = fine(&held).to_string();
    assert!(e.contains("the 2 new pairs are held out") && e.contains("20%"), "{e}");
    let skip = Label::by_teacher(held[0].a, held[0].b, None, "oracle");
    let e = fine(&[skip]).to_string();
    assert!(e.contains("no new labels to train on: the new ones are all skips"), "{e}");
    // One more label on a pair that is trained on, and the fine-tune runs.
    let trained = candidates.iter().find(|l| !held_out(l)).unwrap().clone();
    let with_one = [held[0].clone(), trained];
    let (_, report) =
        reward::fine_tune(&prev, 3, 0.2, &ds, &with_one, &old, run, &mut |_| {}, &|| false).unwrap();
    assert_eq!(report.epochs, 20, "{report:?}");
}

#[test]
fn samplers_keep_to_episodes_and_use_the_ensemble() {
    let ds = maze(8_000);
    let idx = EpisodeIndex::new(&ds);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for kind in [SamplerKind::Uniform, SamplerKind::Kcenter] {
        for comparable in [false, true] {
            let cfg = SamplerConfig { kind, len: 40, pool_factor: 5, comparable };
            let pairs = samplers::sample_pairs(&ds, 50, &cfg, None, &mut rng).unwrap();
            assert_eq!(pairs.len(), 50);
            for (a, b) in &pairs {
                idx.check(*a).unwrap();
                idx.check(*b).unwrap();
            }
        }
    }
    let too_long = SamplerConfig::uniform(10_000);
    assert!(
        samplers::sample_pairs(&ds, 5, &too_long, None, &mut rng)
            .unwrap_err()
            .to_string()
            .contains("no episode has room")
    );
    let cfg = SamplerConfig { kind: SamplerKind::Disagreement, len: 20, pool_factor: 10, comparable: false };
    assert!(
        samplers::sample_pairs(&ds, 5, &cfg, None, &mut rng)
            .unwrap_err()
            .to_string()
            .contains("needs a reward model")
    );

    let labels = oracle_labels(&ds, 60, 20, 4);
    let (model, _) =
        reward::train(&RewardConfig { max_epochs: 2, ..small() }, &ds, &labels, &mut |_| {}, &|| false)
            .unwrap();
    let picked = samplers::sample_pairs(&ds, 20, &cfg, Some(&model), &mut rng).unwrap();
    let pool = samplers::sample_pairs(&ds, 200, &SamplerConfig::uniform(20), None, &mut rng).unwrap();
    let var = |pairs: &[(preflab::data::labels::Segment, preflab::data::labels::Segment)]| {
        let p = model.member_probabilities(&ds, pairs).unwrap();
        p.iter()
            .map(|m| {
                let mu = m.iter().sum::<f64>() / m.len() as f64;
                m.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / m.len() as f64
            })
            .sum::<f64>()
            / p.len() as f64
    };
    assert!(var(&picked) > var(&pool), "disagreement picks pairs the members disagree on");
}

/// The CLI path end to end on a small network, and its refusals.
#[test]
fn cli_train_eval_relabel_and_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().to_str().unwrap().to_string();
    // Commands as one string each, `@` standing for the temporary folder.
    let run = |cmd: &str| {
        let args: Vec<String> = cmd.split_whitespace().map(|a| a.replace('@', &dir)).collect();
        std::process::Command::new(env!("CARGO_BIN_EXE_preflab")).args(&args).output().unwrap()
    };
    let ok = |cmd: &str| -> serde_json::Value {
        let o = run(cmd);
        assert!(o.status.success(), "{cmd}: {}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap_or(serde_json::Value::Null)
    };
    let fails = |cmd: &str, words: &str| {
        let o = run(cmd);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{cmd}: {err}");
        assert!(err.contains(words) && !err.contains("panicked"), "{cmd}: {err}");
    };
    ok(
        "dataset generate --env point-maze-medium-dense --policy medium-replay --steps 20000 --seed 4 --out @/d.hdf5",
    );
    ok("labels teach --dataset @/d.hdf5 --teacher oracle --queries 300 --len 25 --seed 1 --out @/l.jsonl");
    let small = "--set hidden=64 --set depth=2 --set max_epochs=30 --set seed=7";
    let t = ok(&format!("reward train --dataset @/d.hdf5 --labels @/l.jsonl --out @/rm --json {small}"));
    assert_eq!(t["config"]["hidden"], 64);
    assert!(t["report"]["validation_accuracy"].as_f64().unwrap() > 0.7, "{t}");
    ok("labels teach --dataset @/d.hdf5 --teacher oracle --queries 300 --len 25 --seed 2 --out @/test.jsonl");
    let e = ok("reward eval --reward @/rm --dataset @/d.hdf5 --labels @/test.jsonl --json");
    assert!(e["accuracy"].as_f64().unwrap() > 0.85, "held-out: {e}");
    let r = ok("relabel --dataset @/d.hdf5 --reward @/rm --out @/r.hdf5 --json");
    assert!(r["report"]["pearson_with_ground_truth"].as_f64().unwrap() > 0.5, "{r}");
    let info = ok("dataset info @/r.hdf5 --json");
    assert_eq!(info["metadata"]["reward_normalization"], "ensemble");
    ok("reward train --dataset @/d.hdf5 --labels @/l.jsonl --init @/rm --steps 5 --out @/rm2");

    fails(
        "reward train --dataset @/d.hdf5 --labels @/l.jsonl --out @/x --set hiden=3",
        "--set hiden: no such field",
    );
    ok("dataset generate --env pendulum --policy random --steps 500 --out @/pend.hdf5");
    fails("reward eval --reward @/rm --dataset @/pend.hdf5 --labels @/l.jsonl", "label 1: segment");
    ok("labels teach --dataset @/pend.hdf5 --teacher oracle --queries 5 --len 10 --out @/pl.jsonl");
    fails("reward eval --reward @/rm --dataset @/pend.hdf5 --labels @/pl.jsonl", "expects obs 4 + action 2");
    fails("relabel --dataset @/pend.hdf5 --reward @/rm --out @/y.hdf5", "expects obs 4 + action 2");
    fails("relabel --dataset @/d.hdf5 --reward @/missing --out @/y.hdf5", "config.json");
    std::fs::write(
        tmp.path().join("bad.jsonl"),
        "{\"a\":{\"start\":0,\"len\":5},\"b\":{\"start\":9,\"len\":5},\"y\":2}\n",
    )
    .unwrap();
    fails(
        "reward train --dataset @/d.hdf5 --labels @/bad.jsonl --out @/x",
        "line 1: y = 2 is outside [0, 1]",
    );
}
