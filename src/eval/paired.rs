//! Paired differences between planners. Every planner plays the same seeded episodes, so the
//! fair comparison of two planners is the mean of their per-episode differences, with a
//! bootstrap that resamples episodes (both planners' values of an episode together). Two
//! marginal CIs that overlap say little; this interval says whether the difference is real.

use super::episodes::{EpisodeRecord, EvalRun};
use super::metrics::percentile_ci;
use crate::util::rng::Stream;
use serde::{Deserialize, Serialize};

/// Bootstrap resamples of each paired interval.
pub const RESAMPLES: usize = 2000;

/// a minus b in one metric over the episodes both played.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedDiff {
    pub a: String,
    pub b: String,
    /// "length", "collision_rate", "reward" or "high_speed".
    pub metric: String,
    /// Shared episodes.
    pub episodes: usize,
    pub diff: f64,
    /// 95 % paired-bootstrap percentile interval of `diff`.
    pub ci95: [f64; 2],
}

/// One episode's value of a metric.
type PerEpisode = fn(&EpisodeRecord) -> f64;

/// The per-episode value of each reported metric.
pub const METRICS: [(&str, PerEpisode); 4] = [
    ("length", |e| e.len as f64),
    ("collision_rate", |e| e.crashed as u8 as f64),
    ("reward", |e| e.ret),
    // How fast it drives: length and collisions alone are won by never speeding up.
    ("high_speed", |e| e.high_speed),
];

/// Mean of `d` and its seeded percentile-bootstrap 95 % interval.
pub fn mean_ci(d: &[f64], resamples: usize, seed: u64) -> (f64, [f64; 2]) {
    let n = d.len();
    if n == 0 {
        return (f64::NAN, [f64::NAN; 2]);
    }
    let mean = d.iter().sum::<f64>() / n as f64;
    let ci = percentile_ci(d, resamples, &mut Stream::new(seed, &[0xFA12]));
    (mean, ci.unwrap_or([mean; 2]))
}

/// Per-episode differences a - b over the episode indices both runs hold, in index order.
fn differences(a: &EvalRun, b: &EvalRun, f: PerEpisode) -> Vec<f64> {
    let by_index: std::collections::BTreeMap<u64, &EpisodeRecord> =
        b.episodes.iter().map(|e| (e.index, e)).collect();
    a.episodes
        .iter()
        .filter_map(|ea| by_index.get(&ea.index).map(|eb| f(ea) - f(eb)))
        .collect()
}

/// a - b in every metric over the episodes both played.
pub fn pair(a: &EvalRun, b: &EvalRun, seed: u64) -> Vec<PairedDiff> {
    pool(&[(a, b)], seed)
}

/// a - b in every metric, pooled over several pairs of runs (the same change at several
/// seeds): each pair's differences over the episodes both of it played, all resampled
/// together. Named after the first pair; no pairs, no rows.
pub fn pool(pairs: &[(&EvalRun, &EvalRun)], seed: u64) -> Vec<PairedDiff> {
    let Some(&(a, b)) = pairs.first() else {
        return Vec::new();
    };
    METRICS
        .iter()
        .map(|&(metric, f)| {
            let d: Vec<f64> = pairs
                .iter()
                .flat_map(|(x, y)| differences(x, y, f))
                .collect();
            let (diff, ci95) = mean_ci(&d, RESAMPLES, seed);
            PairedDiff {
                a: a.planner.clone(),
                b: b.planner.clone(),
                metric: metric.into(),
                episodes: d.len(),
                diff,
                ci95,
            }
        })
        .collect()
}

/// Every unordered pair of runs (in the order given: a before b), every metric.
pub fn all_pairs(runs: &[&EvalRun], seed: u64) -> Vec<PairedDiff> {
    let mut out = Vec::new();
    for (i, a) in runs.iter().enumerate() {
        for b in &runs[i + 1..] {
            out.extend(pair(a, b, seed));
        }
    }
    out
}

/// A markdown table of the differences: one row per pair, one column per metric.
pub fn markdown(pairs: &[PairedDiff]) -> String {
    let mut s = String::from(
        "### Paired differences (a - b over the shared seeded episodes, 95 % paired-bootstrap CI)\n\n\
         | a | b | episodes | length | collision rate | reward | high-speed reward |\n|---|---|---:|---:|---:|---:|---:|\n",
    );
    for row in pairs.chunks(METRICS.len()) {
        let cell = |p: &PairedDiff| {
            let digits = match p.metric.as_str() {
                "collision_rate" | "high_speed" => 3,
                _ => 1,
            };
            format!(
                "{:+.d$} [{:+.d$}, {:+.d$}]",
                p.diff,
                p.ci95[0],
                p.ci95[1],
                d = digits
            )
        };
        let cells: Vec<String> = row.iter().map(cell).collect();
        s += &format!(
            "| {} | {} | {} | {} |\n",
            row[0].a,
            row[0].b,
            row[0].episodes,
            cells.join(" | ")
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plan::planner::{Accounting, PlannerKind};

    fn run(name: &str, lens: &[(u64, usize)]) -> EvalRun {
        EvalRun {
            planner: name.into(),
            kind: PlannerKind::Continuous.into(),
            episodes: lens
                .iter()
                .map(|&(index, len)| EpisodeRecord {
                    index,
                    seed: index,
                    len,
                    crashed: len < 100,
                    ret: len as f64 / 2.0,
                    high_speed: len as f64 / 1000.0,
                    plans: 1,
                })
                .collect(),
            acct: Accounting::default(),
            nfe_per_plan: 1,
            wall_s: 0.0,
            trace: None,
        }
    }

    #[test]
    fn a_constant_paired_gap_is_certain_even_when_the_marginals_overlap() {
        // Episode difficulty varies widely, b is always 3 steps shorter: the marginal means'
        // intervals overlap, the paired one is exactly [3, 3].
        let la: Vec<(u64, usize)> = (0..40).map(|i| (i, 10 + (i as usize * 37) % 80)).collect();
        let lb: Vec<(u64, usize)> = la.iter().map(|&(i, l)| (i, l - 3)).collect();
        let p = all_pairs(&[&run("a", &la), &run("b", &lb)], 7);
        assert_eq!(p.len(), 4);
        let len = &p[0];
        assert_eq!((len.metric.as_str(), len.episodes), ("length", 40));
        assert!(
            (len.diff - 3.0).abs() < 1e-12 && len.ci95 == [3.0, 3.0],
            "{len:?}"
        );
        let la_v: Vec<f64> = la.iter().map(|x| x.1 as f64).collect();
        let lb_v: Vec<f64> = lb.iter().map(|x| x.1 as f64).collect();
        let (ma, ca) = mean_ci(&la_v, RESAMPLES, 7);
        let (mb, cb) = mean_ci(&lb_v, RESAMPLES, 7);
        assert!(
            ca[0] < mb && cb[1] > ma,
            "the marginals should overlap here"
        );
        assert!((p[2].diff - 1.5).abs() < 1e-12, "reward = len / 2");
        assert_eq!(p[3].metric, "high_speed");
        assert!((p[3].diff - 0.003).abs() < 1e-12, "high speed = len / 1000");
    }

    #[test]
    fn only_shared_episodes_are_paired_and_noise_widens_the_interval() {
        let a = run("a", &[(0, 50), (1, 60), (2, 70), (5, 100)]);
        let b = run("b", &[(1, 40), (2, 90), (0, 50), (9, 1)]);
        let p = &all_pairs(&[&a, &b], 1)[0];
        assert_eq!(p.episodes, 3);
        // differences 0, +20, -20
        assert!(p.diff.abs() < 1e-12);
        assert!(p.ci95[0] < 0.0 && p.ci95[1] > 0.0, "{p:?}");
        let md = markdown(&all_pairs(&[&a, &b], 1));
        assert!(md.contains("| a | b | 3 | +0.0 ["), "{md}");
    }
}
