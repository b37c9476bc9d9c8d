//! The offline dataset: whole episodes of (observation, action, reward, flags), stored as one
//! safetensors file that numpy reads directly (docs/stages.md, "Expert and dataset").
//!
//! Tensors (T transitions, E episodes):
//! `observations` F32 [T, obs_dim], `actions` I64 [T], `rewards` F32 [T], `terminals` I64 [T]
//! (1 where the episode ended by a crash), `timeouts` I64 [T] (1 where it hit the time limit),
//! `episode_starts` I64 [E] (index of each episode's first transition; episodes are contiguous
//! and in order), `episode_lengths` I64 [E], `episode_seeds` I64 [E] (the reset seed's 64 bits).
//! Optional: `effective_actions` I64 [T], the executed action as (s_t, s_t+1) shows it (IDLE
//! where the action changed nothing; `HighwayEnv::effective_action`), in datasets made since.
//! Metadata: `format` = "adaplan-dataset-v1", `obs_dim`, `n_actions`, and `source` (JSON: how it
//! was made).

use crate::util::safetensors::{Out, StFile, write};
use anyhow::{Result, bail};
use std::collections::HashMap;
use std::path::Path;

pub const FORMAT: &str = "adaplan-dataset-v1";

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Dataset {
    pub obs_dim: usize,
    pub n_actions: usize,
    pub observations: Vec<f32>,
    pub actions: Vec<i64>,
    /// The effective action of every transition, where every episode recorded it.
    pub effective_actions: Option<Vec<i64>>,
    pub rewards: Vec<f32>,
    pub terminals: Vec<bool>,
    pub timeouts: Vec<bool>,
    pub episode_starts: Vec<usize>,
    pub episode_seeds: Vec<u64>,
    /// JSON describing how the data was made (policy, noise, env config).
    pub source: String,
}

/// One episode's transitions, as they are recorded.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EpisodeData {
    pub seed: u64,
    pub observations: Vec<f32>,
    pub actions: Vec<i64>,
    /// The effective actions (empty where the environment does not tell them).
    pub effective: Vec<i64>,
    pub rewards: Vec<f32>,
    pub terminated: bool,
    pub truncated: bool,
}

impl Dataset {
    pub fn new(obs_dim: usize, n_actions: usize, source: String) -> Dataset {
        Dataset {
            obs_dim,
            n_actions,
            source,
            effective_actions: Some(Vec::new()),
            ..Default::default()
        }
    }

    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    pub fn n_episodes(&self) -> usize {
        self.episode_starts.len()
    }

    /// The transition range of episode `e`.
    pub fn episode(&self, e: usize) -> std::ops::Range<usize> {
        let end = self
            .episode_starts
            .get(e + 1)
            .copied()
            .unwrap_or(self.len());
        self.episode_starts[e]..end
    }

    pub fn obs(&self, t: usize) -> &[f32] {
        &self.observations[t * self.obs_dim..(t + 1) * self.obs_dim]
    }

    pub fn push(&mut self, ep: EpisodeData) {
        let n = ep.actions.len();
        self.episode_starts.push(self.len());
        self.episode_seeds.push(ep.seed);
        self.observations.extend_from_slice(&ep.observations);
        self.actions.extend_from_slice(&ep.actions);
        // effective actions are known only while every episode records them
        if ep.effective.len() == n {
            if let Some(e) = &mut self.effective_actions {
                e.extend_from_slice(&ep.effective);
            }
        } else {
            self.effective_actions = None;
        }
        self.rewards.extend_from_slice(&ep.rewards);
        for i in 0..n {
            let last = i + 1 == n;
            self.terminals.push(last && ep.terminated);
            self.timeouts.push(last && ep.truncated && !ep.terminated);
        }
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let e = self.n_episodes();
        let t = self.len();
        let flags = |v: &[bool]| -> Vec<i64> { v.iter().map(|&b| b as i64).collect() };
        let starts: Vec<i64> = self.episode_starts.iter().map(|&s| s as i64).collect();
        let lengths: Vec<i64> = (0..e).map(|i| self.episode(i).len() as i64).collect();
        let seeds: Vec<i64> = self.episode_seeds.iter().map(|&s| s as i64).collect();
        let (terms, outs) = (flags(&self.terminals), flags(&self.timeouts));
        let meta = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            ("obs_dim".to_string(), self.obs_dim.to_string()),
            ("n_actions".to_string(), self.n_actions.to_string()),
            ("source".to_string(), self.source.clone()),
        ]);
        let mut tensors = vec![
            Out::F32("observations", vec![t, self.obs_dim], &self.observations),
            Out::I64("actions", vec![t], &self.actions),
            Out::F32("rewards", vec![t], &self.rewards),
            Out::I64("terminals", vec![t], &terms),
            Out::I64("timeouts", vec![t], &outs),
            Out::I64("episode_starts", vec![e], &starts),
            Out::I64("episode_lengths", vec![e], &lengths),
            Out::I64("episode_seeds", vec![e], &seeds),
        ];
        if let Some(eff) = &self.effective_actions {
            tensors.push(Out::I64("effective_actions", vec![t], eff));
        }
        write(path, &tensors, meta)
    }

    /// Loads and checks a dataset: every tensor present with consistent shapes, episodes
    /// contiguous, actions in range, observations finite.
    pub fn load(path: &Path) -> Result<Dataset> {
        let f = StFile::open(path)?;
        let p = path.display();
        let format = f.meta("format")?;
        if format != FORMAT {
            bail!("{p}: format `{format}`, expected `{FORMAT}`");
        }
        let parse = |k: &str| -> Result<usize> {
            f.meta(k)?
                .parse()
                .map_err(|_| anyhow::anyhow!("{p}: metadata `{k}` is not a count"))
        };
        let (obs_dim, n_actions) = (parse("obs_dim")?, parse("n_actions")?);
        let actions = f.i64("actions")?;
        let t = actions.shape.first().copied().unwrap_or(0);
        let observations = f.f32_shaped("observations", &[t, obs_dim])?;
        let rewards = f.f32_shaped("rewards", &[t])?;
        let flag = |k: &str| -> Result<Vec<bool>> {
            let v = f.i64(k)?;
            if v.shape != [t] {
                bail!("{p}: tensor `{k}` has shape {:?}, expected [{t}]", v.shape);
            }
            Ok(v.data.iter().map(|&x| x != 0).collect())
        };
        let (terminals, timeouts) = (flag("terminals")?, flag("timeouts")?);
        let starts = f.i64("episode_starts")?;
        let e = starts.shape.first().copied().unwrap_or(0);
        let seeds = f.i64("episode_seeds")?;
        if seeds.shape != [e] {
            bail!(
                "{p}: tensor `episode_seeds` has shape {:?}, expected [{e}]",
                seeds.shape
            );
        }
        let episode_starts: Vec<usize> = starts.data.iter().map(|&s| s.max(0) as usize).collect();
        let contiguous = episode_starts.first().is_none_or(|&s| s == 0)
            && episode_starts.windows(2).all(|w| w[0] < w[1])
            && episode_starts.last().is_none_or(|&s| s < t.max(1));
        if !contiguous || starts.data.iter().any(|&s| s < 0) || (e == 0) != (t == 0) {
            bail!("{p}: tensor `episode_starts` does not split the {t} transitions into episodes");
        }
        if let Some(bad) = actions
            .data
            .iter()
            .find(|&&a| a < 0 || a as usize >= n_actions)
        {
            bail!("{p}: tensor `actions` holds {bad}, outside 0..{n_actions}");
        }
        let effective_actions = match f.i64("effective_actions") {
            Err(_) => None,
            Ok(v) if v.shape != [t] => bail!(
                "{p}: tensor `effective_actions` has shape {:?}, expected [{t}]",
                v.shape
            ),
            Ok(v) => {
                if let Some(bad) = v.data.iter().find(|&&a| a < 0 || a as usize >= n_actions) {
                    bail!("{p}: tensor `effective_actions` holds {bad}, outside 0..{n_actions}");
                }
                Some(v.data)
            }
        };
        if observations.iter().any(|v| !v.is_finite()) {
            bail!("{p}: tensor `observations` holds a non-finite value");
        }
        Ok(Dataset {
            obs_dim,
            n_actions,
            observations,
            actions: actions.data,
            effective_actions,
            rewards,
            terminals,
            timeouts,
            episode_starts,
            episode_seeds: seeds.data.iter().map(|&s| s as u64).collect(),
            source: f.meta("source").unwrap_or("").to_string(),
        })
    }

    /// Episode returns (undiscounted).
    pub fn returns(&self) -> Vec<f64> {
        (0..self.n_episodes())
            .map(|e| {
                self.rewards[self.episode(e)]
                    .iter()
                    .map(|&r| r as f64)
                    .sum()
            })
            .collect()
    }

    /// The text `adaplan data info` prints.
    pub fn summary(&self) -> String {
        let e = self.n_episodes();
        let mut s = format!(
            "transitions: {}\nepisodes:    {e}\nobs_dim:     {}\nactions:     {}\n",
            self.len(),
            self.obs_dim,
            self.n_actions
        );
        let crashes = self.terminals.iter().filter(|&&b| b).count();
        let timeouts = self.timeouts.iter().filter(|&&b| b).count();
        s += &format!("ended by crash: {crashes}, by time limit: {timeouts}\n");
        let lens: Vec<usize> = (0..e).map(|i| self.episode(i).len()).collect();
        if let Some(&max) = lens.iter().max() {
            s += "episode length histogram:\n";
            let bins = 10usize;
            let width = max.div_ceil(bins).max(1);
            let mut counts = vec![0usize; bins];
            for &l in &lens {
                counts[((l.max(1) - 1) / width).min(bins - 1)] += 1;
            }
            for (i, c) in counts.iter().enumerate() {
                let bar = "#".repeat((c * 40).div_ceil(e.max(1)));
                s += &format!(
                    "  {:>4}-{:<4} {c:>7} {bar}\n",
                    i * width + 1,
                    (i + 1) * width
                );
            }
        }
        s += "action frequencies:\n";
        let names = ["LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER"];
        for a in 0..self.n_actions {
            let c = self.actions.iter().filter(|&&x| x == a as i64).count();
            let name = names.get(a).copied().unwrap_or("");
            s += &format!(
                "  {a} {name:<10} {c:>9} ({:.1}%)\n",
                100.0 * c as f64 / self.len().max(1) as f64
            );
        }
        let r = self.returns();
        if !r.is_empty() {
            let mean = r.iter().sum::<f64>() / r.len() as f64;
            let sd = (r.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / r.len() as f64).sqrt();
            let min = r.iter().copied().fold(f64::INFINITY, f64::min);
            let max = r.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            s += &format!("episode return: mean {mean:.3} sd {sd:.3} min {min:.3} max {max:.3}\n");
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Dataset {
        let mut d = Dataset::new(2, 5, "{}".into());
        d.push(EpisodeData {
            seed: u64::MAX,
            observations: vec![0.0, 1.0, 2.0, 3.0],
            actions: vec![1, 4],
            effective: vec![1, 1],
            rewards: vec![0.5, 0.25],
            terminated: true,
            truncated: false,
        });
        d.push(EpisodeData {
            seed: 3,
            observations: vec![4.0, 5.0],
            actions: vec![0],
            effective: vec![1],
            rewards: vec![1.0],
            terminated: false,
            truncated: true,
        });
        d
    }

    #[test]
    fn save_load_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.safetensors");
        let d = sample();
        d.save(&p).unwrap();
        let back = Dataset::load(&p).unwrap();
        assert_eq!(back, d);
        assert_eq!(back.effective_actions, Some(vec![1, 1, 1]));
        assert_eq!(back.episode(1), 2..3);
        assert_eq!(back.terminals, vec![false, true, false]);
        assert_eq!(back.timeouts, vec![false, false, true]);
        assert!(back.summary().contains("episodes:    2"));
    }

    #[test]
    fn inconsistent_files_are_rejected_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("d.safetensors");
        let mut d = sample();
        d.actions[0] = 7;
        d.save(&p).unwrap();
        let e = Dataset::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("`actions`") && e.contains("d.safetensors"),
            "{e}"
        );
        let mut d = sample();
        d.episode_starts = vec![0, 5];
        d.save(&p).unwrap();
        let e = Dataset::load(&p).unwrap_err().to_string();
        assert!(e.contains("`episode_starts`"), "{e}");
        std::fs::write(&p, b"not a dataset").unwrap();
        assert!(
            Dataset::load(&p)
                .unwrap_err()
                .to_string()
                .contains("d.safetensors")
        );
    }
}
