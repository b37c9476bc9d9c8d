//! Diffusion training on the software adapter with a toy U-Net: the loss falls, a resumed run
//! ends with the same bytes as a straight one, a non-finite loss stops with its step number and
//! keeps the last checkpoint, and the trained model samples plans through the batched sampler.

mod common;

use adaplan::data::dataset::{Dataset, EpisodeData};
use adaplan::data::normalizer::{NormKind, Normalizer};
use adaplan::diffusion::DiffusionConfig;
use adaplan::diffusion::denoiser::UnetDenoiser;
use adaplan::diffusion::sample::sample;
use adaplan::diffusion::schedule::Schedule;
use adaplan::diffusion::train::{DiffusionPaths, INTERRUPTED, Trainer, run};
use adaplan::gpu::GpuContext;
use adaplan::nn::unet::TemporalUnet;
use adaplan::util::safetensors::StFile;

/// Straight-line trajectories in 3 dims with random slopes.
fn lines(episodes: usize, len: usize) -> Dataset {
    let mut ds = Dataset::new(3, 5, "{}".into());
    let mut rng = adaplan::util::rng::Stream::new(3, &[]);
    for e in 0..episodes {
        let v: Vec<f32> = (0..3).map(|_| rng.uniform() as f32 - 0.5).collect();
        let mut ep = EpisodeData {
            seed: e as u64,
            ..Default::default()
        };
        for t in 0..len {
            ep.observations.extend(v.iter().map(|s| s * t as f32 * 0.1));
            ep.actions.push(1);
            ep.rewards.push(0.5);
        }
        ep.truncated = true;
        ds.push(ep);
    }
    ds
}

/// 20 episodes of 16 steps of `lines`, with their min-max normaliser.
fn toy_data() -> (Dataset, Normalizer) {
    let ds = lines(20, 16);
    let norm = Normalizer::fit(NormKind::Minmax, &ds.observations, 3, 64).unwrap();
    (ds, norm)
}

fn cfg(steps: usize) -> DiffusionConfig {
    DiffusionConfig {
        dim: 8,
        dim_mults: vec![1, 2],
        horizon: 8,
        k: 10,
        batch_size: 8,
        grad_accum: 2,
        steps,
        learning_rate: 2e-3,
        ema_start: 4,
        ema_every: 2,
        log_every: 5,
        checkpoint_every: 0,
        ..Default::default()
    }
}

#[test]
fn training_learns_resumes_exactly_guards_nan_and_samples() {
    let ctx = common::gpu();
    let (ds, norm) = toy_data();
    let dir = tempfile::tempdir().unwrap();

    // Learning: 60 steps lower the loss (means of the first and last 10 steps' rows).
    let learn = DiffusionPaths::new(&dir.path().join("learn"));
    let mut t = Trainer::new(
        ctx,
        &DiffusionConfig {
            log_every: 1,
            ..cfg(60)
        },
        5,
        (&ds, &norm),
        None,
    )
    .unwrap();
    let mut losses = Vec::new();
    run(
        &mut t,
        &ds,
        &norm,
        &learn,
        |_, l, _| losses.push(l),
        |_, _| {},
    )
    .unwrap();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (first, last) = (mean(&losses[..10]), mean(&losses[50..]));
    assert!(last < 0.9 * first, "loss {first} -> {last}");

    // Straight: 12 steps.
    let straight = DiffusionPaths::new(&dir.path().join("a"));
    let mut t = Trainer::new(ctx, &cfg(12), 5, (&ds, &norm), None).unwrap();
    run(&mut t, &ds, &norm, &straight, |_, _, _| {}, |_, _| {}).unwrap();

    // 6 steps, then resume to 12.
    let split = DiffusionPaths::new(&dir.path().join("b"));
    let mut t = Trainer::new(ctx, &cfg(6), 5, (&ds, &norm), None).unwrap();
    run(&mut t, &ds, &norm, &split, |_, _, _| {}, |_, _| {}).unwrap();
    let mut t = Trainer::new(ctx, &cfg(12), 5, (&ds, &norm), Some(&split.state())).unwrap();
    assert_eq!(t.step, 6);
    run(&mut t, &ds, &norm, &split, |_, _, _| {}, |_, _| {}).unwrap();
    let a = StFile::open(&straight.state()).unwrap();
    let b = StFile::open(&split.state()).unwrap();
    for name in a.names() {
        assert_eq!(
            a.f32(&name).unwrap(),
            b.f32(&name).unwrap(),
            "tensor {name} differs after resume"
        );
    }
    // Every logged loss of the straight run is in the resumed run's log (wall-clock aside).
    let rows = |p: std::path::PathBuf| -> Vec<String> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .skip(1)
            .map(|l| l.rsplit_once(',').unwrap().0.to_string())
            .collect()
    };
    let resumed = rows(split.loss_csv());
    for r in rows(straight.loss_csv()) {
        assert!(resumed.contains(&r), "{r} missing from {resumed:?}");
    }

    interrupt_checkpoints_and_resumes(ctx, &ds, &norm, dir.path(), &straight);

    // A NaN in the data stops the resumed run at step 13; the step-12 checkpoint survives.
    let mut bad = ds.clone();
    bad.observations.iter_mut().for_each(|v| *v = f32::NAN);
    let mut t = Trainer::new(ctx, &cfg(20), 5, (&bad, &norm), Some(&split.state())).unwrap();
    let e = run(&mut t, &bad, &norm, &split, |_, _, _| {}, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("step 13"), "{e}");
    assert_eq!(
        StFile::open(&split.state()).unwrap().meta("step").unwrap(),
        "12"
    );

    // The EMA model samples a batch of plans that start at the given states.
    let net = TemporalUnet::load(ctx, &straight.model()).unwrap();
    let mut den = UnetDenoiser::new(net);
    let c = cfg(12);
    let s0 = vec![0.1f32, -0.2, 0.3, 0.0, 0.0, 0.0];
    let (plans, stats) = sample(
        ctx,
        &mut den,
        &Schedule::cosine(c.k),
        &c.sampler(1),
        &s0,
        &[0, 1],
        Some(&[0.9, 0.9]),
    )
    .unwrap();
    assert_eq!(plans.len(), 2 * 8 * 3);
    assert_eq!(&plans[..3], &s0[..3]);
    assert_eq!(&plans[24..27], &s0[3..]);
    assert!(plans.iter().all(|v| v.is_finite()));
    assert_eq!(stats.nfe, 10);
}

/// Ctrl-C's path: the flag set during step 4 stops the run after that step with a checkpoint
/// and an error that says how to continue; `--resume` then ends with the straight run's bytes.
/// Lives inside the one training test because the flag is process-wide.
fn interrupt_checkpoints_and_resumes(
    ctx: &GpuContext,
    ds: &Dataset,
    norm: &Normalizer,
    dir: &std::path::Path,
    straight: &DiffusionPaths,
) {
    use std::sync::atomic::Ordering;
    let paths = DiffusionPaths::new(&dir.join("interrupted"));
    let c = DiffusionConfig {
        log_every: 1,
        ..cfg(12)
    };
    let mut t = Trainer::new(ctx, &c, 5, (ds, norm), None).unwrap();
    let stop_at_4 = |s, _, _| {
        if s == 4 {
            INTERRUPTED.store(true, Ordering::SeqCst);
        }
    };
    let e = run(&mut t, ds, norm, &paths, stop_at_4, |_, _| {})
        .unwrap_err()
        .to_string();
    INTERRUPTED.store(false, Ordering::SeqCst);
    let state = paths.state();
    assert!(
        e.contains("interrupted at step 4")
            && e.contains(&state.display().to_string())
            && e.contains("--resume"),
        "{e}"
    );
    assert_eq!(StFile::open(&state).unwrap().meta("step").unwrap(), "4");
    let mut t = Trainer::new(ctx, &cfg(12), 5, (ds, norm), Some(&state)).unwrap();
    assert_eq!(t.step, 4);
    run(&mut t, ds, norm, &paths, |_, _, _| {}, |_, _| {}).unwrap();
    let (a, b) = (
        StFile::open(&straight.state()).unwrap(),
        StFile::open(&state).unwrap(),
    );
    for name in a.names() {
        assert_eq!(a.f32(&name).unwrap(), b.f32(&name).unwrap(), "{name}");
    }
}

#[test]
fn bad_horizons_are_named() {
    let c = DiffusionConfig {
        horizon: 10,
        dim_mults: vec![1, 2, 4],
        ..Default::default()
    };
    let e = c.validate().unwrap_err().to_string();
    assert!(e.contains("diffusion.horizon") && e.contains("10"), "{e}");
}

/// Held-out episodes: validation every 4 steps writes val.csv, the kept model is the
/// validation with the lowest loss (its step in the model's metadata), the held-out windows
/// are no training window's episode, and a run resumed past a validation keeps what it kept.
#[test]
fn validation_picks_the_kept_model_and_survives_a_resume() {
    use adaplan::diffusion::config::Select;
    let ctx = common::gpu();
    let (ds, norm) = toy_data();
    let dir = tempfile::tempdir().unwrap();
    let c = |steps| DiffusionConfig {
        val_fraction: 0.2,
        val_every: 4,
        val_windows: 20,
        val_states: 6,
        select: Select::ValLoss,
        ..cfg(steps)
    };
    let paths = DiffusionPaths::new(&dir.path().join("val"));
    let mut t = Trainer::new(ctx, &c(12), 5, (&ds, &norm), None).unwrap();
    let val = t.val.as_ref().unwrap();
    // 4 of 20 episodes held out, whole: no training window comes from them
    assert_eq!(val.held.n_episodes(), 4);
    assert_eq!(
        val.rows.len(),
        24,
        "20 rows rounded up to whole batches of 8"
    );
    let trained: std::collections::BTreeSet<usize> = t.windows.index.iter().map(|w| w.0).collect();
    assert_eq!(trained.len(), 16);
    let mut seen = Vec::new();
    run(
        &mut t,
        &ds,
        &norm,
        &paths,
        |_, _, _| {},
        |r, k| seen.push((*r, k)),
    )
    .unwrap();
    assert_eq!(
        seen.iter().map(|(r, _)| r.step).collect::<Vec<_>>(),
        [4, 8, 12]
    );
    for (r, _) in &seen {
        assert!(r.loss.is_finite() && r.loss > 0.0, "{r:?}");
        assert!(
            r.next_state.is_finite() && r.persistence.is_finite(),
            "{r:?}"
        );
    }
    // the same weights give the same loss: validation draws nothing new
    assert_eq!(t.val_loss(&ds, &norm).unwrap(), seen[2].0.loss);
    let best = seen
        .iter()
        .min_by(|a, b| a.0.loss.total_cmp(&b.0.loss))
        .unwrap()
        .0;
    // kept exactly when below every earlier validation's loss
    let mut lowest = f64::INFINITY;
    for (r, kept) in &seen {
        assert_eq!(*kept, r.loss < lowest, "{seen:?}");
        lowest = lowest.min(r.loss);
    }
    assert_eq!(t.kept.unwrap().step, best.step);
    let model = StFile::open(&paths.model()).unwrap();
    assert_eq!(model.meta("step").unwrap(), best.step.to_string());
    assert!(model.meta("validation").unwrap().contains("\"loss\""));
    let csv = std::fs::read_to_string(paths.val_csv()).unwrap();
    assert_eq!(csv.lines().count(), 4, "{csv}");
    assert!(csv.starts_with("step,val_loss,next_state_error,persistence_error,kept\n"));

    // resumed from step 12 to 16: the kept row comes back from the state
    let mut r = Trainer::new(ctx, &c(16), 5, (&ds, &norm), Some(&paths.state())).unwrap();
    assert_eq!(r.kept.unwrap().step, best.step);
    run(&mut r, &ds, &norm, &paths, |_, _, _| {}, |_, _| {}).unwrap();
    let csv = std::fs::read_to_string(paths.val_csv()).unwrap();
    assert_eq!(csv.lines().count(), 5, "{csv}");

    // choosing without held-out episodes is a named error
    let e = DiffusionConfig {
        val_fraction: 0.0,
        ..c(4)
    }
    .validate()
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("diffusion.select") && e.contains("val_fraction"),
        "{e}"
    );
}

/// A change-space model: the scale it was trained in is written with it, and its plans come
/// back as normalised states that start at s0.
#[test]
fn a_change_space_model_keeps_its_scale_and_plans_in_state_space() {
    use adaplan::diffusion::change::ChangeScale;
    use adaplan::diffusion::sample::Prediction;
    use adaplan::plan::planner::PlanSource;
    let ctx = common::gpu();
    let (ds, norm) = toy_data();
    let dir = tempfile::tempdir().unwrap();
    let c = DiffusionConfig {
        predict: Prediction::Change,
        guidance: 0.0,
        ..cfg(12)
    };
    let paths = DiffusionPaths::new(&dir.path().join("change"));
    let mut t = Trainer::new(ctx, &c, 5, (&ds, &norm), None).unwrap();
    run(&mut t, &ds, &norm, &paths, |_, _, _| {}, |_, _| {}).unwrap();
    let fitted = t.change.clone().unwrap();
    assert_eq!(fitted, ChangeScale::fit(&ds, &norm, &t.windows));
    // lines: row k's change grows with k, so do its divisors
    assert!(fitted.scale[3] < fitted.scale[7 * 3], "{:?}", fitted.scale);
    let model = StFile::open(&paths.model()).unwrap();
    let saved = ChangeScale::from_meta(model.meta("change_scale").unwrap(), "model", 8, 3).unwrap();
    assert_eq!(saved, fitted);
    let net = TemporalUnet::from_st(ctx, &model).unwrap();
    let mut plans = adaplan::plan::sources::DiffusionSource {
        ctx,
        model: UnetDenoiser::new(net),
        schedule: Schedule::cosine(c.k),
        spec: c.sampler(9),
        target_return: 0.9,
        change: Some(saved),
        still_band: 0.0,
        last: Default::default(),
        beside: Vec::new(),
    };
    let mut s0: Vec<f32> = (0..4)
        .flat_map(|e| ds.obs(ds.episode(e).start + 3).to_vec())
        .collect();
    norm.normalize(&mut s0);
    let got = plans.plan(&s0, &[0, 1, 2, 3]).unwrap();
    assert_eq!(got.len(), 4 * 8 * 3);
    for (b, p) in got.chunks(8 * 3).enumerate() {
        assert_eq!(
            p[..3],
            s0[b * 3..(b + 1) * 3],
            "plan {b} starts at its state"
        );
        assert!(p.iter().all(|v| (-1.0..=1.0).contains(v)), "{p:?}");
    }
}

/// Min-SNR weighting: with a gamma no SNR reaches, an eps model's weights are all 1 and the
/// run ends with the same bytes as an unweighted one; at gamma 5 the weights change the run.
#[test]
fn min_snr_weighting_is_the_identity_above_every_snr_and_changes_training_below() {
    let ctx = common::gpu();
    let (ds, norm) = toy_data();
    let dir = tempfile::tempdir().unwrap();
    let weights = |gamma: f32, tag: &str| {
        let c = DiffusionConfig {
            min_snr_gamma: gamma,
            ..cfg(6)
        };
        let paths = DiffusionPaths::new(&dir.path().join(tag));
        let mut t = Trainer::new(ctx, &c, 5, (&ds, &norm), None).unwrap();
        run(&mut t, &ds, &norm, &paths, |_, _, _| {}, |_, _| {}).unwrap();
        t.net.params.read_all(ctx).unwrap()
    };
    let plain = weights(0.0, "plain");
    assert_eq!(weights(1e9, "huge"), plain);
    assert_ne!(weights(5.0, "five"), plain);
}

/// The state files of two runs hold the same bytes, tensor by tensor.
fn same_state(a: &DiffusionPaths, b: &DiffusionPaths, what: &str) {
    let (a, b) = (
        StFile::open(&a.state()).unwrap(),
        StFile::open(&b.state()).unwrap(),
    );
    assert_eq!(a.names(), b.names());
    for name in a.names() {
        assert_eq!(
            a.f32(&name).unwrap(),
            b.f32(&name).unwrap(),
            "tensor {name} differs ({what})"
        );
    }
}

#[test]
fn a_second_lane_trains_the_same_bytes_as_one() {
    let ctx = common::gpu();
    let other = GpuContext::new(&Default::default()).unwrap();
    let (ds, norm) = toy_data();
    let dir = tempfile::tempdir().unwrap();
    let quiet = |t: &mut Trainer, p: &DiffusionPaths| {
        run(t, &ds, &norm, p, |_, _, _| {}, |_, _| {}).unwrap()
    };
    // 3 micro-batches a step: the first lane runs two of them, the second one.
    for accum in [2, 3] {
        let c = DiffusionConfig {
            grad_accum: accum,
            ..cfg(6)
        };
        let one = DiffusionPaths::new(&dir.path().join(format!("one{accum}")));
        let mut t = Trainer::new(ctx, &c, 5, (&ds, &norm), None).unwrap();
        assert_eq!(t.lanes(), 1);
        quiet(&mut t, &one);
        let two = DiffusionPaths::new(&dir.path().join(format!("two{accum}")));
        let t = Trainer::new(ctx, &c, 5, (&ds, &norm), None).unwrap();
        let mut t = t.beside(&other).unwrap();
        assert_eq!(t.lanes(), 2);
        quiet(&mut t, &two);
        same_state(
            &one,
            &two,
            &format!("{accum} micro-batches, one lane or two"),
        );
        // One lane's checkpoint resumed on two lanes continues as it does on one.
        let resumed = DiffusionPaths::new(&dir.path().join(format!("resumed{accum}")));
        std::fs::create_dir_all(&resumed.dir).unwrap();
        std::fs::copy(one.state(), resumed.state()).unwrap();
        let more = DiffusionConfig { steps: 9, ..c };
        let mut t = Trainer::new(ctx, &more, 5, (&ds, &norm), Some(&one.state())).unwrap();
        quiet(&mut t, &one);
        let t = Trainer::new(ctx, &more, 5, (&ds, &norm), Some(&resumed.state())).unwrap();
        quiet(&mut t.beside(&other).unwrap(), &resumed);
        same_state(&one, &resumed, &format!("{accum} micro-batches, resumed"));
    }
    // One micro-batch a step leaves nothing for a second lane.
    let c = DiffusionConfig {
        grad_accum: 1,
        ..cfg(2)
    };
    let t = Trainer::new(ctx, &c, 5, (&ds, &norm), None).unwrap();
    assert_eq!(t.beside(&other).unwrap().lanes(), 1);
}
