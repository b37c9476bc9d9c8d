//! Which vehicle each observation row shows, for the dataset's transitions: the dataset keeps
//! each episode's reset seed and executed actions, and the simulator is deterministic, so an
//! episode replayed from them passes through the recorded observations. A replay that leaves
//! them (another config, a changed simulator) is not used.

use crate::data::dataset::Dataset;
use crate::sim::{EnvConfig, HighwayEnv};
use anyhow::Result;
use std::cell::RefCell;
use std::collections::HashMap;

pub struct RowReplay<'a> {
    env: RefCell<HighwayEnv>,
    ds: &'a Dataset,
    /// Per replayed episode: its first steps' observed vehicles (as far as asked for), or None
    /// where the replay left the recorded observations.
    episodes: RefCell<HashMap<usize, Option<Vec<Vec<usize>>>>>,
}

impl<'a> RowReplay<'a> {
    pub fn new(cfg: &EnvConfig, ds: &'a Dataset) -> Result<RowReplay<'a>> {
        Ok(RowReplay {
            env: RefCell::new(HighwayEnv::new(cfg)?),
            ds,
            episodes: RefCell::new(HashMap::new()),
        })
    }

    /// For dataset step t (with t + 1 in its episode): per observation row, whether it shows
    /// the same vehicle at t + 1 (rows empty at both count as kept). None where t's episode
    /// does not replay to the recorded observations.
    pub fn kept(&self, t: usize) -> Option<Vec<bool>> {
        let ds = self.ds;
        let e = ds
            .episode_starts
            .partition_point(|&s| s <= t)
            .checked_sub(1)?;
        let start = ds.episode_starts[e];
        let need = t + 2 - start;
        let mut cache = self.episodes.borrow_mut();
        // Replayed again only where it stopped short of t + 1 (a refused episode stays refused).
        let stale = match cache.get(&e) {
            None => true,
            Some(ids) => ids.as_ref().is_some_and(|ids| ids.len() < need),
        };
        if stale {
            cache.insert(e, self.replay(e, need));
        }
        let ids = cache[&e].as_ref()?;
        let (a, b) = (ids.get(t - start)?, ids.get(t + 1 - start)?);
        let rows = self.env.borrow().obs_shape()[0];
        Some((0..rows).map(|r| a.get(r) == b.get(r)).collect())
    }

    /// Episode e's first `steps` steps (fewer where it is shorter).
    fn replay(&self, e: usize, steps: usize) -> Option<Vec<Vec<usize>>> {
        let (ds, mut env) = (self.ds, self.env.borrow_mut());
        let range = ds.episode(e);
        let range = range.start..range.end.min(range.start + steps);
        let mut obs = env.reset(ds.episode_seeds[e]);
        let mut ids = Vec::with_capacity(range.len());
        for t in range {
            if obs.as_slice() != ds.obs(t) {
                return None;
            }
            ids.push(env.observed_vehicles());
            obs = env.step(ds.actions[t] as usize).ok()?.obs;
        }
        Some(ids)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::dataset::EpisodeData;

    /// Two short episodes of the paper preset with fixed actions, recorded as a dataset.
    fn recorded(cfg: &EnvConfig) -> Dataset {
        let mut env = HighwayEnv::new(cfg).unwrap();
        let mut ds = Dataset::new(25, 5, "{}".into());
        for seed in [3u64, 4] {
            let mut obs = env.reset(seed);
            let mut ep = EpisodeData {
                seed,
                ..Default::default()
            };
            for k in 0..12 {
                let a = [3usize, 1, 0, 4, 2][k % 5];
                ep.observations.extend(&obs);
                ep.actions.push(a as i64);
                ep.rewards.push(0.0);
                let s = env.step(a).unwrap();
                let done = s.done();
                obs = s.obs;
                if done {
                    break;
                }
            }
            ep.truncated = true;
            ds.push(ep);
        }
        ds
    }

    #[test]
    fn replays_the_recorded_rows_and_refuses_a_changed_episode() {
        let cfg = EnvConfig::preset("paper").unwrap();
        let mut ds = recorded(&cfg);
        let replay = RowReplay::new(&cfg, &ds).unwrap();
        // The first episode's rows, step by step, from the simulator directly.
        let mut env = HighwayEnv::new(&cfg).unwrap();
        env.reset(3);
        let mut ids = vec![env.observed_vehicles()];
        for t in 0..ds.episode(0).len() - 1 {
            env.step(ds.actions[t] as usize).unwrap();
            ids.push(env.observed_vehicles());
        }
        let kept = |t: usize| -> Vec<bool> {
            (0..5).map(|r| ids[t].get(r) == ids[t + 1].get(r)).collect()
        };
        let want = kept(0);
        assert_eq!(replay.kept(0), Some(want.clone()));
        assert!(want[0], "the ego's row is the ego");
        // a later step of the same episode replays further than the first call did
        let last = ds.episode(0).len() - 2;
        assert!(last >= 2, "a test episode of {} steps", last + 2);
        assert_eq!(replay.kept(last), Some(kept(last)));
        assert_eq!(replay.kept(1), Some(kept(1)));
        // the second episode replays too; the last step of an episode has no t + 1
        let s1 = ds.episode_starts[1];
        assert!(replay.kept(s1).is_some());
        assert_eq!(replay.kept(s1 - 1), None);
        // one recorded value changed: that episode is not replayed, the other still is
        ds.observations[s1 * 25 + 3] += 0.5;
        let replay = RowReplay::new(&cfg, &ds).unwrap();
        assert_eq!(replay.kept(s1), None);
        assert_eq!(replay.kept(0), Some(want));
    }
}
