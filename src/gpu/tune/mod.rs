//! Kernel variants chosen by measurement: the first time a kernel family meets a shape, each
//! candidate variant is timed on scratch buffers of that shape and the fastest is kept, in
//! memory and in a cache file per adapter (name + driver), so later runs skip the timing.
//!
//! A choice never changes results: every family's variants sum in the same order (their tests
//! check them against one another bit for bit), so tuning is safe for seeded runs. With tuning
//! off the family's fixed default runs. A cache file that does not parse, has another format,
//! or names variants this build does not know is ignored with a warning, never trusted.
//!
//! Tuning is bounded (`measure`): a candidate far slower than the default is dropped after one
//! run, a shape stops trying candidates once it has spent `gpu.tune_budget_s`, long waits say
//! so on stderr, and what was left out is written beside the choice in the cache file. The
//! fastest three of that pass are then timed again with their work repeated (`confirm`).

pub mod measure;

use super::context::GpuContext;
use super::pipeline_cache::Batch;
use anyhow::Result;
use measure::Outcome;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Mutex;

/// Bumped when the meaning of a key or a label changes; other formats are ignored. 2: keys
/// name the candidate set, so a cache made before a family gained variants is not trusted to
/// have timed them. 3: keys name a batch (or GEMM rows) bucket (`rows`), not the exact count.
/// 4: choices are confirmed by repeated runs (`measure::confirm`); format 3 chose on single
/// short runs.
const FORMAT: u32 = 4;

/// Choices measured ahead for known adapters, in the cache file's format: where the user's
/// cache has no choice for a shape, a choice here for the same adapter key (name, backend,
/// driver and driver version) and the same key is used without measuring. Made by running
/// the main job with an empty cache (docs/kernels.md, "Shipped choices").
pub const SHIPPED: &str = include_str!("shipped.json");

/// The wall-clock time this process has spent with at least one tuning under way (on any
/// context or lane): how many are under way, since when, and the seconds before that.
static BUSY: Mutex<(usize, Option<std::time::Instant>, f64)> = Mutex::new((0, None, 0.0));

/// Seconds of wall-clock time spent tuning so far in this process. The run record reports
/// its advance over each stage, so a stage's share is never more than its time, even when
/// two lanes tune at once; stages that run side by side each count the other's tuning too.
pub fn spent_s() -> f64 {
    let b = BUSY.lock().unwrap_or_else(|p| p.into_inner());
    b.2 + b.1.map_or(0.0, |t| t.elapsed().as_secs_f64())
}

/// Counts the wall-clock time from its making to its drop as tuning (see `spent_s`).
struct Tuning;

impl Tuning {
    fn start() -> Tuning {
        let mut b = BUSY.lock().unwrap_or_else(|p| p.into_inner());
        b.0 += 1;
        if b.0 == 1 {
            b.1 = Some(std::time::Instant::now());
        }
        Tuning
    }
}

impl Drop for Tuning {
    fn drop(&mut self) {
        let mut b = BUSY.lock().unwrap_or_else(|p| p.into_inner());
        b.0 -= 1;
        if b.0 == 0 {
            b.2 += b.1.take().map_or(0.0, |t| t.elapsed().as_secs_f64());
        }
    }
}

/// The batch as a tuning key names it: the next power of two, so that the batch sizes an
/// evaluation meets as its episodes end (31, 30, ... envs replanning) share one tuning
/// instead of one each. A choice that does not apply at a batch of its bucket runs the default.
pub fn rows(b: u32) -> String {
    format!("rows<={}", b.max(1).next_power_of_two())
}
/// A tuning run counts as hung (an error) after this many `poll_timeout`s; a slow one is
/// waited out and dropped.
const HANG_TIMEOUTS: u32 = 10;
/// A shape whose tuning took this long says so on stderr.
const REPORT_AFTER_S: f64 = 1.0;

/// A variant of one kernel family: a label for the cache and the reports.
pub trait Variant: Copy + PartialEq {
    fn label(&self) -> String;
    /// Whether the tuner times it; a baseline kept for comparison says no (it can still be
    /// forced).
    fn tuned(&self) -> bool {
        true
    }
}

#[derive(Clone, Default, Serialize, Deserialize)]
struct CacheFile {
    format: u32,
    /// adapter key -> (family:shape key -> variant label)
    adapters: BTreeMap<String, BTreeMap<String, String>>,
    /// adapter key -> (family:shape key -> the candidates not kept for want of time, and why):
    /// a record for the reader; a key's choice above is what is used.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    left_out: BTreeMap<String, BTreeMap<String, Vec<String>>>,
}

impl CacheFile {
    /// Adds `other`'s choices for the keys this file lacks, each with its left-out record.
    fn take_missing(&mut self, mut other: CacheFile) {
        for (adapter, choices) in other.adapters {
            let mine = self.adapters.entry(adapter.clone()).or_default();
            let mut records = other.left_out.remove(&adapter).unwrap_or_default();
            for (k, v) in choices {
                if mine.contains_key(&k) {
                    continue;
                }
                if let Some(r) = records.remove(&k) {
                    self.left_out
                        .entry(adapter.clone())
                        .or_default()
                        .insert(k.clone(), r);
                }
                mine.insert(k, v);
            }
        }
    }
}

/// Held while a tuner writes its cache file (see `Tuner::save`).
static SAVING: Mutex<()> = Mutex::new(());

/// Where the choices live, and whether to measure at all.
pub struct Tuner {
    enabled: bool,
    path: Option<PathBuf>,
    adapter: String,
    /// Time one shape's tuning may spend before its untried candidates are left out.
    shape_budget: std::time::Duration,
    /// Choices made ahead (a cache file's JSON), consulted after the cache.
    shipped: Option<&'static str>,
    state: Mutex<State>,
}

#[derive(Default)]
struct State {
    loaded: bool,
    file: CacheFile,
    /// family:shape key -> index into the family's `all`, once resolved in this process (so a
    /// dispatch on the hot path neither re-reads labels nor formats them).
    resolved: std::collections::HashMap<String, usize>,
    /// This adapter's shipped choices (family:shape key -> variant label).
    shipped: BTreeMap<String, String>,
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
    pub fn new(
        enabled: bool,
        cache_dir: Option<PathBuf>,
        shape_budget: std::time::Duration,
        info: &wgpu::AdapterInfo,
    ) -> Tuner {
        Tuner {
            enabled,
            shape_budget,
            path: cache_dir.map(|d| d.join("autotune.json")),
            adapter: format!(
                "{} | {:?} | {} | {}",
                info.name, info.backend, info.driver, info.driver_info
            ),
            shipped: None,
            state: Mutex::new(State::default()),
        }
    }

    /// Consults `shipped` (a cache file's JSON) where the cache has no choice.
    pub fn with_shipped(mut self, shipped: Option<&'static str>) -> Tuner {
        self.shipped = shipped;
        self
    }

    /// The adapter as cache files key it.
    pub fn adapter_key(&self) -> &str {
        &self.adapter
    }

    /// Shapes with a shipped choice for this adapter (0 without shipped choices).
    pub fn shipped_count(&self) -> usize {
        let mut s = self.state.lock().unwrap();
        self.load(&mut s);
        s.shipped.len()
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
        if let Some(text) = self.shipped {
            match serde_json::from_str::<CacheFile>(text) {
                Ok(mut f) if f.format == FORMAT => {
                    s.shipped = f.adapters.remove(&self.adapter).unwrap_or_default()
                }
                _ => eprintln!(
                    "warning: the shipped kernel choices do not parse as format {FORMAT}; ignored"
                ),
            }
        }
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
        // Lanes of one process each have a tuner over the same file: each save takes in what
        // the file holds by now (another lane's or process's choices), its own choices winning.
        let _one_at_a_time = SAVING.lock().unwrap_or_else(|p| p.into_inner());
        let mut file = s.file.clone();
        if let Some(disk) = std::fs::read_to_string(path)
            .ok()
            .and_then(|t| serde_json::from_str::<CacheFile>(&t).ok())
            .filter(|f| f.format == FORMAT)
        {
            file.take_missing(disk);
        }
        let write = || -> Result<()> {
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir)?;
            }
            crate::util::fsx::write_atomic(path, serde_json::to_string_pretty(&file)?.as_bytes())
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
/// default), cached, measured (each tuned candidate recorded by `record` into a batch that the
/// tuner times, within the budgets of [`measure`]), or `default` when tuning is off.
pub fn choose<'c, V: Variant>(
    ctx: &'c GpuContext,
    family: &'static str,
    shape: impl FnOnce() -> String,
    all: &[V],
    applies: impl Fn(V) -> bool,
    default: V,
    mut record: impl FnMut(V) -> Result<Batch<'c>>,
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
        let cached = cached.or_else(|| s.shipped.get(&key));
        if let Some(v) = cached.and_then(|l| by_label(l)) {
            let i = all.iter().position(|a| *a == v).expect("found in all");
            s.resolved.insert(key, i);
            // a batch of the key's bucket where the bucket's choice does not apply
            return Ok(if applies(v) { v } else { default });
        }
        if let Some(l) = cached {
            eprintln!("warning: autotune cache names `{l}` for {key}, unknown here; tuning again");
        }
    }
    // the default first: it is what the run does untuned, and the budgets are set from it
    let mut cands: Vec<V> = all
        .iter()
        .copied()
        .filter(|v| v.tuned() && applies(*v))
        .collect();
    if let Some(i) = cands.iter().position(|v| *v == default) {
        cands[..=i].rotate_right(1);
    }
    // Measure with profiling off: tuning runs are not part of what a profile reports.
    let profiling = ctx.profiler.lock().unwrap().enabled;
    ctx.set_profiling(false);
    let t0 = std::time::Instant::now();
    let tuning = Tuning::start();
    let hang = ctx.poll_timeout.saturating_mul(HANG_TIMEOUTS);
    let outcomes = measure::measure(&cands, t.shape_budget.as_secs_f64(), |v, budget| {
        let what = format!("tuning {key}: candidate `{}`", v.label());
        measure::time_within(ctx, record(v)?, budget, hang, &what)
    });
    let timed: Vec<(V, f64)> = match &outcomes {
        Ok(o) => o
            .iter()
            .filter_map(|(v, o)| match o {
                Outcome::Timed(t) => Some((*v, *t)),
                _ => None,
            })
            .collect(),
        Err(_) => Vec::new(),
    };
    let confirmed = measure::confirm(&timed, |v, n| {
        let what = format!("tuning {key}: confirming `{}`", v.label());
        let run = measure::time_within(ctx, record(v)?.repeated(n), None, hang, &what)?;
        Ok(measure::Run::secs(run) / n as f64)
    });
    ctx.set_profiling(profiling);
    let (outcomes, confirmed) = (outcomes?, confirmed?);
    let best = confirmed.map(|(v, _)| v).unwrap_or_else(|| {
        timed
            .iter()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(default, |(v, _)| *v)
    });
    let left_out: Vec<String> = outcomes
        .iter()
        .filter_map(|(v, o)| match o {
            Outcome::OverBudget(t) => Some(format!("{}: over budget ({t:.2} s)", v.label())),
            Outcome::Untried => Some(format!("{}: not tried (shape budget spent)", v.label())),
            Outcome::Timed(_) => None,
        })
        .collect();
    drop(tuning);
    let took = t0.elapsed().as_secs_f64();
    if took >= REPORT_AFTER_S {
        eprintln!(
            "tuning {key}: {} candidates in {took:.1} s, kept `{}`{}",
            cands.len(),
            best.label(),
            if left_out.is_empty() {
                String::new()
            } else {
                format!(" (left out: {})", left_out.join("; "))
            }
        );
    }
    let mut s = t.state.lock().unwrap();
    s.file
        .adapters
        .entry(t.adapter.clone())
        .or_default()
        .insert(key.clone(), best.label());
    let dropped = s.file.left_out.entry(t.adapter.clone()).or_default();
    if left_out.is_empty() {
        dropped.remove(&key);
    } else {
        dropped.insert(key.clone(), left_out);
    }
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

#[cfg(test)]
mod tests {
    #[test]
    fn the_shipped_choices_are_a_cache_file_of_this_format() {
        let f: super::CacheFile = serde_json::from_str(super::SHIPPED).unwrap();
        assert_eq!(f.format, super::FORMAT);
    }

    #[test]
    fn a_save_keeps_the_choices_another_tuner_wrote_meanwhile() {
        use std::collections::BTreeMap;
        let file = |choices: &[(&str, &str)], left: &[&str]| super::CacheFile {
            format: super::FORMAT,
            adapters: BTreeMap::from([(
                "gpu".to_string(),
                choices
                    .iter()
                    .map(|(k, v)| (k.to_string(), v.to_string()))
                    .collect(),
            )]),
            left_out: BTreeMap::from([(
                "gpu".to_string(),
                left.iter()
                    .map(|k| (k.to_string(), vec![format!("{k}: slow")]))
                    .collect(),
            )]),
        };
        // ours: a and b (b's record is ours); on disk: b (another choice), c with a record
        let mut ours = file(&[("a", "x"), ("b", "x")], &["b"]);
        ours.take_missing(file(&[("b", "y"), ("c", "y")], &["b", "c"]));
        let got = &ours.adapters["gpu"];
        assert_eq!(
            (&got["a"][..], &got["b"][..], &got["c"][..]),
            ("x", "x", "y")
        );
        let left = &ours.left_out["gpu"];
        assert_eq!(left.keys().collect::<Vec<_>>(), ["b", "c"]);
        assert_eq!(left["b"], ["b: slow"]);
    }

    #[test]
    fn batches_share_a_bucket_up_to_the_next_power_of_two() {
        let r = super::rows;
        assert_eq!(
            (r(0), r(1), r(2)),
            ("rows<=1".into(), "rows<=1".into(), "rows<=2".into())
        );
        assert_eq!(
            (r(17), r(31), r(32)),
            ("rows<=32".into(), "rows<=32".into(), "rows<=32".into())
        );
        assert_eq!(r(33), "rows<=64");
    }
}
