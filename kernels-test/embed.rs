//! shaders/embed.wgsl: the sinusoidal embedding against the PyTorch fixture (its float32 values
//! and the float64 truth), and the broadcast / concat / split / transpose helpers against loops.

use crate::common::{assert_close, ctx, data, fixture};
use crate::fixture_check::{assert_f64, poisoned, read, run};
use adaplan::nn::ops::embed;

#[test]
fn sinusoidal_matches_torch_fixture() {
    let f = fixture("ops_sinusoidal");
    let t: Vec<u32> = f.i64("t").unwrap().data.iter().map(|&v| v as u32).collect();
    assert_eq!(t.last(), Some(&999));
    let c = ctx();
    let steps = c.upload_u32("t", &[t.len()], &t).unwrap();
    let rows = embed::TIME_STEPS_MAX;
    for dim in [8usize, 16, 32, 128, 256] {
        let out = poisoned("emb", &[t.len(), dim]);
        let table = embed::sinusoidal_table(dim, rows).unwrap();
        let table = c.upload_f32("table", &[rows, dim], &table).unwrap();
        run("sin", |b| {
            embed::sinusoidal(c, b, &steps, &table, &out).unwrap()
        });
        let got = read(&out);
        // The kernel only copies: bit-equal to the host's rows on any conforming GPU.
        let host = embed::sinusoidal_table(dim, rows).unwrap();
        for (b, &step) in t.iter().enumerate() {
            let s = step as usize * dim;
            assert_eq!(
                &got[b * dim..(b + 1) * dim],
                &host[s..s + dim],
                "dim{dim} t={step}"
            );
        }
        // Against torch's own f32 result: dims 8-128 agree within half an ulp (6e-8); at dim 256
        // torch's f32 arithmetic differs by up to 3.3e-6 (measured), hence 4e-6.
        let want32 = f.f32(&format!("dim{dim}.y")).unwrap().data;
        assert_close(&format!("dim{dim} vs torch f32"), &got, &want32, 4e-6, 0.0);
        // the truth: the f32 argument rounding at t = 999 is ~3e-5 (README)
        let want64 = f.f64(&format!("dim{dim}.f64.y")).unwrap().data;
        assert_f64(&format!("dim{dim} vs f64"), &got, &want64, 0.0, 1e-4);
    }
}

#[test]
fn a_step_past_the_time_table_is_nan_not_a_wrong_row() {
    let c = ctx();
    let (dim, rows) = (8, 4);
    let table = c
        .upload_f32(
            "table",
            &[rows, dim],
            &embed::sinusoidal_table(dim, rows).unwrap(),
        )
        .unwrap();
    let steps = c.upload_u32("t", &[3], &[3, 4, 0]).unwrap();
    let out = poisoned("emb", &[3, dim]);
    run("rows", |b| {
        embed::sinusoidal(c, b, &steps, &table, &out).unwrap()
    });
    let got = read(&out);
    let host = embed::sinusoidal_table(dim, rows).unwrap();
    assert_eq!(&got[..dim], &host[3 * dim..4 * dim]);
    assert!(got[dim..2 * dim].iter().all(|v| v.is_nan()), "{got:?}");
    assert_eq!(&got[2 * dim..], &host[..dim]);
    // row 0 is [sin 0, cos 0]
    assert_eq!(&host[..dim], &[0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0]);
}

#[test]
fn broadcast_add_and_its_backward_match_loops() {
    let (b, ch, l) = (3, 5, 7);
    let c = ctx();
    let h = data(b * ch * l, 51);
    let e = data(b * ch, 52);
    let acc = c.upload_f32("acc", &[b, ch, l], &h).unwrap();
    let et = c.upload_f32("e", &[b, ch], &e).unwrap();
    let sum = poisoned("sum", &[b, ch]);
    let base = data(b * ch, 53);
    let sum_acc = c.upload_f32("sum_acc", &[b, ch], &base).unwrap();
    let g = c.upload_f32("g", &[b, ch, l], &h).unwrap();
    run("bcast", |bt| {
        embed::add_over_len(c, bt, &et, &acc).unwrap();
        embed::sum_over_len(c, bt, &g, &sum, false).unwrap();
        embed::sum_over_len(c, bt, &g, &sum_acc, true).unwrap();
    });
    let want: Vec<f32> = (0..b * ch * l).map(|i| h[i] + e[i / l]).collect();
    assert_close("add_over_len", &read(&acc), &want, 0.0, 0.0);
    let sums: Vec<f32> = (0..b * ch)
        .map(|r| h[r * l..(r + 1) * l].iter().sum())
        .collect();
    assert_close("sum_over_len", &read(&sum), &sums, 1e-6, 1e-6);
    let acc_want: Vec<f32> = sums.iter().zip(&base).map(|(s, b)| s + b).collect();
    assert_close(
        "sum_over_len accumulate",
        &read(&sum_acc),
        &acc_want,
        1e-6,
        1e-6,
    );
}

#[test]
fn concat_split_and_transpose_match_loops() {
    let (b, c1, c2, l) = (2, 3, 5, 9);
    let c = ctx();
    let a = data(b * c1 * l, 61);
    let s = data(b * c2 * l, 62);
    let ta = c.upload_f32("a", &[b, c1, l], &a).unwrap();
    let ts = c.upload_f32("skip", &[b, c2, l], &s).unwrap();
    let cat = poisoned("cat", &[b, c1 + c2, l]);
    let back_a = poisoned("back_a", &[b, c1, l]);
    let back_s = c.upload_f32("back_s", &[b, c2, l], &s).unwrap();
    let tr = poisoned("tr", &[b, l, c1]);
    let mask = c.upload_f32("mask", &[b], &[0.0, 2.5]).unwrap();
    let masked = poisoned("masked", &[b, c1, l]);
    run("layout", |bt| {
        embed::copy_channels(c, bt, (&ta, 0), (&cat, 0), c1, None, false).unwrap();
        embed::copy_channels(c, bt, (&ts, 0), (&cat, c1), c2, None, false).unwrap();
        embed::copy_channels(c, bt, (&cat, 0), (&back_a, 0), c1, None, false).unwrap();
        embed::copy_channels(c, bt, (&cat, c1), (&back_s, 0), c2, None, true).unwrap();
        embed::transpose(c, bt, &ta, &tr).unwrap();
        embed::copy_channels(c, bt, (&ta, 0), (&masked, 0), c1, Some(&mask), false).unwrap();
    });
    let mut want = Vec::new();
    for bi in 0..b {
        want.extend_from_slice(&a[bi * c1 * l..(bi + 1) * c1 * l]);
        want.extend_from_slice(&s[bi * c2 * l..(bi + 1) * c2 * l]);
    }
    assert_close("concat", &read(&cat), &want, 0.0, 0.0);
    assert_close("split first", &read(&back_a), &a, 0.0, 0.0);
    let doubled: Vec<f32> = s.iter().map(|v| 2.0 * v).collect();
    assert_close(
        "split second, accumulated",
        &read(&back_s),
        &doubled,
        0.0,
        0.0,
    );
    let mut tw = vec![0.0; b * c1 * l];
    for bi in 0..b {
        for i in 0..c1 {
            for j in 0..l {
                tw[(bi * l + j) * c1 + i] = a[(bi * c1 + i) * l + j];
            }
        }
    }
    assert_close("transpose", &read(&tr), &tw, 0.0, 0.0);
    let mw: Vec<f32> = (0..b * c1 * l)
        .map(|i| a[i] * [0.0, 2.5][i / (c1 * l)])
        .collect();
    assert_close("row-scaled copy", &read(&masked), &mw, 0.0, 0.0);
    let mut bt = c.batch("bad");
    let e =
        embed::copy_channels(c, &mut bt, (&ts, 0), (&cat, c1 + 1), c2, None, false).unwrap_err();
    assert!(
        e.to_string().contains("skip") && e.to_string().contains("cat"),
        "{e}"
    );
}
