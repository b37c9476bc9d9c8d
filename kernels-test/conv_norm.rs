//! shaders/conv_norm.wgsl: every variant of the fused block, forced in turn, against the split
//! kernels (conv1d + group_norm's act entry) bit for bit on awkward shapes and with each
//! epilogue, one shape cut into uniform-window chunks both ways; the block against a float64
//! CPU loop; variants that do not apply fall back to the split kernels; bad input is refused.

use crate::common::{assert_close, ctx, data, poisoned, read, up};
use crate::cpu_ref::{self, Conv};
use adaplan::gpu::tune::{self, Variant as _};
use adaplan::gpu::{Batch, Tensor};
use adaplan::nn::ops::conv_norm::{self, Block, Variant};
use adaplan::nn::ops::group_norm::{self, Epilogue, Norm};

/// One block's shape: batch, input channels, output channels, length, kernel, groups.
#[derive(Clone, Copy, Debug)]
struct Shape {
    b: usize,
    cx: usize,
    cy: usize,
    l: usize,
    k: usize,
    g: usize,
}

struct Inputs {
    x: Tensor,
    w: Tensor,
    bias: Tensor,
    gamma: Tensor,
    beta: Tensor,
    /// [b + 3, cy]: the block reads rows 2..
    emb: Tensor,
    res: Tensor,
}

impl Inputs {
    fn new(s: Shape, seed: u64) -> Inputs {
        let Shape {
            b, cx, cy, l, k, ..
        } = s;
        // a large beta on channel 1 takes its outputs past Mish's threshold
        let beta: Vec<f32> = (data(cy, seed + 4).into_iter().enumerate())
            .map(|(i, v)| if i == 1 { 25.0 } else { v })
            .collect();
        Inputs {
            x: up("x", &[b, cx, l], &data(b * cx * l, seed)),
            w: up("w", &[cy, cx, k], &data(cy * cx * k, seed + 1)),
            bias: up("bias", &[cy], &data(cy, seed + 2)),
            gamma: up("gamma", &[cy], &data(cy, seed + 3)),
            beta: up("beta", &[cy], &beta),
            emb: up("emb", &[b + 3, cy], &data((b + 3) * cy, seed + 5)),
            res: up("res", &[b, cy, l], &data(b * cy * l, seed + 6)),
        }
    }
}

/// The block's outputs, NaN until written: z, y, stats, act, and the [b, cy + 3, l] tensor
/// whose channels 2.. take the copy.
struct Outputs([Tensor; 5]);

impl Outputs {
    fn new(s: Shape) -> Outputs {
        let act = [s.b, s.cy, s.l];
        Outputs([
            poisoned("z", &act),
            poisoned("y", &act),
            poisoned("stats", &group_norm::stats_shape(s.b, s.g)),
            poisoned("act", &act),
            poisoned("wide", &[s.b, s.cy + 3, s.l]),
        ])
    }

    fn read(&self) -> Vec<Vec<f32>> {
        self.0.iter().map(read).collect()
    }
}

/// Epilogues: (add the embedding, add the residual and copy).
const POSTS: [(bool, bool); 3] = [(false, false), (true, false), (true, true)];

/// The GroupNorm half of a block: z, y and stats of `out`.
fn norm<'a>(s: Shape, inp: &'a Inputs, out: &'a Outputs) -> Norm<'a> {
    let [z, y, stats, ..] = &out.0;
    Norm {
        x: z,
        gamma: &inp.gamma,
        beta: &inp.beta,
        groups: s.g,
        y,
        stats,
        variant: None,
    }
}

/// Records the block with `post` into `bt` (variant as forced by the caller).
fn record(bt: &mut Batch, s: Shape, inp: &Inputs, out: &Outputs, (emb, res): (bool, bool)) {
    let [.., act, wide] = &out.0;
    let block = Block {
        x: &inp.x,
        w: &inp.w,
        bias: &inp.bias,
        norm: norm(s, inp, out),
        act,
        post: Epilogue {
            emb: emb.then_some((&inp.emb, 2)),
            residual: res.then_some(&inp.res),
            copy: res.then_some((wide, 2)),
        },
    };
    conv_norm::forward(ctx(), bt, &block).unwrap();
}

/// Runs variant `v` (forced) and returns its outputs and how many dispatches it recorded.
fn run_variant(v: Variant, s: Shape, inp: &Inputs, post: (bool, bool)) -> (Vec<Vec<f32>>, usize) {
    let _forced = tune::force(conv_norm::FAMILY, v.label());
    let out = Outputs::new(s);
    let mut bt = ctx().batch("conv_norm");
    record(&mut bt, s, inp, &out, post);
    let n = bt.len();
    bt.run().unwrap();
    (out.read(), n)
}

/// Whether forcing variant `v` at shape `s` runs the kernel entry named `entry`.
fn runs_entry(v: Variant, s: Shape, entry: &str) -> bool {
    let inp = Inputs::new(s, 7);
    let ((), _) = ctx()
        .profiled(|| {
            run_variant(v, s, &inp, (true, true));
            Ok(())
        })
        .unwrap();
    ctx()
        .kernel_stats()
        .iter()
        .any(|(k, _)| k.starts_with(entry))
}

/// Equal bit for bit (NaN included: the wide tensor stays NaN outside the copy).
fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

const SHAPES: [Shape; 5] = [
    // two channels a group, a length that is not a multiple of 4
    Shape {
        b: 3,
        cx: 5,
        cy: 16,
        l: 5,
        k: 5,
        g: 8,
    },
    // the quick U-Net's block
    Shape {
        b: 2,
        cx: 24,
        cy: 48,
        l: 16,
        k: 5,
        g: 8,
    },
    // one channel a group, length 1, kernel 3
    Shape {
        b: 1,
        cx: 7,
        cy: 8,
        l: 1,
        k: 3,
        g: 8,
    },
    // 24 channels a group (the serial entry's blocks of 16 and 8), n = 192
    Shape {
        b: 2,
        cx: 5,
        cy: 192,
        l: 8,
        k: 5,
        g: 8,
    },
    // 4 groups of 6 channels, length 12
    Shape {
        b: 4,
        cx: 12,
        cy: 24,
        l: 12,
        k: 5,
        g: 4,
    },
];

#[test]
fn every_fused_variant_writes_the_split_kernels_bits() {
    for (si, s) in SHAPES.into_iter().enumerate() {
        let inp = Inputs::new(s, 40 + si as u64);
        for post in POSTS {
            let (want, n) = run_variant(Variant::Split, s, &inp, post);
            assert!(n >= 2, "{s:?}: split ran as {n} dispatches");
            for &v in &Variant::all()[1..] {
                let what = format!("{} {s:?} {post:?}", v.label());
                let (got, n) = run_variant(v, s, &inp, post);
                // the row entry holds whole rows of up to 16 positions, a multiple of 4; where
                // it cannot, the forced label runs the block's default
                let rows_apply = s.l % 4 == 0 && s.l <= 16;
                if !matches!(v, Variant::FusedRows { .. }) || rows_apply {
                    assert_eq!(n, 1, "{what}: dispatches");
                }
                for (i, name) in ["z", "y", "stats", "act", "wide"].iter().enumerate() {
                    if i < 4 {
                        assert!(got[i].iter().all(|v| v.is_finite()), "{what}: {name}");
                    }
                    let same = same_bits(&got[i], &want[i]);
                    assert!(same, "{what}: {name} differs from the split kernels");
                }
            }
        }
    }
}

/// The row entry runs where whole rows fit it (the quick U-Net's block, a row of 12 with a
/// group of 6 channels cut into blocks of 4 and 2), and not on a row of 5.
#[test]
fn the_row_entry_runs_where_rows_fit() {
    let rows = Variant::FusedRows { br: 4, wg: 8 };
    assert!(runs_entry(rows, SHAPES[1], "conv_norm::forward_norm_rows"));
    assert!(runs_entry(rows, SHAPES[4], "conv_norm::forward_norm_rows"));
    assert!(!runs_entry(rows, SHAPES[0], "conv_norm::forward_norm_rows"));
}

#[test]
fn uniform_chunks_cut_rows_and_groups_and_agree_bit_for_bit() {
    // x rows of 96 x 16 floats (10 a window: 4 row chunks), weights of 6 x 96 x 5 floats a
    // group (5 a window: 2 group chunks)
    let s = Shape {
        b: 33,
        cx: 96,
        cy: 48,
        l: 16,
        k: 5,
        g: 8,
    };
    let inp = Inputs::new(s, 60);
    let post = (true, true);
    let (want, _) = run_variant(Variant::Split, s, &inp, post);
    for v in [
        Variant::FusedUniform { br: 8, wg: 64 },
        Variant::FusedSerial { wg: 8 },
        Variant::FusedRows { br: 4, wg: 8 },
        Variant::Fused { br: 4, wg: 16 },
    ] {
        let (got, n) = run_variant(v, s, &inp, post);
        let chunks = if matches!(v, Variant::Fused { .. }) {
            1
        } else {
            8
        };
        assert_eq!(n, chunks, "{}: dispatches", v.label());
        for i in 0..5 {
            let same = same_bits(&got[i], &want[i]);
            assert!(
                same,
                "{}: output {i} differs from the split kernels",
                v.label()
            );
        }
    }
}

#[test]
fn the_block_matches_a_float64_loop() {
    let s = Shape {
        b: 3,
        cx: 6,
        cy: 16,
        l: 9,
        k: 5,
        g: 8,
    };
    let inp = Inputs::new(s, 70);
    let (got, _) = run_variant(Variant::Fused { br: 8, wg: 64 }, s, &inp, (true, true));
    let conv = Conv {
        b: s.b,
        ci: s.cx,
        co: s.cy,
        l: s.l,
        k: s.k,
        s: 1,
        p: s.k / 2,
    };
    let gy = vec![0.0; s.b * s.cy * s.l];
    let [z, ..] = cpu_ref::conv1d(conv, &read(&inp.x), &read(&inp.w), &read(&inp.bias), &gy);
    let (gamma, beta) = (read(&inp.gamma), read(&inp.beta));
    let [y, ..] = cpu_ref::group_norm(s.b, s.cy, s.l, s.g, &z, &gamma, &beta, &gy);
    let (emb, res) = (read(&inp.emb), read(&inp.res));
    let act: Vec<f32> = (0..y.len())
        .map(|i| {
            let (b, c) = (i / (s.cy * s.l), (i / s.l) % s.cy);
            let m = cpu_ref::mish(y[i] as f64).0;
            (m + emb[(b + 2) * s.cy + c] as f64 + res[i] as f64) as f32
        })
        .collect();
    assert_close("z", &got[0], &z, 1e-5, 1e-5);
    assert_close("y", &got[1], &y, 2e-4, 2e-4);
    assert_close("act", &got[3], &act, 2e-4, 2e-4);
}

#[test]
fn variants_that_do_not_apply_fall_back_to_the_split_kernels() {
    // 8 channels x length 40 = 320 values a group: GroupNorm's tree sums, which the fused
    // kernel does not repeat
    let s = Shape {
        b: 2,
        cx: 4,
        cy: 64,
        l: 40,
        k: 3,
        g: 8,
    };
    let inp = Inputs::new(s, 80);
    let (want, _) = run_variant(Variant::Split, s, &inp, (true, false));
    let (got, n) = run_variant(Variant::Fused { br: 8, wg: 64 }, s, &inp, (true, false));
    assert!(
        n >= 2,
        "ran as {n} dispatches: the fused kernel should not apply"
    );
    assert!(got.iter().zip(&want).all(|(g, w)| same_bits(g, w)));
}

#[test]
fn bad_blocks_are_named_errors() {
    let c = ctx();
    let s = SHAPES[1];
    let inp = Inputs::new(s, 90);
    let out = Outputs::new(s);
    let act = &out.0[3];
    let even = up("even_w", &[s.cy, s.cx, 4], &data(s.cy * s.cx * 4, 1));
    let short = up("short_emb", &[1, s.cy], &data(s.cy, 2));
    let norm = norm(s, &inp, &out);
    let block = |w, emb| Block {
        x: &inp.x,
        w,
        bias: &inp.bias,
        norm,
        act,
        post: Epilogue {
            emb,
            ..Default::default()
        },
    };
    let mut bt = c.batch("bad blocks");
    let e = conv_norm::forward(c, &mut bt, &block(&even, None)).unwrap_err();
    assert!(e.to_string().contains("even_w"), "{e}");
    let e = conv_norm::forward(c, &mut bt, &block(&inp.w, Some((&short, 0)))).unwrap_err();
    assert!(e.to_string().contains("short_emb"), "{e}");
    assert!(
        bt.is_empty(),
        "a refused block recorded {} dispatches",
        bt.len()
    );
}
