//! The paper's metrics (mean trajectory length, collisions, mean reward, mean high-speed
//! reward, saved NFE) with spreads and bootstrap confidence intervals, and ours (plans per
//! episode, NFE per step, wall-clock per step and per plan).

use super::episodes::EvalRun;
use crate::util::rng::Stream;
use serde::Serialize;

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Spread {
    pub mean: f64,
    pub std: f64,
    /// 95% percentile-bootstrap interval of the mean.
    pub ci95: (f64, f64),
}

#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Metrics {
    pub planner: String,
    pub episodes: usize,
    pub length: Spread,
    pub collisions: usize,
    pub collision_rate: Spread,
    pub reward: Spread,
    pub high_speed_reward: f64,
    pub saved_nfe_pct: f64,
    pub plans_per_episode: f64,
    /// U-Net forwards per env step, counting K per plan (the per-trajectory convention).
    pub nfe_per_step: f64,
    /// Batched U-Net forwards actually run per env step (shared calls counted once).
    pub batched_nfe_per_step: f64,
    pub wall_ms_per_step: f64,
    pub wall_ms_per_plan: f64,
    pub sampling_ms_per_batched_nfe: f64,
    pub sim_s: f64,
    pub ensemble_s: f64,
    pub sampling_s: f64,
    pub other_s: f64,
}

/// Mean, population std and a seeded percentile bootstrap of the mean (`resamples` draws).
pub fn spread(v: &[f64], resamples: usize, seed: u64) -> Spread {
    let n = v.len();
    if n == 0 {
        return Spread {
            mean: f64::NAN,
            std: f64::NAN,
            ci95: (f64::NAN, f64::NAN),
        };
    }
    let mean = v.iter().sum::<f64>() / n as f64;
    let std = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64).sqrt();
    let [lo, hi] =
        percentile_ci(v, resamples, &mut Stream::new(seed, &[0xB007])).unwrap_or([mean; 2]);
    Spread {
        mean,
        std,
        ci95: (lo, hi),
    }
}

/// The 2.5 and 97.5 percentiles of the means of `resamples` bootstrap draws of `v` (`None`
/// without data or draws).
pub fn percentile_ci(v: &[f64], resamples: usize, rng: &mut Stream) -> Option<[f64; 2]> {
    let n = v.len();
    if n == 0 || resamples == 0 {
        return None;
    }
    let mut means: Vec<f64> = (0..resamples)
        .map(|_| (0..n).map(|_| v[rng.below(n)]).sum::<f64>() / n as f64)
        .collect();
    means.sort_by(f64::total_cmp);
    let at = |q: f64| means[((q * (resamples - 1) as f64).round() as usize).min(resamples - 1)];
    Some([at(0.025), at(0.975)])
}

impl Metrics {
    pub fn from_run(run: &EvalRun, seed: u64) -> Metrics {
        let ep = &run.episodes;
        let f = |g: &dyn Fn(&super::episodes::EpisodeRecord) -> f64| -> Vec<f64> {
            ep.iter().map(g).collect()
        };
        let a = &run.acct;
        let steps = a.env_steps.max(1) as f64;
        let n = ep.len().max(1) as f64;
        let hs = f(&|e| e.high_speed);
        Metrics {
            planner: run.planner.clone(),
            episodes: ep.len(),
            length: spread(&f(&|e| e.len as f64), 1000, seed),
            collisions: ep.iter().filter(|e| e.crashed).count(),
            collision_rate: spread(&f(&|e| e.crashed as u8 as f64), 1000, seed),
            reward: spread(&f(&|e| e.ret), 1000, seed),
            high_speed_reward: hs.iter().sum::<f64>() / n,
            saved_nfe_pct: a.saved_nfe_pct(run.nfe_per_plan, &run.kind),
            plans_per_episode: a.plans as f64 / n,
            nfe_per_step: a.plan_nfe(run.nfe_per_plan, &run.kind) as f64 / steps,
            batched_nfe_per_step: a.nfe as f64 / steps,
            wall_ms_per_step: 1e3 * run.wall_s / steps,
            // NaN without plans (bc), rather than the run's whole wall time.
            wall_ms_per_plan: match a.plans {
                0 => f64::NAN,
                p => 1e3 * run.wall_s / p as f64,
            },
            sampling_ms_per_batched_nfe: 1e3 * a.sampling_s / a.nfe.max(1) as f64,
            sim_s: a.sim_s,
            ensemble_s: a.ensemble_s,
            sampling_s: a.sampling_s,
            other_s: (run.wall_s - a.sim_s - a.ensemble_s - a.sampling_s).max(0.0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::episodes::EpisodeRecord;
    use crate::plan::planner::{Accounting, PlannerKind, PlannerSpec};

    fn episode(index: u64, len: usize, crashed: bool, ret: f64, high_speed: f64) -> EpisodeRecord {
        EpisodeRecord {
            index,
            seed: index,
            len,
            crashed,
            ret,
            high_speed,
            plans: 0,
        }
    }

    /// Three made-up episodes, every figure worked out by hand.
    #[test]
    fn metrics_of_made_up_episodes_are_the_hand_computed_ones() {
        let acct = Accounting {
            env_steps: 250,
            plans: 50,
            warm_plans: 0,
            nfe: 120,
            sampling_s: 6.0,
            sim_s: 1.0,
            ensemble_s: 2.0,
            ..Accounting::default()
        };
        let run = EvalRun {
            planner: "adaptive(eps=0.1)".into(),
            kind: PlannerKind::NoReplan.into(),
            episodes: vec![
                episode(0, 100, false, 80.0, 0.5),
                episode(1, 50, true, 30.0, 0.2),
                episode(2, 100, false, 70.0, 0.2),
            ],
            acct,
            nfe_per_plan: 10,
            wall_s: 12.5,
            trace: None,
        };
        let m = Metrics::from_run(&run, 3);
        assert_eq!((m.episodes, m.collisions), (3, 1));
        let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
        // length: mean 250 / 3; population variance ((50/3)^2 2 + (100/3)^2) / 3 = 5000 / 9.
        assert!(close(m.length.mean, 250.0 / 3.0));
        assert!(close(m.length.std, (5000.0f64 / 9.0).sqrt()));
        assert!(close(m.collision_rate.mean, 1.0 / 3.0));
        assert!(close(m.reward.mean, 60.0));
        assert!(close(m.high_speed_reward, 0.3));
        // 50 plans of K 10 over 250 steps: 500 / 250 = 2 NFE a step, saved 1 - 50 / 250.
        assert!(close(m.saved_nfe_pct, 80.0));
        assert!(close(m.nfe_per_step, 2.0));
        assert!(close(m.plans_per_episode, 50.0 / 3.0));
        assert!(close(m.batched_nfe_per_step, 120.0 / 250.0));
        assert!(close(m.wall_ms_per_step, 50.0));
        assert!(close(m.wall_ms_per_plan, 250.0));
        assert!(close(m.sampling_ms_per_batched_nfe, 50.0));
        assert!(close(m.other_s, 3.5));
        // Every interval holds its mean and lies within the data's range.
        for s in [&m.length, &m.collision_rate, &m.reward] {
            assert!(s.ci95.0 <= s.mean && s.mean <= s.ci95.1, "{s:?}");
        }
        assert!(m.length.ci95.0 >= 50.0 && m.length.ci95.1 <= 100.0);
        // 20 of the 50 plans warm at k_w 2: 30 * 10 + 20 * 2 = 340 NFE, saved 1 - 340 / 2500.
        let warm = EvalRun {
            kind: PlannerSpec::warm(PlannerKind::Continuous, 2),
            acct: Accounting {
                warm_plans: 20,
                ..run.acct.clone()
            },
            ..run.clone()
        };
        let w = Metrics::from_run(&warm, 3);
        assert!(close(w.nfe_per_step, 340.0 / 250.0));
        assert!(close(w.saved_nfe_pct, 100.0 * (1.0 - 340.0 / 2500.0)));
    }

    #[test]
    fn bootstrap_interval_brackets_the_mean_and_shrinks_with_n() {
        let small: Vec<f64> = (0..20).map(|i| (i % 5) as f64).collect();
        let big: Vec<f64> = (0..2000).map(|i| (i % 5) as f64).collect();
        let s = spread(&small, 1000, 1);
        let b = spread(&big, 1000, 1);
        assert!((s.mean - 2.0).abs() < 1e-12 && (b.mean - 2.0).abs() < 1e-12);
        assert!(s.ci95.0 < 2.0 && s.ci95.1 > 2.0);
        assert!(b.ci95.1 - b.ci95.0 < (s.ci95.1 - s.ci95.0) / 3.0);
        assert!((s.std - 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(spread(&small, 1000, 1), s, "seeded");
    }
}
