//! Alternating A/B repetitions and their summary statistics.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

/// Seconds of the timed repetitions of one side of a case.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    pub median_s: f64,
    pub min_s: f64,
    pub max_s: f64,
    /// Every repetition, in the order run.
    pub samples_s: Vec<f64>,
}

impl Timing {
    pub fn from_samples(samples: Vec<f64>) -> Result<Timing> {
        if samples.is_empty() || samples.iter().any(|s| !s.is_finite() || *s < 0.0) {
            bail!("timing: need at least one finite, non-negative sample, got {samples:?}");
        }
        let mut v = samples.clone();
        v.sort_by(f64::total_cmp);
        let n = v.len();
        let median_s = if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        };
        Ok(Timing {
            median_s,
            min_s: v[0],
            max_s: v[n - 1],
            samples_s: samples,
        })
    }
}

/// One repetition of one side; returns the seconds its timed part took.
pub type RepFn<'a> = dyn FnMut() -> Result<f64> + 'a;

/// Runs `warmup` untimed repetitions of each side, then `reps` timed ones in the order
/// A B, B A, A B, ... so that slow drifts of the machine (other builds, thermal) fall on both
/// sides alike. Without `b` only A runs.
pub fn alternate(
    a: &mut RepFn,
    mut b: Option<&mut RepFn>,
    warmup: usize,
    reps: usize,
) -> Result<(Timing, Option<Timing>)> {
    if reps == 0 {
        bail!("bench: at least one timed repetition is needed");
    }
    for i in 0..warmup {
        a().with_context(|| format!("adaplan side, warm-up {i}"))?;
        if let Some(b) = b.as_mut() {
            b().with_context(|| format!("reference side, warm-up {i}"))?;
        }
    }
    let (mut ta, mut tb) = (Vec::with_capacity(reps), Vec::with_capacity(reps));
    for i in 0..reps {
        let a_first = i % 2 == 0 || b.is_none();
        if a_first {
            ta.push(a().with_context(|| format!("adaplan side, repetition {i}"))?);
        }
        if let Some(b) = b.as_mut() {
            tb.push(b().with_context(|| format!("reference side, repetition {i}"))?);
        }
        if !a_first {
            ta.push(a().with_context(|| format!("adaplan side, repetition {i}"))?);
        }
    }
    let tb = if b.is_some() {
        Some(Timing::from_samples(tb)?)
    } else {
        None
    };
    Ok((Timing::from_samples(ta)?, tb))
}

/// Seconds that `f` takes.
pub fn seconds<T>(f: impl FnOnce() -> Result<T>) -> Result<(f64, T)> {
    let t0 = std::time::Instant::now();
    let out = f()?;
    Ok((t0.elapsed().as_secs_f64(), out))
}
