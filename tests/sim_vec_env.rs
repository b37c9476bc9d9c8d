//! Vectorised environments: thread-count independence, auto-reset, and agreement with single
//! environments.

use adaplan::sim::rng::Pcg64;
use adaplan::sim::vec_env::{Batch, env_seeds, stack_obs};
use adaplan::sim::{EnvConfig, HighwayEnv, Step, VecEnv};

/// Runs `n` environments for `steps` steps with seeded random actions, on `threads` threads.
fn run(cfg: &EnvConfig, n: usize, steps: usize, threads: usize) -> (Vec<Vec<Step>>, VecEnv) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let mut envs = VecEnv::new(cfg, n).unwrap().with_auto_reset(true);
        envs.reset(&env_seeds(5, n)).unwrap();
        let mut pick = Pcg64::from_seed(99);
        let out = (0..steps)
            .map(|_| {
                let a: Vec<usize> = (0..n).map(|_| pick.choice(5) as usize).collect();
                envs.step(&a).unwrap()
            })
            .collect();
        (out, envs)
    })
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let mut cfg = EnvConfig::preset("highway-fast-v0").unwrap();
    cfg.duration = 6.0; // several auto-resets within the run
    let (a, ea) = run(&cfg, 5, 14, 1);
    let (b, eb) = run(&cfg, 5, 14, 2);
    assert_eq!(a, b);
    for (x, y) in ea.envs().iter().zip(eb.envs()) {
        assert_eq!(x.vehicles(), y.vehicles());
    }
    let resets = a.iter().flatten().filter(|s| s.final_obs.is_some()).count();
    assert!(resets >= 5, "auto-reset happened ({resets})");
}

#[test]
fn each_vec_env_member_matches_a_lone_environment() {
    let cfg = EnvConfig::preset("highway-fast-v0").unwrap();
    let seeds = env_seeds(11, 3);
    let mut v = VecEnv::new(&cfg, 3).unwrap();
    let obs = v.reset(&seeds).unwrap();
    let actions = [[3, 1, 0], [2, 4, 1], [1, 1, 3], [0, 2, 2]];
    let steps: Vec<Vec<Step>> = actions.iter().map(|a| v.step(a).unwrap()).collect();
    for (i, &seed) in seeds.iter().enumerate() {
        let mut e = HighwayEnv::new(&cfg).unwrap();
        assert_eq!(e.reset(seed), obs[i]);
        for (k, a) in actions.iter().enumerate() {
            assert_eq!(e.step(a[i]).unwrap(), steps[k][i], "env {i} step {k}");
        }
    }
    assert_eq!(stack_obs(&steps[0]).len(), 3 * 25);
    let b = Batch::from_steps(&steps[1]);
    assert_eq!(b.obs[25..50], steps[1][1].obs[..]);
    assert_eq!(
        b.reward,
        steps[1].iter().map(|s| s.reward).collect::<Vec<_>>()
    );
    assert_eq!(
        (b.terminated.len(), b.truncated.len(), b.crashed.len()),
        (3, 3, 3)
    );
    assert_ne!(obs[0], obs[1], "different seeds give different traffic");
}

#[test]
fn wrong_batch_sizes_and_actions_are_errors() {
    let cfg = EnvConfig::preset("highway-fast-v0").unwrap();
    let mut v = VecEnv::new(&cfg, 2).unwrap();
    assert!(
        v.reset(&[1])
            .unwrap_err()
            .to_string()
            .contains("1 seeds for 2")
    );
    assert!(
        v.step(&[1, 2, 3])
            .unwrap_err()
            .to_string()
            .contains("3 actions for 2")
    );
    let e = v.step(&[1, 5]).unwrap_err().to_string();
    assert!(e.contains("action 5"), "{e}");
    assert!(VecEnv::new(&cfg, 0).is_err());
}

#[test]
fn seeds_of_an_environment_do_not_depend_on_the_batch_size() {
    assert_eq!(env_seeds(3, 4)[..2], env_seeds(3, 2)[..]);
    assert_ne!(env_seeds(3, 2), env_seeds(4, 2));
}

/// highway-env 1.12.1 (`highway-fast-v0`): `reset(seed=3)`, 4 IDLE steps, `reset()`, then
/// `reset()` again; values printed by highway-env itself (libm mode). Auto-reset relies on this.
#[test]
fn unseeded_resets_continue_the_generator_like_highway_env() {
    let cfg = EnvConfig::preset("highway-fast-v0").unwrap();
    let mut env = HighwayEnv::new(&cfg).unwrap();
    env.reset(3);
    for _ in 0..4 {
        env.step(1).unwrap();
    }
    env.reset_unseeded();
    let v = env.vehicles();
    let x: Vec<f64> = v[..4].iter().map(|v| v.x).collect();
    let speed: Vec<f64> = v[..4].iter().map(|v| v.speed).collect();
    assert_eq!(
        x,
        [
            154.76796691762308,
            176.96419989358566,
            198.72300876855826,
            221.98210803012074
        ]
    );
    assert_eq!(
        v[..4].iter().map(|v| v.y).collect::<Vec<_>>(),
        [8.0, 4.0, 8.0, 4.0]
    );
    assert_eq!(
        speed,
        [
            25.0,
            21.162281273612894,
            21.580582744396544,
            21.89027330516835
        ]
    );
    let delta: Vec<f64> = v[1..4]
        .iter()
        .map(|v| match v.driver {
            adaplan::sim::vehicle::Driver::Idm { delta, .. } => delta,
            _ => unreachable!(),
        })
        .collect();
    assert_eq!(
        delta,
        [3.584894772165468, 4.358641932165904, 4.349460411189537]
    );
    env.reset_unseeded();
    let x2: Vec<f64> = env.vehicles()[..3].iter().map(|v| v.x).collect();
    assert_eq!(
        x2,
        [155.87273018909502, 177.41970684296325, 200.73251918162532]
    );
}
