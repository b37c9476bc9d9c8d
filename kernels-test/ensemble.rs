//! shaders/ensemble.wgsl: the invdyn fixture's statistics and a float64 loop on awkward shapes
//! with exact zeros and ties.

use crate::common::{assert_rel, ctx, data, fixture, fixture_labels};
use adaplan::nn::ops::ensemble::{self, GateRow, Stats};

/// (p_mean, entropy, aleatoric, epistemic, argmax) in f64 from probs [m, n, k].
fn cpu(p: &[f32], m: usize, n: usize, k: usize) -> [Vec<f64>; 5] {
    let plogp = |q: f64| if q > 0.0 { -q * q.ln() } else { 0.0 };
    let mut out: [Vec<f64>; 5] = Default::default();
    for i in 0..n {
        let mut alea = 0.0;
        let mut mean = vec![0.0; k];
        for z in 0..m {
            for c in 0..k {
                let q = p[(z * n + i) * k + c] as f64;
                alea += plogp(q) / m as f64;
                mean[c] += q / m as f64;
            }
        }
        let h: f64 = mean.iter().map(|q| plogp(*q)).sum();
        let best = (0..k).fold(0, |b, c| if mean[c] > mean[b] { c } else { b });
        out[0].extend(&mean);
        out[1].push(h);
        out[2].push(alea);
        out[3].push(h - alea);
        out[4].push(best as f64);
    }
    out
}

fn run(probs: &[f32], m: usize, n: usize, k: usize) -> (Vec<Vec<f32>>, Vec<u32>) {
    let c = ctx();
    let t = c.upload_f32("probs", &[m, n, k], probs).unwrap();
    let s = Stats::new(c, n, k).unwrap();
    for x in [&s.p_mean, &s.entropy, &s.aleatoric, &s.epistemic, &s.gate] {
        c.write_f32(x, &vec![f32::NAN; x.numel()]).unwrap();
    }
    let mut b = c.batch("ensemble");
    ensemble::stats(c, &mut b, &t, &s).unwrap();
    b.run().unwrap();
    let r = |x| c.read_f32(x).unwrap();
    let v = vec![
        r(&s.p_mean),
        r(&s.entropy),
        r(&s.aleatoric),
        r(&s.epistemic),
    ];
    let action = c.read_u32(&s.action).unwrap();
    // The packed gate rows repeat the separate outputs exactly.
    for (i, g) in GateRow::decode(&r(&s.gate)).iter().enumerate() {
        let want = GateRow {
            action: action[i],
            entropy: v[1][i],
            aleatoric: v[2][i],
            epistemic: v[3][i],
        };
        assert_eq!(*g, want, "gate row {i}");
    }
    (v, action)
}

#[test]
fn matches_invdyn_fixture() {
    let f = fixture("invdyn");
    let probs = f.f32("output.probs").unwrap();
    let [m, n, k] = probs.shape[..] else { panic!() };
    let (got, action) = run(&probs.data, m, n, k);
    for (i, name) in ["p_mean", "entropy", "aleatoric", "epistemic"]
        .iter()
        .enumerate()
    {
        let want = f.f64(&format!("f64.output.{name}")).unwrap().data;
        // log is 2^-21 absolute near 1, 3 ulp below 0.5: ~10x inside 1e-5 (docs/gpu-precision.md)
        assert_rel(name, &got[i], &want, 1e-5, 0.0);
    }
    assert_eq!(action, fixture_labels(&f, "f64.output.action"));
}

#[test]
fn awkward_shapes_zeros_and_ties_match_f64_loop() {
    for (m, n, k) in [(1usize, 1usize, 1usize), (3, 70, 4), (5, 2, 5), (2, 129, 2)] {
        let raw = data(m * n * k, 80 + n as u64);
        let mut probs: Vec<f32> = raw
            .iter()
            .map(|v| if *v < -0.6 { 0.0 } else { v.exp() })
            .collect();
        for row in probs.chunks_mut(k) {
            let s: f32 = row.iter().sum();
            for v in row.iter_mut() {
                *v = if s > 0.0 { *v / s } else { 1.0 / k as f32 };
            }
        }
        // Row 0 of every member uniform: a tie at every class, argmax must pick class 0.
        for z in 0..m {
            probs[z * n * k..z * n * k + k].fill(1.0 / k as f32);
        }
        let (got, action) = run(&probs, m, n, k);
        let want = cpu(&probs, m, n, k);
        let what = format!("M{m} N{n} C{k}");
        for (i, name) in ["p_mean", "entropy", "aleatoric", "epistemic"]
            .iter()
            .enumerate()
        {
            assert_rel(&format!("{what} {name}"), &got[i], &want[i], 1e-5, 1e-3);
        }
        assert!(
            got[3].iter().all(|v| *v >= 0.0),
            "{what}: negative mutual information"
        );
        assert_eq!(action[0], 0, "{what}: tie");
        let want_a: Vec<u32> = want[4].iter().map(|a| *a as u32).collect();
        assert_eq!(action, want_a, "{what} action");
    }
}
