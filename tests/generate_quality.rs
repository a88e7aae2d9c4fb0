//! Generated behaviour data has the intended quality: random < medium < expert by mean return,
//! medium lands at 30-50 on the normalized scale, and the pinned reference returns are what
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

#[test]
fn medium_scores_between_30_and_50() {
    for env in ENV_NAMES {
        let r = score::reference(env).unwrap();
        let medium = mean(&generate::episode_returns(env, Skill::medium(env), 100, 0).unwrap());
        let s = r.normalize(medium);
        assert!((30.0..=50.0).contains(&s), "{env}: medium normalized score {s:.1}");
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

/// D4RL's maze2d generation: one continuous run between random cells that are never the goal,
/// each leg an episode; no leg aims at the goal, so a policy that reaches it stitches legs.
#[test]
fn waypoint_data_never_aims_at_the_goal_and_runs_on_between_legs() {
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
    let goal =
        preflab::envs::PointMaze::new(preflab::envs::MazeLayout::Medium, preflab::envs::RewardKind::Dense)
            .target();
    let cell = |x: f32, y: f32| ((x as f64).round() as i64, (y as f64).round() as i64);
    let goal_cell = cell(goal[0] as f32, goal[1] as f32);
    let targets = &ds.infos["goal"];
    assert!(
        (0..ds.len()).all(|i| cell(targets.row(i)[0], targets.row(i)[1]) != goal_cell),
        "a leg aimed at the goal"
    );
    // Each leg starts where the last one stopped (the env is not reset).
    let next = ds.next_observations.as_ref().unwrap();
    for &e in ends.iter().filter(|e| **e + 1 < ds.len()) {
        assert_eq!(ds.observations.row(e + 1), next.row(e), "leg after row {e} jumps");
    }
    // Legs end at their own targets, almost never at the goal.
    let at_goal = ends.iter().filter(|e| cell(next.row(**e)[0], next.row(**e)[1]) == goal_cell).count();
    assert!(at_goal * 50 <= ends.len(), "{at_goal} of {} legs end at the goal", ends.len());
    let err = generate::generate(&GenerateConfig { env: "pendulum".into(), ..cfg }, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("not a maze"), "{err}");
}
