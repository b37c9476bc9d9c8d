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
        let src = std::fs::read_to_string(&path).unwrap();
        if let Err(e) = validate(&name, &src) {
            panic!("{e}");
        }
        assert!(
            adaplan::gpu::shaders::source(&name).is_some(),
            "shaders/{name}.wgsl is not listed in src/gpu/shaders.rs"
        );
        seen += 1;
    }
    assert_eq!(seen, adaplan::gpu::shaders::SHADERS.len());
}

#[test]
fn a_broken_shader_is_rejected_with_file_and_line() {
    let src = "@group(0) @binding(0) var<storage, read_write> x: array<f32>;\n\
               @compute @workgroup_size(1) fn main() { x[0] = 1u; }\n";
    let e = validate("broken", src).unwrap_err();
    assert!(e.contains("shaders/broken.wgsl:2"), "{e}");
}

/// Size of WGSL struct `ty` in `shader`, as naga lays it out.
pub fn wgsl_struct_size(shader: &str, ty: &str) -> u32 {
    let src = adaplan::gpu::shaders::source(shader).unwrap();
    let module = naga::front::wgsl::parse_str(src).unwrap();
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).unwrap();
    let (handle, _) = module
        .types
        .iter()
        .find(|(_, t)| t.name.as_deref() == Some(ty))
        .unwrap_or_else(|| panic!("no struct {ty} in {shader}"));
    layouter[handle].size
}

#[test]
fn host_structs_match_wgsl_layout() {
    use adaplan::nn::ops::*;
    use std::mem::size_of;
    let sizes = [
        ("activation", size_of::<activation::Params>()),
        ("conv1d", size_of::<conv1d::Params>()),
        ("ddpm", size_of::<ddpm::Params>()),
        ("elementwise", size_of::<elementwise::Params>()),
        ("embed", size_of::<embed::Params>()),
        ("ensemble", size_of::<ensemble::Params>()),
        ("group_norm", size_of::<group_norm::Params>()),
        ("linear", size_of::<linear::Params>()),
        ("loss", size_of::<loss::Params>()),
        ("mish", size_of::<mish::Params>()),
        ("optim", size_of::<optim::Params>()),
        ("softmax_ce", size_of::<softmax_ce::Params>()),
    ];
    for (shader, size) in sizes {
        assert_eq!(
            wgsl_struct_size(shader, "Params") as usize,
            size,
            "{shader}"
        );
    }
    // Every shader with a Params block is in the table above.
    for (name, src) in adaplan::gpu::shaders::SHADERS {
        if src.contains("struct Params") {
            assert!(
                sizes.iter().any(|(s, _)| s == name),
                "no layout check for shaders/{name}.wgsl"
            );
        }
    }
}
