//! shaders/ddpm.wgsl: the reverse step against the PyTorch fixture (with its given noise), the
//! counter-based noise against its CPU reference, fan-out and q_sample against plain loops.

use crate::common::{assert_close, ctx, data, fixture};
use adaplan::diffusion::{noise, schedule::Schedule};
use adaplan::gpu::DType;
use adaplan::nn::ops::ddpm::{self, Noise};

#[test]
fn reverse_step_matches_fixture() {
    let c = ctx();
    let f = fixture("ddpm_step");
    for k in [20usize, 100] {
        let sched = Schedule::cosine(k);
        let get = |n: &str| f.f32(&format!("K{k}.input.{n}")).unwrap().data;
        let (x_t, ec, eu, z, s0) = (
            get("x_t"),
            get("eps_cond"),
            get("eps_uncond"),
            get("z"),
            get("s0"),
        );
        let t = f.i64(&format!("K{k}.input.t")).unwrap().data;
        let want = f.f64(&format!("K{k}.f64.x_prev_cond")).unwrap().data;
        let (h, d) = (8, 5);
        let row = h * d;
        // Each row has its own t, so each runs as its own batch of one.
        for (r, &tr) in t.iter().enumerate() {
            let sl = |v: &[f32]| v[r * row..(r + 1) * row].to_vec();
            let x = c.upload_f32("x", &[1, h, d], &sl(&x_t)).unwrap();
            let eps = c
                .upload_f32("eps", &[2, h, d], &[sl(&ec), sl(&eu)].concat())
                .unwrap();
            let zt = c.upload_f32("z", &[1, h, d], &sl(&z)).unwrap();
            let s = c
                .upload_f32("s0", &[1, d], &s0[r * d..(r + 1) * d])
                .unwrap();
            let req = c.upload_u32("req", &[1], &[0]).unwrap();
            let noise = if tr > 0 {
                Noise::Given(&zt)
            } else {
                Noise::None
            };
            let mut b = c.batch("ddpm-step");
            let coefs = sched.step(tr as usize);
            let st = ddpm::Step {
                coefs,
                guidance: Some(1.2),
                noise,
                noise_scale: 0.5,
                prediction: adaplan::diffusion::sample::Prediction::Eps,
            };
            ddpm::step(c, &mut b, &x, &eps, &s, &req, &st).unwrap();
            b.run().unwrap();
            let got = c.read_f32(&x).unwrap();
            let w: Vec<f32> = want[r * row..(r + 1) * row]
                .iter()
                .map(|&v| v as f32)
                .collect();
            assert_close(&format!("K{k} row {r} (t={tr})"), &got, &w, 2e-5, 1e-5);
        }
    }
}

#[test]
fn counter_noise_matches_cpu_reference_and_ignores_batch_layout() {
    let c = ctx();
    let (b, h, d) = (3, 5, 7);
    let s0 = c.upload_f32("s0", &[b, d], &data(b * d, 1)).unwrap();
    let req = c.upload_u32("req", &[b], &[40, 7, 1234]).unwrap();
    let x = c.zeros("x", &[b, h, d], DType::F32).unwrap();
    let mut batch = c.batch("init");
    ddpm::init(
        c,
        &mut batch,
        &x,
        &s0,
        &req,
        Noise::Counter { seed: 99, step: 20 },
        0.5,
    )
    .unwrap();
    batch.run().unwrap();
    let got = c.read_f32(&x).unwrap();
    let s0v = c.read_f32(&s0).unwrap();
    let ids = [40u32, 7, 1234];
    let want: Vec<f32> = (0..b * h * d)
        .map(|i| {
            let (r, e) = (i / (h * d), i % (h * d));
            if e < d {
                s0v[r * d + e]
            } else {
                0.5 * noise::normal(99, ids[r], 20, e as u32)
            }
        })
        .collect();
    assert_close("init", &got, &want, 2e-6, 1e-5);
    // Request 7 alone in a batch of one gets the same noise as in the batch of three.
    let x1 = c.zeros("x1", &[1, h, d], DType::F32).unwrap();
    let s1 = c.upload_f32("s1", &[1, d], &s0v[d..2 * d]).unwrap();
    let r1 = c.upload_u32("r1", &[1], &[7]).unwrap();
    let mut batch = c.batch("init1");
    ddpm::init(
        c,
        &mut batch,
        &x1,
        &s1,
        &r1,
        Noise::Counter { seed: 99, step: 20 },
        0.5,
    )
    .unwrap();
    batch.run().unwrap();
    assert_eq!(c.read_f32(&x1).unwrap(), got[h * d..2 * h * d].to_vec());
}

/// q_sample by a plain loop: coef[2r] x0 + coef[2r+1] noise, the state row (the first `d`
/// values of each `row`) kept from x0.
fn q_sample_loop(x0: &[f32], noise: &[f32], coef: &[f32], row: usize, d: usize) -> Vec<f32> {
    (0..x0.len())
        .map(|i| {
            let (r, e) = (i / row, i % row);
            if e < d {
                x0[i]
            } else {
                coef[2 * r] * x0[i] + coef[2 * r + 1] * noise[i]
            }
        })
        .collect()
}

#[test]
fn fan_out_and_q_sample_match_loops() {
    let c = ctx();
    let (b, h, d) = (2, 3, 4);
    let n = b * h * d;
    let x0v = data(n, 5);
    let x0 = c.upload_f32("x0", &[b, h, d], &x0v).unwrap();
    let x2 = c.zeros("x2", &[2 * b, h, d], DType::F32).unwrap();
    let coefv = [0.9f32, 0.3, 0.2, 0.97];
    let coef = c.upload_f32("coef", &[b, 2], &coefv).unwrap();
    let req = c.upload_u32("req", &[b], &[5, 6]).unwrap();
    let nz = c.zeros("noise", &[b, h, d], DType::F32).unwrap();
    let xn = c.zeros("x_noisy", &[b, h, d], DType::F32).unwrap();
    let mut batch = c.batch("train-input");
    ddpm::fan_out(c, &mut batch, &x0, &x2).unwrap();
    let noise = Noise::Counter { seed: 3, step: 17 };
    ddpm::q_sample(c, &mut batch, &x0, &coef, &req, noise, (&nz, &xn)).unwrap();
    batch.run().unwrap();
    assert_eq!(
        c.read_f32(&x2).unwrap(),
        [x0v.clone(), x0v.clone()].concat()
    );
    let noise_v: Vec<f32> = (0..n)
        .map(|i| noise::normal(3, [5, 6][i / (h * d)], 17, (i % (h * d)) as u32))
        .collect();
    assert_close("noise", &c.read_f32(&nz).unwrap(), &noise_v, 2e-6, 1e-5);
    let want = q_sample_loop(&x0v, &noise_v, &coefv, h * d, d);
    assert_close("x_noisy", &c.read_f32(&xn).unwrap(), &want, 2e-6, 1e-5);
}

#[test]
fn shape_errors_name_the_tensor() {
    let c = ctx();
    let x = c.zeros("plan", &[2, 3, 4], DType::F32).unwrap();
    let s0 = c.zeros("state", &[2, 5], DType::F32).unwrap();
    let req = c.upload_u32("req", &[2], &[0, 1]).unwrap();
    let mut b = c.batch("bad");
    let e = ddpm::init(c, &mut b, &x, &s0, &req, Noise::None, 0.5)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("state") && e.contains("[2, 5]") && e.contains("[2, 4]"),
        "{e}"
    );
}

#[test]
fn q_sample_with_given_noise_copies_and_mixes_it() {
    let c = ctx();
    let (b, h, d) = (3, 2, 5);
    let n = b * h * d;
    let (x0v, zv) = (data(n, 8), data(n, 9));
    let x0 = c.upload_f32("x0", &[b, h, d], &x0v).unwrap();
    let z = c.upload_f32("z", &[b, h, d], &zv).unwrap();
    let coefv = [0.8f32, 0.6, 0.1, 0.995, 1.0, 0.0];
    let coef = c.upload_f32("coef", &[b, 2], &coefv).unwrap();
    let req = c.upload_u32("req", &[b], &[0, 1, 2]).unwrap();
    let nz = c
        .upload_f32("noise", &[b, h, d], &vec![f32::NAN; n])
        .unwrap();
    let xn = c
        .upload_f32("x_noisy", &[b, h, d], &vec![f32::NAN; n])
        .unwrap();
    let mut batch = c.batch("q_sample given");
    ddpm::q_sample(
        c,
        &mut batch,
        &x0,
        &coef,
        &req,
        Noise::Given(&z),
        (&nz, &xn),
    )
    .unwrap();
    batch.run().unwrap();
    assert_eq!(c.read_f32(&nz).unwrap(), zv);
    let want = q_sample_loop(&x0v, &zv, &coefv, h * d, d);
    assert_close("x_noisy", &c.read_f32(&xn).unwrap(), &want, 2e-6, 1e-5);
    // A given noise tensor of the wrong shape is a named error.
    let bad = c.zeros("short_noise", &[b, h, d - 1], DType::F32).unwrap();
    let mut batch = c.batch("q_sample bad");
    let e = ddpm::q_sample(
        c,
        &mut batch,
        &x0,
        &coef,
        &req,
        Noise::Given(&bad),
        (&nz, &xn),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("short_noise"), "{e}");
}

/// The kernel's Box-Muller (its own log and cos: see `ln_unit` in shaders/ddpm.wgsl) against the
/// f64 truth over 2^18 counters, among them hundreds with u1 within 2^-10 of 1, where
/// sqrt(-2 ln u1) magnifies any absolute error of the log.
#[test]
fn counter_noise_matches_the_f64_truth_near_u1_equal_one() {
    let c = ctx();
    let (h, d) = (1024, 256);
    let n = h * d;
    let x0 = c.zeros("x0", &[1, h, d], DType::F32).unwrap();
    let coef = c.upload_f32("coef", &[1, 2], &[0.0, 1.0]).unwrap();
    let req = c.upload_u32("req", &[1], &[11]).unwrap();
    let nz = c.zeros("noise", &[1, h, d], DType::F32).unwrap();
    let xn = c.zeros("x_noisy", &[1, h, d], DType::F32).unwrap();
    let mut batch = c.batch("noise");
    let noise = Noise::Counter { seed: 8, step: 2 };
    ddpm::q_sample(c, &mut batch, &x0, &coef, &req, noise, (&nz, &xn)).unwrap();
    batch.run().unwrap();
    let got = c.read_f32(&nz).unwrap();
    let want: Vec<f32> = (0..n as u32).map(|e| noise::normal(8, 11, 2, e)).collect();
    let near_one = (0..n as u32)
        .filter(|&e| (noise::words(8, 11, 2, e).0 >> 8) >= (1 << 24) - (1 << 14))
        .count();
    assert!(near_one > 150, "{near_one} counters with u1 near 1");
    // Error budget (any conforming GPU): ln_unit a few ulp relative, sqrt and the product a few
    // ulp more (covered by rtol); cos_turns ~2 ulp of 1, times |sqrt(-2 ln u1)| <= 5.8: < 2e-6.
    // Measured on lavapipe: worst 4.8e-7, one ulp at |z| ~ 4.
    assert_close("noise", &got, &want, 2e-6, 1e-5);
}

/// The step clamps x0 to the normaliser's [-1, 1] in state space, and not in change space,
/// where a scaled change of 3 is an ordinary value (diffusion::change).
#[test]
fn the_step_clamps_x0_in_state_space_only() {
    use adaplan::diffusion::sample::Prediction;
    let c = ctx();
    let sched = Schedule::cosine(10);
    let (h, d) = (3, 2);
    let out = [0.1, -0.2, 3.0, -2.5, 0.5, 1.5];
    let x_t = [0.1, -0.2, 0.7, -0.4, 0.2, 0.9];
    for (prediction, bound) in [(Prediction::X0, 1.0f32), (Prediction::Change, f32::MAX)] {
        let x = c.upload_f32("x", &[1, h, d], &x_t).unwrap();
        let eps = c.upload_f32("out", &[1, h, d], &out).unwrap();
        let s0 = c.upload_f32("s0", &[1, d], &x_t[..d]).unwrap();
        let req = c.upload_u32("req", &[1], &[0]).unwrap();
        let coefs = sched.step(3);
        let st = ddpm::Step {
            coefs,
            guidance: None,
            noise: Noise::None,
            noise_scale: 0.5,
            prediction,
        };
        let mut b = c.batch("ddpm-step clip");
        ddpm::step(c, &mut b, &x, &eps, &s0, &req, &st).unwrap();
        b.run().unwrap();
        let got = c.read_f32(&x).unwrap();
        let want: Vec<f32> = (0..h * d)
            .map(|e| match e < d {
                true => x_t[e],
                false => coefs.c1 * out[e].clamp(-bound, bound) + coefs.c2 * x_t[e],
            })
            .collect();
        assert_close(&format!("{prediction:?}"), &got, &want, 1e-6, 1e-6);
    }
}
