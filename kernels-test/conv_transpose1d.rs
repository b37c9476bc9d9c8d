//! ConvTranspose1d (on the conv1d kernels): the PyTorch k4 s2 p1 fixture and a scatter-form CPU
//! loop on awkward shapes, including other strides and paddings.

use crate::conv1d::{Kind, against_cpu, fixture_cases};
use crate::cpu_ref::Conv;

#[test]
fn conv_transpose1d_matches_torch_fixture() {
    fixture_cases("ops_convtranspose1d_k4s2p1", Kind::Transposed);
}

#[test]
fn conv_transpose1d_matches_cpu_on_awkward_shapes() {
    for (b, ci, co, l, k, s, p) in [
        (3, 5, 7, 1, 4, 2, 1),
        (2, 9, 3, 13, 4, 2, 1),
        (1, 6, 5, 33, 4, 2, 1),
        (2, 3, 2, 5, 3, 3, 0),
        (2, 7, 11, 9, 1, 1, 0),
    ] {
        against_cpu(
            Kind::Transposed,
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
