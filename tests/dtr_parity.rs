//! Numerical parity of preflab's DTR with a PyTorch port of the authors' code
//! (`scripts/dtr_torch.py`, written from dtr-spec.md §§8-11), on settings under which every
//! part shows: LR 0.05 with coupled weight decay 0.01, dropout 0.1 (the port draws preflab's
//! masks from the seeds it is given), global-norm clipping, an EMA step (β = 0.9) and Polyak
//! τ = 0.1, four steps that take both Q-head branches, batches from the real sampler (short
//! episodes: left padding with −μ/σ, terminals at a window's end).
//!
//! The fixtures are made in two halves. `write_parity_inputs` (ignored; run with
//! `PREFLAB_PARITY_DIR=tests/fixtures/dtr_parity`) writes what preflab decides: the config,
//! the initial weights, the batches, the dropout seeds, and an episode's observations with
//! the candidates' return-to-go tokens for both selection rules (the noise is preflab's).
//! `python scripts/dtr_torch.py --parity tests/fixtures/dtr_parity` then computes with
//! PyTorch what the authors' step and inference give. The test checks preflab against that:
//! n-step targets, losses, the first step's gradients, every step's weight *deltas* (so an
//! optimizer that did nothing fails), the candidates' tokens, their Q scores and the chosen
//! action. PyTorch is needed only to write the fixtures.

use burn::module::Module;
use preflab::data::{Dataset, Matrix};
use preflab::learn::checkpoint::save_module;
use preflab::learn::dtr::{
    DtrConfig, DtrPolicy, DtrTrainer, InferenceSettings, Selection, dropout_seeds, dt_input, q_head_first,
};
use preflab::learn::optim::read_safetensors;
use preflab::learn::trajectories::{Batch, Segmentation, Trajectories};
use rand::{Rng, SeedableRng};
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The first step (η = 3 · 1500/2000, an EMA step) and how many follow.
const START: usize = 1500;
const STEPS: usize = 4;

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dtr_parity")
}

fn read_json(dir: &Path, name: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join(name)).unwrap()).unwrap()
}

/// 30 short episodes (3 to 9 rows) of 3-d states and 2-d actions; every other one ends in a
/// terminal, the rest in a timeout.
fn dataset() -> Dataset {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut obs, mut act, mut rew, mut term, mut tout) = (vec![], vec![], vec![], vec![], vec![]);
    for e in 0..30 {
        let len = 3 + (e * 7) % 7;
        for t in 0..len {
            obs.extend((0..3).map(|_| rng.random_range(-2.0f32..2.0) + t as f32 * 0.1));
            act.extend((0..2).map(|_| rng.random_range(-0.95f32..0.95)));
            rew.push(rng.random_range(-1.0f32..2.0));
            term.push(t == len - 1 && e % 2 == 0);
            tout.push(t == len - 1 && e % 2 == 1);
        }
    }
    let mut ds = Dataset::from_rows(Matrix::new(3, obs), Matrix::new(2, act));
    ds.rewards = Some(rew);
    ds.terminals = term;
    ds.timeouts = tout;
    ds
}

/// A seed whose Q-head coin takes both sides over the steps.
fn seed() -> u64 {
    (7..)
        .find(|s| {
            let heads: Vec<bool> = (START..START + STEPS).map(|t| q_head_first(*s, t)).collect();
            heads.contains(&true) && heads.contains(&false)
        })
        .unwrap()
}

fn config() -> DtrConfig {
    DtrConfig {
        critic: true,
        segmentation: Segmentation::Episodes,
        context_len: 5,
        embed_dim: 32,
        n_layer: 2,
        n_head: 2,
        n_inner: 64,
        max_ep_len: 50,
        dropout: 0.1,
        critic_hidden: 16,
        critic_depth: 3,
        batch_size: 8,
        steps: 2000,
        lr: 0.05,
        critic_lr: 0.05,
        weight_decay: 0.01,
        critic_weight_decay: 0.0,
        grad_norm: 1.0,
        tau: 0.1,
        eta_max: 3.0,
        ema_decay: 0.9,
        ema_every: 5,
        ema_start: 1000,
        ema_dropout: true,
        rtg_decrement_steps: 50,
        seed: seed(),
        ..DtrConfig::default()
    }
}

fn trainer(seed: u64) -> DtrTrainer {
    let data = Trajectories::build(&dataset(), Segmentation::Episodes, 0, 0.999, None).unwrap();
    DtrTrainer::new(DtrConfig { seed, ..config() }, data).unwrap()
}

/// The inference cases: (name, selection, largest return). The softmax case has a negative
/// return, where the target rule matters.
fn cases(data: &Trajectories) -> Vec<(&'static str, Selection, f64)> {
    vec![
        ("argmax", Selection::Argmax, data.max_return()),
        ("softmax", Selection::Softmax, -data.max_return() - 5.0),
    ]
}

fn policy(t: &DtrTrainer, selection: Selection, max_return: f64) -> DtrPolicy {
    let mut settings = InferenceSettings::of(&t.config, &t.data);
    settings.selection = selection;
    settings.max_return = max_return;
    settings.copies_per_target = 3;
    DtrPolicy::new(
        t.actor.valid(),
        t.critic_target.clone(),
        settings,
        t.data.obs_dim,
        t.data.act_dim,
        t.device().clone().inner(),
    )
}

/// Seven observations of the dataset (the context slides past K = 5).
fn observations() -> Vec<Vec<f32>> {
    let ds = dataset();
    (0..7).map(|i| ds.observations.row(i).to_vec()).collect()
}

/// Writes the inputs of the fixtures (see the module doc).
#[test]
#[ignore = "writes fixtures: PREFLAB_PARITY_DIR=tests/fixtures/dtr_parity"]
fn write_parity_inputs() {
    let dir = PathBuf::from(std::env::var("PREFLAB_PARITY_DIR").expect("PREFLAB_PARITY_DIR"));
    let weights = dir.join("weights");
    std::fs::create_dir_all(&weights).unwrap();
    let c = config();
    let t = trainer(c.seed);
    // Targets that differ from the online networks, as a real run's do by then.
    let other = trainer(c.seed + 1000);
    save_module(&t.actor, &weights.join("actor.safetensors")).unwrap();
    save_module(&other.actor, &weights.join("actor_target.safetensors")).unwrap();
    save_module(t.critic.as_ref().unwrap(), &weights.join("critic.safetensors")).unwrap();
    save_module(other.critic.as_ref().unwrap(), &weights.join("critic_target.safetensors")).unwrap();
    let batches: Vec<Batch> = (START..START + STEPS).map(|s| t.batch_for(s)).collect();
    let padded = batches.iter().any(|b| b.mask.contains(&0.0));
    let terminal_last = batches
        .iter()
        .any(|b| (0..b.batch).any(|i| b.dones[i * b.k + b.k - 1] == 1.0 && b.mask[i * b.k + b.k - 1] == 1.0));
    assert!(padded && terminal_last, "the batches should hold left padding and a terminal last row");
    let steps: Vec<Value> = (START..START + STEPS)
        .map(|s| {
            let (actor, target) = dropout_seeds(c.seed, s);
            json!({"step": s, "dropout_actor": actor.to_string(), "dropout_target": target.to_string(),
                "head_first": q_head_first(c.seed, s), "lr": c.lr_at(c.lr, s), "eta": c.eta_at(s)})
        })
        .collect();
    std::fs::write(
        dir.join("inputs.json"),
        serde_json::to_string_pretty(&json!({"config": c, "start_step": START, "steps": steps})).unwrap(),
    )
    .unwrap();
    std::fs::write(dir.join("batches.json"), serde_json::to_string(&batches).unwrap()).unwrap();
    // Inference: the initial actor with the target critics, run by preflab; the port is given
    // the candidates' tokens (the noise is preflab's draw) and the chosen rows to follow.
    let mut t = t;
    t.load_weights(&weights).unwrap();
    let mut out = Vec::new();
    for (name, selection, max_return) in cases(&t.data) {
        let mut p = policy(&t, selection, max_return);
        p.reset(3);
        let decisions: Vec<Value> = observations()
            .iter()
            .map(|o| {
                let d = p.act(o);
                json!({"candidate_rtgs": d.candidate_rtgs, "chosen": d.chosen})
            })
            .collect();
        out.push(json!({"name": name, "settings": p.settings(), "observations": observations(), "decisions": decisions}));
    }
    std::fs::write(dir.join("inference.json"), serde_json::to_string_pretty(&out).unwrap()).unwrap();
}

/// |a − b| ≤ tol · (1 + |b|): absolute for small values, relative for large ones.
fn close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let mut worst = (0.0f32, 0usize);
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        let err = (g - w).abs() / (1.0 + w.abs());
        if err > worst.0 {
            worst = (err, i);
        }
    }
    assert!(
        worst.0 <= tol,
        "{what}: element {} is {} vs {} (scaled error {})",
        worst.1,
        got[worst.1],
        want[worst.1],
        worst.0
    );
}

/// Named tensors of a safetensors file.
type Tensors = BTreeMap<String, Vec<f32>>;

/// Each tensor's step delta against the port's: the largest difference within 2% of the
/// largest delta, and the delta not zero (an optimizer, EMA or Polyak update that did nothing
/// fails here). The key third of `c_attn`'s bias is left out: adding a constant to every key
/// of a query leaves its softmax unchanged, so that gradient is zero in exact arithmetic and
/// what each side computes is rounding noise, which Adam scales up to steps of O(lr) with a
/// random sign.
fn close_deltas(
    what: &str,
    (got_before, got_after): (&Tensors, &Tensors),
    (want_before, want_after): (&Tensors, &Tensors),
) {
    assert_eq!(got_after.keys().collect::<Vec<_>>(), want_after.keys().collect::<Vec<_>>(), "{what}: names");
    let mut moved = 0.0f32;
    for (name, want) in want_after {
        let keys = if name.ends_with("attn.c_attn.bias") { want.len() / 3..2 * want.len() / 3 } else { 0..0 };
        let kept = |v: &[f32], b: &[f32]| -> Vec<f32> {
            v.iter().zip(b).enumerate().filter(|(i, _)| !keys.contains(i)).map(|(_, (a, b))| a - b).collect()
        };
        let dw = kept(want, &want_before[name]);
        let dg = kept(&got_after[name], &got_before[name]);
        let scale = dw.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let err = dg.iter().zip(&dw).fold(0.0f32, |m, (g, w)| m.max((g - w).abs()));
        assert!(err <= 0.02 * scale + 1e-7, "{what} {name}: delta differs by {err}, deltas up to {scale}");
        moved = moved.max(scale);
    }
    assert!(moved > 1e-4, "{what}: nothing moved ({moved})");
}

fn saved<M: burn::module::Module>(m: &M, dir: &Path, name: &str) -> BTreeMap<String, Vec<f32>> {
    let p = dir.join(name);
    save_module(m, &p).unwrap();
    read_safetensors(&p).unwrap().0
}

fn expected(name: &str) -> BTreeMap<String, Vec<f32>> {
    read_safetensors(&fixture().join("expected").join(name)).unwrap().0
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

#[test]
fn dtr_steps_and_inference_match_the_pytorch_port() {
    let dir = fixture();
    let inputs = read_json(&dir, "inputs.json");
    let c: DtrConfig = serde_json::from_value(inputs["config"].clone()).unwrap();
    assert_eq!(c, config(), "the fixture was written for this config");
    let batches: Vec<Batch> = serde_json::from_value(read_json(&dir, "batches.json")).unwrap();
    let expect = read_json(&dir, "expected.json");
    let mut t = trainer(c.seed);
    t.load_weights(&dir.join("weights")).unwrap();
    t.step = START;
    t.actor_optim.record_gradients();
    t.critic_optim.record_gradients();
    let tmp = tempfile::tempdir().unwrap();
    let base = t.device().clone().inner();
    let weights = |t: &DtrTrainer| {
        [
            saved(&t.actor, tmp.path(), "a.safetensors"),
            saved(&t.actor_target, tmp.path(), "at.safetensors"),
            saved(t.critic.as_ref().unwrap(), tmp.path(), "c.safetensors"),
            saved(t.critic_target.as_ref().unwrap(), tmp.path(), "ct.safetensors"),
        ]
    };
    let read = |n: &str| read_safetensors(&dir.join("weights").join(n)).unwrap().0;
    let mut want_before = [
        read("actor.safetensors"),
        read("actor_target.safetensors"),
        read("critic.safetensors"),
        read("critic_target.safetensors"),
    ];
    let mut got_before = weights(&t);
    let (mut heads, mut ema_steps) = (Vec::new(), 0);
    for (n, batch) in batches.iter().enumerate() {
        let step = START + n;
        assert_eq!(*batch, t.batch_for(step), "step {step}: the fixture's batch is the sampler's");
        let e = &expect[n];
        assert_eq!(q_head_first(c.seed, step), e["head_first"].as_bool().unwrap());
        heads.push(q_head_first(c.seed, step));
        ema_steps += usize::from(step > c.ema_start && step.is_multiple_of(c.ema_every));
        assert!((c.lr_at(c.lr, step) - e["lr"].as_f64().unwrap()).abs() < 1e-12);
        let y = t.nstep_targets(batch, &dt_input(batch, &base), t.critic_target.as_ref().unwrap());
        close(&format!("step {step} n-step targets"), &y, &floats(&e["y"]), 1e-4);
        let losses = t.train_step_on(batch);
        for (what, got) in [
            ("critic", losses.critic),
            ("bc", losses.bc),
            ("q", losses.q),
            ("actor", losses.actor),
            ("eta", losses.eta),
        ] {
            close(
                &format!("step {step} {what} loss"),
                &[got as f32],
                &[e[what].as_f64().unwrap() as f32],
                1e-4,
            );
        }
        if n == 0 {
            let grads = |g: &BTreeMap<String, Vec<f32>>, w: &BTreeMap<String, Vec<f32>>, what: &str| {
                assert_eq!(g.keys().collect::<Vec<_>>(), w.keys().collect::<Vec<_>>());
                for (name, v) in w {
                    close(&format!("{what} {name}"), &g[name], v, 1e-4);
                }
            };
            grads(
                t.actor_optim.recorded_gradients().unwrap(),
                &expected("actor_grads.safetensors"),
                "actor gradient",
            );
            grads(
                t.critic_optim.recorded_gradients().unwrap(),
                &expected("critic_grads.safetensors"),
                "critic gradient",
            );
        }
        let tag = format!("step{}", n + 1);
        let got_after = weights(&t);
        let want_after = ["actor", "actor_target", "critic", "critic_target"]
            .map(|w| expected(&format!("{w}_{tag}.safetensors")));
        for (i, what) in ["actor", "actor target", "critic", "critic target"].iter().enumerate() {
            // The EMA actor moves on EMA steps only.
            if i == 1 && !(step > c.ema_start && step.is_multiple_of(c.ema_every)) {
                assert_eq!(got_after[1], got_before[1], "step {step}: no EMA step, the target stays");
                continue;
            }
            close_deltas(
                &format!("step {step} {what}"),
                (&got_before[i], &got_after[i]),
                (&want_before[i], &want_after[i]),
            );
        }
        got_before = got_after;
        want_before = want_after;
    }
    assert!(heads.contains(&true) && heads.contains(&false), "both Q-head branches: {heads:?}");
    assert!(ema_steps >= 1);

    // Inference from the initial actor and target critics.
    let mut t = trainer(c.seed);
    t.load_weights(&dir.join("weights")).unwrap();
    let inference = read_json(&dir, "inference.json");
    let want = read_json(&dir, "inference_expected.json");
    for ((name, selection, max_return), (case, want)) in
        cases(&t.data).into_iter().zip(inference.as_array().unwrap().iter().zip(want.as_array().unwrap()))
    {
        assert_eq!(case["name"], name);
        let mut p = policy(&t, selection, max_return);
        p.reset(3);
        let targets = p.settings().rtg_multipliers.len();
        for (i, o) in observations().iter().enumerate() {
            let d = p.act(o);
            let w = &want["decisions"][i];
            let what = format!("{name} step {i}");
            // The noiseless rows are the rule's targets, decremented; the rest carry noise.
            close(&format!("{what} targets"), &d.candidate_rtgs[..targets], &floats(&w["targets"]), 1e-5);
            assert_eq!(
                d.candidate_rtgs,
                floats(&case["decisions"][i]["candidate_rtgs"]),
                "{what}: same noise"
            );
            close(&format!("{what} Q scores"), &d.scores, &floats(&w["scores"]), 1e-4);
            assert_eq!(d.chosen, case["decisions"][i]["chosen"].as_u64().unwrap() as usize, "{what}: chosen");
            if selection == Selection::Argmax {
                assert_eq!(d.chosen, w["argmax"].as_u64().unwrap() as usize, "{what}: the max-Q candidate");
            }
            close(&format!("{what} action"), &d.action, &floats(&w["action"]), 1e-4);
        }
    }
}
