//! shaders/loss.wgsl: weighted MSE against the PyTorch fixture, a CPU loop on an awkward size
//! (more entries than the workgroup, weights broadcast over the batch or one per value), and
//! finite differences.

use crate::common::{ctx, data, fixture};
use crate::fixture_check::{assert_f64, check, load, poisoned, read, run};
use adaplan::gpu::Tensor;
use adaplan::nn::ops::loss;

fn gpu(pred: &Tensor, target: &Tensor, w: &Tensor, scale: f32) -> [Tensor; 2] {
    let l = poisoned("loss", &[1]);
    let g = poisoned("gpred", &pred.shape);
    run("mse", |b| {
        loss::mse_forward(ctx(), b, pred, target, w, &l).unwrap();
        loss::mse_grad(ctx(), b, pred, target, w, scale, &g).unwrap();
    });
    [l, g]
}

#[test]
fn weighted_mse_matches_torch_fixture() {
    let f = fixture("ops_mse_weighted");
    let gy = f.f32("dd.gy").unwrap().data[0];
    let [l, g] = gpu(
        &load(&f, "dd.pred"),
        &load(&f, "dd.target"),
        &load(&f, "dd.weights"),
        gy,
    );
    check(&f, "dd.f64.y", &l, 1e-6, 0.0);
    check(&f, "dd.f64.grad.pred", &g, 1e-6, 0.0);
}

#[test]
fn weighted_mse_matches_cpu_and_finite_differences() {
    let (b, h, d) = (5, 13, 7); // 455 entries: two strides of the 256 workgroup
    let n = b * h * d;
    let c = ctx();
    let mut pd = data(n, 71);
    let td = data(n, 72);
    let mut wd: Vec<f32> = data(h * d, 73).iter().map(|v| v.abs()).collect();
    wd[..d].iter_mut().for_each(|v| *v = 0.0);
    let target = c.upload_f32("target", &[b, h, d], &td).unwrap();
    let w = c.upload_f32("weights", &[h, d], &wd).unwrap();
    let pred = c.upload_f32("pred", &[b, h, d], &pd).unwrap();
    let [l, g] = gpu(&pred, &target, &w, 0.5);
    let want: f64 = (0..n)
        .map(|i| wd[i % (h * d)] as f64 * ((pd[i] - td[i]) as f64).powi(2))
        .sum::<f64>()
        / n as f64;
    assert_f64("loss", &read(&l), &[want], 1e-6, 0.0);
    let g = read(&g);
    let hs = 1e-2f32;
    let mut fd = Vec::new();
    let idx = [0usize, 8, 100, 300, 454];
    for &i in &idx {
        let orig = pd[i];
        let mut eval = |v: f32| {
            pd[i] = v;
            let p = c.upload_f32("p", &[b, h, d], &pd).unwrap();
            read(&gpu(&p, &target, &w, 1.0)[0])[0] as f64
        };
        let (up, down) = (eval(orig + hs), eval(orig - hs));
        pd[i] = orig;
        fd.push(0.5 * (up - down) / (2.0 * hs as f64));
    }
    let got: Vec<f32> = idx.iter().map(|&i| g[i]).collect();
    assert_f64("gpred vs finite differences", &got, &fd, 1e-2, 1e-6);
    assert_eq!(got[0], 0.0, "zero weight, zero gradient");
}

/// A weight per value ([B, H, D], the min-SNR weighting's), on the awkward size.
#[test]
fn weighted_mse_with_a_weight_per_value_matches_cpu() {
    let (b, h, d) = (5, 13, 7);
    let n = b * h * d;
    let c = ctx();
    let (pd, td) = (data(n, 81), data(n, 82));
    let wd: Vec<f32> = data(n, 83).iter().map(|v| v.abs()).collect();
    let up = |name: &str, v: &[f32]| c.upload_f32(name, &[b, h, d], v).unwrap();
    let [l, g] = gpu(
        &up("pred", &pd),
        &up("target", &td),
        &up("weights", &wd),
        0.5,
    );
    let want: f64 = (0..n)
        .map(|i| wd[i] as f64 * ((pd[i] - td[i]) as f64).powi(2))
        .sum::<f64>()
        / n as f64;
    assert_f64("loss", &read(&l), &[want], 1e-6, 0.0);
    let want_g: Vec<f64> = (0..n)
        .map(|i| 0.5 * 2.0 * wd[i] as f64 * (pd[i] - td[i]) as f64 / n as f64)
        .collect();
    assert_f64("gpred", &read(&g), &want_g, 1e-5, 1e-9);
}

#[test]
fn weights_of_the_wrong_shape_are_named() {
    let c = ctx();
    let p = c
        .zeros("pred", &[2, 4, 3], adaplan::gpu::DType::F32)
        .unwrap();
    let w = c.zeros("wmask", &[4, 4], adaplan::gpu::DType::F32).unwrap();
    let l = c.zeros("loss", &[1], adaplan::gpu::DType::F32).unwrap();
    let mut b = c.batch("bad");
    let e = loss::mse_forward(c, &mut b, &p, &p, &w, &l)
        .unwrap_err()
        .to_string();
    assert!(e.contains("wmask") && e.contains("pred"), "{e}");
}
