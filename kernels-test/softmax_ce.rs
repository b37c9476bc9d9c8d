//! shaders/softmax_ce.wgsl: every case of the PyTorch fixture (extreme logits included), a
//! float64 loop on batched awkward shapes, the all-padding and bad-label edges.

use crate::common::{assert_rel, ctx, data, fixture, fixture_labels, poisoned, read, up};
use adaplan::gpu::Tensor;
use adaplan::nn::ops::softmax_ce::{self, Targets};

/// Loss and logit gradient for one fixture case, with the given per-row weights and scale.
fn run_loss(case: &str, weights: &[f32], norm: Option<f32>, gloss: f32) -> (Vec<f32>, Vec<f32>) {
    let c = ctx();
    let f = fixture("ops_softmax_ce");
    let logits = f.f32(&format!("{case}.logits")).unwrap();
    let (n, k) = (logits.shape[0], logits.shape[1]);
    let tl = up("logits", &[n, k], &logits.data);
    let lab = fixture_labels(&f, &format!("{case}.labels"));
    let lab = c.upload_u32("labels", &[n], &lab).unwrap();
    let w = up("weights", &[n], weights);
    let tn = poisoned("norm", &[1]);
    let (ce, loss, dl) = (
        poisoned("ce", &[n]),
        poisoned("loss", &[1]),
        poisoned("dl", &[n, k]),
    );
    let g = up("gloss", &[1], &[gloss]);
    let t = Targets {
        labels: &lab,
        weights: &w,
        norm: &tn,
    };
    let mut b = c.batch("ce fixture");
    match norm {
        Some(v) => c.write_f32(&tn, &[v]).unwrap(),
        None => softmax_ce::mask_norm(c, &mut b, &w, &tn).unwrap(),
    }
    softmax_ce::ce_loss(c, &mut b, &tl, t, &ce, &loss).unwrap();
    softmax_ce::ce_backward(c, &mut b, &tl, t, &g, &dl).unwrap();
    b.run().unwrap();
    (
        if norm.is_some() {
            read(&ce)
        } else {
            read(&loss)
        },
        read(&dl),
    )
}

#[test]
fn matches_torch_fixture_cases() {
    let c = ctx();
    let f = fixture("ops_softmax_ce");
    let want = |k: &str| f.f64(k).unwrap().data;
    // softmax and its backward
    let lg = f.f32("softmax.logits").unwrap();
    let (tl, gy) = (
        up("l", &lg.shape, &lg.data),
        up("gy", &lg.shape, &f.f32("softmax.gy").unwrap().data),
    );
    let (pr, dl) = (poisoned("p", &lg.shape), poisoned("dl", &lg.shape));
    let mut b = c.batch("softmax");
    softmax_ce::softmax(c, &mut b, &tl, &pr).unwrap();
    softmax_ce::softmax_backward(c, &mut b, &pr, &gy, &dl).unwrap();
    b.run().unwrap();
    // Any conforming GPU: the top probability sees <= 6 ulp of exp and 2^-21 of log
    // (docs/gpu-precision.md).
    assert_rel("softmax", &read(&pr), &want("softmax.f64.y"), 1e-6, 0.0);
    assert_rel(
        "softmax grad",
        &read(&dl),
        &want("softmax.f64.grad.logits"),
        1e-5,
        0.0,
    );
    // rows: loss = sum(ce * gy), so gy are the per-row weights with norm 1
    let gy = f.f32("rows.gy").unwrap().data;
    let (ce, dl) = run_loss("rows", &gy, Some(1.0), 1.0);
    assert_rel("rows ce", &ce, &want("rows.f64.y"), 1e-6, 0.0);
    assert_rel("rows grad", &dl, &want("rows.f64.grad.logits"), 1e-5, 0.0);
    // mean: weights 1
    let g = f.f32("mean.gy").unwrap().data[0];
    let (loss, dl) = run_loss("mean", &[1.0; 16], None, g);
    assert_rel("mean ce", &loss, &want("mean.f64.y"), 1e-6, 0.0);
    assert_rel("mean grad", &dl, &want("mean.f64.grad.logits"), 1e-5, 0.0);
    // masked: the last rows are padding
    let g = f.f32("masked.gy").unwrap().data[0];
    let mask = f.f32("masked.mask").unwrap().data;
    let (loss, dl) = run_loss("masked", &mask, None, g);
    assert_rel("masked ce", &loss, &want("masked.f64.y"), 1e-6, 0.0);
    assert_rel(
        "masked grad",
        &dl,
        &want("masked.f64.grad.logits"),
        1e-5,
        0.0,
    );
}

#[test]
fn batched_blocks_match_f64_loops() {
    let c = ctx();
    for (m, n, k) in [(3usize, 7usize, 5usize), (2, 1, 1), (1, 300, 3), (4, 33, 9)] {
        let logits: Vec<f32> = data(m * n * k, 50 + n as u64)
            .iter()
            .map(|v| 20.0 * v)
            .collect();
        let lab: Vec<u32> = (0..n).map(|i| ((i * 7 + 3) % k) as u32).collect();
        let mut w: Vec<f32> = data(n, 60)
            .iter()
            .map(|v| if *v > -0.3 { 1.0 } else { 0.0 })
            .collect();
        w[0] = 1.0;
        let gl: Vec<f32> = data(m, 70).iter().map(|v| v + 2.0).collect();
        let tl = up("logits", &[m, n, k], &logits);
        let tlab = c.upload_u32("labels", &[n], &lab).unwrap();
        let (tw, tg) = (up("w", &[n], &w), up("gl", &[m], &gl));
        let (tn, ce, loss, dl, pr) = (
            poisoned("norm", &[1]),
            poisoned("ce", &[m, n]),
            poisoned("loss", &[m]),
            poisoned("dl", &[m, n, k]),
            poisoned("probs", &[m, n, k]),
        );
        let t = Targets {
            labels: &tlab,
            weights: &tw,
            norm: &tn,
        };
        let mut b = c.batch("ce batched");
        softmax_ce::mask_norm(c, &mut b, &tw, &tn).unwrap();
        softmax_ce::softmax(c, &mut b, &tl, &pr).unwrap();
        softmax_ce::ce_loss(c, &mut b, &tl, t, &ce, &loss).unwrap();
        softmax_ce::ce_backward(c, &mut b, &tl, t, &tg, &dl).unwrap();
        b.run().unwrap();
        let wsum: f64 = w.iter().map(|v| *v as f64).sum();
        let (mut wp, mut wce, mut wloss, mut wdl) = (vec![], vec![], vec![0.0; m], vec![]);
        for z in 0..m {
            for i in 0..n {
                let row: Vec<f64> = logits[(z * n + i) * k..][..k]
                    .iter()
                    .map(|v| *v as f64)
                    .collect();
                let mx = row.iter().cloned().fold(f64::MIN, f64::max);
                let lse = mx + row.iter().map(|v| (v - mx).exp()).sum::<f64>().ln();
                let ce = lse - row[lab[i] as usize];
                wce.push(ce);
                wloss[z] += w[i] as f64 * ce / wsum;
                for (q, v) in row.iter().enumerate() {
                    let p = (v - lse).exp();
                    wp.push(p);
                    let onehot = if q == lab[i] as usize { 1.0 } else { 0.0 };
                    wdl.push(gl[z] as f64 * w[i] as f64 / wsum * (p - onehot));
                }
            }
        }
        let what = format!("M{m} N{n} C{k}");
        // Logits up to +-20: one f32 ulp of the exponent is ~2e-6 already.
        assert_rel(&format!("{what} probs"), &read(&pr), &wp, 1e-5, 0.0);
        assert_rel(&format!("{what} ce"), &read(&ce), &wce, 1e-6, 1e-3);
        assert_rel(&format!("{what} loss"), &read(&loss), &wloss, 1e-6, 1e-3);
        assert_rel(&format!("{what} dlogits"), &read(&dl), &wdl, 1e-5, 0.0);
    }
}

#[test]
fn all_padding_gives_zero_and_a_bad_label_gives_nan() {
    let c = ctx();
    let tl = up("logits", &[2, 3], &[1.0, 2.0, 3.0, 0.0, 0.0, 9.0]);
    let tlab = c.upload_u32("labels", &[2], &[1, 7]).unwrap();
    let (tw, tg) = (up("w", &[2], &[0.0, 0.0]), up("g", &[1], &[1.0]));
    let (tn, ce, loss, dl) = (
        poisoned("n", &[1]),
        poisoned("ce", &[2]),
        poisoned("l", &[1]),
        poisoned("d", &[2, 3]),
    );
    let t = Targets {
        labels: &tlab,
        weights: &tw,
        norm: &tn,
    };
    let mut b = c.batch("edges");
    softmax_ce::mask_norm(c, &mut b, &tw, &tn).unwrap();
    softmax_ce::ce_loss(c, &mut b, &tl, t, &ce, &loss).unwrap();
    softmax_ce::ce_backward(c, &mut b, &tl, t, &tg, &dl).unwrap();
    b.run().unwrap();
    assert_eq!(read(&tn), vec![0.0]);
    let ce = read(&ce);
    assert!(ce[0].is_finite() && ce[1].is_nan(), "{ce:?}");
    let d = read(&dl);
    assert!(
        d[..3].iter().all(|v| *v == 0.0) && d[3..].iter().all(|v| v.is_nan()),
        "{d:?}"
    );
    // Shape errors name the tensors.
    let bad = c.upload_u32("labels3", &[3], &[0, 0, 0]).unwrap();
    let e = softmax_ce::ce_rows(c, &mut b_new(), &tl, &bad, &ce_t())
        .unwrap_err()
        .to_string();
    assert!(e.contains("logits") && e.contains("labels3"), "{e}");
}

fn b_new() -> adaplan::gpu::Batch<'static> {
    ctx().batch("errors")
}

fn ce_t() -> Tensor {
    poisoned("ce", &[2])
}
