//! shaders/conv1d.wgsl as Conv1d: PyTorch fixtures (k5, k3 stride 2, k1), a CPU loop on awkward
//! shapes, and finite differences of the loss sum(y * gy).

use crate::common::{assert_close, ctx, data, fixture};
use crate::cpu_ref::{self, Conv};
use crate::fixture_check::{assert_f64, cases, check, load, poisoned, read, run};
use adaplan::gpu::Tensor;
use adaplan::nn::ops::{conv_transpose1d, conv1d};

#[derive(Clone, Copy, PartialEq)]
pub enum Kind {
    Conv,
    Transposed,
}

/// GPU y, gx, gw, gb for one conv (either kind) in a single batch; outputs start as NaN.
pub fn gpu_conv(
    kind: Kind,
    c: Conv,
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    gy: &Tensor,
) -> [Tensor; 4] {
    let lo = if kind == Kind::Conv {
        c.lout()
    } else {
        c.lout_t()
    };
    let y = poisoned("y", &[c.b, c.co, lo]);
    let gx = poisoned("gx", &x.shape);
    let gw = poisoned("gw", &w.shape);
    let gb = poisoned("gb", &[c.co]);
    run("conv", |bt| {
        let cx = ctx();
        if kind == Kind::Conv {
            conv1d::forward(cx, bt, x, w, Some(b), &y, conv1d::Geom::new(c.s, c.p)).unwrap();
            conv1d::input_grad(cx, bt, gy, w, &gx, conv1d::Geom::new(c.s, c.p), false).unwrap();
            conv1d::weight_grad(cx, bt, gy, x, &gw, conv1d::Geom::new(c.s, c.p), false).unwrap();
        } else {
            conv_transpose1d::forward(cx, bt, x, w, Some(b), &y, conv1d::Geom::new(c.s, c.p))
                .unwrap();
            conv_transpose1d::input_grad(cx, bt, gy, w, &gx, conv1d::Geom::new(c.s, c.p), false)
                .unwrap();
            conv_transpose1d::weight_grad(cx, bt, gy, x, &gw, conv1d::Geom::new(c.s, c.p), false)
                .unwrap();
        }
        conv1d::bias_grad(cx, bt, gy, &gb, false).unwrap();
    });
    [y, gx, gw, gb]
}

/// Every case of an op fixture against its float64 values.
pub fn fixture_cases(name: &str, kind: Kind) {
    let f = fixture(name);
    let meta = |k: &str| f.meta(k).unwrap().parse::<usize>().unwrap();
    let (k, s, p) = (meta("kernel"), meta("stride"), meta("padding"));
    let all = cases(&f);
    assert!(all.len() >= 3, "{name}: cases");
    for case in all {
        let key = |s: &str| format!("{case}.{s}");
        let x = load(&f, &key("x"));
        let w = load(&f, &key("w"));
        let b = load(&f, &key("b"));
        let gy = load(&f, &key("gy"));
        let (ci, co) = if kind == Kind::Conv {
            (w.shape[1], w.shape[0])
        } else {
            (w.shape[0], w.shape[1])
        };
        let c = Conv {
            b: x.shape[0],
            ci,
            co,
            l: x.shape[2],
            k,
            s,
            p,
        };
        let [y, gx, gw, gb] = gpu_conv(kind, c, &x, &w, &b, &gy);
        check(&f, &key("f64.y"), &y, 1e-6, 0.0);
        check(&f, &key("f64.grad.x"), &gx, 1e-6, 0.0);
        check(&f, &key("f64.grad.w"), &gw, 1e-6, 0.0);
        check(&f, &key("f64.grad.b"), &gb, 1e-6, 0.0);
    }
}

#[test]
fn conv1d_matches_torch_fixtures() {
    fixture_cases("ops_conv1d_k5", Kind::Conv);
    fixture_cases("ops_conv1d_k3s2", Kind::Conv);
    fixture_cases("ops_conv1d_k1", Kind::Conv);
}

/// GPU against the CPU loop for one geometry (inputs from the LCG); returns y, gx, gw, gb.
pub fn against_cpu(kind: Kind, c: Conv) -> Vec<Vec<f32>> {
    let lo = if kind == Kind::Conv {
        c.lout()
    } else {
        c.lout_t()
    };
    let wshape = if kind == Kind::Conv {
        [c.co, c.ci, c.k]
    } else {
        [c.ci, c.co, c.k]
    };
    let (xd, wd) = (data(c.b * c.ci * c.l, 11), data(c.co * c.ci * c.k, 12));
    let (bd, gyd) = (data(c.co, 13), data(c.b * c.co * lo, 14));
    let up = |n: &str, s: &[usize], d: &[f32]| ctx().upload_f32(n, s, d).unwrap();
    let x = up("x", &[c.b, c.ci, c.l], &xd);
    let w = up("w", &wshape, &wd);
    let b = up("b", &[c.co], &bd);
    let gy = up("gy", &[c.b, c.co, lo], &gyd);
    let got = gpu_conv(kind, c, &x, &w, &b, &gy);
    let want = if kind == Kind::Conv {
        cpu_ref::conv1d(c, &xd, &wd, &bd, &gyd)
    } else {
        cpu_ref::conv_transpose1d(c, &xd, &wd, &bd, &gyd)
    };
    let got: Vec<Vec<f32>> = got.iter().map(read).collect();
    for (name, (g, w)) in ["y", "gx", "gw", "gb"].iter().zip(got.iter().zip(&want)) {
        assert_close(&format!("{c:?} {name}"), g, w, 2e-5, 1e-5);
    }
    got
}

#[test]
fn conv1d_matches_cpu_on_awkward_shapes() {
    for (b, ci, co, l, k, s, p) in [
        (3, 5, 7, 1, 5, 1, 2),
        (2, 3, 9, 13, 5, 1, 2),
        (1, 6, 5, 67, 3, 2, 1),
        (4, 2, 3, 2, 3, 2, 1),
        (2, 7, 11, 9, 1, 1, 0),
        (2, 3, 2, 10, 4, 3, 0),
    ] {
        against_cpu(
            Kind::Conv,
            Conv {
                b,
                ci,
                co,
                l,
                k,
                s,
                p,
            },
        );
    }
}

/// Awkward shapes of both kinds: a single position, odd channel counts, strides 2 and 3,
/// column counts that leave partial blocks, channel counts past one block of 16, and stride-1
/// shapes with lengths a multiple of 4 (where the window variants apply; pads 0 to 3), and two
/// past one 64 x 64 tile of the tiled forward in both channels and columns, with a partial
/// chunk of input channels; and where the rearranged-weight windows apply (channel counts a
/// multiple of 4, one of them short of a block of 8 or 16).
const VARIANT_SHAPES: [(Kind, [usize; 7]); 14] = [
    (Kind::Conv, [3, 5, 7, 1, 5, 1, 2]),
    (Kind::Conv, [2, 9, 19, 13, 5, 1, 2]),
    (Kind::Conv, [1, 6, 5, 67, 3, 2, 1]),
    (Kind::Conv, [2, 3, 2, 10, 4, 3, 0]),
    (Kind::Conv, [3, 9, 19, 12, 5, 1, 2]),
    (Kind::Conv, [1, 5, 6, 4, 3, 1, 1]),
    (Kind::Conv, [2, 7, 11, 8, 1, 1, 0]),
    (Kind::Conv, [1, 3, 4, 8, 7, 1, 3]),
    (Kind::Transposed, [2, 17, 3, 13, 4, 2, 1]),
    (Kind::Transposed, [2, 17, 3, 12, 5, 1, 2]),
    (Kind::Conv, [3, 6, 70, 30, 5, 1, 2]),
    (Kind::Conv, [2, 5, 66, 70, 3, 2, 1]),
    (Kind::Conv, [2, 8, 12, 16, 5, 1, 2]),
    (Kind::Transposed, [2, 12, 20, 8, 3, 1, 1]),
];

/// The kernels that ran for a forward, an input gradient and a weight gradient at a
/// window-friendly shape (2 x 8 x 16 in, 12 channels out, k 5) with the conv variant `label`
/// forced.
fn kernels_run_by(label: &str) -> Vec<String> {
    let _forced = adaplan::gpu::tune::force(conv1d::FAMILY, label.into());
    let cx = ctx();
    let up = |n: &str, s: &[usize]| cx.zeros(n, s, adaplan::gpu::DType::F32).unwrap();
    let (x, w, y) = (
        up("x", &[2, 8, 16]),
        up("w", &[12, 8, 5]),
        up("y", &[2, 12, 16]),
    );
    let ((), _) = cx
        .profiled(|| {
            let mut bt = cx.batch(label);
            conv1d::forward(cx, &mut bt, &x, &w, None, &y, conv1d::Geom::new(1, 2))?;
            conv1d::input_grad(cx, &mut bt, &y, &w, &x, conv1d::Geom::new(1, 2), false)?;
            conv1d::weight_grad(cx, &mut bt, &y, &x, &w, conv1d::Geom::new(1, 2), false)?;
            bt.run()
        })
        .unwrap();
    cx.kernel_stats().into_iter().map(|(n, _)| n).collect()
}

/// The rearranged-weight window variant and the whole-row variant run where they apply (the
/// former's weights rearranged first) instead of falling back to the default.
#[test]
fn the_window_and_row_variants_run_where_they_apply() {
    let cases: [(&str, &[&str]); 2] = [
        (
            "window-wt-br8-wg8",
            &[
                "conv1d::weights_ci_k_co",
                "conv1d::forward_window_wt",
                "conv1d::weights_co_k_ci",
                "conv1d::transposed_window_wt",
            ],
        ),
        (
            "rows-br8-wg8",
            &["conv1d::forward_rows", "conv1d::transposed_rows"],
        ),
    ];
    for (label, want) in cases {
        let ran = kernels_run_by(label);
        for k in want {
            assert!(
                ran.iter().any(|r| r.starts_with(k)),
                "{label}: {k} did not run: {ran:?}"
            );
        }
    }
}

/// Every conv variant, forced in turn, against the CPU loop; the ones the tuner picks among
/// also bit for bit against one another (it may pick any, so none may change a result).
#[test]
fn every_conv_variant_matches_cpu_and_the_tuned_ones_agree_bit_for_bit() {
    use adaplan::gpu::tune::{self, Variant as _};
    use adaplan::nn::ops::conv1d::Variant;
    for (kind, [b, ci, co, l, k, s, p]) in VARIANT_SHAPES {
        let c = Conv {
            b,
            ci,
            co,
            l,
            k,
            s,
            p,
        };
        let mut first: Option<(String, Vec<Vec<f32>>)> = None;
        for &v in Variant::all() {
            let _forced = tune::force(conv1d::FAMILY, v.label());
            let got = against_cpu(kind, c);
            if !v.tuned() {
                continue;
            }
            match &first {
                None => first = Some((v.label(), got)),
                Some((label, want)) => assert!(
                    *want == got,
                    "{c:?}: variant {} differs from {label} in some bit",
                    v.label()
                ),
            }
        }
    }
}

#[test]
fn a_forced_unknown_conv_variant_is_a_named_error() {
    let _forced = adaplan::gpu::tune::force(conv1d::FAMILY, "blocked-br3-wg7".into());
    let cx = ctx();
    let x = cx.zeros("x", &[1, 2, 4], adaplan::gpu::DType::F32).unwrap();
    let w = cx.zeros("w", &[2, 2, 3], adaplan::gpu::DType::F32).unwrap();
    let y = cx.zeros("y", &[1, 2, 4], adaplan::gpu::DType::F32).unwrap();
    let mut bt = cx.batch("unknown variant");
    let e = conv1d::forward(cx, &mut bt, &x, &w, None, &y, conv1d::Geom::new(1, 1)).unwrap_err();
    let e = format!("{e:#}");
    assert!(e.contains("blocked-br3-wg7") && e.contains("direct"), "{e}");
}

#[test]
fn conv1d_weight_grad_matches_finite_differences() {
    let c = Conv {
        b: 2,
        ci: 3,
        co: 5,
        l: 7,
        k: 3,
        s: 2,
        p: 1,
    };
    let (xd, mut wd, bd) = (data(42, 1), data(45, 2), data(5, 3));
    let gyd = data(c.b * c.co * c.lout(), 4);
    let cx = ctx();
    let x = cx.upload_f32("x", &[2, 3, 7], &xd).unwrap();
    let b = cx.upload_f32("b", &[5], &bd).unwrap();
    let gy = cx.upload_f32("gy", &[2, 5, 4], &gyd).unwrap();
    let w = cx.upload_f32("w", &[5, 3, 3], &wd).unwrap();
    let [_, gx, gw, _] = gpu_conv(Kind::Conv, c, &x, &w, &b, &gy);
    let loss = |w: &Tensor, x: &Tensor| -> f64 {
        let y = poisoned("y", &[2, 5, 4]);
        run("fd", |bt| {
            conv1d::forward(cx, bt, x, w, Some(&b), &y, conv1d::Geom::new(2, 1)).unwrap()
        });
        read(&y)
            .iter()
            .zip(&gyd)
            .map(|(a, g)| (*a as f64) * (*g as f64))
            .sum()
    };
    let h = 1e-2f32;
    let gw = read(&gw);
    let mut fd = Vec::new();
    for i in 0..wd.len() {
        let orig = wd[i];
        wd[i] = orig + h;
        let up = loss(&cx.upload_f32("w+", &[5, 3, 3], &wd).unwrap(), &x);
        wd[i] = orig - h;
        let down = loss(&cx.upload_f32("w-", &[5, 3, 3], &wd).unwrap(), &x);
        wd[i] = orig;
        fd.push((up - down) / (2.0 * h as f64));
    }
    assert_f64("gw vs finite differences", &gw, &fd, 1e-3, 1e-4);
    // and one input-gradient entry per channel
    let gx = read(&gx);
    let mut xm = xd.clone();
    for i in [0usize, 8, 20, 41] {
        xm[i] = xd[i] + h;
        let up = loss(&w, &cx.upload_f32("x+", &[2, 3, 7], &xm).unwrap());
        xm[i] = xd[i] - h;
        let down = loss(&w, &cx.upload_f32("x-", &[2, 3, 7], &xm).unwrap());
        xm[i] = xd[i];
        let fd = (up - down) / (2.0 * h as f64);
        assert!(
            (gx[i] as f64 - fd).abs() < 1e-3,
            "gx[{i}] {} vs fd {fd}",
            gx[i]
        );
    }
}

#[test]
fn accumulate_adds_into_the_input_gradient() {
    let c = Conv {
        b: 2,
        ci: 3,
        co: 4,
        l: 5,
        k: 5,
        s: 1,
        p: 2,
    };
    let cx = ctx();
    let w = cx.upload_f32("w", &[4, 3, 5], &data(60, 5)).unwrap();
    let gy = cx.upload_f32("gy", &[2, 4, 5], &data(40, 6)).unwrap();
    let base = data(30, 7);
    let gx = cx.upload_f32("gx", &[2, 3, 5], &base).unwrap();
    let fresh = poisoned("fresh", &[2, 3, 5]);
    run("acc", |bt| {
        conv1d::input_grad(cx, bt, &gy, &w, &gx, conv1d::Geom::new(c.s, c.p), true).unwrap();
        conv1d::input_grad(cx, bt, &gy, &w, &fresh, conv1d::Geom::new(c.s, c.p), false).unwrap();
    });
    let want: Vec<f32> = base.iter().zip(read(&fresh)).map(|(a, b)| a + b).collect();
    assert_close("accumulated gx", &read(&gx), &want, 1e-6, 1e-6);
}

#[test]
fn bad_conv_shapes_are_named_errors() {
    let cx = ctx();
    let x = cx
        .zeros("input_x", &[2, 3, 8], adaplan::gpu::DType::F32)
        .unwrap();
    let w = cx
        .zeros("weight_w", &[4, 5, 3], adaplan::gpu::DType::F32)
        .unwrap();
    let y = cx
        .zeros("out_y", &[2, 4, 8], adaplan::gpu::DType::F32)
        .unwrap();
    let mut bt = cx.batch("bad");
    let e = conv1d::forward(cx, &mut bt, &x, &w, None, &y, conv1d::Geom::new(1, 1))
        .unwrap_err()
        .to_string();
    assert!(e.contains("weight_w") && e.contains("input_x"), "{e}");
    let w = cx
        .zeros("weight_w", &[4, 3, 3], adaplan::gpu::DType::F32)
        .unwrap();
    let e = conv1d::forward(cx, &mut bt, &x, &w, None, &y, conv1d::Geom::new(2, 1))
        .unwrap_err()
        .to_string();
    assert!(e.contains("out_y") && e.contains("length 8"), "{e}");
}

/// GFLOP/s of the three conv entries at a U-Net shape, best of 5: run by hand with
/// `CONV_BENCH=B,C,L [CONV_FORCE=label] [CONV_REPS=n] cargo test --test kernels conv_bench -- --ignored --nocapture`.
#[test]
#[ignore = "a timing probe, not a check"]
fn conv_bench() {
    let spec = std::env::var("CONV_BENCH").unwrap_or_else(|_| "16,512,8".into());
    let v: Vec<usize> = spec.split(',').map(|s| s.parse().unwrap()).collect();
    let (b, ch, l) = (v[0], v[1], v[2]);
    let _forced = std::env::var("CONV_FORCE")
        .ok()
        .map(|label| adaplan::gpu::tune::force(conv1d::FAMILY, label));
    let cx = ctx();
    let up = |n: &str, s: &[usize]| cx.upload_f32(n, s, &data(s.iter().product(), 3)).unwrap();
    let (x, w, y) = (
        up("x", &[b, ch, l]),
        up("w", &[ch, ch, 5]),
        up("y", &[b, ch, l]),
    );
    let flops = 2.0 * (b * ch * ch * 5 * l) as f64;
    type Rec<'a> = Box<dyn Fn(&mut adaplan::gpu::Batch) + 'a>;
    let runs: [(&str, Rec); 3] = [
        (
            "forward",
            Box::new(|bt| {
                conv1d::forward(cx, bt, &x, &w, None, &y, conv1d::Geom::new(1, 2)).unwrap()
            }),
        ),
        (
            "input_grad",
            Box::new(|bt| {
                conv1d::input_grad(cx, bt, &y, &w, &x, conv1d::Geom::new(1, 2), false).unwrap()
            }),
        ),
        (
            "weight_grad",
            Box::new(|bt| {
                conv1d::weight_grad(cx, bt, &y, &x, &w, conv1d::Geom::new(1, 2), false).unwrap()
            }),
        ),
    ];
    for (name, rec) in runs {
        let mut best = f64::MAX;
        let reps = std::env::var("CONV_REPS").map_or(5, |r| r.parse().unwrap());
        for _ in 0..reps {
            let t0 = std::time::Instant::now();
            run(name, |bt| rec(bt));
            best = best.min(t0.elapsed().as_secs_f64());
        }
        eprintln!(
            "{name:12} B {b} C {ch} L {l}: {:.1} ms, {:.2} GFLOP/s",
            best * 1e3,
            flops / best / 1e9
        );
    }
}

/// Convs too big for one 64 KiB uniform window: the uniform and row variants cut them into
/// chunks (the batch rows, the output channels, and the summed channels and rows that they
/// resume) and still agree bit for bit with the blocked variant, and all with the CPU loop.
/// Both kinds, with biases on both sides of the cut sums.
#[test]
fn uniform_windows_cut_big_convs_and_agree_bit_for_bit() {
    use adaplan::gpu::tune;
    // the second: ConvTranspose1d, whose forward is the transposed entry with its bias, summing
    // 80 input channels of 48 x 5 weights (19200 floats: a cut sum, resumed, bias on the last)
    let shapes = [
        (Kind::Conv, [40, 48, 80, 16, 5, 1, 2]),
        (Kind::Transposed, [24, 80, 48, 16, 5, 1, 2]),
        (Kind::Transposed, [24, 70, 48, 16, 4, 2, 1]),
    ];
    for (kind, [b, ci, co, l, k, s, p]) in shapes {
        let c = Conv {
            b,
            ci,
            co,
            l,
            k,
            s,
            p,
        };
        let blocked = {
            let _f = tune::force(conv1d::FAMILY, "blocked-br8-wg32".into());
            against_cpu(kind, c)
        };
        // the whole-row variant in the same chunks (the stride-2 shape runs the default)
        for label in ["uniform-br8-wg8", "rows-br4-wg8"] {
            let _f = tune::force(conv1d::FAMILY, label.into());
            assert!(
                against_cpu(kind, c) == blocked,
                "{c:?}: {label} differs from blocked"
            );
        }
    }
    // the first shape's forward: 2 batch chunks x 2 output-channel chunks (a fallback would be 1)
    let _f = tune::force(conv1d::FAMILY, "uniform-br8-wg8".into());
    let cx = ctx();
    let (x, w, y) = (
        poisoned("x", &[40, 48, 16]),
        poisoned("w", &[80, 48, 5]),
        poisoned("y", &[40, 80, 16]),
    );
    let mut bt = cx.batch("uniform chunks");
    conv1d::forward(cx, &mut bt, &x, &w, None, &y, conv1d::Geom::new(1, 2)).unwrap();
    assert_eq!(bt.len(), 4);
    // the second's forward: 2 chunks of batch rows (12 of 80 x 16 floats a window) x 2 of
    // its sum over 80 channels (68 weight rows of 240 floats a window)
    let (xt, wt, bt_, yt) = (
        poisoned("x", &[24, 80, 16]),
        poisoned("w", &[80, 48, 5]),
        poisoned("b", &[48]),
        poisoned("y", &[24, 48, 16]),
    );
    let mut bt = cx.batch("uniform transposed chunks");
    let g = conv1d::Geom::new(1, 2);
    conv_transpose1d::forward(cx, &mut bt, &xt, &wt, Some(&bt_), &yt, g).unwrap();
    assert_eq!(bt.len(), 4);
}

/// Where an input gradient accumulates and its sum would be cut, the uniform variant does not
/// apply (a resumed chain cannot keep the earlier value apart) and the default runs: one dispatch.
#[test]
fn uniform_windows_refuse_a_cut_sum_that_accumulates() {
    let _f = adaplan::gpu::tune::force(conv1d::FAMILY, "uniform-br8-wg8".into());
    let cx = ctx();
    let (gy, w, gx) = (
        poisoned("gy", &[40, 80, 16]),
        poisoned("w", &[80, 48, 5]),
        poisoned("gx", &[40, 48, 16]),
    );
    let g = conv1d::Geom::new(1, 2);
    let mut bt = cx.batch("uniform refused");
    conv1d::input_grad(cx, &mut bt, &gy, &w, &gx, g, false).unwrap();
    assert!(bt.len() > 1, "the plain input gradient is cut");
    let n = bt.len();
    conv1d::input_grad(cx, &mut bt, &gy, &w, &gx, g, true).unwrap();
    assert_eq!(bt.len(), n + 1);
}
