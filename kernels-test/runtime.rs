//! The runtime itself: folded grids, range bindings, profiling, errors with kernel names.

use crate::common::{ctx, data};
use adaplan::gpu::{Bind, DType};
use adaplan::nn::ops::elementwise;

#[test]
fn grid_folds_past_the_dimension_limit() {
    let c = ctx();
    let max = c.limits.max_compute_workgroups_per_dimension as usize;
    let g = c.grid_1d(256 * (max + 10), 256);
    assert!(g[0] as usize <= max && g[1] >= 2);
    assert!(g[0] as usize * g[1] as usize >= max + 10);
    assert_eq!(c.grid_1d(10, 256), [1, 1, 1]);
}

#[test]
fn folded_dispatch_covers_every_element() {
    // 2^24 + 3 elements needs 65 537 groups of 256: more than one dimension holds.
    let c = ctx();
    let n = (1usize << 24) + 3;
    let ta = c.upload_f32("a", &[n], &vec![1.0; n]).unwrap();
    let out = c.zeros("out", &[n], DType::F32).unwrap();
    let mut b = c.batch("fold");
    elementwise::add(c, &mut b, &ta, &ta, &out).unwrap();
    b.run().unwrap();
    let got = c.read_f32(&out).unwrap();
    let bad = got.iter().position(|v| *v != 2.0);
    assert_eq!(bad, None, "first element not written");
}

#[test]
fn range_binding_touches_only_its_window() {
    let c = ctx();
    let x = data(640, 3);
    let t = c.upload_f32("x", &[640], &x).unwrap();
    let k = c.kernel("elementwise", "axpy", &[]).unwrap();
    // Storage offsets must be aligned; 64 floats = 256 bytes.
    let win = Bind::range(&t, 64, 100).unwrap();
    let ones = c.upload_f32("ones", &[100], &[1.0; 100]).unwrap();
    let p = elementwise::Params {
        n: 100,
        alpha: 1.0,
        _pad0: 0,
        _pad1: 0,
    };
    let mut b = c.batch("range");
    // The same window as input and output is refused by name.
    let e = b
        .dispatch(
            &k,
            Some(bytemuck::bytes_of(&p)),
            &[(2, win.clone()), (4, win.clone())],
            [1, 1, 1],
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("elementwise::axpy") && e.contains("`x`"), "{e}");
    // So is a disjoint window of the same buffer read beside it: wgpu tracks usage per buffer.
    let other = Bind::range(&t, 320, 100).unwrap();
    let e = b
        .dispatch(
            &k,
            Some(bytemuck::bytes_of(&p)),
            &[(2, other), (4, win.clone())],
            [1, 1, 1],
        )
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("views of one buffer") && e.contains("disjoint"),
        "{e}"
    );
    b.dispatch(
        &k,
        Some(bytemuck::bytes_of(&p)),
        &[(2, (&ones).into()), (4, win)],
        [1, 1, 1],
    )
    .unwrap();
    b.run().unwrap();
    let got = c.read_f32(&t).unwrap();
    for i in 0..640 {
        let want = if (64..164).contains(&i) {
            x[i] + 1.0
        } else {
            x[i]
        };
        assert_eq!(got[i], want, "index {i}");
    }
    assert!(Bind::range(&t, 600, 100).is_err());
}

#[test]
fn unknown_kernel_and_entry_are_errors() {
    let c = ctx();
    let e = c.kernel("nope", "main", &[]).err().unwrap().to_string();
    assert!(e.contains("nope"), "{e}");
    let e = c
        .kernel("elementwise", "missing_entry", &[])
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("elementwise::missing_entry"), "{e}");
}

#[test]
fn oversized_tensor_names_the_limit() {
    let c = ctx();
    let n = c.limits.max_storage_buffer_binding_size as usize / 4 + 1;
    let e = c.zeros("huge", &[n], DType::F32).unwrap_err().to_string();
    assert!(e.contains("huge") && e.contains("max_"), "{e}");
}

#[test]
fn profiler_counts_each_dispatch() {
    // A separate device so that other tests' batches do not land in these statistics.
    let c = adaplan::gpu::GpuContext::new(&Default::default()).unwrap();
    c.set_profiling(true);
    let t = c.upload_f32("x", &[1000], &data(1000, 4)).unwrap();
    let u = c.zeros("y", &[1000], DType::F32).unwrap();
    let mut b = c.batch("prof");
    for _ in 0..3 {
        elementwise::scale(&c, &mut b, &t, 1.0, &u).unwrap();
    }
    elementwise::axpy(&c, &mut b, &t, 1.0, &u).unwrap();
    b.run().unwrap();
    let stats = c.kernel_stats();
    let scale = stats
        .iter()
        .find(|(k, _)| k == "elementwise::scale")
        .unwrap()
        .1;
    let axpy = stats
        .iter()
        .find(|(k, _)| k == "elementwise::axpy")
        .unwrap()
        .1;
    assert_eq!((scale.count, axpy.count), (3, 1));
    assert!(scale.total_ns > 0.0, "{scale:?}");
    assert!(c.kernel_table().contains("elementwise::scale"));
}

/// Dispatches with the same kernel, parameters and buffers share one bind group (a sampling
/// call's K steps); any difference in the three makes another, and every dispatch still runs
/// in order: out = ((x + x) + x) + x ... as recorded.
#[test]
fn repeated_dispatches_share_bind_groups_and_all_run() {
    let c = ctx();
    let x = c.upload_f32("x", &[5], &[1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
    let acc = c.upload_f32("acc", &[5], &[0.0; 5]).unwrap();
    let other = c.upload_f32("other", &[5], &[0.0; 5]).unwrap();
    let mut b = c.batch("shared bind groups");
    for _ in 0..4 {
        elementwise::axpy(c, &mut b, &acc, 1.0, &x).unwrap();
    }
    assert_eq!((b.len(), b.bind_group_count()), (4, 1));
    elementwise::axpy(c, &mut b, &acc, 0.5, &x).unwrap(); // other parameters
    elementwise::axpy(c, &mut b, &other, 1.0, &x).unwrap(); // another buffer
    assert_eq!((b.len(), b.bind_group_count()), (6, 3));
    b.run().unwrap();
    assert_eq!(c.read_f32(&acc).unwrap(), vec![4.5, 9.0, 13.5, 18.0, 22.5]);
    assert_eq!(c.read_f32(&other).unwrap(), vec![1.0, 2.0, 3.0, 4.0, 5.0]);
}

/// `Batch::repeated` (the tuner's repeated work): the recorded dispatches n times over, in
/// order, sharing their bind groups.
#[test]
fn a_repeated_batch_runs_its_dispatches_n_times_in_order() {
    let c = ctx();
    let x = c.upload_f32("x", &[3], &[1.0, 2.0, 3.0]).unwrap();
    let acc = c.upload_f32("acc", &[3], &[0.0; 3]).unwrap();
    let mut b = c.batch("repeated");
    elementwise::axpy(c, &mut b, &acc, 1.0, &x).unwrap();
    elementwise::axpy(c, &mut b, &acc, 0.5, &x).unwrap();
    let b = b.repeated(3);
    assert_eq!((b.len(), b.bind_group_count()), (6, 2));
    b.run().unwrap();
    assert_eq!(c.read_f32(&acc).unwrap(), vec![4.5, 9.0, 13.5]);
}
