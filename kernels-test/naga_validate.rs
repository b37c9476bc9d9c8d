//! Every file in shaders/ parses and validates with naga, and is registered in the runtime.

fn validate(name: &str, src: &str) -> Result<naga::Module, String> {
    let module = naga::front::wgsl::parse_str(src)
        .map_err(|e| e.emit_to_string_with_path(src, &format!("shaders/{name}.wgsl")))?;
    naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::empty(),
    )
    .validate(&module)
    .map_err(|e| e.emit_to_string_with_path(src, &format!("shaders/{name}.wgsl")))?;
    Ok(module)
}

#[test]
fn every_shader_validates() {
    let dir = crate::common::root().join("shaders");
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("wgsl") {
            continue;
        }
        let name = path.file_stem().unwrap().to_str().unwrap().to_string();
        let file = std::fs::read_to_string(&path).unwrap();
        let src = adaplan::gpu::shaders::source(&name)
            .unwrap_or_else(|| panic!("shaders/{name}.wgsl is not listed in src/gpu/shaders.rs"));
        // what runs is the file itself, after any shared functions of shaders/include/
        assert!(
            src.ends_with(&file),
            "shaders/{name}.wgsl: embedded source differs"
        );
        if let Err(e) = validate(&name, src) {
            panic!("{e}");
        }
        seen += 1;
    }
    assert_eq!(seen, adaplan::gpu::shaders::SHADERS.len());
    // the modules assembled from those files with other declarations ahead of them
    for (name, src) in adaplan::gpu::shaders::DERIVED {
        if let Err(e) = validate(name, src) {
            panic!("{e}");
        }
    }
}

#[test]
fn a_broken_shader_is_rejected_with_file_and_line() {
    let src = "@group(0) @binding(0) var<storage, read_write> x: array<f32>;\n\
               @compute @workgroup_size(1) fn main() { x[0] = 1u; }\n";
    let e = validate("broken", src).unwrap_err();
    assert!(e.contains("shaders/broken.wgsl:2"), "{e}");
}

/// Size and named members (name, offset; padding members, named `_...`, left out) of WGSL
/// struct `ty` in `shader`, as naga lays it out.
pub fn wgsl_struct_layout(shader: &str, ty: &str) -> (u32, Vec<(String, u32)>) {
    let src = adaplan::gpu::shaders::source(shader).unwrap();
    let module = naga::front::wgsl::parse_str(src).unwrap();
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).unwrap();
    let (handle, t) = module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(ty))
        .unwrap_or_else(|| panic!("no struct {ty} in {shader}"));
    let naga::TypeInner::Struct { members, .. } = &t.inner else {
        panic!("{ty} in {shader} is not a struct");
    };
    let named = members
        .iter()
        .filter_map(|m| Some((m.name.clone()?, m.offset)))
        .filter(|(n, _)| !n.starts_with('_'))
        .collect();
    (layouter[handle].size, named)
}

/// (name, offset) of the listed fields of a host struct, as the compiler lays it out.
macro_rules! host_members {
    ($t:ty; $($f:ident),* $(,)?) => {
        vec![$((stringify!($f).to_string(), std::mem::offset_of!($t, $f) as u32)),*]
    };
}

/// The host `Params` of every op against its shader's: the same size, and every named member
/// at the same offset under the same name, so two swapped fields fail, not only a wrong size.
#[test]
fn host_structs_match_wgsl_layout() {
    use adaplan::nn::ops::*;
    use std::mem::size_of;
    let host = [
        (
            "activation",
            size_of::<activation::Params>(),
            host_members!(activation::Params; n),
        ),
        (
            "conv1d",
            size_of::<conv1d::Params>(),
            host_members!(conv1d::Params; b, cx, lx, cy, ly, k, stride, pad, flags, b0, c0, c1, g, gpw, nflags, eps, emb_row0, copy_c, copy_off),
        ),
        (
            "conv_norm",
            size_of::<conv1d::Params>(),
            host_members!(conv1d::Params; b, cx, lx, cy, ly, k, stride, pad, flags, b0, c0, c1, g, gpw, nflags, eps, emb_row0, copy_c, copy_off),
        ),
        (
            "ddpm",
            size_of::<ddpm::Params>(),
            host_members!(ddpm::Params; n, row, dim, seed, step, noise_mode, cfg, x0_plus_s0, sqrt_recip_ac, sqrt_recipm1_ac, c1, c2, noise_scale, guidance, clip),
        ),
        (
            "elementwise",
            size_of::<elementwise::Params>(),
            host_members!(elementwise::Params; n, alpha),
        ),
        (
            "embed",
            size_of::<embed::Params>(),
            host_members!(embed::Params; b, c, l, n, dst_c, dst_off, src_off, flags),
        ),
        (
            "ensemble",
            size_of::<ensemble::Params>(),
            host_members!(ensemble::Params; members, rows, classes),
        ),
        (
            "group_norm",
            size_of::<group_norm::Params>(),
            host_members!(group_norm::Params; b, c, l, g, eps, flags, emb_row0, copy_c, copy_off),
        ),
        (
            "linear",
            size_of::<linear::Params>(),
            host_members!(linear::Params; rows, cols, depth, flags, a_batch, a_row, a_k, bias_batch, b_batch, b_k, b_col, c_batch, c_row, a_off, b_off, c_off, z0),
        ),
        (
            "loss",
            size_of::<loss::Params>(),
            host_members!(loss::Params; n, wn, scale),
        ),
        (
            "mish",
            size_of::<mish::Params>(),
            host_members!(mish::Params; n),
        ),
        (
            "optim",
            size_of::<optim::Params>(),
            host_members!(optim::Params; n, lr_step, bc2_sqrt, eps, beta1, beta2, c1, c2),
        ),
        (
            "softmax_ce",
            size_of::<softmax_ce::Params>(),
            host_members!(softmax_ce::Params; rows, classes, period, label_period),
        ),
    ];
    for (shader, size, members) in &host {
        let (wsize, wmembers) = wgsl_struct_layout(shader, "Params");
        assert_eq!(wsize as usize, *size, "{shader}: size");
        assert_eq!(&wmembers, members, "{shader}: members (name, offset)");
    }
    // Every shader with a Params block is in the table above.
    for (name, src) in adaplan::gpu::shaders::SHADERS {
        if src.contains("struct Params") {
            assert!(
                host.iter().any(|(s, _, _)| s == name),
                "no layout check for shaders/{name}.wgsl"
            );
        }
    }
}

#[test]
fn a_swapped_pair_of_fields_is_caught() {
    #[repr(C)]
    #[allow(dead_code)]
    struct Swapped {
        n: u32,
        rows: u32,
        cols: u32,
        depth: u32,
    }
    let (_, w) = wgsl_struct_layout("linear", "Params");
    let host = host_members!(Swapped; n, rows, cols, depth);
    // linear's Params starts rows, cols, depth: every shared name sits elsewhere here
    let at = |v: &[(String, u32)], name: &str| v.iter().find(|m| m.0 == name).map(|m| m.1);
    // naga reads the real layout: rows, cols, depth at 0, 4, 8 ...
    assert_eq!(
        (at(&w, "rows"), at(&w, "cols"), at(&w, "depth")),
        (Some(0), Some(4), Some(8))
    );
    // ... and the swapped host struct puts every shared name elsewhere.
    for name in ["rows", "cols", "depth"] {
        assert_ne!(at(&w, name), at(&host, name), "{name}");
    }
}
