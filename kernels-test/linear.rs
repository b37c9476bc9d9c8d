//! shaders/linear.wgsl: the PyTorch fixture, a plain-Rust loop on awkward batched shapes,
//! finite differences and named shape errors.

use crate::common::{assert_rel, ctx, data, fixture, poisoned, read, up};
use adaplan::nn::ops::linear::{self, Grads};

/// A host array and its shape.
type Arr<'a> = (&'a [usize], &'a [f32]);

/// y, dx, dw, db of one forward and full backward pass (every output poisoned first).
fn fwd_bwd(x: Arr, w: Arr, b: Arr, g: Arr) -> [Vec<f32>; 4] {
    let c = ctx();
    let t = [x, w, b, g].map(|(s, v)| up("in", s, v));
    let out = [g.0, x.0, w.0, b.0].map(|s| poisoned("out", s));
    let mut batch = c.batch("linear");
    linear::forward(c, &mut batch, &t[0], &t[1], Some(&t[2]), &out[0]).unwrap();
    let grads = Grads {
        dx: Some(&out[1]),
        dw: Some(&out[2]),
        db: Some(&out[3]),
        accumulate: false,
    };
    linear::backward(c, &mut batch, &t[0], &t[1], &t[3], &grads).unwrap();
    batch.run().unwrap();
    out.map(|t| read(&t))
}

#[test]
fn matches_torch_fixture() {
    let f = fixture("ops_linear");
    let cases = f.meta_json("cases").unwrap();
    for (case, dims) in cases.as_object().unwrap() {
        let n = dims["N"].as_u64().unwrap() as usize;
        let (i, o) = (
            dims["in"].as_u64().unwrap() as usize,
            dims["out"].as_u64().unwrap() as usize,
        );
        let get = |k: &str| f.f32(&format!("{case}.{k}")).unwrap().data;
        let want = |k: &str| f.f64(&format!("{case}.f64.{k}")).unwrap().data;
        let got = fwd_bwd(
            (&[n, i], &get("input")),
            (&[o, i], &get("weight")),
            (&[o], &get("bias")),
            (&[n, o], &get("gy")),
        );
        let names = ["y", "grad.input", "grad.weight", "grad.bias"];
        for (got, name) in got.iter().zip(names) {
            assert_rel(&format!("{case} {name}"), got, &want(name), 1e-5, 0.0);
        }
    }
}
/// The layer's operands as host vectors, with the batch axis present or not.
struct Case {
    m: usize,
    n: usize,
    i: usize,
    o: usize,
    x_shared: bool,
    w_shared: bool,
    b_shared: bool,
}

impl Case {
    fn xs(&self) -> usize {
        if self.x_shared { 0 } else { self.n * self.i }
    }
    fn ws(&self) -> usize {
        if self.w_shared { 0 } else { self.o * self.i }
    }
    fn bs(&self) -> usize {
        if self.b_shared { 0 } else { self.o }
    }
    fn shape(&self, shared: bool, rest: &[usize]) -> Vec<usize> {
        let mut s = if shared { vec![] } else { vec![self.m] };
        s.extend_from_slice(rest);
        s
    }
}

/// y, dx, dw, db for loss sum(y * g), by plain loops in f64; shared operands sum over members.
fn cpu(c: &Case, x: &[f32], w: &[f32], b: &[f32], g: &[f32]) -> [Vec<f64>; 4] {
    let (m, n, i, o) = (c.m, c.n, c.i, c.o);
    let mut y = vec![0.0; m * n * o];
    let mut dx = vec![0.0; x.len()];
    let mut dw = vec![0.0; w.len()];
    let mut db = vec![0.0; b.len()];
    for z in 0..m {
        for r in 0..n {
            for q in 0..o {
                let mut s = b[z * c.bs() + q] as f64;
                for k in 0..i {
                    s += x[z * c.xs() + r * i + k] as f64 * w[z * c.ws() + q * i + k] as f64;
                }
                y[(z * n + r) * o + q] = s;
                let gq = g[(z * n + r) * o + q] as f64;
                db[z * c.bs() + q] += gq;
                for k in 0..i {
                    dx[z * c.xs() + r * i + k] += gq * w[z * c.ws() + q * i + k] as f64;
                    dw[z * c.ws() + q * i + k] += gq * x[z * c.xs() + r * i + k] as f64;
                }
            }
        }
    }
    [y, dx, dw, db]
}

#[test]
fn batched_awkward_shapes_match_cpu_loops() {
    // Awkward sizes take the scalar entry point; the multiples of 4 the vec4 ones.
    let shapes = [
        (3, 1, 1, 1),
        (2, 5, 7, 3),
        (3, 33, 37, 17),
        (1, 9, 4, 70),
        (3, 8, 16, 12),
        (2, 3, 8, 4),
    ];
    let mut seed = 10;
    for (m, n, i, o) in shapes {
        for (x_shared, w_shared, b_shared) in [
            (false, false, false),
            (true, false, false),
            (false, true, true),
            (false, false, true),
        ] {
            let cs = Case {
                m,
                n,
                i,
                o,
                x_shared,
                w_shared,
                b_shared,
            };
            seed += 1;
            let xs = cs.shape(x_shared, &[n, i]);
            let ws = cs.shape(w_shared, &[o, i]);
            let bs = cs.shape(b_shared, &[o]);
            let x = data(xs.iter().product(), seed);
            let w = data(ws.iter().product(), seed + 100);
            let b = data(bs.iter().product(), seed + 200);
            let g = data(m * n * o, seed + 300);
            let yshape = if x_shared && w_shared {
                vec![n, o]
            } else {
                vec![m, n, o]
            };
            let what = format!("M{m} N{n} in{i} out{o} shared x{x_shared} w{w_shared} b{b_shared}");
            if yshape.len() == 2 && m > 1 {
                continue;
            }
            let got = fwd_bwd((&xs, &x), (&ws, &w), (&bs, &b), (&yshape, &g));
            let want = cpu(&cs, &x, &w, &b, &g);
            for ((name, got), want) in ["y", "dx", "dw", "db"].iter().zip(&got).zip(&want) {
                assert_rel(&format!("{what} {name}"), got, want, 1e-5, 1e-3);
            }
        }
    }
}

#[test]
fn accumulate_adds_to_existing_gradients_and_no_bias_works() {
    let c = ctx();
    let cs = Case {
        m: 2,
        n: 6,
        i: 5,
        o: 9,
        x_shared: false,
        w_shared: false,
        b_shared: false,
    };
    let (x, w, g) = (data(2 * 6 * 5, 1), data(2 * 9 * 5, 2), data(2 * 6 * 9, 3));
    let zeros_b = vec![0.0; 2 * 9];
    let (tx, tw, tg) = (
        up("x", &[2, 6, 5], &x),
        up("w", &[2, 9, 5], &w),
        up("g", &[2, 6, 9], &g),
    );
    let (sx, sw, sb) = (data(60, 4), data(90, 5), data(18, 6));
    let (dx, dw, db) = (
        up("dx", &[2, 6, 5], &sx),
        up("dw", &[2, 9, 5], &sw),
        up("db", &[2, 9], &sb),
    );
    let y = poisoned("y", &[2, 6, 9]);
    let mut batch = c.batch("linear acc");
    linear::forward(c, &mut batch, &tx, &tw, None, &y).unwrap();
    let grads = Grads {
        dx: Some(&dx),
        dw: Some(&dw),
        db: Some(&db),
        accumulate: true,
    };
    linear::backward(c, &mut batch, &tx, &tw, &tg, &grads).unwrap();
    batch.run().unwrap();
    let want = cpu(&cs, &x, &w, &zeros_b, &g);
    let plus = |a: &[f64], s: &[f32]| {
        a.iter()
            .zip(s)
            .map(|(a, s)| a + *s as f64)
            .collect::<Vec<_>>()
    };
    assert_rel("y without bias", &read(&y), &want[0], 1e-5, 0.0);
    assert_rel(
        "dx accumulated",
        &read(&dx),
        &plus(&want[1], &sx),
        1e-5,
        0.0,
    );
    assert_rel(
        "dw accumulated",
        &read(&dw),
        &plus(&want[2], &sw),
        1e-5,
        0.0,
    );
    assert_rel(
        "db accumulated",
        &read(&db),
        &plus(&want[3], &sb),
        1e-5,
        0.0,
    );
}

/// Central differences of L = sum(y * g), evaluated on the device, against the backward pass.
#[test]
fn gradients_match_finite_differences() {
    let c = ctx();
    let (m, n, i, o) = (2, 3, 4, 3);
    // x, w, b
    let mut ops = [data(m * n * i, 7), data(m * o * i, 8), data(m * o, 9)];
    let g = data(m * n * o, 10);
    let tg = up("g", &[m, n, o], &g);
    let loss = |[x, w, b]: &[Vec<f32>; 3]| -> f64 {
        let y = poisoned("y", &[m, n, o]);
        let mut batch = c.batch("fd");
        linear::forward(
            c,
            &mut batch,
            &up("x", &[m, n, i], x),
            &up("w", &[m, o, i], w),
            Some(&up("b", &[m, o], b)),
            &y,
        )
        .unwrap();
        batch.run().unwrap();
        read(&y)
            .iter()
            .zip(&g)
            .map(|(y, g)| (*y as f64) * (*g as f64))
            .sum()
    };
    let (dx, dw, db) = (
        poisoned("dx", &[m, n, i]),
        poisoned("dw", &[m, o, i]),
        poisoned("db", &[m, o]),
    );
    let mut batch = c.batch("bwd");
    let grads = Grads {
        dx: Some(&dx),
        dw: Some(&dw),
        db: Some(&db),
        accumulate: false,
    };
    linear::backward(
        c,
        &mut batch,
        &up("x", &[m, n, i], &ops[0]),
        &up("w", &[m, o, i], &ops[1]),
        &tg,
        &grads,
    )
    .unwrap();
    batch.run().unwrap();
    let (gx, gw, gb) = (read(&dx), read(&dw), read(&db));
    let h = 0.05f32;
    for which in 0..3 {
        for k in (0..ops[which].len()).step_by(5) {
            let mut fd = [0.0f64; 2];
            let old = ops[which][k];
            for (s, sign) in [(0, 1.0f32), (1, -1.0)] {
                ops[which][k] = old + sign * h;
                fd[s] = loss(&ops);
            }
            ops[which][k] = old;
            let num = (fd[0] - fd[1]) / (2.0 * h as f64);
            let ana = [&gx, &gw, &gb][which][k] as f64;
            assert!(
                (num - ana).abs() < 2e-3 * (1.0 + ana.abs()),
                "operand {which} index {k}: fd {num} vs {ana}"
            );
        }
    }
}

#[test]
fn shape_errors_name_the_tensor() {
    let c = ctx();
    let x = up("input_x", &[4, 6], &[0.0; 24]);
    let w = up("weight_w", &[3, 5], &[0.0; 15]);
    let y = poisoned("out_y", &[4, 3]);
    let mut batch = c.batch("bad");
    let e = linear::forward(c, &mut batch, &x, &w, None, &y)
        .unwrap_err()
        .to_string();
    assert!(e.contains("input_x") && e.contains("[4, 6]"), "{e}");
    let w = up("weight_w", &[2, 3, 6], &[0.0; 36]);
    let e = linear::forward(c, &mut batch, &x, &w, None, &y)
        .unwrap_err()
        .to_string();
    assert!(e.contains("out_y") && e.contains("[2, 4, 3]"), "{e}");
    let xb = up("input_x", &[3, 4, 6], &[0.0; 72]);
    let y2 = poisoned("out_y", &[2, 4, 3]);
    let e = linear::forward(c, &mut batch, &xb, &w, None, &y2)
        .unwrap_err()
        .to_string();
    assert!(e.contains("batch size"), "{e}");
    let bias = up("bias_b", &[4], &[0.0; 4]);
    let e = linear::forward(c, &mut batch, &x, &w, Some(&bias), &y2)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bias_b"), "{e}");
    // y aliased with x is refused by the runtime, naming the buffer.
    let xy = up("both", &[4, 4], &[0.0; 16]);
    let wsq = up("wsq", &[4, 4], &[0.0; 16]);
    let e = linear::forward(c, &mut batch, &xy, &wsq, None, &xy)
        .unwrap_err()
        .to_string();
    assert!(e.contains("both"), "{e}");
}

/// Each gemm entry point (vec4 along the shared dimension, vec4 along B's columns, scalar),
/// with offsets, batch strides, bias and accumulation, against a strided f64 loop; each in both
/// memory paths (`linear::Mode`), which agree bit for bit. The last two cases' operands do not
/// fit one uniform window: the first's three entries take two dispatches (two entries, then
/// one), the second's entries are each cut along their rows (160 + 40: six dispatches).
#[test]
fn every_gemm_variant_matches_a_strided_loop() {
    use adaplan::gpu::tune::{self, Variant as _};
    use linear::{Gemm, Mode, Operand};
    let c = ctx();
    // (variant, rows, cols, depth, a = [outer, inner], b = [outer, inner], offset)
    let cases = [
        ("gemm_kdot", 5, 7, 12, [12, 1], [1, 12], 4),
        ("gemm_kvec", 7, 12, 8, [8, 1], [12, 1], 8),
        ("gemm_bvec", 7, 12, 9, [9, 1], [12, 1], 8),
        ("gemm_bvec", 6, 8, 5, [1, 6], [8, 1], 0),
        ("gemm_outer", 8, 8, 5, [1, 8], [8, 1], 4),
        ("gemm", 5, 7, 12, [1, 5], [7, 1], 3),
        ("gemm", 1, 1, 1, [1, 1], [1, 1], 1),
        ("gemm_kdot", 64, 12, 100, [100, 1], [1, 100], 4),
        ("gemm_kdot", 200, 12, 100, [100, 1], [1, 100], 4),
    ];
    for (want_variant, rows, cols, depth, sa, sb, off) in cases {
        let nb = 3;
        let (ba, bb) = (rows * depth + off, depth * cols + off);
        let a = data(off + nb * ba, rows as u64);
        let b = data(off + nb * bb, cols as u64);
        let bias = data(nb * cols, 5);
        let c0 = data(nb * rows * cols, 6);
        let (ta, tb, tbias) = (
            up("a", &[a.len()], &a),
            up("b", &[b.len()], &b),
            up("bias", &[bias.len()], &bias),
        );
        let tc = up("c", &[c0.len()], &c0);
        let g = Gemm {
            a: Operand::new(&ta, ba, sa[0], sa[1]).at(off),
            b: Operand::new(&tb, bb, sb[0], sb[1]).at(off),
            c: Operand::new(&tc, rows * cols, cols, 1),
            bias: Some((&tbias, cols)),
            batch: nb,
            rows,
            cols,
            depth,
            accumulate: true,
            act: None,
        };
        let v = linear::Variant::for_gemm(&g);
        assert_eq!(v.entry_point(), want_variant, "{rows}x{cols}x{depth}");
        let uniform_dispatches = match rows {
            64 => 2,
            200 => 6,
            _ => 1,
        };
        let mut got = Vec::new();
        for mode in [Mode::Storage, Mode::Uniform] {
            let _f = tune::force(linear::FAMILY, mode.label());
            c.write_f32(&tc, &c0).unwrap();
            let mut batch = c.batch("gemm variants");
            linear::gemm(c, &mut batch, &g).unwrap();
            let dispatches = if mode == Mode::Uniform {
                uniform_dispatches
            } else {
                1
            };
            assert_eq!(batch.len(), dispatches, "{want_variant} {mode:?}");
            batch.run().unwrap();
            got.push(read(&tc));
        }
        assert!(
            got[0] == got[1],
            "{want_variant}: the uniform path differs in some bit"
        );
        let mut want = vec![0.0f64; c0.len()];
        for z in 0..nb {
            for r in 0..rows {
                for q in 0..cols {
                    let mut s = c0[(z * rows + r) * cols + q] as f64 + bias[z * cols + q] as f64;
                    for k in 0..depth {
                        let av = a[off + z * ba + r * sa[0] + k * sa[1]] as f64;
                        s += av * b[off + z * bb + k * sb[0] + q * sb[1]] as f64;
                    }
                    want[(z * rows + r) * cols + q] = s;
                }
            }
        }
        assert_rel(want_variant, &got[1], &want, 1e-6, 1e-3);
    }
    // Reaching past a tensor is an error naming it, not a silent clamp.
    let t = up("small", &[10], &[0.0; 10]);
    let out = poisoned("out", &[4]);
    let g = Gemm {
        a: Operand::new(&t, 0, 8, 1),
        b: Operand::new(&t, 0, 2, 1),
        c: Operand::new(&out, 0, 2, 1),
        bias: None,
        batch: 1,
        rows: 2,
        cols: 2,
        depth: 4,
        accumulate: false,
        act: None,
    };
    let e = linear::gemm(c, &mut c.batch("bad"), &g)
        .unwrap_err()
        .to_string();
    assert!(e.contains("small"), "{e}");
}

/// The Mish epilogue: `forward_act` writes y bit for bit as `forward` does and act as
/// mish::forward of y would, in both memory paths (the uniform one cut into two dispatches, so
/// the forced mode is the one that ran), on a batched shape with ragged edges and values past
/// Mish's threshold through the bias; a mis-shaped act is refused by name.
#[test]
fn mish_epilogue_writes_what_the_mish_kernel_would() {
    use adaplan::gpu::tune::{self, Variant as _};
    use adaplan::nn::ops::mish;
    let c = ctx();
    // A: 3 entries of 600 x 12 floats, 21600 in all: more than one 16384-float window holds
    let (m, n, i, o) = (3, 600, 12, 9);
    let x = up("x", &[m, n, i], &data(m * n * i, 31));
    let w = up("w", &[m, o, i], &data(m * o * i, 32));
    let bias: Vec<f32> = (data(m * o, 33).into_iter().enumerate())
        .map(|(k, v)| if k % 4 == 1 { 30.0 } else { v })
        .collect();
    let b = up("b", &[m, o], &bias);
    let bits = |t: &adaplan::gpu::Tensor| read(t).iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    for (mode, dispatches) in [(linear::Mode::Storage, 1), (linear::Mode::Uniform, 2)] {
        let _forced = tune::force(linear::FAMILY, mode.label());
        let [y0, a0, y1, a1] = ["y0", "a0", "y1", "a1"].map(|s| poisoned(s, &[m, n, o]));
        let mut batch = c.batch("mish epilogue");
        linear::forward(c, &mut batch, &x, &w, Some(&b), &y0).unwrap();
        mish::forward(c, &mut batch, &y0, &a0).unwrap();
        let before = batch.len();
        linear::forward_act(c, &mut batch, &x, &w, Some(&b), &y1, &a1).unwrap();
        assert_eq!(batch.len() - before, dispatches, "{mode:?}: dispatches");
        batch.run().unwrap();
        assert!(read(&a0).iter().all(|v| v.is_finite()), "{mode:?}");
        assert_eq!(bits(&y0), bits(&y1), "{mode:?}: y");
        assert_eq!(bits(&a0), bits(&a1), "{mode:?}: act");
    }
    let short = poisoned("short_act", &[m, n, o - 1]);
    let y = poisoned("y", &[m, n, o]);
    let mut batch = c.batch("bad act");
    let e = linear::forward_act(c, &mut batch, &x, &w, Some(&b), &y, &short).unwrap_err();
    assert!(e.to_string().contains("short_act"), "{e}");
}
