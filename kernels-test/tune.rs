//! The autotune cache (`gpu::tune`): measured choices persist per adapter; a corrupt, foreign
//! or stale cache is ignored, never trusted; a valid entry is used as it says.

use adaplan::gpu::{DType, GpuContext, GpuOptions};
use adaplan::nn::ops::conv1d;
use serde_json::Value;
use std::path::Path;

fn tuned_ctx(dir: &Path) -> GpuContext {
    tuned_ctx_within(dir, GpuOptions::default().tune_budget)
}

/// A tuning context whose shapes may spend `budget` each.
fn tuned_ctx_within(dir: &Path, budget: std::time::Duration) -> GpuContext {
    GpuContext::new(&GpuOptions {
        autotune: true,
        tune_cache: Some(dir.to_path_buf()),
        tune_budget: budget,
        ..Default::default()
    })
    .unwrap()
}

/// Runs one conv forward under profiling; returns the kernel names that ran.
fn conv_once(ctx: &GpuContext) -> Vec<String> {
    let x = ctx.zeros("x", &[2, 3, 6], DType::F32).unwrap();
    let w = ctx.zeros("w", &[4, 3, 5], DType::F32).unwrap();
    let y = ctx.zeros("y", &[2, 4, 6], DType::F32).unwrap();
    let ((), _) = ctx
        .profiled(|| {
            let mut bt = ctx.batch("tuned conv");
            conv1d::forward(ctx, &mut bt, &x, &w, None, &y, conv1d::Geom::new(1, 2))?;
            bt.run()
        })
        .unwrap();
    ctx.kernel_stats().into_iter().map(|(n, _)| n).collect()
}

fn read(path: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn autotune_cache_survives_corruption_and_is_trusted_only_when_valid() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("autotune.json");
    // corrupt: ignored, tuned afresh, rewritten whole
    std::fs::write(&file, "{ not json").unwrap();
    let ran = conv_once(&tuned_ctx(dir.path()));
    assert_eq!(ran.len(), 1, "tuning runs stay out of the profile: {ran:?}");
    let v = read(&file);
    assert_eq!(v["format"], 4);
    let adapters = v["adapters"].as_object().unwrap();
    assert_eq!(adapters.len(), 1);
    let (adapter, choices) = adapters.iter().next().unwrap();
    let (key, label) = choices.as_object().unwrap().iter().next().unwrap();
    assert!(
        key.starts_with("conv1d[") && key.contains("]:Forward rows<=2 cx3 lx6 cy4 ly6 k5 s1 p2 f0"),
        "{key}"
    );
    let labels: Vec<String> = conv1d::Variant::all()
        .iter()
        .map(adaplan::gpu::tune::Variant::label)
        .collect();
    assert!(
        labels.contains(&label.as_str().unwrap().to_string()),
        "{label}"
    );

    // valid and ours: used as written (the cache says direct, the direct entry runs), and a
    // foreign adapter's entry is kept but not used
    let mut edited = v.clone();
    edited["adapters"][adapter][key] = "direct".into();
    edited["adapters"]["some other GPU | Vulkan | x | y"] =
        serde_json::json!({ key.clone(): "blocked-br16-wg64" });
    std::fs::write(&file, edited.to_string()).unwrap();
    let ran = conv_once(&tuned_ctx(dir.path()));
    assert!(ran[0].starts_with("conv1d::forward["), "{ran:?}");

    // a known label that does not apply at this batch of its bucket (window needs lengths a
    // multiple of 4): the default runs, and the entry stays
    edited["adapters"][adapter][key] = "window-br8-wg8".into();
    std::fs::write(&file, edited.to_string()).unwrap();
    let ran = conv_once(&tuned_ctx(dir.path()));
    assert!(
        ran[0].starts_with("conv1d::forward_blocked[WG=32,BR=8,KT=5]"),
        "{ran:?}"
    );
    assert_eq!(read(&file)["adapters"][adapter][key], "window-br8-wg8");

    // a label this build does not know: tuned again and replaced
    edited["adapters"][adapter][key] = "im2col-from-the-future".into();
    std::fs::write(&file, edited.to_string()).unwrap();
    conv_once(&tuned_ctx(dir.path()));
    let again = read(&file);
    let label = again["adapters"][adapter][key]
        .as_str()
        .unwrap()
        .to_string();
    assert!(labels.contains(&label), "{label}");
    assert_eq!(
        again["adapters"]["some other GPU | Vulkan | x | y"][key],
        "blocked-br16-wg64"
    );

    // a choice made among another candidate set (a build with other variants): not used
    let stale = format!("conv1d[00000000]{}", &key[key.find(']').unwrap() + 1..]);
    let other_set =
        serde_json::json!({"format": 4, "adapters": {adapter.clone(): {stale: "direct"}}});
    std::fs::write(&file, other_set.to_string()).unwrap();
    let ran = conv_once(&tuned_ctx(dir.path()));
    assert!(!ran[0].starts_with("conv1d::forward["), "{ran:?}");

    // another format (here the one before confirmed choices): ignored whole, rewritten
    let old =
        serde_json::json!({"format": 3, "adapters": {adapter.clone(): {key.clone(): "direct"}}});
    std::fs::write(&file, old.to_string()).unwrap();
    let ran = conv_once(&tuned_ctx(dir.path()));
    assert!(!ran[0].starts_with("conv1d::forward["), "{ran:?}");
    assert_eq!(read(&file)["format"], 4);
}

#[test]
fn tuning_off_runs_the_default_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let ctx = GpuContext::new(&GpuOptions {
        tune_cache: Some(dir.path().to_path_buf()),
        ..Default::default()
    })
    .unwrap();
    let ran = conv_once(&ctx);
    assert!(
        ran[0].starts_with("conv1d::forward_blocked[WG=32,BR=8,KT=5]"),
        "{ran:?}"
    );
    assert!(!dir.path().join("autotune.json").exists());
}

/// One shape met twice under tuning, once writing its output and once accumulating into it:
/// the uniform variant applies only to the first (its cut sum cannot keep an earlier value),
/// so the two are tuned apart and both run; each result checked against the other.
#[test]
fn a_tuned_shape_that_accumulates_is_its_own_choice() {
    let dir = tempfile::tempdir().unwrap();
    let ctx = tuned_ctx(dir.path());
    let up = |n: &str, s: &[usize], seed: u32| {
        let len: usize = s.iter().product();
        let d: Vec<f32> = (0..len)
            .map(|i| ((i as u32 * 7 + seed) % 13) as f32 * 0.1 - 0.6)
            .collect();
        ctx.upload_f32(n, s, &d).unwrap()
    };
    let (gy, w) = (up("gy", &[40, 80, 16], 1), up("w", &[80, 48, 5], 2));
    let (once, twice) = (
        up("gx once", &[40, 48, 16], 0),
        up("gx twice", &[40, 48, 16], 0),
    );
    let g = conv1d::Geom::new(1, 2);
    let mut bt = ctx.batch("written then accumulated");
    conv1d::input_grad(&ctx, &mut bt, &gy, &w, &once, g, false).unwrap();
    conv1d::input_grad(&ctx, &mut bt, &gy, &w, &twice, g, false).unwrap();
    conv1d::input_grad(&ctx, &mut bt, &gy, &w, &twice, g, true).unwrap();
    bt.run().unwrap();
    let (a, b) = (ctx.read_f32(&once).unwrap(), ctx.read_f32(&twice).unwrap());
    for (i, (x, y)) in a.iter().zip(&b).enumerate() {
        assert!(
            (2.0 * x - y).abs() <= 1e-4 * (1.0 + x.abs()),
            "gx[{i}]: twice {y}, once {x}"
        );
    }
    let keys = read(&dir.path().join("autotune.json"))["adapters"].clone();
    let keys = keys
        .as_object()
        .unwrap()
        .values()
        .next()
        .unwrap()
        .as_object()
        .unwrap()
        .clone();
    assert!(
        keys.keys().any(|k| k.ends_with(" f0")) && keys.keys().any(|k| k.ends_with(" f2")),
        "{keys:?}"
    );
}

/// With no time to spend on a shape, tuning times the default alone, keeps it, and writes the
/// candidates it left out beside the choice; the run goes on.
#[test]
fn a_spent_tuning_budget_keeps_the_default_and_says_what_was_left_out() {
    let dir = tempfile::tempdir().unwrap();
    let ctx = tuned_ctx_within(dir.path(), std::time::Duration::ZERO);
    let ran = conv_once(&ctx);
    assert!(
        ran[0].starts_with("conv1d::forward_blocked[WG=32,BR=8,KT=5]"),
        "{ran:?}"
    );
    let v = read(&dir.path().join("autotune.json"));
    let (adapter, choices) = v["adapters"].as_object().unwrap().iter().next().unwrap();
    let (key, label) = choices.as_object().unwrap().iter().next().unwrap();
    assert_eq!(label, "blocked-br8-wg32");
    let left: Vec<&str> = v["left_out"][adapter][key]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l.as_str().unwrap())
        .collect();
    let tuned = conv1d::Variant::all()
        .iter()
        .filter(|v| adaplan::gpu::tune::Variant::tuned(*v))
        .count();
    assert!(left.len() >= 2 && left.len() < tuned, "{left:?}");
    assert!(
        left.iter()
            .all(|l| l.ends_with(": not tried (shape budget spent)")),
        "{left:?}"
    );
    assert!(!left.iter().any(|l| l.starts_with("blocked-br8-wg32:")));
}

/// A run given no time is over its budget once it has finished, not an error: a slow
/// candidate is waited out and reported, never fatal.
#[test]
fn a_run_past_its_budget_is_reported_not_fatal() {
    use adaplan::gpu::tune::measure::{Run, time_within};
    let ctx = GpuContext::new(&GpuOptions::default()).unwrap();
    let x = ctx.zeros("x", &[8, 32, 64], DType::F32).unwrap();
    let w = ctx.zeros("w", &[32, 32, 5], DType::F32).unwrap();
    let y = ctx.zeros("y", &[8, 32, 64], DType::F32).unwrap();
    let mut bt = ctx.batch("slow candidate");
    conv1d::forward(&ctx, &mut bt, &x, &w, None, &y, conv1d::Geom::new(1, 2)).unwrap();
    let hang = std::time::Duration::from_secs(120);
    match time_within(&ctx, bt, Some(0.0), hang, "a test run").unwrap() {
        Run::Over(t) => assert!(t > 0.0),
        r => panic!("{r:?}"),
    }
    let mut bt = ctx.batch("unbudgeted");
    conv1d::forward(&ctx, &mut bt, &x, &w, None, &y, conv1d::Geom::new(1, 2)).unwrap();
    assert!(matches!(
        time_within(&ctx, bt, None, hang, "a test run").unwrap(),
        Run::Within(_)
    ));
}

/// Choices shipped for an adapter are used where the cache has none, without measuring or
/// writing the cache; the cache's own choice wins over a shipped one.
#[test]
fn shipped_choices_fill_what_the_cache_lacks() {
    // the key and the adapter, from one measured run
    let first = tempfile::tempdir().unwrap();
    let ctx = tuned_ctx(first.path());
    conv_once(&ctx);
    let v = read(&first.path().join("autotune.json"));
    let adapter = ctx.tuner.adapter_key().to_string();
    let key = v["adapters"][&adapter]
        .as_object()
        .unwrap()
        .keys()
        .next()
        .unwrap()
        .clone();
    let shipped =
        serde_json::json!({"format": 4, "adapters": {adapter.clone(): {key.clone(): "direct"}}});
    let shipped: &'static str = Box::leak(shipped.to_string().into_boxed_str());
    let with_shipped = |dir: &Path| {
        GpuContext::new(&GpuOptions {
            autotune: true,
            tune_cache: Some(dir.to_path_buf()),
            shipped_choices: Some(shipped),
            ..Default::default()
        })
        .unwrap()
    };
    let empty = tempfile::tempdir().unwrap();
    let ran = conv_once(&with_shipped(empty.path()));
    assert!(ran[0].starts_with("conv1d::forward["), "{ran:?}");
    assert!(
        !empty.path().join("autotune.json").exists(),
        "nothing measured, nothing written"
    );
    // the cache's choice (one that does not apply here, so the default runs) comes first
    let cached = serde_json::json!({"format": 4, "adapters": {adapter: {key: "window-br8-wg8"}}});
    std::fs::write(empty.path().join("autotune.json"), cached.to_string()).unwrap();
    let ran = conv_once(&with_shipped(empty.path()));
    assert!(
        ran[0].starts_with("conv1d::forward_blocked[WG=32,BR=8,KT=5]"),
        "{ran:?}"
    );
}
