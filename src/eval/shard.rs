//! Sharded evaluation: shard I of N plays its block of the seeded episodes (of every planner,
//! or every grid point of a sweep) and writes a partial result; `merge` combines the N partials
//! into what one unsharded run writes. Episodes are seeded and their plans' noise keyed by the
//! episode's index, so a shard's episodes are the unsharded run's, byte for byte.

use super::episodes::EvalRun;
use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Shard `index` of `count` (0-based, as `SLURM_ARRAY_TASK_ID` counts with `--array=0-(N-1)`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl std::str::FromStr for Shard {
    type Err = String;

    /// "I/N" with 0 <= I < N.
    fn from_str(s: &str) -> Result<Shard, String> {
        let bad = || format!("--shard {s:?}: expected I/N with 0 <= I < N, e.g. 0/4");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse::<u64>().map_err(|_| bad())?,
            n.trim().parse::<u64>().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    /// The whole run as one shard.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// This shard's contiguous block of episodes 0..total.
    pub fn episodes(&self, total: u64) -> std::ops::Range<u64> {
        let at = |i: u64| (total as u128 * i as u128 / self.count as u128) as u64;
        at(self.index)..at(self.index + 1)
    }

    /// Where a stage's partial result goes inside a results folder.
    pub fn path(&self, results: &Path, stage: &str) -> PathBuf {
        results
            .join("shards")
            .join(format!("{stage}-{}-of-{}.json", self.index, self.count))
    }
}

/// Bumped when the partial's layout changes.
pub const PARTIAL_FORMAT: u32 = 1;

/// One shard's result: its runs (every planner or grid point over its block of episodes) and
/// what the merge needs to write the report without the config or a GPU.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Partial {
    pub format: u32,
    /// "eval" or "sweep".
    pub stage: String,
    pub shard: Shard,
    /// Episodes per planner over all shards.
    pub episodes: u64,
    /// What must agree between shards: the config sections and models the results depend on,
    /// and the code revision.
    pub key: serde_json::Value,
    pub git: String,
    /// The bootstrap seed of the metrics' CIs.
    pub seed: u64,
    /// The report's header (adapter, sizes, the fidelity table); the merge writes shard 0's.
    pub header: String,
    /// Files written once per run (name, contents): shard 0's config, fidelity and trace.
    pub files: Vec<(String, String)>,
    /// The kernel profile section, or why profiling failed (shard 0's).
    pub kernels: Option<Result<String, String>>,
    /// The sweep's epsilon grid (sweep partials).
    pub epsilons: Vec<f32>,
    pub runs: Vec<EvalRun>,
}

impl Partial {
    pub fn write(&self, path: &Path) -> Result<()> {
        if let Some(d) = path.parent() {
            std::fs::create_dir_all(d)?;
        }
        crate::util::fsx::write_atomic(path, serde_json::to_string(self)?.as_bytes())
    }

    pub fn read(path: &Path) -> Result<Partial> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let p: Partial = serde_json::from_str(&text)
            .with_context(|| format!("{}: not a shard's partial result", path.display()))?;
        if p.format != PARTIAL_FORMAT {
            bail!(
                "{}: partial format {}, this adaplan reads {PARTIAL_FORMAT}",
                path.display(),
                p.format
            );
        }
        Ok(p)
    }
}

/// The partial result files under `dirs` (each a results folder holding `shards/`, or a
/// `shards/` folder itself), sorted by path.
pub fn find(dirs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for d in dirs {
        let sub = d.join("shards");
        let dir = if sub.is_dir() { sub } else { d.clone() };
        let entries =
            std::fs::read_dir(&dir).with_context(|| format!("reading {}", dir.display()))?;
        for e in entries {
            let p = e?.path();
            if p.extension().is_some_and(|x| x == "json") {
                out.push(p);
            }
        }
    }
    out.sort();
    out.dedup();
    Ok(out)
}

/// Checks that `parts` (with their files) are shards 0..N of one run of one stage: a missing,
/// duplicated or foreign shard is an error naming it. Returns them in shard order.
pub fn check(stage: &str, mut parts: Vec<(PathBuf, Partial)>) -> Result<Vec<Partial>> {
    parts.retain(|(_, p)| p.stage == stage);
    let Some((first_path, first)) = parts.first().cloned() else {
        bail!("merge: no {stage} shards found");
    };
    let n = first.shard.count;
    for (path, p) in &parts {
        let foreign = |what: &str| {
            anyhow::anyhow!(
                "merge: {} is a foreign {stage} shard: its {what} differs from {}'s",
                path.display(),
                first_path.display()
            )
        };
        if p.shard.count != n || p.episodes != first.episodes {
            return Err(foreign("shard count or episode count"));
        }
        if p.git != first.git {
            return Err(foreign(&format!(
                "code revision ({} vs {})",
                p.git, first.git
            )));
        }
        if p.key != first.key {
            return Err(foreign("config or models"));
        }
    }
    let mut slots: Vec<Option<(PathBuf, Partial)>> = vec![None; n as usize];
    for (path, p) in parts {
        let i = p.shard.index as usize;
        if let Some((other, _)) = &slots[i] {
            bail!(
                "merge: {stage} shard {i}/{n} twice: {} and {}",
                other.display(),
                path.display()
            );
        }
        slots[i] = Some((path, p));
    }
    let missing: Vec<String> = (0..n as usize)
        .filter(|&i| slots[i].is_none())
        .map(|i| format!("{i}/{n}"))
        .collect();
    if !missing.is_empty() {
        bail!(
            "merge: {stage} shards {} missing (rerun them with --shard I/N)",
            missing.join(", ")
        );
    }
    Ok(slots.into_iter().flatten().map(|(_, p)| p).collect())
}

/// The shards' runs joined planner by planner: episodes in index order, counts summed; the
/// wall-clock of a planner is the longest shard's (the shards run side by side).
pub fn join_runs(parts: &[Partial]) -> Result<Vec<EvalRun>> {
    let mut out: Vec<EvalRun> = parts[0].runs.clone();
    for p in &parts[1..] {
        if p.runs.len() != out.len() {
            bail!(
                "merge: shard {} has {} planners, shard 0 has {}",
                p.shard.index,
                p.runs.len(),
                out.len()
            );
        }
        for (run, r) in out.iter_mut().zip(&p.runs) {
            if r.planner != run.planner {
                bail!(
                    "merge: shard {} has planner {} where shard 0 has {}",
                    p.shard.index,
                    r.planner,
                    run.planner
                );
            }
            run.episodes.extend(r.episodes.iter().cloned());
            run.acct.add(&r.acct);
            run.wall_s = run.wall_s.max(r.wall_s);
        }
    }
    for run in &mut out {
        run.episodes.sort_by_key(|e| e.index);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_and_cover_every_episode_once() {
        let s: Shard = "2/4".parse().unwrap();
        assert_eq!(s, Shard { index: 2, count: 4 });
        for bad in ["4/4", "1", "a/2", "0/0", "-1/3"] {
            let e = bad.parse::<Shard>().unwrap_err();
            assert!(e.contains("I/N"), "{e}");
        }
        for (total, n) in [(10u64, 3u64), (7, 7), (3, 5), (1000, 8)] {
            let mut all = Vec::new();
            for i in 0..n {
                all.extend(Shard { index: i, count: n }.episodes(total));
            }
            assert_eq!(all, (0..total).collect::<Vec<_>>(), "{total} over {n}");
        }
        assert_eq!(Shard::ALL.episodes(5), 0..5);
    }

    fn partial(i: u64, n: u64, git: &str) -> (PathBuf, Partial) {
        (
            PathBuf::from(format!("s{i}.json")),
            Partial {
                format: PARTIAL_FORMAT,
                stage: "eval".into(),
                shard: Shard { index: i, count: n },
                episodes: 10,
                key: serde_json::json!({"k": 1}),
                git: git.into(),
                seed: 0,
                header: String::new(),
                files: Vec::new(),
                kernels: None,
                epsilons: Vec::new(),
                runs: Vec::new(),
            },
        )
    }

    #[test]
    fn missing_duplicated_and_foreign_shards_are_named() {
        let ok = check("eval", vec![partial(1, 2, "a"), partial(0, 2, "a")]).unwrap();
        assert_eq!(ok[0].shard.index, 0);
        let e = check("eval", vec![partial(0, 3, "a"), partial(2, 3, "a")])
            .unwrap_err()
            .to_string();
        assert!(e.contains("1/3") && e.contains("missing"), "{e}");
        let e = check("eval", vec![partial(0, 2, "a"), partial(0, 2, "a")])
            .unwrap_err()
            .to_string();
        assert!(e.contains("twice"), "{e}");
        let e = check("eval", vec![partial(0, 2, "a"), partial(1, 2, "b")])
            .unwrap_err()
            .to_string();
        assert!(e.contains("foreign") && e.contains("revision"), "{e}");
        let mut other = partial(1, 2, "a");
        other.1.key = serde_json::json!({"k": 2});
        let e = check("eval", vec![partial(0, 2, "a"), other])
            .unwrap_err()
            .to_string();
        assert!(e.contains("s1.json") && e.contains("config"), "{e}");
        assert!(check("sweep", vec![partial(0, 1, "a")]).is_err());
    }
}
