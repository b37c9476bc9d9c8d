//! Kernel variants chosen by measurement: the first time a kernel family meets a shape, each
//! candidate variant is timed on scratch buffers of that shape and the fastest is kept, in
//! memory and in a cache file per adapter (name + driver), so later runs skip the timing.
//!
//! A choice never changes results: every family's variants sum in the same order (their tests
//! check them against one another bit for bit), so tuning is safe for seeded runs. With tuning
//! off the family's fixed default runs. A cache file that does not parse, has another format,
//! or names variants this build does not know is ignored with a warning, never trusted.

use super::context::GpuContext;
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Mutex;

/// Bumped when the meaning of a key or a label changes; other formats are ignored. 2: keys
/// name the candidate set, so a cache made before a family gained variants is not trusted to
/// have timed them.
const FORMAT: u32 = 2;
/// Timed repetitions per candidate (the minimum is kept: noise only adds time).
const REPS: usize = 3;
/// ... unless its first is this many times the fastest candidate's so far.
const SLOW: f64 = 2.0;

/// A variant of one kernel family: a label for the cache and the reports.
pub trait Variant: Copy + PartialEq {
    fn label(&self) -> String;
    /// Whether the tuner times it; a baseline kept for comparison says no (it can still be
    /// forced).
    fn tuned(&self) -> bool {
        true
    }
}

#[derive(Default, Serialize, Deserialize)]
struct CacheFile {
    format: u32,
    /// adapter key -> (family:shape key -> variant label)
    adapters: BTreeMap<String, BTreeMap<String, String>>,
}

/// Where the choices live, and whether to measure at all.
pub struct Tuner {
    enabled: bool,
    path: Option<PathBuf>,
    adapter: String,
    state: Mutex<State>,
}

#[derive(Default)]
struct State {
    loaded: bool,
    file: CacheFile,
    /// family:shape key -> index into the family's `all`, once resolved in this process (so a
    /// dispatch on the hot path neither re-reads labels nor formats them).
    resolved: std::collections::HashMap<String, usize>,
}

thread_local! {
    /// family -> label forced on this thread by a test or a benchmark (per thread, so tests
    /// running side by side on one context do not force each other's kernels).
    static FORCED: std::cell::RefCell<BTreeMap<&'static str, String>> = Default::default();
}

/// While the guard lives, this thread runs `family` as the variant labelled `label`, whatever
/// the cache or the default says. A label no candidate carries fails the next choice.
pub fn force(family: &'static str, label: String) -> Forced {
    let before = FORCED.with(|f| f.borrow_mut().insert(family, label));
    Forced { family, before }
}

/// Lifts a [`force`] when dropped (restoring an outer one).
pub struct Forced {
    family: &'static str,
    before: Option<String>,
}

impl Drop for Forced {
    fn drop(&mut self) {
        FORCED.with(|f| {
            let mut f = f.borrow_mut();
            match self.before.take() {
                Some(l) => f.insert(self.family, l),
                None => f.remove(self.family),
            };
        });
    }
}

/// `$ADAPLAN_CACHE_DIR`, else `$XDG_CACHE_HOME/adaplan`, else `~/.cache/adaplan`.
pub fn default_cache_dir() -> Option<PathBuf> {
    let env = |k: &str| {
        std::env::var_os(k)
            .filter(|v| !v.is_empty())
            .map(PathBuf::from)
    };
    env("ADAPLAN_CACHE_DIR")
        .or_else(|| env("XDG_CACHE_HOME").map(|d| d.join("adaplan")))
        .or_else(|| env("HOME").map(|h| h.join(".cache").join("adaplan")))
}

impl Tuner {
    /// `cache_dir` None keeps choices in memory only.
    pub fn new(enabled: bool, cache_dir: Option<PathBuf>, info: &wgpu::AdapterInfo) -> Tuner {
        Tuner {
            enabled,
            path: cache_dir.map(|d| d.join("autotune.json")),
            adapter: format!(
                "{} | {:?} | {} | {}",
                info.name, info.backend, info.driver, info.driver_info
            ),
            state: Mutex::new(State::default()),
        }
    }

    pub fn enabled(&self) -> bool {
        self.enabled
    }

    pub fn cache_path(&self) -> Option<&PathBuf> {
        self.path.as_ref()
    }

    fn load(&self, s: &mut State) {
        if s.loaded {
            return;
        }
        s.loaded = true;
        s.file.format = FORMAT;
        let Some(path) = &self.path else { return };
        let Ok(text) = std::fs::read_to_string(path) else {
            return;
        };
        match serde_json::from_str::<CacheFile>(&text) {
            Ok(f) if f.format == FORMAT => s.file = f,
            Ok(f) => eprintln!(
                "warning: autotune cache {} has format {} (this build writes {FORMAT}); ignored",
                path.display(),
                f.format
            ),
            Err(e) => eprintln!(
                "warning: autotune cache {} does not parse ({e}); ignored",
                path.display()
            ),
        }
    }

    fn save(&self, s: &State) {
        let Some(path) = &self.path else { return };
        let write = || -> Result<()> {
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir)?;
            }
            crate::util::fsx::write_atomic(path, serde_json::to_string_pretty(&s.file)?.as_bytes())
        };
        if let Err(e) = write() {
            eprintln!(
                "warning: autotune cache {} not written: {e:#}",
                path.display()
            );
        }
    }
}

/// The variant of `family` for the shape named by `shape`, among the variants in `all` that
/// `applies` accepts: forced (a forced variant that does not apply to this shape runs the
/// default), cached, measured (each tuned candidate timed by `time`, which returns seconds), or
/// `default` when tuning is off.
pub fn choose<V: Variant>(
    ctx: &GpuContext,
    family: &'static str,
    shape: impl FnOnce() -> String,
    all: &[V],
    applies: impl Fn(V) -> bool,
    default: V,
    mut time: impl FnMut(V) -> Result<f64>,
) -> Result<V> {
    let t = &ctx.tuner;
    let by_label = |label: &str| all.iter().copied().find(|v| v.label() == label);
    if let Some(l) = FORCED.with(|f| f.borrow().get(family).cloned()) {
        let v = by_label(&l)
            .ok_or_else(|| anyhow::anyhow!("{family}: no variant `{l}` (have {})", labels(all)))?;
        return Ok(if applies(v) { v } else { default });
    }
    if !t.enabled {
        return Ok(default);
    }
    let key = format!("{family}[{}]:{}", fingerprint(&labels(all)), shape());
    {
        let mut s = t.state.lock().unwrap();
        if let Some(&i) = s.resolved.get(&key) {
            // a key must name all that decides where a variant applies; if not, the default
            return Ok(if applies(all[i]) { all[i] } else { default });
        }
        t.load(&mut s);
        let cached = s.file.adapters.get(&t.adapter).and_then(|m| m.get(&key));
        if let Some(v) = cached.and_then(|l| by_label(l)).filter(|v| applies(*v)) {
            let i = all.iter().position(|a| *a == v).expect("found in all");
            s.resolved.insert(key, i);
            return Ok(v);
        }
        if let Some(l) = cached {
            eprintln!(
                "warning: autotune cache names `{l}` for {key}, unknown or not applicable here; tuning again"
            );
        }
    }
    // Measure with profiling off: tuning runs are not part of what a profile reports.
    let profiling = ctx.profiler.lock().unwrap().enabled;
    ctx.set_profiling(false);
    // A candidate whose first timed run is over SLOW x the best so far is not timed again:
    // noise only adds time, so it cannot be the fastest, and its repetitions are most of what
    // tuning a family of slow candidates costs.
    let mut fastest = f64::INFINITY;
    let timed: Result<Vec<(V, f64)>> = all
        .iter()
        .filter(|v| v.tuned() && applies(**v))
        .map(|&v| {
            time(v)?; // warm-up: first-use costs
            let mut best = time(v)?;
            if best <= SLOW * fastest {
                for _ in 1..REPS {
                    best = best.min(time(v)?);
                }
            }
            fastest = fastest.min(best);
            Ok((v, best))
        })
        .collect();
    ctx.set_profiling(profiling);
    let best = timed?
        .into_iter()
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .map_or(default, |(v, _)| v);
    let mut s = t.state.lock().unwrap();
    s.file
        .adapters
        .entry(t.adapter.clone())
        .or_default()
        .insert(key.clone(), best.label());
    t.save(&s);
    if let Some(i) = all.iter().position(|a| *a == best) {
        s.resolved.insert(key, i);
    }
    Ok(best)
}

/// FNV-1a of a family's candidate labels: short, and stable across builds and platforms.
fn fingerprint(labels: &str) -> String {
    let h = labels.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    });
    format!("{:08x}", h as u32)
}

fn labels<V: Variant>(c: &[V]) -> String {
    c.iter().map(|v| v.label()).collect::<Vec<_>>().join(", ")
}
