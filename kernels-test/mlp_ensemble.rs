//! src/nn/mlp_ensemble.rs: the whole ensemble against the invdyn fixture (outputs, losses and
//! every parameter gradient), save/load, and a toy problem it must learn.

use crate::common::{assert_rel, ctx, data, fixture, fixture_labels};
use adaplan::nn::mlp_ensemble::{MlpEnsemble, Shape, pair_rows};

/// The ensemble's PyTorch reference.
const FIXTURE: &str = "invdyn";

#[test]
fn matches_invdyn_fixture_forward_loss_and_gradients() {
    let c = ctx();
    let f = fixture("invdyn");
    let mut ens = MlpEnsemble::load(c, &crate::common::fixture_path(FIXTURE)).unwrap();
    let s = ens.shape;
    assert_eq!((s.members, s.obs, s.hidden, s.classes), (5, 25, 64, 5));
    let st = f.f32("input.s").unwrap().data;
    let sn = f.f32("input.s_next").unwrap().data;
    let n = st.len() / s.obs;
    let x = c
        .upload_f32("x", &[n, 2 * s.obs], &pair_rows(&st, &sn, s.obs).unwrap())
        .unwrap();
    let labels = fixture_labels(&f, "input.labels");
    let tl = c.upload_u32("labels", &[n], &labels).unwrap();
    let tm = c
        .upload_f32("mask", &[n], &f.f32("input.mask").unwrap().data)
        .unwrap();
    for g in &ens.grads {
        c.write_f32(g, &vec![f32::NAN; g.numel()]).unwrap();
    }
    let ev = ens.evaluate(c, &x).unwrap();
    let want = |k: &str| f.f64(&format!("f64.{k}")).unwrap().data;
    assert_rel("logits", &ev.logits, &want("output.logits"), 1e-5, 0.0);
    assert_rel("probs", &ev.probs, &want("output.probs"), 1e-5, 0.0);
    assert_rel("p_mean", &ev.p_mean, &want("output.p_mean"), 1e-5, 0.0);
    assert_rel("entropy", &ev.entropy, &want("output.entropy"), 1e-5, 0.0);
    assert_rel(
        "aleatoric",
        &ev.aleatoric,
        &want("output.aleatoric"),
        1e-5,
        0.0,
    );
    assert_rel(
        "epistemic",
        &ev.epistemic,
        &want("output.epistemic"),
        1e-5,
        0.0,
    );
    assert_eq!(ev.action, fixture_labels(&f, "f64.output.action"));
    let gate = ens.predict(c, &x).unwrap();
    assert_eq!(gate.len(), n);
    for (i, g) in gate.iter().enumerate() {
        assert_eq!(
            (g.action, g.entropy),
            (ev.action[i], ev.entropy[i]),
            "row {i}"
        );
    }
    let mut b = c.batch("ens grads");
    ens.record_forward(c, &mut b, &x).unwrap();
    ens.record_backward(c, &mut b, &x, &tl, &tm).unwrap();
    b.run().unwrap();
    assert_rel(
        "loss",
        &ens.read_loss(c).unwrap(),
        &want("output.loss"),
        1e-5,
        0.0,
    );
    // Floor: 1e-3 of the model's largest gradient, as the fixture README suggests.
    let names: Vec<String> = s.params().into_iter().map(|(n, _)| n).collect();
    let grads: Vec<Vec<f64>> = names
        .iter()
        .map(|n| want(&format!("grad.param.{n}")))
        .collect();
    let top = grads.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
    for ((name, g), w) in names.iter().zip(&ens.grads).zip(&grads) {
        assert_rel(
            &format!("grad {name}"),
            &c.read_f32(g).unwrap(),
            w,
            1e-4,
            1e-3 * top,
        );
    }
}

#[test]
fn save_load_round_trip_and_named_errors() {
    let c = ctx();
    let shape = Shape {
        members: 2,
        obs: 3,
        hidden: 7,
        classes: 5,
    };
    let ens = MlpEnsemble::new(c, shape, 9).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ens.safetensors");
    ens.save(c, &p).unwrap();
    let back = MlpEnsemble::load(c, &p).unwrap();
    assert_eq!(back.shape, shape);
    for (a, b) in ens.params.iter().zip(&back.params) {
        assert_eq!(c.read_f32(a).unwrap(), c.read_f32(b).unwrap(), "{}", a.name);
    }
    // Members are initialised from different streams; the same seed repeats exactly.
    let w = c.read_f32(&ens.params[0]).unwrap();
    let per = 7 * 6;
    assert_ne!(w[..per], w[per..]);
    let again = MlpEnsemble::new(c, shape, 9).unwrap();
    assert_eq!(c.read_f32(&again.params[0]).unwrap(), w);
    // A checkpoint with a wrong bias shape names the tensor.
    let f = adaplan::util::safetensors::StFile::open(&p).unwrap();
    let mut outs = vec![];
    let vals: Vec<_> = shape
        .params()
        .iter()
        .map(|(n, _)| f.f32(n).unwrap())
        .collect();
    for ((n, _), v) in shape.params().iter().zip(&vals) {
        let dims = if n == "lin1.bias" {
            vec![2, 6]
        } else {
            v.shape.clone()
        };
        let len = dims.iter().product::<usize>();
        outs.push((n.clone(), dims, v.data[..len.min(v.data.len())].to_vec()));
    }
    let bad = dir.path().join("bad.safetensors");
    let o: Vec<_> = outs
        .iter()
        .map(|(n, d, v)| adaplan::util::safetensors::Out::F32(n, d.clone(), v))
        .collect();
    adaplan::util::safetensors::write(&bad, &o, Default::default()).unwrap();
    let e = format!("{:#}", MlpEnsemble::load(c, &bad).err().unwrap());
    assert!(
        e.contains("lin1.bias") && e.contains("bad.safetensors"),
        "{e}"
    );
    let x = c.upload_f32("x_bad", &[4, 5], &[0.0; 20]).unwrap();
    let mut e2 = MlpEnsemble::new(c, shape, 1).unwrap();
    let e = e2.evaluate(c, &x).unwrap_err().to_string();
    assert!(e.contains("x_bad") && e.contains("[N, 6]"), "{e}");
}

#[test]
fn learns_a_separable_toy_problem() {
    let c = ctx();
    let shape = Shape {
        members: 3,
        obs: 4,
        hidden: 16,
        classes: 5,
    };
    let mut ens = MlpEnsemble::new(c, shape, 3).unwrap();
    ens.adam.lr = 1e-2;
    // Class = which of 5 fixed directions the pair's features align with best.
    let n = 200;
    let x = data(n * 8, 11);
    let dirs = data(5 * 8, 12);
    let labels: Vec<u32> = x
        .chunks(8)
        .map(|r| {
            let score = |k: usize| {
                r.iter()
                    .zip(&dirs[k * 8..])
                    .map(|(a, b)| a * b)
                    .sum::<f32>()
            };
            (0..5).fold(0, |b, k| if score(k) > score(b) { k } else { b }) as u32
        })
        .collect();
    let mut mask = vec![1.0f32; n];
    mask[n - 20..].fill(0.0); // padding rows with labels that must not matter
    let tx = c.upload_f32("x", &[n, 8], &x).unwrap();
    let tl = c.upload_u32("labels", &[n], &labels).unwrap();
    let tm = c.upload_f32("mask", &[n], &mask).unwrap();
    ens.train_step(c, &tx, &tl, &tm).unwrap();
    let first = ens.read_loss(c).unwrap();
    for _ in 0..150 {
        ens.train_step(c, &tx, &tl, &tm).unwrap();
    }
    let last = ens.read_loss(c).unwrap();
    for m in 0..3 {
        assert!(
            last[m] < 0.35 * first[m],
            "member {m}: loss {} -> {}",
            first[m],
            last[m]
        );
    }
    let ev = ens.evaluate(c, &tx).unwrap();
    let right = (0..n - 20).filter(|&i| ev.action[i] == labels[i]).count();
    assert!(
        right as f32 >= 0.9 * (n - 20) as f32,
        "accuracy {right}/{}",
        n - 20
    );
    assert_eq!(ens.step, 151);
}

/// The same seed and data repeat bit for bit; labels of masked-out rows change nothing.
#[test]
fn training_repeats_exactly_and_padding_is_ignored() {
    let c = ctx();
    let shape = Shape {
        members: 2,
        obs: 3,
        hidden: 9,
        classes: 5,
    };
    let n = 37;
    let x = c.upload_f32("x", &[n, 6], &data(n * 6, 21)).unwrap();
    let mut mask = vec![1.0f32; n];
    mask[30..].fill(0.0);
    let tm = c.upload_f32("mask", &[n], &mask).unwrap();
    let labels: Vec<u32> = (0..n as u32).map(|i| i % 5).collect();
    let mut other = labels.clone();
    for l in &mut other[30..] {
        *l = (*l + 2) % 5;
    }
    let run = |labels: &[u32], seed: u64| -> Vec<Vec<f32>> {
        let tl = c.upload_u32("labels", &[n], labels).unwrap();
        let mut ens = MlpEnsemble::new(c, shape, seed).unwrap();
        ens.adam.lr = 1e-2;
        for _ in 0..4 {
            ens.train_step(c, &x, &tl, &tm).unwrap();
        }
        ens.params.iter().map(|p| c.read_f32(p).unwrap()).collect()
    };
    let first = run(&labels, 5);
    assert_eq!(first, run(&labels, 5), "same seed, same data");
    assert_eq!(first, run(&other, 5), "only masked labels differ");
    assert_ne!(first, run(&labels, 6), "another seed");
}

/// Per-member minibatches (`x` [M, N, 2 obs], labels [M N]) give each member the gradients it
/// gets from its own rows fed to the (fixture-checked) shared-input path.
#[test]
fn per_member_batches_match_the_shared_input_path_member_by_member() {
    let c = ctx();
    let shape = Shape {
        members: 3,
        obs: 4,
        hidden: 8,
        classes: 5,
    };
    let (m, n, d2) = (3, 7, 8);
    let xs = data(m * n * d2, 91);
    let labels: Vec<u32> = (0..m * n).map(|i| ((i * 7 + 3) % 5) as u32).collect();
    let mask = c.upload_f32("mask", &[n], &vec![1.0; n]).unwrap();
    let grads_of = |ens: &MlpEnsemble| -> Vec<Vec<f32>> {
        ens.grads.iter().map(|g| c.read_f32(g).unwrap()).collect()
    };
    let mut ens = MlpEnsemble::new(c, shape, 5).unwrap();
    let x = c.upload_f32("x", &[m, n, d2], &xs).unwrap();
    let tl = c.upload_u32("labels", &[m * n], &labels).unwrap();
    let mut b = c.batch("per-member");
    ens.record_forward(c, &mut b, &x).unwrap();
    ens.record_backward(c, &mut b, &x, &tl, &mask).unwrap();
    b.run().unwrap();
    let per_member = grads_of(&ens);
    let loss = ens.read_loss(c).unwrap();
    for mi in 0..m {
        let xm = c
            .upload_f32("xm", &[n, d2], &xs[mi * n * d2..(mi + 1) * n * d2])
            .unwrap();
        let lm = c
            .upload_u32("lm", &[n], &labels[mi * n..(mi + 1) * n])
            .unwrap();
        let mut b = c.batch("shared");
        ens.record_forward(c, &mut b, &xm).unwrap();
        ens.record_backward(c, &mut b, &xm, &lm, &mask).unwrap();
        b.run().unwrap();
        let shared = grads_of(&ens);
        // every parameter tensor is [M, ...]: member mi's slice
        for (t, (g, w)) in per_member.iter().zip(&shared).enumerate() {
            let k = g.len() / m;
            let (got, want) = (&g[mi * k..(mi + 1) * k], &w[mi * k..(mi + 1) * k]);
            crate::common::assert_close(&format!("member {mi} grad {t}"), got, want, 1e-6, 1e-5);
        }
        let lw = ens.read_loss(c).unwrap();
        crate::common::assert_close("loss", &loss[mi..mi + 1], &lw[mi..mi + 1], 1e-6, 1e-5);
    }
}
