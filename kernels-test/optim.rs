//! shaders/optim.wgsl: Adam against the PyTorch fixture (3 steps) and a float64 loop on an
//! awkward size; EMA against a plain loop.

use crate::common::{assert_close, assert_rel, ctx, data, fixture};
use adaplan::nn::ops::optim::{self, Adam, Moments};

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
