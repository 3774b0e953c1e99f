// Probe: cost of storage-buffer writes vs storage-texture writes on this adapter.
use ntr::device::gpu;
fn main() {
    let g = gpu();
    let dev = &g.device;
    let w = 1024u32;
    let h = 1024u32; // 1M texels = 4M floats
    let src = r#"
@group(0) @binding(0) var<storage, read_write> buf: array<vec4<f32>>;
@group(0) @binding(1) var tex: texture_storage_2d<rgba32float, write>;
@compute @workgroup_size(64)
fn to_buf(@builtin(global_invocation_id) id: vec3<u32>) {
    for (var i = 0u; i < 16u; i++) {
        let t = id.x * 16u + i;
        buf[t] = vec4<f32>(f32(t), 1.0, 2.0, 3.0);
    }
}
@group(0) @binding(2) var rtex: texture_2d<f32>;
@compute @workgroup_size(64)
fn from_buf(@builtin(global_invocation_id) id: vec3<u32>) {
    var acc = vec4<f32>(0.0);
    for (var i = 0u; i < 16u; i++) {
        acc += buf[id.x * 16u + i];
    }
    if (acc.x == -1.0) { buf[id.x] = acc; }
}
@compute @workgroup_size(64)
fn from_tex(@builtin(global_invocation_id) id: vec3<u32>) {
    var acc = vec4<f32>(0.0);
    for (var i = 0u; i < 16u; i++) {
        let t = id.x * 16u + i;
        acc += textureLoad(rtex, vec2<u32>(t % 1024u, t / 1024u), 0);
    }
    if (acc.x == -1.0) { buf[id.x] = acc; }
}
@compute @workgroup_size(64)
fn to_tex(@builtin(global_invocation_id) id: vec3<u32>) {
    for (var i = 0u; i < 16u; i++) {
        let t = id.x * 16u + i;
        textureStore(tex, vec2<u32>(t % 1024u, t / 1024u), vec4<f32>(f32(t), 1.0, 2.0, 3.0));
    }
}
"#;
    let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: None,
        source: wgpu::ShaderSource::Wgsl(src.into()),
    });
    let buf = dev.create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size: (w * h * 16) as u64,
        usage: wgpu::BufferUsages::STORAGE,
        mapped_at_creation: false,
    });
    let tex = dev.create_texture(&wgpu::TextureDescriptor {
        label: None,
        size: wgpu::Extent3d {
            width: w,
            height: h,
            depth_or_array_layers: 1,
        },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba32Float,
        usage: wgpu::TextureUsages::STORAGE_BINDING,
        view_formats: &[],
    });
    let rt = dev.create_texture(&wgpu::TextureDescriptor {
        label: None,
        size: wgpu::Extent3d {
            width: w,
            height: h,
            depth_or_array_layers: 1,
        },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::Rgba32Float,
        usage: wgpu::TextureUsages::TEXTURE_BINDING,
        view_formats: &[],
    });
    let rview = rt.create_view(&Default::default());
    let view = tex.create_view(&Default::default());
    for entry in ["to_buf", "to_tex", "from_buf", "from_tex"] {
        let p = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: None,
            layout: None,
            module: &module,
            entry_point: Some(entry),
            compilation_options: Default::default(),
            cache: None,
        });
        let layout = p.get_bind_group_layout(0);
        let bg = if entry == "from_tex" {
            dev.create_bind_group(&wgpu::BindGroupDescriptor {
                label: None,
                layout: &layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: buf.as_entire_binding(),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: wgpu::BindingResource::TextureView(&rview),
                    },
                ],
            })
        } else if entry == "to_buf" || entry == "from_buf" {
            dev.create_bind_group(&wgpu::BindGroupDescriptor {
                label: None,
                layout: &layout,
                entries: &[wgpu::BindGroupEntry {
                    binding: 0,
                    resource: buf.as_entire_binding(),
                }],
            })
        } else {
            dev.create_bind_group(&wgpu::BindGroupDescriptor {
                label: None,
                layout: &layout,
                entries: &[wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::TextureView(&view),
                }],
            })
        };
        let mut best = f64::MAX;
        for _ in 0..4 {
            let mut enc = dev.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                pass.set_pipeline(&p);
                pass.set_bind_group(0, &bg, &[]);
                pass.dispatch_workgroups(w * h / 16 / 64, 1, 1);
            }
            let t0 = std::time::Instant::now();
            g.queue.submit(Some(enc.finish()));
            let _ = dev.poll(wgpu::PollType::wait_indefinitely());
            best = best.min(t0.elapsed().as_secs_f64());
        }
        let floats = (w * h * 4) as f64;
        println!(
            "{entry}: {:.2} ms, {:.2} ns/float, {:.2} GB/s",
            best * 1e3,
            best * 1e9 / floats,
            floats * 4.0 / best / 1e9
        );
    }
}
