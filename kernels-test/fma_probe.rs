//! shaders/fma_probe.wgsl (the ceiling `bench kernels` reports against): each entry's sums
//! against an f64 replay of its FMA chains, at a few iterations, on invocations spread over the
//! grid (a wrong index or load shows as a wrong sum).

use crate::common::ctx;
use adaplan::bench::probe::{ENTRIES, Probe};

/// The 16 FMAs of one iteration over the 4 chains, in f64.
fn fmas(x: [f64; 4], y: [f64; 4], s: &mut [[f64; 4]; 4]) {
    for j in 0..4 {
        for l in 0..4 {
            s[0][l] += x[j] * y[l];
            s[1][l] += y[j] * x[l];
            s[2][l] += x[j] * x[l];
            s[3][l] += y[j] * y[l];
        }
    }
}

#[test]
fn every_probe_entry_sums_what_an_f64_replay_sums() {
    let src: Vec<f32> = (0..16384)
        .map(|i| ((i * 37) % 101) as f32 / 101.0 - 0.5)
        .collect();
    let v4 = |i: usize| -> [f64; 4] { std::array::from_fn(|l| src[4 * (i & 4095) + l] as f64) };
    let probe = Probe::new(ctx(), &src).unwrap();
    let iters = 3;
    for entry in ENTRIES {
        probe.run(entry, iters).unwrap();
        let out = probe.output().unwrap();
        for (gx, gy) in [(0, 0), (5, 1), (255, 3), (17, 1000), (200, 1023)] {
            let y = v4(gy);
            let mut s = [[0.0; 4]; 4];
            let mut x = v4(gx);
            for k in 0..iters as usize {
                x = match entry {
                    "no_load" => x.map(|v| (v as f32 * 0.999) as f64),
                    "storage_lanes" => v4(k * 256 + gx),
                    _ => v4(gy * 1024 + k),
                };
                fmas(x, y, &mut s);
            }
            for l in 0..4 {
                let want: f64 = s.iter().map(|c| c[l]).sum();
                let got = out[4 * (gy * 256 + gx) + l] as f64;
                assert!(
                    (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                    "{entry} invocation ({gx}, {gy}) lane {l}: {got} against {want}"
                );
            }
        }
    }
}
