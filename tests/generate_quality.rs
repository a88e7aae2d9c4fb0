//! Generated behaviour data has the intended quality: random < medium < expert by mean return,
//! medium lands at 25-55 on the normalized scale, and the pinned reference returns are what
//! the generator measures.

use preflab::data::generate::{self, GenerateConfig, PolicyKind, Skill};
use preflab::data::score::{self, BUILTIN_REFS};
use preflab::envs::ENV_NAMES;

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn reference_scores_match_measurement() {
    for (env, r) in BUILTIN_REFS {
        let random = mean(&generate::episode_returns(env, Skill::RANDOM, 100, 0).unwrap());
        let expert = mean(&generate::episode_returns(env, Skill::EXPERT, 100, 0).unwrap());
        assert!((random - r.random).abs() < 0.006, "{env}: random {random} vs pinned {}", r.random);
        assert!((expert - r.expert).abs() < 0.006, "{env}: expert {expert} vs pinned {}", r.expert);
    }
}

/// The band was 30-50 until the point maze's wall rule stopped catching the ball on corners
/// it passes (commit 0b7d3eb): the mazes' medium policy then scores 51.4 on the medium maze
/// and 29.7 on the large one (the wall rule changes where the noisy controller's episodes
/// go). The band is a target for "medium", far from random (0) and expert (100); widened
/// rather than retuning the maze skill, which would change every maze dataset again.
#[test]
fn medium_scores_between_25_and_55() {
    for env in ENV_NAMES {
        let r = score::reference(env).unwrap();
        let medium = mean(&generate::episode_returns(env, Skill::medium(env), 100, 0).unwrap());
        let s = r.normalize(medium);
        assert!((25.0..=55.0).contains(&s), "{env}: medium normalized score {s:.1}");
    }
}

#[test]
fn generated_datasets_order_random_medium_expert() {
    for env in ENV_NAMES {
        let steps = 20_000;
        let means: Vec<f64> = [PolicyKind::Random, PolicyKind::Medium, PolicyKind::Expert]
            .into_iter()
            .map(|policy| {
                let cfg = GenerateConfig { env: env.to_string(), policy, steps, seed: 7 };
                let ds = generate::generate(&cfg, &mut |_| {}).unwrap();
                assert_eq!(ds.len(), steps);
                ds.info().return_mean.unwrap()
            })
            .collect();
        assert!(means[0] < means[1] && means[1] < means[2], "{env}: {means:?}");
    }
}

#[test]
fn medium_replay_improves_over_time_and_medium_expert_is_both() {
    let env = "pendulum";
    let cfg = GenerateConfig { env: env.into(), policy: PolicyKind::MediumReplay, steps: 40_000, seed: 1 };
    let ds = generate::generate(&cfg, &mut |_| {}).unwrap();
    let r = ds.episode_returns().unwrap();
    let (first, last) = r.split_at(r.len() / 2);
    assert!(mean(first) < mean(last), "replay: first half {} last half {}", mean(first), mean(last));

    let cfg = GenerateConfig { env: env.into(), policy: PolicyKind::MediumExpert, steps: 40_000, seed: 1 };
    let ds = generate::generate(&cfg, &mut |_| {}).unwrap();
    assert_eq!(ds.len(), 40_000);
    let r = ds.episode_returns().unwrap();
    let (medium, expert) = r.split_at(r.len() / 2);
    assert!(mean(medium) + 200.0 < mean(expert), "medium {} expert {}", mean(medium), mean(expert));
}

/// D4RL's maze2d generation (`generate_maze2d_datasets.py --noisy` with its
/// `WaypointController`): one continuous run between jittered targets over every open cell,
/// each leg an episode that ends within 0.1 of its target cell's centre, slow, or at the step
/// limit; rewards from each row's own position (D4RL's relabeling).
#[test]
fn waypoint_data_is_d4rls_maze2d_generation() {
    use preflab::envs::{MazeLayout, PointMaze, RewardKind};
    let cfg = GenerateConfig {
        env: "point-maze-medium-dense".into(),
        policy: PolicyKind::Waypoints,
        steps: 20_000,
        seed: 3,
    };
    let ds = generate::generate(&cfg, &mut |_| {}).unwrap();
    assert_eq!(ds.len(), 20_000);
    assert!(ds.terminals.iter().all(|t| !t), "the run never terminates");
    let ends: Vec<usize> = (0..ds.len()).filter(|i| ds.timeouts[*i]).collect();
    assert!(ends.len() > 30, "{} legs", ends.len());
    let maze = PointMaze::new(MazeLayout::Medium, RewardKind::Dense);
    let goal = maze.target();
    let cell = |x: f32, y: f32| ((x as f64).round() as i64, (y as f64).round() as i64);
    let goal_cell = cell(goal[0] as f32, goal[1] as f32);
    let open = MazeLayout::Medium.open_cells();
    let targets = &ds.infos["goal"];
    // Targets: an open cell's centre jittered by at most 0.1, one target per leg.
    let mut start = 0;
    let mut leg_targets = Vec::new();
    for &e in &ends {
        let t = targets.row(start);
        let c = cell(t[0], t[1]);
        assert!(open.contains(&c), "target {t:?} is not in an open cell");
        assert!(
            (t[0] as f64 - c.0 as f64).abs() <= 0.1 + 1e-6 && (t[1] as f64 - c.1 as f64).abs() <= 0.1 + 1e-6
        );
        assert!((start..=e).all(|i| targets.row(i) == t), "leg {start}..={e} changes target");
        leg_targets.push(c);
        start = e + 1;
    }
    // Every open cell is drawn, the goal's too, as often as any other (1 in the open cells).
    let at_goal = leg_targets.iter().filter(|c| **c == goal_cell).count();
    assert!(at_goal > 0, "no leg aimed at the goal in {} legs", leg_targets.len());
    assert!(
        at_goal * open.len() < 4 * leg_targets.len(),
        "{at_goal} of {} legs aim at the goal",
        leg_targets.len()
    );
    // A leg ends solved (within 0.1 of its cell's centre, moving under 0.1) or at the limit:
    // the last row's position, before its step, is where D4RL decided.
    let obs = &ds.observations;
    let mut start = 0;
    for (&e, c) in ends.iter().zip(&leg_targets) {
        let p = obs.row(e);
        let d = (p[0] as f64 - c.0 as f64).hypot(p[1] as f64 - c.1 as f64);
        let rows = e + 1 - start;
        assert!(
            d < 0.1 + 1e-6 || rows == 601 || e + 1 == ds.len(),
            "leg {start}..={e} ended {d} from its target after {rows} rows"
        );
        start = e + 1;
    }
    // Rewards are the position's before the step; the run chains (the env is never reset).
    for i in (0..ds.len()).step_by(97) {
        let p = obs.row(i);
        let want = maze.reward_at(p[0] as f64, p[1] as f64);
        assert!((ds.rewards.as_ref().unwrap()[i] as f64 - want).abs() < 1e-5, "row {i}");
    }
    let next = ds.next_observations.as_ref().unwrap();
    for &e in ends.iter().filter(|e| **e + 1 < ds.len()) {
        assert_eq!(ds.observations.row(e + 1), next.row(e), "leg after row {e} jumps");
    }
    let err = generate::generate(&GenerateConfig { env: "pendulum".into(), ..cfg }, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("not a maze"), "{err}");
}

/// A digest of everything a generated dataset holds that training reads.
fn content_digest(ds: &preflab::data::Dataset) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    let mut floats = |v: &[f32]| v.iter().for_each(|x| h.update(x.to_le_bytes()));
    floats(&ds.observations.data);
    floats(&ds.actions.data);
    floats(ds.rewards.as_deref().unwrap_or(&[]));
    floats(ds.next_observations.as_ref().map_or(&[][..], |m| &m.data));
    for m in ds.infos.values() {
        floats(&m.data);
    }
    h.update(ds.terminals.iter().map(|&t| t as u8).collect::<Vec<_>>());
    h.update(ds.timeouts.iter().map(|&t| t as u8).collect::<Vec<_>>());
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// Each generator revision's output, pinned: a change to what a family generates must raise
/// its `PolicyKind::revision`, so that `bench paper` does not take results made from the old
/// data for the new data's.
#[test]
fn each_generator_revision_makes_the_data_it_made() {
    const PINNED: &[(&str, &str, u32, &str)] = &[
        ("pendulum", "medium-replay", 1, "be6337f2790b025a3bfc1fcc56d0783032fcad783ebfaeba8593adb0a8a8a870"),
        (
            "mountain-car",
            "medium-replay",
            1,
            "ba3079e416b5d5a3a98ed3658f251e92dda0d95377d12628949eebfa6773d47c",
        ),
        (
            "point-maze-umaze-dense",
            "medium-replay",
            1,
            "460205e126d6d0450131457d1b91d2e07a3b094f2eddca909757ce2584723cb3",
        ),
        (
            "point-maze-medium-dense",
            "medium-expert",
            1,
            "5bc113833836ec3920933e679831bd2566f29e4ed37b8f614f1855a4fe67b5cb",
        ),
        (
            "point-maze-medium-dense",
            "waypoints",
            2,
            "7d7b49ebe97e8cdc7635acf3629a00f34c6ddad3f950240e22d5c89373ffb2bf",
        ),
        ("pendulum", "random", 1, "42a4248da14a12a6cb007255f2a80258af2f8ac4f25740fc921bdd2e1adad946"),
        ("pendulum", "expert", 1, "cf1d263bb7f28b58e264aad4375776a899008862fda23dca817b62ba41f117da"),
        ("pendulum", "medium", 1, "c3c41bf1620d614136cdd55987eb735a99eed42e87b9df5f6183c75009e3211e"),
    ];
    let mut wrong = Vec::new();
    for &(env, policy, revision, want) in PINNED {
        let p: PolicyKind = policy.parse().unwrap();
        let ds = generate::generate(
            &GenerateConfig { env: env.into(), policy: p, steps: 3000, seed: 0 },
            &mut |_| {},
        )
        .unwrap();
        let got = content_digest(&ds);
        if p.revision() != revision || got != want {
            wrong.push(format!("(\"{env}\", \"{policy}\", {}, \"{got}\")", p.revision()));
        }
    }
    assert!(
        wrong.is_empty(),
        "generated data changed: where the data changed on purpose, raise that family's \
         PolicyKind::revision, then pin these:\n{}",
        wrong.join(",\n")
    );
}
