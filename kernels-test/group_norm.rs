//! shaders/group_norm.wgsl: PyTorch fixtures (incl. one element per group, constant groups and a
//! large offset), a CPU loop on awkward shapes, and finite differences of gamma's gradient;
//! each for both variants (workgroup tree and serial loop).

use crate::common::{assert_close, ctx, data, fixture};
use crate::cpu_ref;
use crate::fixture_check::{assert_f64, cases, check, load, poisoned, read, run};
use adaplan::gpu::Tensor;
use adaplan::nn::ops::group_norm::{self, Affine, Norm, NormGrad, Variant};

/// The forward's tensors with variant `v` (None: by shape).
fn norm<'a>(
    v: Option<Variant>,
    x: &'a Tensor,
    gamma: &'a Tensor,
    beta: &'a Tensor,
    y: &'a Tensor,
    stats: &'a Tensor,
) -> Norm<'a> {
    Norm {
        x,
        gamma,
        beta,
        groups: G,
        y,
        stats,
        variant: v,
    }
}

const G: usize = 8;
const VARIANTS: [Variant; 2] = [Variant::Workgroup, Variant::Serial];

/// GPU y, gx, ggamma, gbeta in one batch with variant `v` (None: by shape); outputs start as NaN.
fn gpu_with(
    v: Option<Variant>,
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    gy: &Tensor,
) -> [Tensor; 4] {
    let c = ctx();
    let y = poisoned("y", &x.shape);
    let stats = poisoned("stats", &group_norm::stats_shape(x.shape[0], G));
    let gx = poisoned("gx", &x.shape);
    let gg = poisoned("ggamma", &gamma.shape);
    let gb = poisoned("gbeta", &gamma.shape);
    run("group_norm", |b| {
        group_norm::forward(c, b, &norm(v, x, gamma, beta, &y, &stats)).unwrap();
        let affine = Affine {
            ggamma: &gg,
            gbeta: &gb,
            accumulate: false,
        };
        let grads = NormGrad {
            x,
            gamma,
            stats: &stats,
            groups: G,
            gy,
            gx: &gx,
            affine,
            variant: v,
        };
        group_norm::backward(c, b, &grads).unwrap();
    });
    [y, gx, gg, gb]
}

#[test]
fn group_norm_matches_torch_fixture() {
    let f = fixture("ops_groupnorm");
    let all = cases(&f);
    assert!(all.iter().any(|c| c == "C8_L1") && all.iter().any(|c| c.ends_with("offset")));
    for (case, v) in all.iter().flat_map(|c| VARIANTS.map(|v| (c, v))) {
        let key = |s: &str| format!("{case}.{s}");
        let [y, gx, gg, gb] = gpu_with(
            Some(v),
            &load(&f, &key("x")),
            &load(&f, &key("gamma")),
            &load(&f, &key("beta")),
            &load(&f, &key("gy")),
        );
        // rstd = 1 / sqrt: ~7 ulp on any conforming GPU, under 2e-6 (docs/gpu-precision.md).
        // Degenerate groups (zero or tiny variance) amplify rounding by rstd ~ 316: absolute.
        let degenerate = case == "C8_L1" || case.ends_with("const");
        let atol = if degenerate { 3e-4 } else { 0.0 };
        check(&f, &key("f64.y"), &y, 2e-6, atol);
        check(&f, &key("f64.grad.x"), &gx, 1e-5, atol);
        check(&f, &key("f64.grad.gamma"), &gg, 1e-5, atol);
        check(&f, &key("f64.grad.beta"), &gb, 1e-6, 0.0);
    }
}

#[test]
fn group_norm_matches_cpu_on_awkward_shapes() {
    for ((b, c, l, offset), v) in [
        (3, 8, 1, 0.0),
        (2, 16, 7, 3.0),
        (1, 24, 67, 0.0),
        (5, 40, 3, -2.0),
        // 520 groups: more than one workgroup of the serial variant
        (65, 64, 2, 1.0),
    ]
    .into_iter()
    .flat_map(|s| VARIANTS.map(|v| (s, v)))
    {
        let n = b * c * l;
        let xd: Vec<f32> = data(n, 21).iter().map(|v| v + offset).collect();
        let (gd, bd, gyd) = (data(c, 22), data(c, 23), data(n, 24));
        let up = |name: &str, s: &[usize], d: &[f32]| ctx().upload_f32(name, s, d).unwrap();
        let got = gpu_with(
            Some(v),
            &up("x", &[b, c, l], &xd),
            &up("gamma", &[c], &gd),
            &up("beta", &[c], &bd),
            &up("gy", &[b, c, l], &gyd),
        );
        let want = cpu_ref::group_norm(b, c, l, G, &xd, &gd, &bd, &gyd);
        for (name, (g, w)) in ["y", "gx", "ggamma", "gbeta"]
            .iter()
            .zip(got.iter().zip(&want))
        {
            // L = 1 with 1 channel per group is the degenerate case: zero variance.
            let atol = if l == 1 { 1e-3 } else { 5e-5 };
            assert_close(
                &format!("{v:?} b{b} c{c} l{l} {name}"),
                &read(g),
                w,
                atol,
                1e-4,
            );
        }
    }
}

#[test]
fn group_norm_input_grad_matches_finite_differences() {
    for v in VARIANTS {
        input_grad_matches_finite_differences(v);
    }
}

fn input_grad_matches_finite_differences(v: Variant) {
    let (b, c, l) = (2, 16, 5);
    let n = b * c * l;
    let cx = ctx();
    let mut xd = data(n, 31);
    let gd = data(c, 32);
    let gyd = data(n, 33);
    let gamma = cx.upload_f32("gamma", &[c], &gd).unwrap();
    let beta = cx.upload_f32("beta", &[c], &data(c, 34)).unwrap();
    let gy = cx.upload_f32("gy", &[b, c, l], &gyd).unwrap();
    let x = cx.upload_f32("x", &[b, c, l], &xd).unwrap();
    let gx = read(&gpu_with(Some(v), &x, &gamma, &beta, &gy)[1]);
    let loss = |xd: &[f32]| -> f64 {
        let y = poisoned("y", &[b, c, l]);
        let stats = poisoned("stats", &[b, G, 2]);
        let x = cx.upload_f32("x", &[b, c, l], xd).unwrap();
        run("fd", |bt| {
            group_norm::forward(cx, bt, &norm(Some(v), &x, &gamma, &beta, &y, &stats)).unwrap()
        });
        read(&y)
            .iter()
            .zip(&gyd)
            .map(|(a, g)| *a as f64 * *g as f64)
            .sum()
    };
    let h = 1e-2f32;
    let idx = [0usize, 7, 33, 79, 101, 159];
    let mut fd = Vec::new();
    for &i in &idx {
        let orig = xd[i];
        xd[i] = orig + h;
        let up = loss(&xd);
        xd[i] = orig - h;
        let down = loss(&xd);
        xd[i] = orig;
        fd.push((up - down) / (2.0 * h as f64));
    }
    let got: Vec<f32> = idx.iter().map(|&i| gx[i]).collect();
    assert_f64(
        &format!("{v:?} gx vs finite differences"),
        &got,
        &fd,
        2e-2,
        2e-3,
    );
}

#[test]
fn variant_follows_group_size() {
    // the quick U-Net (n = 32) and the paper's (n = 512..1024)
    assert_eq!(Variant::for_shape(16, 16, G), Variant::Serial);
    assert_eq!(Variant::for_shape(128, 32, G), Variant::Workgroup);
    assert_eq!(
        Variant::for_shape(8 * group_norm::SERIAL_MAX_N, 1, G),
        Variant::Serial
    );
    assert_eq!(
        Variant::for_shape(8 * group_norm::SERIAL_MAX_N + 8, 1, G),
        Variant::Workgroup
    );
}

#[test]
fn channels_not_divisible_by_groups_is_an_error() {
    let cx = ctx();
    let x = cx
        .zeros("act_x", &[1, 12, 4], adaplan::gpu::DType::F32)
        .unwrap();
    let g = cx.zeros("gamma", &[12], adaplan::gpu::DType::F32).unwrap();
    let s = cx
        .zeros("stats", &[1, 8, 2], adaplan::gpu::DType::F32)
        .unwrap();
    let mut b = cx.batch("bad");
    let e = group_norm::forward(cx, &mut b, &norm(None, &x, &g, &g, &x, &s))
        .unwrap_err()
        .to_string();
    assert!(e.contains("act_x") && e.contains("12 channels"), "{e}");
}

/// The fused GroupNorm -> Mish (-> + embedding) forward against the three kernels it replaces,
/// bit for bit, on both variants, with and without the embedding; large values (past Mish's
/// threshold) included through a big beta.
#[test]
fn fused_norm_mish_equals_the_unfused_kernels_bit_for_bit() {
    use adaplan::nn::ops::group_norm::Epilogue;
    use adaplan::nn::ops::{elementwise, embed, mish};
    let c = ctx();
    for (b, ch, l) in [(3, 16, 5), (2, 24, 33), (1, 8, 1)] {
        let x = c
            .upload_f32("x", &[b, ch, l], &data(b * ch * l, 21))
            .unwrap();
        let gamma = c.upload_f32("gamma", &[ch], &data(ch, 22)).unwrap();
        let beta_v: Vec<f32> = data(ch, 23)
            .iter()
            .enumerate()
            .map(|(i, v)| if i == 1 { 25.0 } else { *v })
            .collect();
        let beta = c.upload_f32("beta", &[ch], &beta_v).unwrap();
        // The fused kernel reads rows 2.. of a larger table, the unfused add its own copy.
        let table = data((b + 3) * ch, 24);
        let emb_table = c.upload_f32("emb_table", &[b + 3, ch], &table).unwrap();
        let emb = c
            .upload_f32("emb", &[b, ch], &table[2 * ch..(b + 2) * ch])
            .unwrap();
        let res = c
            .upload_f32("res", &[b, ch, l], &data(b * ch * l, 25))
            .unwrap();
        for v in VARIANTS {
            for (with_emb, with_res) in [(false, false), (true, false), (false, true), (true, true)]
            {
                let (y0, s0, a0, o0) = (
                    poisoned("y0", &x.shape),
                    poisoned("s0", &[b, G, 2]),
                    poisoned("a0", &x.shape),
                    poisoned("o0", &x.shape),
                );
                let (y1, s1, a1) = (
                    poisoned("y1", &x.shape),
                    poisoned("s1", &[b, G, 2]),
                    poisoned("a1", &x.shape),
                );
                // act written again into channels 2..2 + ch of a wider tensor (the skip concat)
                let wide = poisoned("wide", &[b, ch + 3, l]);
                run("fused vs unfused", |bt| {
                    group_norm::forward(c, bt, &norm(Some(v), &x, &gamma, &beta, &y0, &s0))
                        .unwrap();
                    mish::forward(c, bt, &y0, &a0).unwrap();
                    if with_emb {
                        embed::add_over_len(c, bt, &emb, &a0).unwrap();
                    }
                    if with_res {
                        elementwise::add(c, bt, &a0, &res, &o0).unwrap();
                    }
                    let n = norm(Some(v), &x, &gamma, &beta, &y1, &s1);
                    let post = Epilogue {
                        emb: with_emb.then_some((&emb_table, 2)),
                        residual: with_res.then_some(&res),
                        copy: with_res.then_some((&wide, 2)),
                    };
                    group_norm::forward_act(c, bt, &n, &a1, post).unwrap();
                });
                let what = format!("{v:?} emb {with_emb} res {with_res} [{b}, {ch}, {l}]");
                assert_eq!(read(&y0), read(&y1), "{what}: y");
                assert_eq!(read(&s0), read(&s1), "{what}: stats");
                let (u, f) = (read(if with_res { &o0 } else { &a0 }), read(&a1));
                assert!(u.iter().all(|v| v.is_finite()), "{what}: {u:?}");
                assert_eq!(u, f, "{what}: act");
                let w = read(&wide);
                for (i, v) in w.iter().enumerate() {
                    let (bi, c, li) = (i / ((ch + 3) * l), (i / l) % (ch + 3), i % l);
                    if with_res && (2..2 + ch).contains(&c) {
                        assert_eq!(*v, f[(bi * ch + c - 2) * l + li], "{what}: copy at {i}");
                    } else {
                        assert!(v.is_nan(), "{what}: wrote outside the copy at {i}");
                    }
                }
            }
        }
        // An embedding table too short for the batch is refused, naming the tensor.
        let (y, s, a) = (
            poisoned("y", &x.shape),
            poisoned("s", &[b, G, 2]),
            poisoned("a", &x.shape),
        );
        let mut bt = c.batch("short table");
        let post = Epilogue {
            emb: Some((&emb_table, 4)),
            ..Default::default()
        };
        let n = norm(None, &x, &gamma, &beta, &y, &s);
        let err = group_norm::forward_act(c, &mut bt, &n, &a, post).unwrap_err();
        assert!(err.to_string().contains("emb_table"), "{err}");
        // ... and so is a copy that overruns its destination's channels
        let narrow = poisoned("narrow", &[b, ch + 1, l]);
        let post = Epilogue {
            copy: Some((&narrow, 2)),
            ..Default::default()
        };
        let err = group_norm::forward_act(c, &mut bt, &n, &a, post).unwrap_err();
        assert!(err.to_string().contains("narrow"), "{err}");
    }
}
