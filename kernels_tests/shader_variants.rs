//! Every shader variant the host can request (`ntr::kernels::variants::variants`: each kernel
//! with the defines of each of its pipelines under the CPU tuning, the GPU tuning and this
//! process's own (`NTR_TUNING`, `NTR_MM_TILE`, ...), both input modes, and the attention head
//! dims of every model preset plus the bounds 1 and `MAX_HEAD_DIM`) as the device would
//! compile it (`ntr::device::shader_source`):
//!
//! - parses with naga's WGSL front end and validates with no optional capabilities (the
//!   engine requests no shader features);
//! - translates, for its entry point, to MSL 2.1, HLSL SM 5.1 and 6.0 and SPIR-V 1.3 (what
//!   wgpu's Metal, DX12 and Vulkan back ends do before the driver's compiler runs);
//! - fits the WebGPU default limits (`wgpu::Limits::default()`, what `NTR_LIMITS=webgpu`
//!   requests): workgroup size, workgroup memory, storage buffers and storage textures per stage;
//! - holds no non-finite constant (a literal, or a bitcast of a constant inf/NaN bit
//!   pattern): the WGSL spec makes that a shader-creation error, which tint (Chrome) enforces
//!   though naga accepts it.
//!
//! Every `@compute` entry point of every shader file must be among the variants, and broken
//! variants (a type error, a missing define, a `bitcast<f32>(0xff800000u)`) must be rejected.
use naga::back::{hlsl, msl, spv};
use naga::valid::{Capabilities, ModuleInfo, ValidationFlags, Validator};
use naga::{AddressSpace, Expression, Literal, Module, ScalarKind, ShaderStage};
use ntr::device::Variant;
use ntr::device::{Kernel, Tuning};
use ntr::kernels::variants::variants;

/// Parse and validate: the module and its analysis, or the error with its source location.
fn validate(source: &str) -> Result<(Module, ModuleInfo), String> {
    let module = naga::front::wgsl::parse_str(source).map_err(|e| e.emit_to_string(source))?;
    // no capabilities beyond the core ones: the device requests no shader features
    let info = Validator::new(ValidationFlags::all(), Capabilities::empty())
        .validate(&module)
        .map_err(|e| e.emit_to_string(source))?;
    Ok((module, info))
}

/// Translate entry point `entry` with each back end wgpu has.
fn translate(module: &Module, info: &ModuleInfo, entry: &str) -> Result<(), String> {
    let msl_options = msl::Options {
        lang_version: (2, 1),
        ..Default::default()
    };
    let msl_pipeline = msl::PipelineOptions {
        entry_point: Some((ShaderStage::Compute, entry.to_string())),
        ..Default::default()
    };
    msl::write_string(module, info, &msl_options, &msl_pipeline)
        .map_err(|e| format!("MSL 2.1: {e:?}"))?;
    for model in [hlsl::ShaderModel::V5_1, hlsl::ShaderModel::V6_0] {
        let options = hlsl::Options {
            shader_model: model,
            ..Default::default()
        };
        let pipeline = hlsl::PipelineOptions {
            entry_point: Some((ShaderStage::Compute, entry.to_string())),
        };
        let mut out = String::new();
        hlsl::Writer::new(&mut out, &options, &pipeline)
            .write(module, info, None)
            .map_err(|e| format!("HLSL {model:?}: {e:?}"))?;
    }
    let spv_options = spv::Options {
        lang_version: (1, 3),
        ..Default::default()
    };
    let spv_pipeline = spv::PipelineOptions {
        shader_stage: ShaderStage::Compute,
        entry_point: entry.to_string(),
    };
    spv::write_vec(module, info, &spv_options, Some(&spv_pipeline))
        .map_err(|e| format!("SPIR-V 1.3: {e:?}"))?;
    Ok(())
}

/// Whether an f32 bit pattern is inf or NaN.
fn non_finite_bits(bits: u32) -> bool {
    bits & 0x7f80_0000 == 0x7f80_0000
}

/// Whether expression `h` of `arena` is a constant whose bits, read as f32, are inf or NaN
/// (an integer literal, a splat or composite of them, or a named constant).
fn constant_non_finite_bits(
    module: &Module,
    arena: &naga::Arena<Expression>,
    h: naga::Handle<Expression>,
) -> bool {
    match &arena[h] {
        Expression::Literal(Literal::U32(v)) => non_finite_bits(*v),
        Expression::Literal(Literal::I32(v)) => non_finite_bits(*v as u32),
        Expression::Literal(Literal::AbstractInt(v)) => non_finite_bits(*v as u32),
        Expression::Splat { value, .. } => constant_non_finite_bits(module, arena, *value),
        Expression::Compose { components, .. } => components
            .iter()
            .any(|c| constant_non_finite_bits(module, arena, *c)),
        Expression::Constant(c) => {
            let init = module.constants[*c].init;
            constant_non_finite_bits(module, &module.global_expressions, init)
        }
        _ => false,
    }
}

/// Non-finite constants in the module's IR: float literals (what constant folding of a
/// bitcast gives) and bitcasts of constant inf/NaN bit patterns.
fn non_finite_constants(module: &Module) -> Vec<String> {
    let mut found = Vec::new();
    let mut scan = |where_: &str, arena: &naga::Arena<Expression>| {
        for (_, e) in arena.iter() {
            let bad = match e {
                Expression::Literal(Literal::F32(v)) => !v.is_finite(),
                Expression::Literal(Literal::F64(v))
                | Expression::Literal(Literal::AbstractFloat(v)) => !v.is_finite(),
                Expression::As {
                    expr,
                    kind: ScalarKind::Float,
                    convert: None,
                } => constant_non_finite_bits(module, arena, *expr),
                _ => false,
            };
            if bad {
                found.push(format!("{where_}: {e:?}"));
            }
        }
    };
    scan("module scope", &module.global_expressions);
    for (_, f) in module.functions.iter() {
        scan(f.name.as_deref().unwrap_or("function"), &f.expressions);
    }
    for ep in &module.entry_points {
        scan(&ep.name, &ep.function.expressions);
    }
    found
}

/// The same in the text outside comments: `bitcast<f32>(0x...)` of an inf/NaN pattern.
fn non_finite_bitcasts_in_text(source: &str) -> Vec<String> {
    let code: String = source
        .lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n");
    let mut found = Vec::new();
    for (i, _) in code.match_indices("bitcast<f32>(") {
        let rest = &code[i + "bitcast<f32>(".len()..];
        let Some(hex) = rest.trim_start().strip_prefix("0x") else {
            continue;
        };
        let digits: String = hex.chars().take_while(|c| c.is_ascii_hexdigit()).collect();
        if let Ok(bits) = u32::from_str_radix(&digits, 16) {
            if non_finite_bits(bits) {
                found.push(format!("bitcast<f32>(0x{digits}u)"));
            }
        }
    }
    found
}

/// Where entry point `entry` exceeds the WebGPU default limits (`NTR_LIMITS=webgpu`).
fn over_webgpu_limits(module: &Module, info: &ModuleInfo, k: &Kernel) -> Vec<String> {
    let limits = wgpu::Limits::default();
    let mut over = Vec::new();
    let (index, ep) = module
        .entry_points
        .iter()
        .enumerate()
        .find(|(_, ep)| ep.name == k.entry)
        .expect("entry point checked before");
    let [x, y, z] = ep.workgroup_size;
    if x * y * z > limits.max_compute_invocations_per_workgroup
        || x > limits.max_compute_workgroup_size_x
        || y > limits.max_compute_workgroup_size_y
        || z > limits.max_compute_workgroup_size_z
    {
        over.push(format!("workgroup {x}x{y}x{z}"));
    }
    let fi = info.get_entry_point(index);
    let shared: u32 = module
        .global_variables
        .iter()
        .filter(|(h, g)| g.space == AddressSpace::WorkGroup && !fi[*h].is_empty())
        .map(|(_, g)| module.types[g.ty].inner.size(module.to_ctx()))
        .sum();
    if shared > limits.max_compute_workgroup_storage_size {
        over.push(format!(
            "{shared} bytes of workgroup memory (limit {})",
            limits.max_compute_workgroup_storage_size
        ));
    }
    let fixed_textures = k
        .bindings
        .iter()
        .filter(|a| **a == ntr::device::Access::Texture)
        .count() as u32;
    let storage = k.bindings.len() as u32 - fixed_textures;
    if storage > limits.max_storage_buffers_per_shader_stage {
        over.push(format!("up to {storage} storage buffers"));
    }
    // every `Input` may be a read-only storage texture too (TEX = 1)
    let textures = k
        .bindings
        .iter()
        .filter(|a| matches!(a, ntr::device::Access::Texture | ntr::device::Access::Input))
        .count() as u32;
    if textures > limits.max_storage_textures_per_shader_stage {
        over.push(format!("up to {textures} storage textures"));
    }
    over
}

/// Every check on one variant's source; Err names the first failure.
fn check(kernel: &Kernel, source: &str) -> Result<(), String> {
    let (module, info) = validate(source)?;
    if !module.entry_points.iter().any(|ep| ep.name == kernel.entry) {
        return Err(format!("no entry point {}", kernel.entry));
    }
    let bad = non_finite_constants(&module);
    let text = non_finite_bitcasts_in_text(source);
    if !bad.is_empty() || !text.is_empty() {
        return Err(format!(
            "non-finite constants (WGSL forbids them; tint rejects the shader): {text:?} {bad:?}"
        ));
    }
    let over = over_webgpu_limits(&module, &info, kernel);
    if !over.is_empty() {
        return Err(format!("over the WebGPU default limits: {over:?}"));
    }
    translate(&module, &info, kernel.entry)
}

fn head_dims() -> Vec<usize> {
    let mut dims = vec![1, ntr::kernels::attention::MAX_HEAD_DIM];
    for (name, _) in ntr::model::config::PRESETS {
        let cfg = ntr::model::Config::load(name).expect("preset loads");
        dims.extend(cfg.model.head_dims());
    }
    dims.sort_unstable();
    dims.dedup();
    dims
}

fn all_variants() -> Vec<Variant> {
    let mut tunings = vec![Tuning::cpu(), Tuning::gpu()];
    // this process's tuning too, so `NTR_MM_TILE=...` etc. get checked when set
    match ntr::device::try_gpu() {
        Ok(g) => tunings.push(g.tuning),
        Err(e) => eprintln!("no device ({e}); checking the cpu and gpu tunings only"),
    }
    variants(&tunings, &head_dims())
}

#[test]
fn every_variant_validates_and_translates() {
    let started = std::time::Instant::now();
    let vs = all_variants();
    assert!(vs.len() > 100, "only {} variants enumerated", vs.len());
    // both input modes of kernels with `Access::Input` tensors, and every head dim
    let with = |def: &str, v: u32| vs.iter().any(|x| x.defines.contains(&(def, v)));
    assert!(with("TEX", 0) && with("TEX", 1), "both input modes");
    for dh in head_dims() {
        assert!(with("DH", dh as u32), "head dim {dh}");
    }
    let mut failures = Vec::new();
    // entry points per shader file, from the expanded modules
    let mut entries: std::collections::BTreeMap<&str, std::collections::BTreeSet<String>> =
        Default::default();
    for v in &vs {
        let source = v.source().unwrap_or_else(|e| panic!("{}: {e}", v.name()));
        if let Ok((module, _)) = validate(&source) {
            let set = entries.entry(v.kernel.family).or_default();
            set.extend(module.entry_points.iter().map(|ep| ep.name.clone()));
        }
        if let Err(e) = check(v.kernel, &source) {
            failures.push(format!("{}: {e}", v.name()));
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {} variants fail:\n{}",
        failures.len(),
        vs.len(),
        failures.join("\n")
    );
    // every shader file under shaders/ has variants, and every entry point of it is one
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
    let mut files = 0;
    for f in std::fs::read_dir(dir).unwrap() {
        let path = f.unwrap().path();
        if path.extension().is_some_and(|e| e == "wgsl") {
            files += 1;
            let family = path.file_stem().unwrap().to_str().unwrap().to_string();
            let eps = entries
                .get(family.as_str())
                .unwrap_or_else(|| panic!("shaders/{family}.wgsl has no variant"));
            for ep in eps {
                assert!(
                    vs.iter()
                        .any(|v| v.kernel.family == family && v.kernel.entry == ep),
                    "shaders/{family}.wgsl: entry point {ep} is no kernel variant"
                );
            }
        }
    }
    assert_eq!(
        files,
        entries.len(),
        "shader files vs families with variants"
    );
    eprintln!(
        "{} variants of {} shader files checked in {:.1} s",
        vs.len(),
        files,
        started.elapsed().as_secs_f64()
    );
}

/// A variant source with `extra` appended (a function the entry point does not call is
/// still parsed, validated and scanned).
fn broken(extra: &str) -> (&'static Kernel, String) {
    let v = all_variants()
        .into_iter()
        .find(|v| v.kernel.family == "attention")
        .expect("an attention variant");
    (v.kernel, v.source().unwrap() + extra)
}

#[test]
fn a_type_error_is_rejected() {
    let (k, src) = broken("fn broken() -> u32 { return 1.5; }\n");
    let e = check(k, &src).expect_err("a type error passed");
    assert!(e.contains("broken"), "{e}");
}

#[test]
fn a_non_finite_constant_is_rejected() {
    // the fused attention's old -inf, before the host passed it in (issue 18)
    for extra in [
        "fn broken() -> f32 { return bitcast<f32>(0xff800000u); }\n",
        "fn broken() -> vec4<f32> { return bitcast<vec4<f32>>(vec4<u32>(0x7fc00000u)); }\n",
        "const BITS = 0x7f800000u;\nfn broken() -> f32 { return bitcast<f32>(BITS); }\n",
    ] {
        let (k, src) = broken(extra);
        let e = check(k, &src).expect_err(extra);
        assert!(e.contains("non-finite"), "{extra}: {e}");
    }
    // a finite pattern (f32::MAX, loss.wgsl's start value) and a runtime bitcast pass
    let (k, src) = broken(
        "fn fine(x: u32) -> f32 { return bitcast<f32>(0x7f7fffffu) + bitcast<f32>(x | 0x7fc00000u); }\n",
    );
    check(k, &src).unwrap();
}

#[test]
fn a_missing_define_is_rejected() {
    let v = all_variants()
        .into_iter()
        .find(|v| v.kernel.entry == "matmul_vec4")
        .expect("a matmul variant");
    let mut defines = v.defines.clone();
    defines.retain(|(n, _)| *n != "TM");
    let src = ntr::device::shader_source(v.kernel, &defines);
    assert!(
        src.as_deref().map_or(true, |s| check(v.kernel, s).is_err()),
        "matmul without TM passed"
    );
}

#[test]
fn over_the_webgpu_limits_is_rejected() {
    let (k, src) = broken("var<workgroup> big: array<f32, 8192>;\nfn touch() { big[0] = 1.0; }\n");
    // `big` is used by no entry point: fine
    check(k, &src).unwrap();
    let v = all_variants()
        .into_iter()
        .find(|v| v.kernel.entry == "sum_partial")
        .expect("sum_partial");
    let src = v
        .source()
        .unwrap()
        .replace("@workgroup_size(WG)", "@workgroup_size(512)");
    let e = check(v.kernel, &src).expect_err("a 512-lane workgroup passed");
    assert!(e.contains("WebGPU"), "{e}");
}
