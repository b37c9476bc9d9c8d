//! shaders/optim.wgsl: Adam against the PyTorch fixture (3 steps) and a float64 loop on an
//! awkward size; EMA against a plain loop; the `ParamSet` forms against the per-tensor ones.

use crate::common::{assert_close, assert_rel, ctx, data, fixture};
use adaplan::nn::checkpoint::{self, ParamSet};
use adaplan::nn::ops::optim::{self, Adam, Moments, SetMoments};

#[test]
fn adam_matches_torch_fixture_over_three_steps() {
    let c = ctx();
    let f = fixture("ops_adam");
    let lr: f64 = f.meta("lr").unwrap().parse().unwrap();
    let opt = Adam {
        lr,
        ..Adam::default()
    };
    let p0 = f.f32("p0").unwrap().data;
    let grads = f.f32("grads").unwrap().data;
    let n = p0.len();
    let p = c.upload_f32("p", &[n], &p0).unwrap();
    let g = c.zeros("g", &[n], adaplan::gpu::DType::F32).unwrap();
    let mom = Moments::zeros(c, &p).unwrap();
    for step in 1..=3u64 {
        let s = step as usize - 1;
        c.write_f32(&g, &grads[s * n..(s + 1) * n]).unwrap();
        let mut b = c.batch("adam");
        optim::adam(c, &mut b, &opt, step, &p, &g, &mom).unwrap();
        b.run().unwrap();
        let want = |k: &str| f.f64(&format!("f64.{k}")).unwrap().data[s * n..(s + 1) * n].to_vec();
        let got = c.read_f32(&p).unwrap();
        assert_rel(
            &format!("step {step} params"),
            &got,
            &want("params"),
            1e-6,
            0.0,
        );
        // The update itself (params - p0) must be right, not only the sum with p0.
        let moved: Vec<f32> = got.iter().zip(&p0).map(|(a, b)| a - b).collect();
        let want_moved: Vec<f64> = want("params")
            .iter()
            .zip(&p0)
            .map(|(a, b)| a - *b as f64)
            .collect();
        assert_rel(
            &format!("step {step} update"),
            &moved,
            &want_moved,
            1e-3,
            0.0,
        );
        let m = c.read_f32(&mom.m).unwrap();
        assert_rel(
            &format!("step {step} exp_avg"),
            &m,
            &want("exp_avg"),
            1e-5,
            0.0,
        );
        let v = c.read_f32(&mom.v).unwrap();
        assert_rel(
            &format!("step {step} exp_avg_sq"),
            &v,
            &want("exp_avg_sq"),
            1e-5,
            0.0,
        );
    }
    let e = optim::adam(c, &mut c.batch("bad"), &opt, 0, &p, &g, &mom)
        .unwrap_err()
        .to_string();
    assert!(e.contains("`p`"), "{e}");
}

#[test]
fn adam_matches_f64_loop_on_awkward_size() {
    let c = ctx();
    let n = 1000;
    let opt = Adam {
        lr: 1e-2,
        beta1: 0.8,
        beta2: 0.99,
        eps: 1e-6,
    };
    let mut p: Vec<f64> = data(n, 1).iter().map(|v| *v as f64).collect();
    let (mut m, mut v) = (vec![0.0f64; n], vec![0.0f64; n]);
    let tp = c
        .upload_f32("p", &[n], &p.iter().map(|x| *x as f32).collect::<Vec<_>>())
        .unwrap();
    let tg = c.zeros("g", &[n], adaplan::gpu::DType::F32).unwrap();
    let mom = Moments::zeros(c, &tp).unwrap();
    for step in 1..=5u64 {
        let g = data(n, 10 + step);
        c.write_f32(&tg, &g).unwrap();
        let mut b = c.batch("adam");
        optim::adam(c, &mut b, &opt, step, &tp, &tg, &mom).unwrap();
        b.run().unwrap();
        for i in 0..n {
            let gi = g[i] as f64;
            m[i] = opt.beta1 * m[i] + (1.0 - opt.beta1) * gi;
            v[i] = opt.beta2 * v[i] + (1.0 - opt.beta2) * gi * gi;
            let bc1 = 1.0 - opt.beta1.powi(step as i32);
            let bc2 = 1.0 - opt.beta2.powi(step as i32);
            p[i] -= opt.lr / bc1 * m[i] / (v[i].sqrt() / bc2.sqrt() + opt.eps);
        }
    }
    assert_rel(
        "params after 5 steps",
        &c.read_f32(&tp).unwrap(),
        &p,
        1e-6,
        0.0,
    );
}

#[test]
fn ema_matches_loop_and_decay_zero_copies() {
    let c = ctx();
    let n = 777;
    let (e0, w) = (data(n, 3), data(n, 4));
    let te = c.upload_f32("ema", &[n], &e0).unwrap();
    let tw = c.upload_f32("w", &[n], &w).unwrap();
    let mut b = c.batch("ema");
    optim::ema(c, &mut b, 0.995, &te, &tw).unwrap();
    b.run().unwrap();
    let want: Vec<f32> = e0
        .iter()
        .zip(&w)
        .map(|(e, w)| 0.995 * e + 0.005 * w)
        .collect();
    assert_close("ema", &c.read_f32(&te).unwrap(), &want, 1e-7, 1e-6);
    let mut b = c.batch("ema reset");
    optim::ema(c, &mut b, 0.0, &te, &tw).unwrap();
    b.run().unwrap();
    assert_close("ema decay 0", &c.read_f32(&te).unwrap(), &w, 0.0, 0.0);
    let e = optim::ema(c, &mut c.batch("bad"), 1.5, &te, &tw)
        .unwrap_err()
        .to_string();
    assert!(e.contains("decay"), "{e}");
}

/// Awkward parameter shapes: none a multiple of the view alignment, one a single element.
fn awkward_specs() -> Vec<(String, Vec<usize>)> {
    [vec![3usize], vec![5, 7], vec![1], vec![130], vec![2, 3, 11]]
        .into_iter()
        .enumerate()
        .map(|(i, s)| (format!("t{i}"), s))
        .collect()
}

/// Seeded values for every tensor of `specs`, tensor i from seed `seed + i`.
fn values_for(specs: &[(String, Vec<usize>)], seed: u64) -> Vec<Vec<f32>> {
    specs
        .iter()
        .enumerate()
        .map(|(i, (_, s))| data(s.iter().product(), seed + i as u64))
        .collect()
}

#[test]
fn param_set_views_are_aligned_apart_and_split_at_the_binding_limit() {
    let specs = awkward_specs();
    let mut l = wgpu::Limits {
        min_storage_buffer_offset_alignment: 256,
        min_uniform_buffer_offset_alignment: 64,
        ..wgpu::Limits::default()
    };
    let (at, lens) = checkpoint::layout(&l, &specs);
    // 256-byte alignment = 64 floats: one flat buffer, every view on its own 64-float step
    assert_eq!(at, vec![(0, 0), (0, 64), (0, 128), (0, 192), (0, 384)]);
    assert_eq!(lens, vec![384 + 66]);
    // a binding limit of 200 floats: a new flat buffer where the next view would pass it
    l.max_storage_buffer_binding_size = 200 * 4;
    let (at, lens) = checkpoint::layout(&l, &specs);
    assert_eq!(at, vec![(0, 0), (0, 64), (0, 128), (1, 0), (2, 0)]);
    assert_eq!(lens, vec![129, 130, 66]);
    // on the adapter: each view reads back what was written, the gaps stay zero
    let c = ctx();
    let values = values_for(&specs, 40);
    let set = ParamSet::from_host(c, &specs, &values, "p.").unwrap();
    assert_eq!(set.read_all(c).unwrap(), values);
    let flat = c.read_f32(&set.flats[0]).unwrap();
    let live: usize = values.iter().map(|v| v.len()).sum();
    let nonzero = flat.iter().filter(|x| **x != 0.0).count();
    assert_eq!(nonzero, live, "only the views' elements are non-zero");
}

#[test]
fn adam_and_ema_over_a_param_set_equal_the_per_tensor_kernels_bit_for_bit() {
    let c = ctx();
    let specs = awkward_specs();
    let opt = Adam {
        lr: 1e-2,
        ..Adam::default()
    };
    let p0 = values_for(&specs, 60);
    let params = ParamSet::from_host(c, &specs, &p0, "p.").unwrap();
    let grads = ParamSet::zeros(c, &specs, "g.").unwrap();
    let moments = SetMoments::zeros(c, &params).unwrap();
    let ema = ParamSet::from_host(c, &specs, &p0, "e.").unwrap();
    // the per-tensor reference: one buffer a tensor
    let one = |n: &str, v: &[f32]| c.upload_f32(n, &[v.len()], v).unwrap();
    let refs: Vec<_> = p0
        .iter()
        .map(|v| {
            let p = one("rp", v);
            let m = Moments::zeros(c, &p).unwrap();
            (p, one("rg", &vec![0.0; v.len()]), m, one("re", v))
        })
        .collect();
    for step in 1..=3u64 {
        let g: Vec<Vec<f32>> = p0
            .iter()
            .enumerate()
            .map(|(i, v)| data(v.len(), 100 * step + i as u64))
            .collect();
        let mut b = c.batch("adam set");
        for (t, v) in grads.tensors.iter().zip(&g) {
            c.write_f32(t, v).unwrap();
        }
        optim::adam_set(c, &mut b, &opt, step, (&params, &grads), &moments).unwrap();
        optim::ema_set(c, &mut b, 0.9, &ema, &params).unwrap();
        for ((p, rg, m, e), v) in refs.iter().zip(&g) {
            c.write_f32(rg, v).unwrap();
            optim::adam(c, &mut b, &opt, step, p, rg, m).unwrap();
            optim::ema(c, &mut b, 0.9, e, p).unwrap();
        }
        b.run().unwrap();
    }
    let got = params.read_all(c).unwrap();
    let got_ema = ema.read_all(c).unwrap();
    let got_m = moments.m.read_all(c).unwrap();
    for (i, (p, _, m, e)) in refs.iter().enumerate() {
        assert_eq!(got[i], c.read_f32(p).unwrap(), "param {i}");
        assert_ne!(got[i], p0[i], "param {i} moved");
        assert_eq!(got_m[i], c.read_f32(&m.m).unwrap(), "exp_avg {i}");
        assert_eq!(got_ema[i], c.read_f32(e).unwrap(), "ema {i}");
    }
    let gaps = |s: &ParamSet| {
        let flat = c.read_f32(&s.flats[0]).unwrap();
        let mut live = vec![false; flat.len()];
        for t in &s.tensors {
            let at = (t.offset / 4) as usize;
            live[at..at + t.numel()].iter_mut().for_each(|x| *x = true);
        }
        flat.iter()
            .zip(&live)
            .filter(|(x, l)| !**l && **x != 0.0)
            .count()
    };
    assert_eq!(
        gaps(&params) + gaps(&moments.v) + gaps(&ema),
        0,
        "gaps stay zero"
    );
    // sets laid out differently are refused by name
    let other = ParamSet::zeros(c, &specs[1..], "o.").unwrap();
    let e = optim::adam_set(c, &mut c.batch("bad"), &opt, 4, (&params, &other), &moments)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("laid out differently") && e.contains("o.flat0"),
        "{e}"
    );
}
