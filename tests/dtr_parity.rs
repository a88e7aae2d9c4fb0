//! Numerical parity of preflab's DTR with a PyTorch port of the authors' code
//! (`scripts/dtr_torch.py`, ported from TU2021/DTR's `experiment.py`, `ql_trainer.py` and
//! `ql_DT.py`, not from preflab), on settings under which every part shows: LR 0.05 with
//! coupled weight decay 0.01, dropout 0.1, global-norm clipping that bites (the fixture's
//! norms are above the limit), an EMA step (β = 0.9) and Polyak τ = 0.1, four steps that take
//! both Q-head branches, short episodes (left padding, terminals at a window's end).
//!
//! The fixtures are made in two halves. `write_parity_inputs` (ignored; run with
//! `PREFLAB_PARITY_DIR=tests/fixtures/dtr_parity`) writes what the two sides share: the
//! config, the initial weights, the trajectory list, and the random draws (each sample's
//! (trajectory, start) pair, the dropout seeds, the Q-head coin, the candidates' normals and
//! the softmax uniform). `python scripts/dtr_torch.py --parity tests/fixtures/dtr_parity` then
//! computes with PyTorch what the authors' code makes of them. The test checks preflab against
//! that: the batch statistics and every batch, the LR and η schedules, the n-step targets, the
//! losses, the first step's gradients before and after clipping, every step's weight *deltas*
//! (an optimizer that did nothing fails), every candidate's return token, Q score, the chosen
//! row and its action. Every tensor is compared relative to its own scale.
//! `the_checks_catch_the_bugs_they_are_for` runs the same checks on preflab made wrong (no
//! clipping, a LayerNorm gradient 5% off, returns-to-go shifted by one step) and asserts that
//! they fail. PyTorch is needed only to write the fixtures.

use burn::module::Module;
use preflab::data::{Dataset, Matrix};
use preflab::learn::checkpoint::save_module;
use preflab::learn::dtr::{
    DtrConfig, DtrPolicy, DtrTrainer, InferenceSettings, Selection, dropout_seeds, dt_input, q_head_first,
    softmax,
};
use preflab::learn::mutations::{self, Mutation};
use preflab::learn::optim::{RecordedGradients, read_safetensors};
use preflab::learn::trajectories::{Batch, Segmentation, Trajectories};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The tests of this file one at a time: the mutations switch preflab wrong process-wide.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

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

/// Episode seed of the inference cases.
const EPISODE_SEED: u64 = 3;

/// preflab's randomness of one episode (`DtrPolicy`, documented here so the port can share
/// it): a ChaCha8 stream from the episode seed; per step, one standard normal for every row
/// past the first `n_targets` (row order), then, under softmax, one uniform for the draw.
fn policy_draws(steps: usize, rows: usize, n_targets: usize, softmax: bool) -> Vec<Value> {
    let mut rng = ChaCha8Rng::seed_from_u64(EPISODE_SEED);
    (0..steps)
        .map(|_| {
            let noisy = rows.saturating_sub(n_targets);
            let noise: Vec<f64> = (0..noisy).map(|_| rng.sample(StandardNormal)).collect();
            let u = softmax.then(|| rng.random::<f64>());
            json!({"noise": noise, "u": u})
        })
        .collect()
}

/// The rows of one path of `data`, as the authors' trajectory dicts hold them.
fn path_json(data: &Trajectories, p: usize) -> Value {
    let path = data.paths[p];
    let (o, a) = (data.obs_dim, data.act_dim);
    let rows = path.start..path.start + path.len;
    json!({
        "observations": rows.clone().map(|r| data.observations[r * o..(r + 1) * o].to_vec()).collect::<Vec<_>>(),
        "actions": rows.clone().map(|r| data.actions[r * a..(r + 1) * a].to_vec()).collect::<Vec<_>>(),
        "rewards": data.rewards[rows.clone()].to_vec(),
        "terminals": data.terminals[rows].to_vec(),
    })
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
                "head_first": q_head_first(c.seed, s), "starts": t.starts_for(s)})
        })
        .collect();
    std::fs::write(
        dir.join("inputs.json"),
        serde_json::to_string_pretty(&json!({"config": c, "start_step": START, "steps": steps})).unwrap(),
    )
    .unwrap();
    let paths: Vec<Value> = (0..t.data.paths.len()).map(|p| path_json(&t.data, p)).collect();
    std::fs::write(dir.join("trajectories.json"), serde_json::to_string(&paths).unwrap()).unwrap();
    let mut out = Vec::new();
    for (name, selection, max_return) in cases(&t.data) {
        let p = policy(&t, selection, max_return);
        let s = p.settings();
        let softmax = selection == Selection::Softmax;
        let rows = s.rtg_multipliers.len() * if softmax { s.copies_per_target } else { 1 };
        out.push(json!({
            "name": name, "selection": s.selection, "copies_per_target": s.copies_per_target,
            "rtg_noise": s.rtg_noise, "rtg_rule": s.rtg_rule, "rtg_multipliers": s.rtg_multipliers,
            "rtg_scale": s.rtg_scale, "rtg_decrement_steps": s.rtg_decrement_steps,
            "context_len": s.context_len, "max_ep_len": s.max_ep_len,
            // The port's own max return, but for the case that asks for a negative one.
            "max_return": (max_return != t.data.max_return()).then_some(max_return),
            "observations": observations(),
            "draws": policy_draws(observations().len(), rows, s.rtg_multipliers.len(), softmax),
        }));
    }
    std::fs::write(dir.join("inference.json"), serde_json::to_string_pretty(&out).unwrap()).unwrap();
}

/// A failed check: what, and by how much.
type Check = Result<(), String>;

/// |a − b| ≤ tol · (1 + |b|), for scalars (losses, η, norms).
fn close(what: &str, got: f64, want: f64, tol: f64) -> Check {
    let err = (got - want).abs() / (1.0 + want.abs());
    if err <= tol { Ok(()) } else { Err(format!("{what}: {got} vs {want} (scaled error {err:e})")) }
}

/// A tensor against the port's, relative to the port tensor's scale: max |a − b| ≤ rel ·
/// max |b| (+ 1e-9 for a tensor of zeros). A 5% error anywhere near the largest element
/// fails, however small the tensor's values.
fn close_tensor(what: &str, got: &[f32], want: &[f32], rel: f32) -> Check {
    if got.len() != want.len() {
        return Err(format!("{what}: {} values vs {}", got.len(), want.len()));
    }
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let (err, at) = got.iter().zip(want).enumerate().fold((0.0f32, 0), |(m, at), (i, (g, w))| {
        if (g - w).abs() > m { ((g - w).abs(), i) } else { (m, at) }
    });
    if err <= rel * scale + 1e-9 {
        Ok(())
    } else {
        Err(format!(
            "{what}: element {at} is {} vs {} (error {err:e}, {:.2e} of the tensor's scale {scale:e})",
            got[at],
            want[at],
            err / scale
        ))
    }
}

/// Named tensors of a safetensors file.
type Tensors = BTreeMap<String, Vec<f32>>;

/// Every tensor of a gradient map against the port's.
fn close_tensors(what: &str, got: &Tensors, want: &Tensors, rel: f32) -> Check {
    if got.keys().ne(want.keys()) {
        return Err(format!("{what}: names differ"));
    }
    want.iter().try_for_each(|(name, w)| close_tensor(&format!("{what} {name}"), &got[name], w, rel))
}

/// Tolerance of the gradients, relative to each tensor's largest element.
const GRAD_REL: f32 = 2e-3;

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
) -> Check {
    if got_after.keys().ne(want_after.keys()) {
        return Err(format!("{what}: names differ"));
    }
    let mut moved = 0.0f32;
    for (name, want) in want_after {
        let keys = if name.ends_with("attn.c_attn.bias") { want.len() / 3..2 * want.len() / 3 } else { 0..0 };
        let kept = |v: &[f32], b: &[f32]| -> Vec<f32> {
            v.iter().zip(b).enumerate().filter(|(i, _)| !keys.contains(i)).map(|(_, (a, b))| a - b).collect()
        };
        let dw = kept(want, &want_before[name]);
        let dg = kept(&got_after[name], &got_before[name]);
        close_tensor(&format!("{what} {name} delta"), &dg, &dw, 0.02)?;
        moved = moved.max(dw.iter().fold(0.0f32, |m, v| m.max(v.abs())));
    }
    if moved > 1e-4 { Ok(()) } else { Err(format!("{what}: nothing moved ({moved})")) }
}

/// preflab's batch against the port's `get_batch` on the same draws.
fn check_batch(what: &str, got: &Batch, want: &Value) -> Check {
    let want: Batch = serde_json::from_value(want.clone()).map_err(|e| format!("{what}: {e}"))?;
    if (got.batch, got.k, got.obs_dim, got.act_dim) != (want.batch, want.k, want.obs_dim, want.act_dim) {
        return Err(format!("{what}: shapes differ"));
    }
    if got.timesteps != want.timesteps || got.mask != want.mask || got.dones != want.dones {
        return Err(format!("{what}: timesteps, mask or dones differ"));
    }
    close_tensor(&format!("{what} states"), &got.states, &want.states, 1e-5)?;
    close_tensor(&format!("{what} actions"), &got.actions, &want.actions, 1e-6)?;
    close_tensor(&format!("{what} rewards"), &got.rewards, &want.rewards, 1e-6)?;
    close_tensor(&format!("{what} returns-to-go"), &got.returns_to_go, &want.returns_to_go, 1e-5)
}

fn saved<M: burn::module::Module>(m: &M, dir: &Path, name: &str) -> Tensors {
    let p = dir.join(name);
    save_module(m, &p).unwrap();
    read_safetensors(&p).unwrap().0
}

fn expected(name: &str) -> Tensors {
    read_safetensors(&fixture().join("expected").join(name)).unwrap().0
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

fn num(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

/// The fixture's trainer at the first step, gradients recorded.
fn fixture_trainer(c: &DtrConfig) -> DtrTrainer {
    let data = Trajectories::build(&dataset(), Segmentation::Episodes, 0, 0.999, None).unwrap();
    let mut t = DtrTrainer::new(c.clone(), data).unwrap();
    t.load_weights(&fixture().join("weights")).unwrap();
    t.step = START;
    t.actor_optim.record_gradients();
    t.critic_optim.record_gradients();
    t
}

/// The first step's gradients (actor, critic) against the port's, before and after clipping.
fn check_first_gradients(actor: &RecordedGradients, critic: &RecordedGradients) -> Check {
    close_tensors("actor gradient", &actor.raw, &expected("actor_grads.safetensors"), GRAD_REL)?;
    close_tensors("critic gradient", &critic.raw, &expected("critic_grads.safetensors"), GRAD_REL)?;
    close_tensors(
        "clipped actor gradient",
        &actor.clipped,
        &expected("actor_grads_clipped.safetensors"),
        GRAD_REL,
    )?;
    close_tensors(
        "clipped critic gradient",
        &critic.clipped,
        &expected("critic_grads_clipped.safetensors"),
        GRAD_REL,
    )
}

/// Fails unless `cond`, with `what`.
fn ensure(cond: bool, what: impl FnOnce() -> String) -> Check {
    if cond { Ok(()) } else { Err(what()) }
}

#[test]
fn dtr_steps_and_inference_match_the_pytorch_port() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let c: DtrConfig =
        serde_json::from_value(read_json(&fixture(), "inputs.json")["config"].clone()).unwrap();
    assert_eq!(c, config(), "the fixture was written for this config");
    parity(&c).unwrap();
}

/// Every check of preflab's steps and inference on config `c` against the fixture, the first
/// that fails as the error.
fn parity(c: &DtrConfig) -> Check {
    let c = c.clone();
    let dir = fixture();
    let inputs = read_json(&dir, "inputs.json");
    let expect = read_json(&dir, "expected.json");
    let want_batches = read_json(&dir, "expected/batches.json");
    let stats = read_json(&dir, "expected/data.json");
    let mut t = fixture_trainer(&c);

    // experiment.py's statistics: state normalization, the largest return, p_sample.
    close_tensor("state mean", &t.data.state_mean, &floats(&stats["state_mean"]), 1e-5)?;
    close_tensor("state std", &t.data.state_std, &floats(&stats["state_std"]), 1e-5)?;
    close("max return", t.data.max_return(), num(&stats["max_return"]), 1e-6)?;
    let total: usize = t.data.paths.iter().map(|p| p.len).sum();
    let ours: Vec<f32> = t.data.paths.iter().map(|p| p.len as f32 / total as f32).collect();
    close_tensor("sampling probabilities", &ours, &floats(&stats["p_sample"]), 1e-6)?;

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
    for n in 0..STEPS {
        let step = START + n;
        let e = &expect[n];
        let starts: Vec<(usize, usize)> =
            serde_json::from_value(inputs["steps"][n]["starts"].clone()).unwrap();
        ensure(starts == t.starts_for(step), || {
            format!("step {step}: the fixture's draws are not the sampler's")
        })?;
        let batch = t.batch_for(step);
        check_batch(&format!("step {step} batch"), &batch, &want_batches[n])?;
        ensure(q_head_first(c.seed, step) == e["head_first"].as_bool().unwrap(), || {
            format!("step {step}: Q-head coin")
        })?;
        heads.push(q_head_first(c.seed, step));
        ema_steps += usize::from(step > c.ema_start && step.is_multiple_of(c.ema_every));
        close(&format!("step {step} lr"), c.lr_at(c.lr, step), num(&e["lr"]), 1e-12)?;
        close(&format!("step {step} critic lr"), c.lr_at(c.critic_lr, step), num(&e["critic_lr"]), 1e-12)?;
        close(&format!("step {step} eta"), c.eta_at(step), num(&e["eta"]), 1e-12)?;
        // The targets where the critic's loss reads them (real rows, all but the last).
        let y = t.nstep_targets(&batch, &dt_input(&batch, &base), t.critic_target.as_ref().unwrap());
        let read_at = |v: &[f32]| -> Vec<f32> {
            (0..v.len()).filter(|i| i % batch.k < batch.k - 1 && batch.mask[*i] > 0.0).map(|i| v[i]).collect()
        };
        close_tensor(&format!("step {step} n-step targets"), &read_at(&y), &read_at(&floats(&e["y"])), 1e-5)?;
        let losses = t.train_step_on(&batch);
        for (what, got) in
            [("critic", losses.critic), ("bc", losses.bc), ("q", losses.q), ("actor", losses.actor)]
        {
            close(&format!("step {step} {what} loss"), got, num(&e[what]), 1e-4)?;
        }
        let (ga, gc) =
            (t.actor_optim.recorded_gradients().unwrap(), t.critic_optim.recorded_gradients().unwrap());
        close(&format!("step {step} actor grad norm"), ga.norm, num(&e["actor_grad_norm"]), 1e-4)?;
        close(&format!("step {step} critic grad norm"), gc.norm, num(&e["critic_grad_norm"]), 1e-4)?;
        if n == 0 {
            ensure(ga.norm > c.grad_norm && gc.norm > c.grad_norm, || {
                format!(
                    "the clipping should bite at the first step: norms {} and {}, limit {}",
                    ga.norm, gc.norm, c.grad_norm
                )
            })?;
            check_first_gradients(ga, gc)?;
        }
        let tag = format!("step{}", n + 1);
        let got_after = weights(&t);
        let want_after = ["actor", "actor_target", "critic", "critic_target"]
            .map(|w| expected(&format!("{w}_{tag}.safetensors")));
        for (i, what) in ["actor", "actor target", "critic", "critic target"].iter().enumerate() {
            // The EMA actor moves on EMA steps only.
            if i == 1 && !(step > c.ema_start && step.is_multiple_of(c.ema_every)) {
                ensure(got_after[1] == got_before[1], || {
                    format!("step {step}: no EMA step, the target must stay")
                })?;
                continue;
            }
            close_deltas(
                &format!("step {step} {what}"),
                (&got_before[i], &got_after[i]),
                (&want_before[i], &want_after[i]),
            )?;
        }
        got_before = got_after;
        want_before = want_after;
    }
    ensure(heads.contains(&true) && heads.contains(&false), || format!("both Q-head branches: {heads:?}"))?;
    ensure(ema_steps >= 1, || "no EMA step".into())?;

    // Inference from the initial actor and target critics, on the shared draws.
    let mut t = trainer(c.seed);
    t.load_weights(&dir.join("weights")).unwrap();
    let inference = read_json(&dir, "inference.json");
    let want = read_json(&dir, "inference_expected.json");
    for ((name, selection, max_return), (case, want)) in
        cases(&t.data).into_iter().zip(inference.as_array().unwrap().iter().zip(want.as_array().unwrap()))
    {
        ensure(case["name"] == name, || format!("inference case {name}"))?;
        let mut p = policy(&t, selection, max_return);
        p.reset(EPISODE_SEED);
        let mut chosen = Vec::new();
        for (i, o) in observations().iter().enumerate() {
            let d = p.act(o);
            let w = &want["decisions"][i];
            let what = format!("{name} step {i}");
            close_tensor(
                &format!("{what} candidates' return tokens"),
                &d.candidate_rtgs,
                &floats(&w["candidate_rtgs"]),
                1e-5,
            )?;
            close_tensor(&format!("{what} Q scores"), &d.scores, &floats(&w["scores"]), 1e-4)?;
            if selection == Selection::Softmax {
                // The draw's distribution: softmax over the reference's Q scores (the code's
                // `F.softmax(q_value)`), each probability to 1e-4 of the largest.
                let reference = |q: &[f32]| -> Vec<f32> {
                    let max = q.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let e: Vec<f64> = q.iter().map(|v| f64::from(v - max).exp()).collect();
                    let total: f64 = e.iter().sum();
                    e.iter().map(|x| (x / total) as f32).collect()
                };
                let q = floats(&w["scores"]);
                let got: Vec<f32> = d.probabilities.iter().map(|p| *p as f32).collect();
                close_tensor(&format!("{what} softmax probabilities"), &got, &reference(&q), 1e-4)?;
                // The fixture's untrained critics score every candidate alike (a spread of
                // ~1e-5), where any temperature gives the same draw: the same rule on those
                // scores stretched to a spread of 4.
                let (lo, hi) = q.iter().fold((f32::MAX, f32::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
                if hi > lo {
                    let wide: Vec<f32> = q.iter().map(|v| (v - lo) / (hi - lo) * 4.0).collect();
                    let got: Vec<f32> = softmax(&wide).iter().map(|p| *p as f32).collect();
                    close_tensor(
                        &format!("{what} softmax of stretched scores"),
                        &got,
                        &reference(&wide),
                        1e-4,
                    )?;
                }
            }
            ensure(d.chosen == w["chosen"].as_u64().unwrap() as usize, || {
                format!("{what}: the chosen candidate {} against {}", d.chosen, w["chosen"])
            })?;
            close_tensor(&format!("{what} action"), &d.action, &floats(&w["action"]), 1e-4)?;
            chosen.push(d.chosen);
        }
        if selection == Selection::Softmax {
            ensure(chosen.iter().any(|c| *c >= p.settings().rtg_multipliers.len()), || {
                format!("no noisy row chosen: {chosen:?}")
            })?;
        }
    }
    Ok(())
}

/// Switches a mutation off when dropped (a failing check must not leave preflab wrong).
struct Mutated;

impl Mutated {
    fn on(m: Option<Mutation>) -> Mutated {
        mutations::set(m);
        Mutated
    }
}

impl Drop for Mutated {
    fn drop(&mut self) {
        mutations::set(None);
    }
}

/// Issue 36: preflab itself made wrong, at the one place each bug would live (through
/// `preflab::learn::mutations` or its config), must fail the whole parity check; each failure
/// is printed with the check that caught it.
#[test]
fn every_mutation_of_preflab_fails_the_parity_checks() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let c: DtrConfig =
        serde_json::from_value(read_json(&fixture(), "inputs.json")["config"].clone()).unwrap();
    let cases: [(&str, Option<Mutation>, DtrConfig); 7] = [
        ("no clipping", None, DtrConfig { grad_norm: 1e30, ..c.clone() }),
        ("Adam ε 1e-5", Some(Mutation::AdamEpsilon), c.clone()),
        ("EMA decay 0.99", None, DtrConfig { ema_decay: 0.99, ..c.clone() }),
        ("Q-loss weight × 2", Some(Mutation::DoubleQWeight), c.clone()),
        ("returns-to-go shifted by one step", Some(Mutation::ShiftedReturnsToGo), c.clone()),
        ("LayerNorm ε × 100", Some(Mutation::LayerNormEpsilon), c.clone()),
        ("softmax draw at temperature 2", Some(Mutation::SoftmaxTemperature), c.clone()),
    ];
    for (name, m, config) in cases {
        let _m = Mutated::on(m);
        match parity(&config) {
            Ok(()) => panic!("preflab with {name} passes every parity check"),
            Err(caught) => eprintln!("{name}: caught by {caught}"),
        }
    }
    parity(&c).expect("and unmutated it passes");
}

/// Issue 36: `DtrConfig`'s defaults are the authors' code's, as `dtr-spec.md` §13.1 states
/// them (the spec is read, not copied: a changed default or a changed spec fails).
#[test]
fn dtr_config_defaults_are_the_authors_in_dtr_spec() {
    let shared = std::env::var("PREFLAB_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|_| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"));
    let spec = std::fs::read_to_string(shared.join("reference/dtr-spec.md"))
        .expect("dtr-spec.md in the shared folder");
    // Table 13.1's rows: | item | value | source |.
    let row = |item: &str| -> String {
        spec.lines()
            .find_map(|l| {
                let cells: Vec<&str> = l.split('|').map(str::trim).collect();
                (cells.len() > 3 && cells[1] == item).then(|| cells[2].to_string())
            })
            .unwrap_or_else(|| panic!("dtr-spec.md §13.1 has no row {item:?}"))
    };
    let numbers = |item: &str| -> Vec<f64> {
        row(item)
            .split(|ch: char| !(ch.is_ascii_digit() || ch == '.' || ch == 'e' || ch == '-'))
            .filter_map(|t| t.trim_matches(|ch: char| ch == '.' || ch == 'e' || ch == '-').parse().ok())
            .collect()
    };
    let d = DtrConfig::default();
    let cases: [(&str, Vec<f64>); 12] = [
        ("batch size", vec![d.batch_size as f64]),
        ("embed dim / layers / heads", vec![d.embed_dim as f64, d.n_layer as f64, d.n_head as f64]),
        ("MLP inner dim, activation", vec![d.n_inner as f64]),
        ("dropout (resid, attn, embd)", vec![d.dropout]),
        ("actor lr / weight decay", vec![d.lr, d.weight_decay]),
        ("critic lr / weight decay", vec![d.critic_lr, d.critic_weight_decay]),
        ("grad clip (both)", vec![d.grad_norm]),
        ("γ", vec![d.discount]),
        ("critic Polyak τ", vec![d.tau]),
        ("EMA actor", vec![d.ema_decay, d.ema_every as f64, d.ema_start as f64]),
        ("RTG targets", d.rtg_multipliers.clone()),
        ("η2 (BC weight)", vec![d.eta2]),
    ];
    for (item, ours) in cases {
        let spec_numbers = numbers(item);
        assert!(
            spec_numbers.len() >= ours.len()
                && spec_numbers.iter().zip(&ours).all(|(a, b)| (a - b).abs() <= 1e-12 * a.abs().max(1.0)),
            "{item}: DtrConfig::default() has {ours:?}, dtr-spec.md says {:?}",
            row(item)
        );
    }
    // The candidates: 10 per target, σ = 0.1 on the noisy ones, softmax(Q) sampling.
    let inference = row("inference candidates");
    assert!(
        inference.contains("10 per target") && inference.contains("σ = 0.1") && inference.contains("softmax"),
        "{inference}"
    );
    assert_eq!((d.copies_per_target, d.rtg_noise, d.selection), (10, 0.1, Selection::Softmax));
    // η_max: Table D3 (§13.2) sets it per task; the default is hopper-medium-v2's.
    let hopper =
        spec.lines().find(|l| l.starts_with("| hopper-medium-v2 |")).expect("§13.2's hopper-medium-v2 row");
    let eta: f64 = hopper.split('|').map(str::trim).nth(3).unwrap().parse().unwrap();
    assert_eq!(d.eta_max, eta, "η_max default against Table D3's hopper-medium-v2");
}

/// The checks above fail on preflab made wrong in the ways they are meant to catch.
#[test]
fn the_checks_catch_the_bugs_they_are_for() {
    let _one = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let inputs = read_json(&fixture(), "inputs.json");
    let c: DtrConfig = serde_json::from_value(inputs["config"].clone()).unwrap();
    let want_batches = read_json(&fixture(), "expected/batches.json");
    let first = |c: &DtrConfig| {
        let mut t = fixture_trainer(c);
        let batch = t.batch_for(START);
        t.train_step_on(&batch);
        let grads = |o: &preflab::learn::optim::Adam| o.recorded_gradients().unwrap().clone();
        (batch, grads(&t.actor_optim), grads(&t.critic_optim))
    };
    let (batch, actor, critic) = first(&c);
    check_batch("batch", &batch, &want_batches[0]).expect("the right batch passes");
    check_first_gradients(&actor, &critic).expect("the right gradients pass");

    // No clipping: the raw gradients still agree, the clipped ones do not.
    let (_, a, cr) = first(&DtrConfig { grad_norm: 1e30, ..c.clone() });
    let err = check_first_gradients(&a, &cr).expect_err("a step without clipping must fail");
    assert!(err.starts_with("clipped"), "{err}");

    // A LayerNorm gradient 5% off.
    let mut wrong = actor.clone();
    for g in wrong.raw.get_mut("blocks.0.ln_1.gamma").expect("a LayerNorm gain") {
        *g *= 1.05;
    }
    let err = check_first_gradients(&wrong, &critic).expect_err("a 5% LayerNorm error must fail");
    assert!(err.contains("ln_1.gamma"), "{err}");

    // Returns-to-go shifted by one step within each window.
    let mut shifted = batch.clone();
    for w in shifted.returns_to_go.chunks_mut(batch.k + 1) {
        w.rotate_left(1);
        w[batch.k] = 0.0;
    }
    let err = check_batch("batch", &shifted, &want_batches[0]).expect_err("shifted returns-to-go must fail");
    assert!(err.contains("returns-to-go"), "{err}");
}
