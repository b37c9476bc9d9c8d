//! Timing a family's candidates at one shape within a budget, so that no candidate can stall
//! or kill a run.
//!
//! GPU work cannot be taken back once queued: a slow candidate's run is always waited out.
//! What the budget bounds is how many runs a shape gets: the default is timed first (it is what
//! the run would do anyway), each later candidate's run may take at most a few times the
//! fastest so far (its warm-up, which pays first-use costs, at least a second) or it is
//! dropped after that one run, and once a shape has spent its budget
//! the candidates left are not tried. Long waits print a line, so a first run that tunes does
//! not sit silent.
//!
//! One run of a small kernel lasts about as long as a submission's fixed cost and the wake-up
//! jitter of a software adapter's threads (a few hundred us), so the first pass ranks close
//! candidates by noise. So the fastest few are then timed again (`confirm`), alternated, each
//! run repeating the candidate's work in one submission for about `CONFIRM_S`; where the
//! fastest run already lasts that long, the first pass stands.

use super::super::context::GpuContext;
use super::super::pipeline_cache::Batch;
use anyhow::{Result, bail};
use std::time::{Duration, Instant};

/// Timed repetitions per candidate (the minimum is kept: noise only adds time).
const REPS: usize = 3;
/// A timed run over this many times the fastest candidate's so far is dropped: noise only adds
/// time, so it cannot be the fastest.
const SLOW: f64 = 2.0;
/// The warm-up run (first-use costs) may take this many times the fastest.
const WARM_SLOW: f64 = 4.0;
/// No run shorter than this counts as over budget: at such sizes a drop saves nothing.
const FLOOR_S: f64 = 0.05;
/// Nor a warm-up shorter than this: it pays first-use costs (a software adapter compiles a
/// pipeline on its first dispatch, 0.1-0.2 s for the conv entries here), which say nothing
/// about the candidate's speed.
const WARM_FLOOR_S: f64 = 1.0;
/// How often a long wait says that it is still waiting.
const PROGRESS_EVERY: Duration = Duration::from_secs(10);

/// Candidates the confirmation times again: the fastest of the first pass.
const CONFIRM: usize = 3;
/// Alternated rounds of the confirmation.
const CONFIRM_ROUNDS: usize = 2;
/// A confirmation run repeats a candidate's work until it lasts about this long.
const CONFIRM_S: f64 = 0.01;
/// Nor more than this many times.
const MAX_REPEAT: usize = 64;

/// What one run of a candidate did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Run {
    /// Finished within its budget, in these seconds.
    Within(f64),
    /// Ran past its budget; took these seconds in all.
    Over(f64),
}

impl Run {
    pub fn secs(self) -> f64 {
        match self {
            Run::Within(t) | Run::Over(t) => t,
        }
    }
}

/// How one candidate fared at a shape.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Outcome {
    /// Its best timed run, seconds.
    Timed(f64),
    /// Dropped: a run went past its budget (seconds that run took).
    OverBudget(f64),
    /// Not run: the shape had spent its budget before its turn.
    Untried,
}

/// Times `cands` in order (the first is the default and runs without a budget) through `run`,
/// which gets each run's budget in seconds (None: none). Stops trying new candidates once
/// `shape_budget` seconds are spent.
pub fn measure<V: Copy>(
    cands: &[V],
    shape_budget: f64,
    mut run: impl FnMut(V, Option<f64>) -> Result<Run>,
) -> Result<Vec<(V, Outcome)>> {
    let mut spent = 0.0;
    let mut fastest = f64::INFINITY;
    let mut out = Vec::with_capacity(cands.len());
    let budget = |factor: f64, floor: f64, fastest: f64| {
        fastest.is_finite().then(|| (factor * fastest).max(floor))
    };
    for &v in cands {
        if !out.is_empty() && spent >= shape_budget {
            out.push((v, Outcome::Untried));
            continue;
        }
        let warm = run(v, budget(WARM_SLOW, WARM_FLOOR_S, fastest))?;
        spent += warm.secs();
        if let Run::Over(t) = warm {
            out.push((v, Outcome::OverBudget(t)));
            continue;
        }
        let mut best = f64::INFINITY;
        let mut outcome = None;
        for r in 0..REPS {
            // a first timed run past SLOW x the fastest is not repeated; nor past the budget
            if r > 0 && (best > SLOW * fastest || spent >= shape_budget) {
                break;
            }
            match run(v, budget(SLOW, FLOOR_S, fastest))? {
                Run::Within(t) => {
                    spent += t;
                    best = best.min(t);
                }
                Run::Over(t) => {
                    spent += t;
                    // a later repetition over budget is noise on a timed candidate: keep its best
                    if r == 0 {
                        outcome = Some(Outcome::OverBudget(t));
                    }
                    break;
                }
            }
        }
        let outcome = outcome.unwrap_or(Outcome::Timed(best));
        if let Outcome::Timed(t) = outcome {
            fastest = fastest.min(t);
        }
        out.push((v, outcome));
    }
    Ok(out)
}

/// The fastest of `timed` (candidates with their first-pass seconds) by a second timing: the
/// `CONFIRM` fastest, `CONFIRM_ROUNDS` alternated rounds, each run through `run(v, n)`, which
/// repeats the candidate's work `n` times back to back and returns seconds per repetition; the
/// best repetition time counts. None when fewer than two candidates were timed, or when the
/// fastest run already lasted `CONFIRM_S` (repeating it would only add time to the shape).
pub fn confirm<V: Copy>(
    timed: &[(V, f64)],
    mut run: impl FnMut(V, usize) -> Result<f64>,
) -> Result<Option<(V, f64)>> {
    let mut top = timed.to_vec();
    top.sort_by(|a, b| a.1.total_cmp(&b.1));
    if top.len() < 2 || top[0].1 >= CONFIRM_S {
        return Ok(None);
    }
    top.truncate(CONFIRM);
    let repeats: Vec<usize> = top
        .iter()
        .map(|(_, t)| ((CONFIRM_S / t.max(1e-9)).ceil() as usize).clamp(1, MAX_REPEAT))
        .collect();
    let mut best = vec![f64::INFINITY; top.len()];
    for _ in 0..CONFIRM_ROUNDS {
        for (i, (v, _)) in top.iter().enumerate() {
            best[i] = best[i].min(run(*v, repeats[i])?);
        }
    }
    let i = (0..top.len())
        .min_by(|&a, &b| best[a].total_cmp(&best[b]))
        .expect("two or more");
    Ok(Some((top[i].0, best[i])))
}

/// Submits `batch` and waits for it: `Within` if it finished inside `budget` (or there was
/// none), else `Over` once it has finished. Waits of over `PROGRESS_EVERY` print a line naming
/// `what`; only a wait past `hang` seconds is an error (a device that stopped, not a slow
/// variant).
pub fn time_within(
    ctx: &GpuContext,
    batch: Batch<'_>,
    budget: Option<f64>,
    hang: Duration,
    what: &str,
) -> Result<Run> {
    let t0 = Instant::now();
    let idx = batch.submit()?;
    let first = budget.map_or(PROGRESS_EVERY, |b| {
        Duration::from_secs_f64(b).min(PROGRESS_EVERY)
    });
    let mut wait = first;
    loop {
        match ctx.device.poll(wgpu::PollType::Wait {
            submission_index: Some(idx.clone()),
            timeout: Some(wait),
        }) {
            Ok(_) => break,
            Err(wgpu::PollError::Timeout) => {}
            Err(e) => bail!("GPU error while {what}: {e}"),
        }
        let t = t0.elapsed();
        if t >= hang {
            bail!("GPU did not finish {what} within {hang:?}: the device looks hung");
        }
        if t >= PROGRESS_EVERY {
            let over = budget
                .filter(|&b| t.as_secs_f64() > b)
                .map_or(String::new(), |b| format!(" (over its {b:.2} s budget)"));
            eprintln!(
                "tuning: still waiting for {what}{over} after {:.0} s; queued GPU work cannot be withdrawn",
                t.as_secs_f64()
            );
        }
        wait = PROGRESS_EVERY;
    }
    ctx.take_uncaptured(what)?;
    let t = t0.elapsed().as_secs_f64();
    Ok(match budget {
        Some(b) if t > b => Run::Over(t),
        _ => Run::Within(t),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Candidates that take fixed times; records every run with its budget.
    fn fake(times: &[(char, f64)]) -> impl FnMut(char, Option<f64>) -> Result<Run> + '_ {
        move |v, budget| {
            let t = times.iter().find(|(c, _)| *c == v).unwrap().1;
            Ok(match budget {
                Some(b) if t > b => Run::Over(t),
                _ => Run::Within(t),
            })
        }
    }

    #[test]
    fn the_fastest_is_timed_and_a_slow_candidate_is_dropped_after_one_run() {
        let times = [('d', 1.0), ('f', 0.5), ('s', 30.0)];
        let mut runs = Vec::new();
        let mut inner = fake(&times);
        let out = measure(&['d', 'f', 's'], 100.0, |v, b| {
            runs.push((v, b));
            inner(v, b)
        })
        .unwrap();
        assert_eq!(
            out,
            [
                ('d', Outcome::Timed(1.0)),
                ('f', Outcome::Timed(0.5)),
                ('s', Outcome::OverBudget(30.0))
            ]
        );
        // the default: warm-up and 3 timed runs, no budget; f: budgets from d's time; s: one run
        assert_eq!(&runs[..4], &[('d', None); 4]);
        assert_eq!(runs[4], ('f', Some(4.0)));
        assert_eq!(runs[5], ('f', Some(2.0)));
        assert_eq!(runs.last(), Some(&('s', Some(2.0))), "{runs:?}");
        assert_eq!(runs.iter().filter(|(v, _)| *v == 's').count(), 1);
    }

    #[test]
    fn a_spent_shape_budget_leaves_the_rest_untried() {
        let times = [('d', 2.0), ('a', 3.0), ('b', 0.1)];
        let out = measure(&['d', 'a', 'b'], 5.0, fake(&times)).unwrap();
        // d: warm-up (2 s) and timed runs until 5 s are spent (6 s): nothing else is run
        assert_eq!(out[0], ('d', Outcome::Timed(2.0)));
        assert_eq!(out[1], ('a', Outcome::Untried));
        assert_eq!(out[2], ('b', Outcome::Untried));
    }

    #[test]
    fn short_runs_are_never_over_budget() {
        // 0.04 s is 40 x the default's time but under the floor
        let times = [('d', 0.001), ('x', 0.04)];
        let out = measure(&['d', 'x'], 10.0, fake(&times)).unwrap();
        assert_eq!(out[1], ('x', Outcome::Timed(0.04)));
    }

    #[test]
    fn a_slow_first_use_does_not_drop_a_fast_candidate() {
        // x's warm-up pays a 0.3 s compile, 300 x the default's run; its runs after are fast
        let mut first = true;
        let out = measure(&['d', 'x'], 10.0, |v, b| {
            let t = match v {
                'd' => 0.001,
                _ if std::mem::take(&mut first) => 0.3,
                _ => 0.0005,
            };
            Ok(match b {
                Some(b) if t > b => Run::Over(t),
                _ => Run::Within(t),
            })
        })
        .unwrap();
        assert_eq!(out[1], ('x', Outcome::Timed(0.0005)));
    }

    #[test]
    fn a_noisy_repetition_keeps_the_timing_already_made() {
        // x's first timed run is fast, its second a 10x spike over its budget
        let mut calls = 0;
        let out = measure(&['d', 'x'], 100.0, |v, b| {
            let t = match v {
                'd' => 1.0,
                _ => {
                    calls += 1;
                    if calls == 3 { 9.0 } else { 0.9 }
                }
            };
            Ok(match b {
                Some(b) if t > b => Run::Over(t),
                _ => Run::Within(t),
            })
        })
        .unwrap();
        assert_eq!(out[1], ('x', Outcome::Timed(0.9)));
    }

    #[test]
    fn an_error_is_not_a_slow_candidate() {
        let out = measure(&['d'], 10.0, |_, _| bail!("device lost"));
        assert!(out.unwrap_err().to_string().contains("device lost"));
    }

    #[test]
    fn confirmation_retimes_the_fastest_three_and_keeps_the_second_timing() {
        // the first pass ranks a, b, c, d; repeated runs show c is the fastest per repetition
        let timed = [('a', 0.001), ('b', 0.002), ('c', 0.0025), ('d', 0.004)];
        let per_rep = |v: char| match v {
            'a' => 0.0009,
            'b' => 0.0011,
            'c' => 0.0007,
            _ => 0.0001,
        };
        let mut runs = Vec::new();
        let got = confirm(&timed, |v, n| {
            runs.push((v, n));
            Ok(per_rep(v))
        })
        .unwrap();
        assert_eq!(got, Some(('c', 0.0007)));
        // d (fourth) is never run; each of the three twice, alternated, repeated to ~10 ms
        assert_eq!(
            runs,
            [('a', 10), ('b', 5), ('c', 4), ('a', 10), ('b', 5), ('c', 4)]
        );
    }

    #[test]
    fn confirmation_needs_two_short_candidates_and_bounds_its_repeats() {
        assert_eq!(confirm(&[('a', 1.0)], |_, _| Ok(0.0)).unwrap(), None);
        // the fastest already as long as a confirmation run: the first pass stands, nothing runs
        let none = confirm(&[('a', 0.5), ('b', 0.02)], |_, _| bail!("must not run"));
        assert_eq!(none.unwrap(), None);
        let mut ns = Vec::new();
        confirm(&[('a', 1e-7), ('b', 5.0)], |_, n| {
            ns.push(n);
            Ok(1.0)
        })
        .unwrap();
        assert_eq!(ns, [MAX_REPEAT, 1, MAX_REPEAT, 1]);
        let e = confirm(&[('a', 0.001), ('b', 0.002)], |_, _| bail!("device lost"));
        assert!(e.unwrap_err().to_string().contains("device lost"));
    }
}
