//! The paper's Table 1 layout (plus our columns) as markdown.

use crate::eval::metrics::Metrics;

fn pm(mean: f64, std: f64, digits: usize) -> String {
    format!("{mean:.digits$} (± {std:.digits$})")
}

/// One row per planner: the paper's five columns, then ours.
pub fn table1(rows: &[Metrics]) -> String {
    let mut s = String::from(
        "| Model | Mean Trajectory Length | Num. Collisions | Mean Reward | Mean High-Speed Reward | Saved NFE (%) | episodes | length 95% CI | collision rate | plans / episode | NFE / step | ms / step | ms / plan |\n\
         |---|---|---:|---|---:|---:|---:|---|---:|---:|---:|---:|---:|\n",
    );
    for m in rows {
        s += &format!(
            "| {} | {} | {} | {} | {:.3} | {:.1} | {} | [{:.1}, {:.1}] | {:.3} | {:.2} | {:.2} | {:.2} | {:.1} |\n",
            m.planner,
            pm(m.length.mean, m.length.std, 1),
            m.collisions,
            pm(m.reward.mean, m.reward.std, 2),
            m.high_speed_reward,
            m.saved_nfe_pct,
            m.episodes,
            m.length.ci95.0,
            m.length.ci95.1,
            m.collision_rate.mean,
            m.plans_per_episode,
            m.nfe_per_step,
            m.wall_ms_per_step,
            m.wall_ms_per_plan,
        );
    }
    s
}

/// Where the time went, per planner.
pub fn time_split(rows: &[Metrics]) -> String {
    let mut s = String::from(
        "| Model | sim s | ensemble s | sampling s | other s | sampling ms / batched NFE |\n|---|---:|---:|---:|---:|---:|\n",
    );
    for m in rows {
        s += &format!(
            "| {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |\n",
            m.planner,
            m.sim_s,
            m.ensemble_s,
            m.sampling_s,
            m.other_s,
            m.sampling_ms_per_batched_nfe
        );
    }
    s
}
