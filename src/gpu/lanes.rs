//! Independent jobs spread over several GPU contexts at once ("lanes").
//!
//! On a software adapter one context leaves the cores idle much of the time: lavapipe waits
//! for every dispatch's workgroups to finish before it starts the next, and a U-Net step is
//! hundreds of small dispatches. The dispatches of a second context (its own lavapipe device
//! and threads) fill those gaps. Measured on the 2-core machine (docs/kernels.md, "Lanes"):
//! the diffusion and ensemble trainings together in 0.43 and 0.59 of their time one after the
//! other (two rounds), two halves of the planners in 0.62 and 0.71.
//!
//! A job's result must not depend on which lane ran it or on what ran beside it; the kernels
//! are deterministic and every variant agrees bit for bit, so that holds for the network work.
//! Results come back in job order, so a run is the same with one lane or several.

use super::GpuContext;
use anyhow::Result;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};

/// How many lanes `gpu.lanes` asks for on `ctx`'s adapter: `want` where it is not 0; else 2 on
/// a software adapter with at least 2 cores (where the gaps are), 1 on a GPU.
pub fn count(want: usize, ctx: &GpuContext) -> usize {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    choose(want, ctx.is_software(), cores)
}

fn choose(want: usize, software: bool, cores: usize) -> usize {
    match want {
        0 if software && cores >= 2 => 2,
        0 => 1,
        n => n,
    }
}

/// Runs jobs `0..jobs` over the lanes, each lane taking the next job when it is free. A lane
/// makes its state with `init` before its first job (a lane that gets no job makes none).
/// Returns the results in job order; if jobs fail, the error of the lowest-numbered failure.
/// A lane takes no new job once it sees a failure (a job another lane had just taken still
/// runs); a panicking job is raised again when every lane has stopped.
pub fn run<'c, S, T: Send>(
    lanes: &[&'c GpuContext],
    jobs: usize,
    init: impl Fn(&'c GpuContext) -> Result<S> + Sync,
    job: impl Fn(&mut S, usize) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    let out: Mutex<Vec<Option<Result<T>>>> = Mutex::new((0..jobs).map(|_| None).collect());
    let work = |ctx: &'c GpuContext| {
        let mut state: Option<S> = None;
        while !failed.load(Ordering::SeqCst) {
            let i = next.fetch_add(1, Ordering::SeqCst);
            if i >= jobs {
                break;
            }
            let r = match state.as_mut() {
                Some(s) => job(s, i),
                None => init(ctx).and_then(|s| job(state.insert(s), i)),
            };
            if r.is_err() {
                failed.store(true, Ordering::SeqCst);
            }
            out.lock().unwrap()[i] = Some(r);
        }
    };
    match lanes {
        [] => anyhow::bail!("lanes: no GPU context to run {jobs} jobs on"),
        [one] => work(one),
        _ => std::thread::scope(|s| {
            for &ctx in lanes {
                s.spawn(move || work(ctx));
            }
        }),
    }
    let mut results = Vec::with_capacity(jobs);
    let mut first_err = None;
    for r in out.into_inner().unwrap() {
        match r {
            Some(Ok(t)) => results.push(t),
            Some(Err(e)) => {
                first_err.get_or_insert(e);
            }
            None => {}
        }
    }
    match first_err {
        Some(e) => Err(e),
        None => Ok(results),
    }
}

/// The contexts of a run, each opened when first asked for: the first, then the extra lanes
/// (their number is known once the first shows its adapter). A run that skips every GPU stage
/// opens no device.
pub struct LazyLanes {
    opts: super::GpuOptions,
    want: usize,
    first: OnceLock<GpuContext>,
    extra: OnceLock<Vec<OnceLock<GpuContext>>>,
    opening: Mutex<()>,
}

/// Opens `cell`'s context unless it is open; `opening` keeps two threads from both making one.
fn open<'a>(
    cell: &'a OnceLock<GpuContext>,
    opts: &super::GpuOptions,
    opening: &Mutex<()>,
) -> Result<&'a GpuContext> {
    if let Some(c) = cell.get() {
        return Ok(c);
    }
    let _one = opening.lock().unwrap_or_else(|p| p.into_inner());
    if cell.get().is_none() {
        let _ = cell.set(GpuContext::new(opts)?);
    }
    Ok(cell.get().expect("set above"))
}

impl LazyLanes {
    /// `want` is `gpu.lanes` (0: `count`'s choice).
    pub fn new(opts: super::GpuOptions, want: usize) -> LazyLanes {
        LazyLanes {
            opts,
            want,
            first: OnceLock::new(),
            extra: OnceLock::new(),
            opening: Mutex::new(()),
        }
    }

    /// The first context.
    pub fn get(&self) -> Result<&GpuContext> {
        open(&self.first, &self.opts, &self.opening)
    }

    /// How many lanes there are (opens the first context to see its adapter).
    pub fn count(&self) -> Result<usize> {
        let first = self.get()?;
        let extra = self.extra.get_or_init(|| {
            (1..count(self.want, first))
                .map(|_| OnceLock::new())
                .collect()
        });
        Ok(1 + extra.len())
    }

    /// Lane `i` modulo the number of lanes: with one lane, every index is the first context.
    pub fn lane(&self, i: usize) -> Result<&GpuContext> {
        match i % self.count()? {
            0 => self.get(),
            j => open(
                &self.extra.get().expect("sized by count")[j - 1],
                &self.opts,
                &self.opening,
            ),
        }
    }

    /// Every lane, the first context first.
    pub fn all(&self) -> Result<Vec<&GpuContext>> {
        (0..self.count()?).map(|i| self.lane(i)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx() -> GpuContext {
        GpuContext::new(&Default::default()).expect("a GPU context (lavapipe on CI)")
    }

    #[test]
    fn results_come_back_in_job_order_over_two_lanes() {
        let (a, b) = (ctx(), ctx());
        let inits = AtomicUsize::new(0);
        let out = run(
            &[&a, &b],
            9,
            |_| {
                inits.fetch_add(1, Ordering::SeqCst);
                Ok(0usize)
            },
            |done, i| {
                *done += 1;
                // uneven work, so the lanes interleave their jobs
                std::thread::sleep(std::time::Duration::from_millis((i % 3) as u64 * 5));
                Ok(i * i)
            },
        )
        .unwrap();
        assert_eq!(out, (0..9).map(|i| i * i).collect::<Vec<_>>());
        assert!(inits.load(Ordering::SeqCst) <= 2);
        // one lane: the same results, one state
        let inits1 = AtomicUsize::new(0);
        let one = run(
            &[&a],
            9,
            |_| Ok(inits1.fetch_add(1, Ordering::SeqCst)),
            |_, i| Ok(i * i),
        )
        .unwrap();
        assert_eq!(one, out);
        assert_eq!(inits1.load(Ordering::SeqCst), 1);
    }

    #[test]
    fn the_lowest_failed_job_is_the_error_and_no_job_starts_after_it() {
        let a = ctx();
        let ran = AtomicUsize::new(0);
        let err = run(
            &[&a],
            10,
            |_| Ok(()),
            |_, i| {
                ran.fetch_add(1, Ordering::SeqCst);
                if i >= 3 {
                    anyhow::bail!("job {i} failed");
                }
                Ok(i)
            },
        )
        .unwrap_err();
        assert_eq!(err.to_string(), "job 3 failed");
        assert_eq!(ran.load(Ordering::SeqCst), 4);
        // a failing init is the job's error
        let err = run(
            &[&a],
            2,
            |_| anyhow::bail!("no model"),
            |_: &mut (), i| Ok(i),
        );
        assert_eq!(err.unwrap_err().to_string(), "no model");
        assert!(run(&[], 1, |_| Ok(()), |_, i| Ok(i)).is_err());
    }

    #[test]
    fn the_automatic_count_is_two_on_a_software_adapter_with_two_cores() {
        assert_eq!(choose(0, true, 2), 2);
        assert_eq!(choose(0, true, 16), 2);
        assert_eq!(choose(0, true, 1), 1);
        assert_eq!(choose(0, false, 16), 1);
        assert_eq!(choose(3, false, 1), 3);
    }

    #[test]
    fn lazy_lanes_open_each_context_once_and_wrap_around() {
        let lanes = LazyLanes::new(Default::default(), 2);
        assert_eq!(lanes.count().unwrap(), 2);
        let (l0, l1) = (lanes.lane(0).unwrap(), lanes.lane(1).unwrap());
        assert!(std::ptr::eq(l0, lanes.get().unwrap()));
        assert!(!std::ptr::eq(l0, l1));
        assert!(std::ptr::eq(lanes.lane(3).unwrap(), l1));
        let all = lanes.all().unwrap();
        assert!(all.len() == 2 && std::ptr::eq(all[0], l0) && std::ptr::eq(all[1], l1));
        // one lane: every index is the first context
        let one = LazyLanes::new(Default::default(), 1);
        assert!(std::ptr::eq(one.lane(1).unwrap(), one.get().unwrap()));
    }
}
