//! Seeded, time-bounded mutation fuzzing of every loader that reads user files: the config
//! parser, safetensors, the dataset, the normaliser, the policy and the golden-trace loader.
//! Each input either loads or gives an error; a panic fails the test with the seed and a saved
//! copy of the input.
//!
//! Budget: `ADAPLAN_FUZZ_SECS` seconds in all (default 10, split over the targets);
//! `ADAPLAN_FUZZ_SEED` picks the master seed (default 0). Same seed and iteration count, same
//! inputs; the time budget only decides how many are tried.

use adaplan::config::Config;
use adaplan::data::dataset::{Dataset, EpisodeData};
use adaplan::data::normalizer::{NormKind, Normalizer};
use adaplan::expert::policy::Policy;
use adaplan::sim::trace::Trace;
use adaplan::util::rng::Stream;
use adaplan::util::safetensors::StFile;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The fuzz targets below; the budget is split evenly.
const TARGETS: u32 = 6;

fn env_u64(key: &str, default: u64) -> u64 {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// This target's share of the budget.
fn budget() -> Duration {
    Duration::from_secs_f64(env_u64("ADAPLAN_FUZZ_SECS", 10) as f64 / TARGETS as f64)
}

/// Small random edits of a valid input: bit flips, truncation, inserted bytes, overwritten
/// runs (zeros, 0xff, digits), and splices from another corpus entry.
fn mutate(rng: &mut Stream, base: &[u8], corpus: &[Vec<u8>]) -> Vec<u8> {
    let mut v = base.to_vec();
    for _ in 0..1 + rng.below(4) {
        let n = v.len().max(1);
        match rng.below(6) {
            0 => {
                if !v.is_empty() {
                    let i = rng.below(v.len());
                    v[i] ^= 1 << rng.below(8);
                }
            }
            1 => v.truncate(rng.below(n)),
            2 => {
                let at = rng.below(n).min(v.len());
                let k = 1 + rng.below(8);
                let bytes: Vec<u8> = (0..k).map(|_| rng.below(256) as u8).collect();
                v.splice(at..at, bytes);
            }
            3 => {
                let at = rng.below(n).min(v.len());
                let k = (1 + rng.below(8)).min(v.len() - at);
                let fill = [0u8, 0xff, b'9', b'-', b'"', b','][rng.below(6)];
                v[at..at + k].fill(fill);
            }
            4 => {
                let other = &corpus[rng.below(corpus.len())];
                if !other.is_empty() {
                    let a = rng.below(other.len());
                    let b = a + rng.below(other.len() - a + 1);
                    let at = rng.below(n).min(v.len());
                    let end = (at + rng.below(b - a + 1)).min(v.len());
                    v.splice(at..end, other[a..b].iter().copied());
                }
            }
            _ => {
                // The safetensors header length: the first thing every reader trusts.
                if v.len() >= 8 {
                    let k = [0u64, 1, 7, u64::MAX, v.len() as u64, rng.next_u64()][rng.below(6)];
                    v[..8].copy_from_slice(&k.to_le_bytes());
                }
            }
        }
    }
    v
}

/// Replaces one random node of a JSON document with an edge-case value: reaches the checks
/// behind the parser (types, counts, ranges) that byte edits mostly cannot.
fn mutate_json(rng: &mut Stream, base: &[u8]) -> Vec<u8> {
    let Ok(mut j) = serde_json::from_slice::<serde_json::Value>(base) else {
        return base.to_vec();
    };
    fn pointers(v: &serde_json::Value, at: String, out: &mut Vec<String>) {
        match v {
            serde_json::Value::Object(m) => m
                .iter()
                .for_each(|(k, c)| pointers(c, format!("{at}/{k}"), out)),
            serde_json::Value::Array(a) => a
                .iter()
                .enumerate()
                .for_each(|(i, c)| pointers(c, format!("{at}/{i}"), out)),
            _ => {}
        }
        out.push(at);
    }
    let mut all = Vec::new();
    pointers(&j, String::new(), &mut all);
    for _ in 0..1 + rng.below(3) {
        let at = &all[rng.below(all.len())];
        let edge = serde_json::json!([
            null,
            -1,
            0,
            1,
            99,
            1e308,
            -1e308,
            u64::MAX,
            "x",
            "nan",
            [],
            {},
            [0, 0],
            true
        ]);
        let new = edge[rng.below(14)].clone();
        if let Some(slot) = j.pointer_mut(at) {
            *slot = new;
        }
    }
    serde_json::to_vec(&j).unwrap()
}

/// Runs `load` on mutated copies of `corpus` entries until the budget is spent (`json`: half
/// of the mutations edit the document's structure); a panic fails with the seed, the iteration
/// and a saved copy of the input. `load`'s result says whether the input loaded.
fn fuzz(
    target: &str,
    corpus: &[Vec<u8>],
    json: bool,
    load: impl Fn(&Path, &[u8]) -> anyhow::Result<()>,
) {
    let seed = env_u64("ADAPLAN_FUZZ_SEED", 0);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(format!("{target}.input"));
    let t0 = Instant::now();
    let (mut i, mut loaded) = (0u64, 0u64);
    let tag = target
        .bytes()
        .fold(0u64, |h, b| h.wrapping_mul(131).wrapping_add(b as u64));
    while t0.elapsed() < budget() || i < 50 {
        let mut rng = Stream::new(seed, &[tag, i]);
        let base = &corpus[rng.below(corpus.len())];
        let input = if json && rng.below(2) == 0 {
            mutate_json(&mut rng, base)
        } else {
            mutate(&mut rng, base, corpus)
        };
        std::fs::write(&path, &input).unwrap();
        match catch_unwind(AssertUnwindSafe(|| load(&path, &input))) {
            Ok(r) => loaded += r.is_ok() as u64,
            Err(_) => {
                let keep = saved_path(target, seed, i);
                std::fs::write(&keep, &input).unwrap();
                panic!(
                    "{target}: panic on input {i} of seed {seed} (ADAPLAN_FUZZ_SEED={seed}); input saved to {}",
                    keep.display()
                );
            }
        }
        i += 1;
    }
    eprintln!("{target}: {i} inputs, {loaded} loaded, no panic");
}

fn saved_path(target: &str, seed: u64, i: u64) -> PathBuf {
    std::env::temp_dir().join(format!("adaplan-fuzz-{target}-seed{seed}-{i}.bin"))
}

/// Small valid files the loaders accept: the corpus every mutation starts from.
struct Corpus {
    _dir: tempfile::TempDir,
    dataset: Vec<u8>,
    normalizer: Vec<u8>,
    policy: Vec<u8>,
}

fn corpus() -> Corpus {
    let dir = tempfile::tempdir().unwrap();
    let mut ds = Dataset::new(2, 5, "{\"policy\":\"test\"}".into());
    for (e, len) in [(0u64, 3usize), (1, 2)] {
        ds.push(EpisodeData {
            seed: e,
            observations: (0..2 * len).map(|i| i as f32 * 0.5 - 1.0).collect(),
            actions: (0..len as i64).collect(),
            effective: Vec::new(),
            rewards: vec![0.25; len],
            terminated: e == 0,
            truncated: e == 1,
        });
    }
    let p = dir.path().join("d.safetensors");
    ds.save(&p).unwrap();
    let dataset = std::fs::read(&p).unwrap();
    let norm = Normalizer::fit(NormKind::Cdf, &ds.observations, 2, 4).unwrap();
    norm.save(&p).unwrap();
    let normalizer = std::fs::read(&p).unwrap();
    let mut rng = Stream::new(1, &[]);
    Policy::new(2, 3, &[4], &mut rng)
        .save(&p, Default::default())
        .unwrap();
    let policy = std::fs::read(&p).unwrap();
    Corpus {
        _dir: dir,
        dataset,
        normalizer,
        policy,
    }
}

impl Corpus {
    fn all(&self) -> Vec<Vec<u8>> {
        vec![
            self.dataset.clone(),
            self.normalizer.clone(),
            self.policy.clone(),
        ]
    }
}

#[test]
fn safetensors_reader_never_panics() {
    let c = corpus();
    fuzz("safetensors", &c.all(), false, |p, _| {
        let f = StFile::open(p)?;
        for n in f.names() {
            let _ = (f.f32(&n), f.f64(&n), f.i64(&n), f.shape(&n));
        }
        f.meta_json("source").map(|_| ())
    });
}

#[test]
fn dataset_loader_never_panics() {
    let c = corpus();
    fuzz("dataset", &[c.dataset], false, |p, _| {
        let d = Dataset::load(p)?;
        // What loading promises: every episode range and observation row is in bounds.
        (0..d.n_episodes())
            .flat_map(|e| d.episode(e))
            .for_each(|t| {
                d.obs(t);
            });
        d.summary();
        Ok(())
    });
}

#[test]
fn normaliser_loader_never_panics() {
    let c = corpus();
    fuzz("normaliser", &[c.normalizer], false, |p, _| {
        let n = Normalizer::load(p)?;
        let mut x = vec![0.3f32; 2 * n.dim()];
        n.normalize(&mut x);
        n.unnormalize(&mut x);
        Ok(())
    });
}

#[test]
fn policy_loader_never_panics() {
    let c = corpus();
    fuzz("policy", &[c.policy], false, |p, _| {
        let pol = Policy::load(p)?;
        pol.probs(&vec![0.1; pol.obs_dim()], 1);
        Ok(())
    });
}

/// A golden trace cut to its first two steps: small, but every section present.
fn tiny_trace() -> Vec<u8> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/highway/highway-fast-v0_seed0.json");
    let mut j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    j["steps"].as_array_mut().unwrap().truncate(2);
    let text = serde_json::to_vec(&j).unwrap();
    Trace::parse(std::str::from_utf8(&text).unwrap(), "tiny").expect("the cut trace is valid");
    text
}

#[test]
fn trace_loader_never_panics() {
    // A trace that loads is also replayed: `adaplan sim replay` runs user files through the
    // simulator, so out-of-range lanes or counts must be errors there too.
    fuzz("trace", &[tiny_trace()], true, |p, _| {
        let t = Trace::load(p)?;
        let _ = adaplan::sim::trace::replay(&t, false);
        Ok(())
    });
}

/// Every `section.key` of the default config, with its value.
fn default_keys() -> Vec<(String, toml::Value)> {
    let t: toml::Table = toml::from_str(&Config::default().to_toml()).unwrap();
    let mut out = Vec::new();
    for (k, v) in t {
        match v {
            toml::Value::Table(sub) => {
                out.extend(sub.into_iter().map(|(s, v)| (format!("{k}.{s}"), v)))
            }
            v => out.push((k, v)),
        }
    }
    out
}

/// A random TOML value of any type, biased to edge cases (0, negatives, huge, NaN, long
/// arrays).
fn random_value(rng: &mut Stream, depth: usize) -> String {
    match rng.below(if depth > 1 { 9 } else { 11 }) {
        0 => ["0", "1", "-1", "2", "3", "65"][rng.below(6)].into(),
        1 => [i64::MAX, i64::MIN, 1 << 40, 4096][rng.below(4)].to_string(),
        2 => ["nan", "inf", "-inf", "0.0", "-0.5", "1e308", "1e-320"][rng.below(7)].into(),
        3 => ["true", "false"][rng.below(2)].into(),
        4 => format!(
            "{:?}",
            ["", "x", "paper", "highway-v0", "/", "adaptive"][rng.below(6)]
        ),
        5 => format!("{}", rng.uniform() * 100.0),
        6 => "[]".into(),
        7 => format!("{}", rng.below(1000)),
        8 => "1979-05-27".into(),
        _ => {
            let n = [1, 2, 3, 70][rng.below(4)];
            let items: Vec<String> = (0..n).map(|_| random_value(rng, depth + 1)).collect();
            format!("[{}]", items.join(", "))
        }
    }
}

/// A config file of random known keys (and a few unknown ones) with random values.
fn random_config(rng: &mut Stream, keys: &[(String, toml::Value)]) -> String {
    let mut sections: std::collections::BTreeMap<String, Vec<String>> = Default::default();
    for _ in 0..1 + rng.below(6) {
        let key = match rng.below(10) {
            0 => "diffusion.bogus".to_string(),
            1 => "env.observation.vehicles_count".to_string(),
            _ => keys[rng.below(keys.len())].0.clone(),
        };
        let (sec, k) = key.split_once('.').unwrap_or(("", &key));
        let v = if rng.below(3) == 0 {
            keys.iter()
                .find(|(n, _)| *n == key)
                .map_or("1".into(), |(_, v)| v.to_string())
        } else {
            random_value(rng, 0)
        };
        sections
            .entry(sec.to_string())
            .or_default()
            .push(format!("{k} = {v}"));
    }
    let mut text = sections.remove("").unwrap_or_default().join("\n") + "\n";
    for (s, lines) in sections {
        text += &format!("[{s}]\n{}\n", lines.join("\n"));
    }
    text
}

#[test]
fn config_parser_never_panics() {
    let keys = default_keys();
    let seeds = vec![
        Config::default().to_toml().into_bytes(),
        std::fs::read(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/ci.toml")).unwrap(),
    ];
    let seed = env_u64("ADAPLAN_FUZZ_SEED", 0);
    let mut gen_rng = Stream::new(seed, &[0xC0F]);
    let random: Vec<Vec<u8>> = (0..64)
        .map(|_| random_config(&mut gen_rng, &keys).into_bytes())
        .collect();
    let corpus: Vec<Vec<u8>> = seeds.into_iter().chain(random).collect();
    fuzz("config", &corpus, false, |p, input| {
        let from_file = Config::load(Some(p), &[]).map(|_| ());
        // The same text as --set overrides, line by line, under the defaults.
        let sets: Vec<String> = String::from_utf8_lossy(input)
            .lines()
            .filter(|l| l.contains('='))
            .map(|l| format!("diffusion.{}", l.replacen(' ', "", 2)))
            .take(4)
            .collect();
        let _ = Config::load(None, &sets);
        from_file
    });
}

/// The harness itself can fail: a loader that panics on short inputs is caught, and the
/// message names the seed and a saved copy of the input.
#[test]
fn a_panic_is_reported_with_seed_and_saved_input() {
    let base = vec![b'a'; 64];
    let caught = catch_unwind(|| {
        fuzz(
            "selftest",
            std::slice::from_ref(&base),
            false,
            |_, input| {
                assert!(input.len() >= 64, "short input");
                Ok(())
            },
        )
    });
    let e = caught.unwrap_err();
    let msg = e.downcast_ref::<String>().unwrap();
    assert!(
        msg.contains("selftest: panic on input") && msg.contains("ADAPLAN_FUZZ_SEED="),
        "{msg}"
    );
    let saved = msg.rsplit("saved to ").next().unwrap();
    let input = std::fs::read(saved).unwrap();
    assert!(input.len() < 64);
    std::fs::remove_file(saved).unwrap();
}
