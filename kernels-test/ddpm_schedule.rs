//! The cosine schedule against the PyTorch fixture's float64 values (CPU only).

use crate::common::fixture;
use adaplan::diffusion::schedule::Schedule;

#[test]
fn cosine_schedule_matches_float64_reference() {
    let f = fixture("ddpm_schedule");
    for k in [20usize, 100] {
        let s = Schedule::cosine(k);
        for (name, ours) in s.named() {
            let want = f.f64(&format!("K{k}.f64.{name}")).unwrap().data;
            assert_eq!(want.len(), k, "{name}");
            for (i, (a, b)) in ours.iter().zip(&want).enumerate() {
                let tol = 1e-12 * b.abs().max(1.0);
                assert!((a - b).abs() <= tol, "K{k} {name}[{i}]: {a} vs {b}");
            }
        }
    }
}
