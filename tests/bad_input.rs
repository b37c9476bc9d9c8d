//! One test per class of bad input (issue 10): each checks that the error names what is wrong
//! (file, key, tensor, shapes, limit) instead of panicking or saying something vague. The
//! README's "Reliability" table quotes these messages.

use adaplan::config::Config;
use adaplan::data::dataset::{Dataset, EpisodeData};
use adaplan::data::normalizer::{NormKind, Normalizer};
use adaplan::diffusion::train::{DiffusionPaths, Trainer};
use adaplan::ensemble::EnsemblePaths;
use adaplan::eval::suite::Stack;
use adaplan::expert::policy::Policy;
use adaplan::gpu::{DType, GpuContext, GpuOptions};
use adaplan::nn::mlp_ensemble::{MlpEnsemble, Shape};
use adaplan::nn::unet::TemporalUnet;
use adaplan::sim::trace::Trace;
use adaplan::util::safetensors::{self, StFile};
use std::path::Path;

mod common;
use common::gpu as ctx;

/// The error (with its whole context chain) of a config built from `--set` overrides.
fn config_err(sets: &[&str]) -> String {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    format!("{:#}", Config::load(None, &sets).unwrap_err())
}

/// Asserts `msg` holds every one of `parts` and is one line.
fn says(msg: &str, parts: &[&str]) {
    // Shown with --nocapture: the README's table quotes these.
    eprintln!("message: {msg}");
    for p in parts {
        assert!(msg.contains(p), "expected {p:?} in: {msg}");
    }
    assert!(!msg.contains('\n'), "one line: {msg}");
}

/// A small config whose U-Net is cheap: default env (5 x 5 observation), dim 8, two levels.
fn small_cfg(extra: &[&str]) -> Config {
    let mut sets = vec![
        "diffusion.dim=8",
        "diffusion.dim_mults=[1, 2]",
        "diffusion.horizon=8",
    ];
    sets.extend_from_slice(extra);
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Config::load(None, &sets).unwrap()
}

/// A dataset of one 3-step episode with `obs_dim` values per state.
fn tiny_dataset(obs_dim: usize) -> Dataset {
    dataset_of(obs_dim, 3)
}

/// One episode of `len` steps with `obs_dim` values per state.
/// A fresh diffusion model of `cfg` for `ds` written as a checkpoint under `dir` (no
/// training step): its paths and the normaliser it was written with.
fn fresh_checkpoint(dir: &Path, cfg: &Config, ds: &Dataset) -> (DiffusionPaths, Normalizer) {
    let norm = Normalizer::fit(NormKind::Minmax, &ds.observations, ds.obs_dim, 8).unwrap();
    let paths = DiffusionPaths::new(dir);
    std::fs::create_dir_all(&paths.dir).unwrap();
    Trainer::new(ctx(), &cfg.diffusion, 0, (ds, &norm), None)
        .unwrap()
        .checkpoint(&paths, &norm)
        .unwrap();
    (paths, norm)
}

fn dataset_of(obs_dim: usize, len: usize) -> Dataset {
    let mut ds = Dataset::new(obs_dim, 5, "{}".into());
    ds.push(EpisodeData {
        seed: 1,
        observations: (0..len * obs_dim).map(|i| (i % 7) as f32 * 0.1).collect(),
        actions: (0..len as i64).map(|a| a % 5).collect(),
        effective: Vec::new(),
        rewards: vec![0.5; len],
        terminated: false,
        truncated: true,
    });
    ds
}

#[test]
fn unknown_config_key_is_named() {
    let msg = config_err(&["diffusion.horizn=8"]);
    says(
        &msg,
        &["config defaults", "key `diffusion.horizn`", "unknown field"],
    );
    // From a file: the file is named too.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("exp.toml");
    std::fs::write(&p, "[ensemble]\nmember = 3\n").unwrap();
    let msg = format!("{:#}", Config::load(Some(&p), &[]).unwrap_err());
    says(
        &msg,
        &["exp.toml", "key `ensemble.member`", "unknown field"],
    );
}

#[test]
fn ill_typed_config_key_is_named() {
    let msg = config_err(&["diffusion.k=\"many\""]);
    says(
        &msg,
        &["key `diffusion.k`", "invalid type", "string \"many\""],
    );
    let msg = config_err(&["plan.planners=3"]);
    says(&msg, &["key `plan.planners`", "invalid type"]);
}

#[test]
fn invalid_config_values_are_named() {
    let msg = config_err(&["diffusion.horizon=30", "diffusion.dim_mults=[1, 2, 4]"]);
    says(
        &msg,
        &[
            "key `diffusion.horizon`",
            "30 is not divisible by 2^(levels - 1) = 4",
        ],
    );
    says(
        &config_err(&["diffusion.k=0"]),
        &["key `diffusion.k`: must be at least 1"],
    );
    says(
        &config_err(&["ensemble.members=0"]),
        &["key `ensemble.members`: must be at least 1"],
    );
    // NaN is refused whichever planners are listed (a sweep uses epsilon too).
    for planners in [
        "plan.planners=[\"adaptive\"]",
        "plan.planners=[\"continuous\"]",
    ] {
        says(
            &config_err(&["plan.epsilon=nan", planners]),
            &["key `plan.epsilon`", "got NaN"],
        );
    }
}

#[test]
fn tensors_over_adapter_limits_name_the_tensor_and_limit() {
    let ctx = ctx();
    let bind = ctx.limits.max_storage_buffer_binding_size;
    let buf = ctx.limits.max_buffer_size;
    if bind < buf {
        let n = (bind / 4 + 1) as usize;
        let msg = ctx
            .zeros("plan.noise", &[n], DType::F32)
            .unwrap_err()
            .to_string();
        says(
            &msg,
            &[
                "tensor `plan.noise`",
                "max_storage_buffer_binding_size",
                &bind.to_string(),
            ],
        );
    }
    let n = (buf / 4 + 1) as usize;
    let msg = ctx
        .zeros("unet.x", &[n], DType::F32)
        .unwrap_err()
        .to_string();
    says(
        &msg,
        &["tensor `unet.x`", "max_buffer_size", &buf.to_string()],
    );
    // Sizes whose product wraps are caught, not allocated small.
    let msg = ctx
        .zeros("wrapped", &[usize::MAX / 2, 4], DType::F32)
        .unwrap_err()
        .to_string();
    says(&msg, &["tensor `wrapped`", "overflows"]);
}

#[test]
fn missing_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("nothing-here.safetensors");
    let msgs = [
        format!("{:#}", Config::load(Some(&p), &[]).unwrap_err()),
        format!("{:#}", StFile::open(&p).err().unwrap()),
        format!("{:#}", Dataset::load(&p).unwrap_err()),
        format!("{:#}", Normalizer::load(&p).unwrap_err()),
        format!("{:#}", Policy::load(&p).unwrap_err()),
        format!("{:#}", MlpEnsemble::load(ctx(), &p).err().unwrap()),
        format!("{:#}", TemporalUnet::load(ctx(), &p).err().unwrap()),
        format!("{:#}", Trace::load(&p).unwrap_err()),
    ];
    for m in &msgs {
        says(m, &["nothing-here.safetensors", "cannot read"]);
    }
    // A run directory without a trained model names the model file it looked for.
    let msg = format!(
        "{:#}",
        Stack::load(ctx(), &small_cfg(&[]), dir.path())
            .err()
            .unwrap()
    );
    says(&msg, &["diffusion/model.safetensors", "cannot read"]);
}

/// Saves a zero-weight U-Net of `cfg`'s shape where `Stack::load` looks for it.
fn save_unet(cfg: &Config, run_dir: &Path) {
    let ucfg = cfg.diffusion.unet(25);
    let values: Vec<Vec<f32>> = ucfg
        .param_shapes()
        .iter()
        .map(|(_, s)| vec![0.0; s.iter().product()])
        .collect();
    let net = TemporalUnet::new(ctx(), ucfg, &values).unwrap();
    let paths = DiffusionPaths::new(run_dir);
    std::fs::create_dir_all(&paths.dir).unwrap();
    net.save(ctx(), &paths.model()).unwrap();
}

#[test]
fn unet_checkpoint_of_another_config_names_tensor_and_shapes() {
    let dir = tempfile::tempdir().unwrap();
    save_unet(&small_cfg(&[]), dir.path());
    let msg = format!(
        "{:#}",
        Stack::load(ctx(), &small_cfg(&["diffusion.dim=16"]), dir.path())
            .err()
            .unwrap()
    );
    says(
        &msg,
        &[
            "model.safetensors",
            "tensor `param.time_mlp.lin0.weight` has shape [32, 8], the config's [diffusion] wants [64, 16]",
            "retrain or fix the config",
        ],
    );
    // Same shapes (the horizon sizes no parameter): the configs themselves are compared.
    let msg = format!(
        "{:#}",
        Stack::load(ctx(), &small_cfg(&["diffusion.horizon=16"]), dir.path())
            .err()
            .unwrap()
    );
    says(
        &msg,
        &[
            "model.safetensors",
            "horizon: 8",
            "horizon: 16",
            "does not match the config",
        ],
    );
}

#[test]
fn resume_from_a_state_of_another_config_names_tensor_and_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let ds = dataset_of(3, 12);
    let cfg = small_cfg(&["diffusion.batch_size=2"]);
    let (paths, norm) = fresh_checkpoint(dir.path(), &cfg, &ds);
    let other = small_cfg(&["diffusion.batch_size=2", "diffusion.dim_mults=[1, 4]"]);
    let msg = format!(
        "{:#}",
        Trainer::new(
            ctx(),
            &other.diffusion,
            0,
            (&ds, &norm),
            Some(&paths.state())
        )
        .err()
        .unwrap()
    );
    says(
        &msg,
        &[
            "train_state.safetensors",
            "tensor `param.down.1.res0.block0.conv.weight` has shape [16, 8, 5], the config's [diffusion] wants [32, 8, 5]",
            "resume only with the config it was trained with",
        ],
    );
}

#[test]
fn sampling_a_model_as_the_other_prediction_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let x0 = small_cfg(&["diffusion.predict=\"x0\""]);
    fresh_checkpoint(dir.path(), &x0, &dataset_of(25, 12));
    let msg = format!(
        "{:#}",
        Stack::load(ctx(), &small_cfg(&[]), dir.path())
            .err()
            .unwrap()
    );
    says(
        &msg,
        &[
            "model.safetensors",
            "trained with diffusion.predict = X0, the config says Eps",
        ],
    );
}

/// Rewrites an st file keeping every tensor except `drop`, and reshaping `reshape`'s to 2-D
/// [1, n].
fn rewrite(path: &Path, drop: Option<&str>, reshape: Option<&str>) {
    let f = StFile::open(path).unwrap();
    let kept: Vec<(String, safetensors::Loaded<f32>)> = f
        .names()
        .into_iter()
        .filter(|n| Some(n.as_str()) != drop)
        .map(|n| {
            let mut t = f.f32(&n).unwrap();
            if Some(n.as_str()) == reshape {
                t.shape = vec![1, t.data.len()];
            }
            (n, t)
        })
        .collect();
    let outs: Vec<safetensors::Out> = kept
        .iter()
        .map(|(n, t)| safetensors::Out::F32(n, t.shape.clone(), &t.data))
        .collect();
    safetensors::write(path, &outs, Default::default()).unwrap();
}

#[test]
fn ensemble_checkpoint_with_missing_or_misshapen_tensor_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ens.safetensors");
    let shape = Shape {
        members: 2,
        obs: 3,
        hidden: 8,
        classes: 5,
    };
    let ens = MlpEnsemble::new(ctx(), shape, 0).unwrap();
    ens.save(ctx(), &p).unwrap();
    rewrite(&p, Some("lin1.bias"), None);
    let msg = format!("{:#}", MlpEnsemble::load(ctx(), &p).err().unwrap());
    says(&msg, &["ens.safetensors", "no tensor `lin1.bias`"]);
    ens.save(ctx(), &p).unwrap();
    rewrite(&p, None, Some("lin1.bias"));
    let msg = format!("{:#}", MlpEnsemble::load(ctx(), &p).err().unwrap());
    says(
        &msg,
        &[
            "ens.safetensors",
            "tensor `lin1.bias` has shape [1, 16], expected [2, 8]",
        ],
    );
}

#[test]
fn ensemble_of_another_observation_size_is_named_by_stack_load() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small_cfg(&[]);
    save_unet(&cfg, dir.path());
    let norm = Normalizer::fit(NormKind::Minmax, &tiny_dataset(25).observations, 25, 8).unwrap();
    norm.save(&DiffusionPaths::new(dir.path()).normalizer())
        .unwrap();
    let p = EnsemblePaths::new(dir.path()).model();
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    let shape = Shape {
        members: 2,
        obs: 3,
        hidden: 8,
        classes: 5,
    };
    MlpEnsemble::new(ctx(), shape, 0)
        .unwrap()
        .save(ctx(), &p)
        .unwrap();
    let msg = format!("{:#}", Stack::load(ctx(), &cfg, dir.path()).err().unwrap());
    says(
        &msg,
        &[
            "ensemble.safetensors",
            "states of 3 dims",
            "[env] observes 25",
        ],
    );
}

/// Truncations and overwrites of `path`: each load must fail naming the file.
fn assert_corruptions_named(path: &Path, load: impl Fn(&Path) -> String) {
    let good = std::fs::read(path).unwrap();
    let name = path.file_name().unwrap().to_str().unwrap();
    for cut in [0, 7, 8, good.len() / 2, good.len() - 1] {
        std::fs::write(path, &good[..cut]).unwrap();
        says(&load(path), &[name]);
    }
    let mut flipped = good.clone();
    flipped[3] ^= 0x40; // the header length's high byte
    std::fs::write(path, &flipped).unwrap();
    says(&load(path), &[name]);
    std::fs::write(path, good).unwrap();
}

#[test]
fn corrupt_or_truncated_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let ds_path = dir.path().join("dataset.safetensors");
    tiny_dataset(4).save(&ds_path).unwrap();
    assert_corruptions_named(&ds_path, |p| format!("{:#}", Dataset::load(p).unwrap_err()));
    let msg = {
        std::fs::write(&ds_path, b"\x08\0\0\0\0\0\0\0{}").unwrap();
        format!("{:#}", Dataset::load(&ds_path).unwrap_err())
    };
    says(
        &msg,
        &["dataset.safetensors", "not a valid safetensors file"],
    );

    let st_path = dir.path().join("weights.safetensors");
    safetensors::write(
        &st_path,
        &[safetensors::Out::F32(
            "w",
            vec![2, 2],
            &[1.0, 2.0, 3.0, 4.0],
        )],
        Default::default(),
    )
    .unwrap();
    assert_corruptions_named(&st_path, |p| {
        format!("{:#}", StFile::open(p).err().unwrap())
    });

    let trace = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/highway/highway-fast-v0_seed0.json");
    let text = std::fs::read_to_string(trace).unwrap();
    let tr_path = dir.path().join("golden.json");
    for cut in [0, 1, text.len() / 3, text.len() - 2] {
        std::fs::write(&tr_path, &text[..cut]).unwrap();
        let msg = format!("{:#}", Trace::load(&tr_path).unwrap_err());
        says(&msg, &["trace", "golden.json", "not JSON"]);
    }
    // Valid JSON, wrong content: the key is named.
    std::fs::write(&tr_path, text.replacen("\"steps\"", "\"stepz\"", 1)).unwrap();
    let msg = format!("{:#}", Trace::load(&tr_path).unwrap_err());
    says(&msg, &["golden.json", "steps"]);
}

#[test]
fn dataset_of_another_observation_size_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let paths = adaplan::data::DataPaths::new(dir.path());
    std::fs::create_dir_all(&paths.dir).unwrap();
    // Writes the dataset and/or a normaliser fitted on a dataset of `norm_dim`.
    let write = |ds_dim: Option<usize>, norm_dim: Option<usize>| {
        if let Some(d) = ds_dim {
            tiny_dataset(d).save(&paths.dataset()).unwrap();
        }
        if let Some(d) = norm_dim {
            Normalizer::fit(NormKind::Minmax, &tiny_dataset(d).observations, d, 8)
                .unwrap()
                .save(&paths.normalizer())
                .unwrap();
        }
    };
    let load = || adaplan::data::load_for(&small_cfg(&[]), dir.path());
    write(Some(4), Some(4));
    let msg = format!("{:#}", load().unwrap_err());
    says(
        &msg,
        &[
            "dataset.safetensors",
            "observations of 4 values",
            "[env] observes 25",
        ],
    );
    // The right size, but the normaliser left from the old data: named too.
    write(Some(25), None);
    let msg = format!("{:#}", load().unwrap_err());
    says(
        &msg,
        &[
            "normalizer.safetensors",
            "normaliser of 4 dims for a dataset of 25",
        ],
    );
    write(None, Some(25));
    let (back, norm) = load().unwrap();
    assert_eq!((back.obs_dim, norm.dim()), (25, 25));
}

/// A submission that outlives `poll_timeout` is an error naming the batch that was running
/// (here a 1 ns timeout against a few hundred MB of additions on the software adapter).
#[test]
fn gpu_poll_timeout_names_what_was_running() {
    use adaplan::nn::ops::elementwise;
    let ctx = GpuContext::new(&GpuOptions {
        poll_timeout: std::time::Duration::from_nanos(1),
        ..Default::default()
    })
    .unwrap();
    let n = 1 << 22;
    let a = ctx.zeros("a", &[n], DType::F32).unwrap();
    let b = ctx.zeros("b", &[n], DType::F32).unwrap();
    let out = ctx.zeros("out", &[n], DType::F32).unwrap();
    let mut b_ = ctx.batch("slow adds");
    for _ in 0..16 {
        elementwise::add(&ctx, &mut b_, &a, &b, &out).unwrap();
    }
    let msg = format!("{:#}", b_.run().unwrap_err());
    says(
        &msg,
        &["GPU did not finish running batch `slow adds`", "within 1ns"],
    );
}

#[test]
fn a_change_space_model_without_its_scale_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let change = small_cfg(&["diffusion.predict=\"change\""]);
    let (paths, _) = fresh_checkpoint(dir.path(), &change, &dataset_of(25, 12));
    // the same file with every metadata key but the scale
    let f = StFile::open(&paths.model()).unwrap();
    assert!(f.meta("change_scale").is_ok());
    let meta = ["config", "diffusion", "kind", "returns_scale", "step"]
        .map(|k| (k.to_string(), f.meta(k).unwrap().to_string()));
    let tensors: Vec<(String, safetensors::Loaded<f32>)> = f
        .names()
        .into_iter()
        .map(|n| (n.clone(), f.f32(&n).unwrap()))
        .collect();
    let outs: Vec<safetensors::Out> = tensors
        .iter()
        .map(|(n, t)| safetensors::Out::F32(n, t.shape.clone(), &t.data))
        .collect();
    safetensors::write(&paths.model(), &outs, meta.into_iter().collect()).unwrap();
    let msg = format!(
        "{:#}",
        Stack::load(ctx(), &change, dir.path()).err().unwrap()
    );
    says(
        &msg,
        &["model.safetensors", "no metadata key `change_scale`"],
    );
}
