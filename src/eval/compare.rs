//! Two evaluations of the same seeded episodes side by side (an ablation against its
//! baseline): for every planner label both ran, the paired difference a - b in each metric
//! over the shared episodes, with its paired-bootstrap CI (`eval::paired`); or several such
//! pairs (one change at several seeds) pooled.

use super::episodes::{EpisodeRecord, EvalRun};
use super::paired::{PairedDiff, pool};
use crate::plan::planner::{Accounting, PlannerKind};
use anyhow::{Context, Result, bail};
use std::path::Path;

/// The planners' episodes of an evaluation's `episodes.json` ([[label, [records]], ...]).
pub fn read_episodes(dir: &Path) -> Result<Vec<EvalRun>> {
    let path = dir.join("episodes.json");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let rows: Vec<(String, Vec<EpisodeRecord>)> = serde_json::from_str(&text)
        .with_context(|| format!("{}: not an evaluation's episodes", path.display()))?;
    Ok(rows
        .into_iter()
        .map(|(planner, episodes)| EvalRun {
            planner,
            // only the episodes are compared; the kind is not recorded in episodes.json
            kind: PlannerKind::Continuous.into(),
            episodes,
            acct: Accounting::default(),
            nfe_per_plan: 0,
            wall_s: 0.0,
            trace: None,
        })
        .collect())
}

/// Paired differences (a - b) of every planner label found in both evaluations, or, with
/// `labels`, of planner `labels.0` of `a` against planner `labels.1` of `b` (which may be the
/// same folder).
pub fn compare(
    a: &Path,
    b: &Path,
    labels: Option<(&str, &str)>,
    seed: u64,
) -> Result<Vec<PairedDiff>> {
    compare_pooled(&[(a, b)], labels, seed)
}

/// [`compare`] over several (a, b) pairs of evaluations at once (one change at several seeds):
/// each planner's differences within each pair, pooled (`paired::pool`). A planner counts when
/// every pair has it on both sides.
pub fn compare_pooled(
    dirs: &[(&Path, &Path)],
    labels: Option<(&str, &str)>,
    seed: u64,
) -> Result<Vec<PairedDiff>> {
    let Some(&(a0, b0)) = dirs.first() else {
        bail!("compare: no evaluations given");
    };
    let runs = dirs
        .iter()
        .map(|(a, b)| Ok((read_episodes(a)?, read_episodes(b)?)))
        .collect::<Result<Vec<_>>>()?;
    let wanted = |x: &EvalRun, y: &EvalRun| match labels {
        Some((la, lb)) => x.planner == la && y.planner == lb,
        None => x.planner == y.planner,
    };
    let names = |first: bool| {
        dirs.iter()
            .map(|d| if first { d.0 } else { d.1 }.display().to_string())
            .collect::<Vec<_>>()
            .join(" + ")
    };
    let (na, nb) = (names(true), names(false));
    let mut out = Vec::new();
    for x in &runs[0].0 {
        let found: Option<Vec<(&EvalRun, &EvalRun)>> = runs
            .iter()
            .map(|(ra, rb)| {
                let xa = ra.iter().find(|r| r.planner == x.planner)?;
                let yb = rb.iter().find(|y| wanted(xa, y))?;
                Some((xa, yb))
            })
            .collect();
        if let Some(pairs) = found {
            let mut d = pool(&pairs, seed);
            for p in &mut d {
                p.a = format!("{} ({na})", pairs[0].0.planner);
                p.b = format!("{} ({nb})", pairs[0].1.planner);
            }
            out.extend(d);
        }
    }
    if out.is_empty() {
        let both = if dirs.len() > 1 {
            "every pair of"
        } else {
            "both"
        };
        let what = labels.map_or(format!("no planner label is in {both}"), |(la, lb)| {
            format!("no planner {la:?} in the first or {lb:?} in the second of")
        });
        bail!("compare: {what} {} and {}", a0.display(), b0.display());
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(dir: &Path, rows: &[(&str, &[(u64, usize)])]) {
        let rows: Vec<(String, Vec<EpisodeRecord>)> = rows
            .iter()
            .map(|(name, eps)| {
                let recs = eps
                    .iter()
                    .map(|&(index, len)| EpisodeRecord {
                        index,
                        seed: index,
                        len,
                        crashed: len < 100,
                        ret: len as f64,
                        high_speed: 0.0,
                        plans: 1,
                    })
                    .collect();
                (name.to_string(), recs)
            })
            .collect();
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(
            dir.join("episodes.json"),
            serde_json::to_string(&rows).unwrap(),
        )
        .unwrap();
    }

    #[test]
    fn shared_labels_are_paired_over_shared_episodes() {
        let t = tempfile::tempdir().unwrap();
        let (a, b) = (t.path().join("a"), t.path().join("b"));
        write(
            &a,
            &[
                ("continuous", &[(0, 30), (1, 50), (2, 100)]),
                ("only-a", &[(0, 1)]),
            ],
        );
        write(&b, &[("continuous", &[(1, 40), (2, 100), (7, 3)])]);
        let d = compare(&a, &b, None, 3).unwrap();
        assert_eq!(d.len(), 4, "one label, four metrics");
        assert_eq!((d[0].metric.as_str(), d[0].episodes), ("length", 2));
        assert!((d[0].diff - 5.0).abs() < 1e-12, "{:?}", d[0]);
        assert!(d[0].a.starts_with("continuous (") && d[0].a.ends_with("/a)"));
        let e = compare(&a, &t.path().join("none"), None, 3).unwrap_err();
        assert!(format!("{e:#}").contains("none/episodes.json"), "{e:#}");
        // Two planners of one evaluation: only-a's episode 0 (1 step) against continuous's (30).
        let d = compare(&a, &a, Some(("only-a", "continuous")), 3).unwrap();
        assert_eq!((d[0].episodes, d[0].diff), (1, -29.0));
        write(&b, &[("other", &[(0, 1)])]);
        let e = compare(&a, &b, None, 3).unwrap_err();
        assert!(e.to_string().contains("no planner label is in both"), "{e}");
        let e = compare(&a, &a, Some(("x", "continuous")), 3).unwrap_err();
        assert!(e.to_string().contains("no planner \"x\""), "{e}");
    }

    #[test]
    fn pooled_pairs_resample_every_pairs_differences_together() {
        let t = tempfile::tempdir().unwrap();
        let p = |n: &str| t.path().join(n);
        // seed 1: a - b = +10 on two episodes; seed 2 (the same episode indices): -4 on one
        write(
            &p("a1"),
            &[("continuous", &[(0, 60), (1, 70)]), ("bc", &[(0, 1)])],
        );
        write(
            &p("b1"),
            &[("continuous", &[(0, 50), (1, 60)]), ("bc", &[(0, 2)])],
        );
        write(&p("a2"), &[("continuous", &[(0, 96)])]);
        write(&p("b2"), &[("continuous", &[(0, 100)])]);
        let (a1, b1, a2, b2) = (p("a1"), p("b1"), p("a2"), p("b2"));
        let d = compare_pooled(&[(&a1, &b1), (&a2, &b2)], None, 3).unwrap();
        assert_eq!(d.len(), 4, "bc is not in the second pair: continuous only");
        assert_eq!((d[0].metric.as_str(), d[0].episodes), ("length", 3));
        assert!((d[0].diff - 16.0 / 3.0).abs() < 1e-12, "{:?}", d[0]);
        assert!(
            d[0].a.contains("a1 + ") && d[0].a.ends_with("a2)"),
            "{}",
            d[0].a
        );
        // a single pair is `compare`
        assert_eq!(
            compare_pooled(&[(&a1, &b1)], None, 3).unwrap(),
            compare(&a1, &b1, None, 3).unwrap()
        );
        write(&p("b2"), &[("other", &[(0, 1)])]);
        let e = compare_pooled(&[(&a1, &b1), (&a2, &b2)], None, 3).unwrap_err();
        assert!(e.to_string().contains("every pair of"), "{e}");
    }
}
