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
        let warm = run.kind.warm_start_steps;
        Metrics {
            planner: run.planner.clone(),
            episodes: ep.len(),
            length: spread(&f(&|e| e.len as f64), 1000, seed),
            collisions: ep.iter().filter(|e| e.crashed).count(),
            collision_rate: spread(&f(&|e| e.crashed as u8 as f64), 1000, seed),
            reward: spread(&f(&|e| e.ret), 1000, seed),
            high_speed_reward: hs.iter().sum::<f64>() / n,
            saved_nfe_pct: a.saved_nfe_pct(run.nfe_per_plan, warm),
            plans_per_episode: a.plans as f64 / n,
            nfe_per_step: a.plan_nfe(run.nfe_per_plan, warm) as f64 / steps,
            batched_nfe_per_step: a.nfe as f64 / steps,
            wall_ms_per_step: 1e3 * run.wall_s / steps,
            wall_ms_per_plan: 1e3 * run.wall_s / a.plans.max(1) as f64,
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
