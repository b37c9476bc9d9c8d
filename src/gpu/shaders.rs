//! Every WGSL file in `shaders/`, embedded at build time, with the shared functions of
//! `shaders/include/` it calls prepended (WGSL has no includes; `conv_norm` also comes after
//! `conv1d.wgsl`, whose bindings and helpers it shares). A test checks that each file
//! on disk is listed here and validates each assembled source with naga.

/// (name, source) for each shader; the name is the file stem.
pub const SHADERS: &[(&str, &str)] = &[
    ("ddpm", include_str!("../../shaders/ddpm.wgsl")),
    ("conv1d", include_str!("../../shaders/conv1d.wgsl")),
    (
        "conv_norm",
        concat!(
            include_str!("../../shaders/include/mish_parts.wgsl"),
            include_str!("../../shaders/conv1d.wgsl"),
            include_str!("../../shaders/conv_norm.wgsl")
        ),
    ),
    (
        "elementwise",
        include_str!("../../shaders/elementwise.wgsl"),
    ),
    (
        "linear",
        concat!(
            include_str!("../../shaders/include/mish_parts.wgsl"),
            include_str!("../../shaders/include/linear_no_windows.wgsl"),
            include_str!("../../shaders/include/linear_no_act.wgsl"),
            include_str!("../../shaders/linear.wgsl")
        ),
    ),
    ("activation", include_str!("../../shaders/activation.wgsl")),
    ("optim", include_str!("../../shaders/optim.wgsl")),
    ("softmax_ce", include_str!("../../shaders/softmax_ce.wgsl")),
    ("ensemble", include_str!("../../shaders/ensemble.wgsl")),
    ("embed", include_str!("../../shaders/embed.wgsl")),
    ("fma_probe", include_str!("../../shaders/fma_probe.wgsl")),
    (
        "group_norm",
        concat!(
            include_str!("../../shaders/include/mish_parts.wgsl"),
            include_str!("../../shaders/group_norm.wgsl")
        ),
    ),
    ("loss", include_str!("../../shaders/loss.wgsl")),
    (
        "mish",
        concat!(
            include_str!("../../shaders/include/mish_parts.wgsl"),
            include_str!("../../shaders/mish.wgsl")
        ),
    ),
];

/// Modules assembled from a file of `SHADERS` with other declarations ahead of it: `linear`
/// with its operands' uniform windows bound (`linear::Mode::Uniform`), with its Mish
/// epilogue's output bound (`linear::forward_act`), or both.
pub const DERIVED: &[(&str, &str)] = &[
    (
        "linear_uniform",
        concat!(
            include_str!("../../shaders/include/mish_parts.wgsl"),
            include_str!("../../shaders/include/linear_windows.wgsl"),
            include_str!("../../shaders/include/linear_no_act.wgsl"),
            include_str!("../../shaders/linear.wgsl")
        ),
    ),
    (
        "linear_act",
        concat!(
            include_str!("../../shaders/include/mish_parts.wgsl"),
            include_str!("../../shaders/include/linear_no_windows.wgsl"),
            include_str!("../../shaders/include/linear_act.wgsl"),
            include_str!("../../shaders/linear.wgsl")
        ),
    ),
    (
        "linear_uniform_act",
        concat!(
            include_str!("../../shaders/include/mish_parts.wgsl"),
            include_str!("../../shaders/include/linear_windows.wgsl"),
            include_str!("../../shaders/include/linear_act.wgsl"),
            include_str!("../../shaders/linear.wgsl")
        ),
    ),
];

pub fn source(name: &str) -> Option<&'static str> {
    SHADERS
        .iter()
        .chain(DERIVED)
        .find(|(n, _)| *n == name)
        .map(|(_, s)| *s)
}
