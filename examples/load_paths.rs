//! How fast llvmpipe serves one lane's loads from each binding kind: per-lane (scattered)
//! vec4 loads from a storage buffer, a read-only storage buffer, a `texture_2d<f32>`
//! (rgba32float, `textureLoad`), a uniform buffer, a read-only storage texture
//! (`texture_storage_2d<rgba32float, read>`, what the weights are) and a `texture_1d<f32>`; and
//! the same-address (broadcast) case.
#![allow(clippy::unwrap_used, clippy::expect_used)]
use std::time::Instant;

const SRC: &str = r#"
struct P { n: u32, m: u32, w: u32, pad: u32 }
@group(0) @binding(0) var<uniform> p: P;
@group(0) @binding(1) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> rw: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> ro: array<vec4<f32>>;
@group(0) @binding(4) var tex: texture_2d<f32>;
@group(0) @binding(5) var<uniform> ub: array<vec4<f32>, 1024>;
@group(0) @binding(6) var img: texture_storage_2d<rgba32float, read>;
@group(0) @binding(7) var tex1: texture_1d<f32>;

@compute @workgroup_size(16)
fn k_img(@builtin(global_invocation_id) g: vec3<u32>) {
    let i = g.x; if (i >= p.n) { return; }
    var s = vec4<f32>(0.0);
    for (var j = 0u; j < 64u; j++) {
        let a = addr(i, j);
        s += textureLoad(img, vec2<u32>(a % p.w, a / p.w));
    }
    out[i] = s;
}
@compute @workgroup_size(16)
fn k_tex1d(@builtin(global_invocation_id) g: vec3<u32>) {
    let i = g.x; if (i >= p.n) { return; }
    var s = vec4<f32>(0.0);
    for (var j = 0u; j < 64u; j++) {
        let a = addr(i, j) % 8192u;
        s += textureLoad(tex1, a, 0);
    }
    out[i] = s;
}

fn addr(i: u32, j: u32) -> u32 { return (i * 17u + j * 131u) % p.m; }

@compute @workgroup_size(16)
fn k_rw(@builtin(global_invocation_id) g: vec3<u32>) {
    let i = g.x; if (i >= p.n) { return; }
    var s = vec4<f32>(0.0);
    for (var j = 0u; j < 64u; j++) { s += rw[addr(i, j)]; }
    out[i] = s;
}
@compute @workgroup_size(16)
fn k_ro(@builtin(global_invocation_id) g: vec3<u32>) {
    let i = g.x; if (i >= p.n) { return; }
    var s = vec4<f32>(0.0);
    for (var j = 0u; j < 64u; j++) { s += ro[addr(i, j)]; }
    out[i] = s;
}
@compute @workgroup_size(16)
fn k_tex(@builtin(global_invocation_id) g: vec3<u32>) {
    let i = g.x; if (i >= p.n) { return; }
    var s = vec4<f32>(0.0);
    for (var j = 0u; j < 64u; j++) {
        let a = addr(i, j);
        s += textureLoad(tex, vec2<u32>(a % p.w, a / p.w), 0);
    }
    out[i] = s;
}
@compute @workgroup_size(16)
fn k_ubo(@builtin(global_invocation_id) g: vec3<u32>) {
    let i = g.x; if (i >= p.n) { return; }
    var s = vec4<f32>(0.0);
    for (var j = 0u; j < 64u; j++) { s += ub[addr(i, j) % 1024u]; }
    out[i] = s;
}
// Same address on every lane (j only): the weights' pattern.
@compute @workgroup_size(16)
fn k_rw_bcast(@builtin(global_invocation_id) g: vec3<u32>) {
    let i = g.x; if (i >= p.n) { return; }
    var s = vec4<f32>(f32(i));
    for (var j = 0u; j < 64u; j++) { s += rw[addr(0u, j)]; }
    out[i] = s;
}
@compute @workgroup_size(16)
fn k_tex_bcast(@builtin(global_invocation_id) g: vec3<u32>) {
    let i = g.x; if (i >= p.n) { return; }
    var s = vec4<f32>(f32(i));
    for (var j = 0u; j < 64u; j++) {
        let a = addr(0u, j);
        s += textureLoad(tex, vec2<u32>(a % p.w, a / p.w), 0);
    }
    out[i] = s;
}
@compute @workgroup_size(16)
fn k_ubo_bcast(@builtin(global_invocation_id) g: vec3<u32>) {
    let i = g.x; if (i >= p.n) { return; }
    var s = vec4<f32>(f32(i));
    for (var j = 0u; j < 64u; j++) { s += ub[addr(0u, j) % 1024u]; }
    out[i] = s;
}
// Stores: 64 scattered vec4 stores per lane, to a storage buffer.
@compute @workgroup_size(16)
fn k_store(@builtin(global_invocation_id) g: vec3<u32>) {
    let i = g.x; if (i >= p.n) { return; }
    for (var j = 0u; j < 64u; j++) { rw[addr(i, j)] = vec4<f32>(f32(j)); }
}
"#;

fn main() -> anyhow::Result<()> {
    ivmp::cli::ensure_lp_threads();
    let gpu = ivmp::gpu::Gpu::new(&Default::default())?;
    let dev = &gpu.device;
    let q = &gpu.queue;
    let n: u32 = 65536;
    let w: u32 = 256;
    let m: u32 = w * 256; // 65536 texels / vec4s
    let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("load_paths"),
        source: wgpu::ShaderSource::Wgsl(SRC.into()),
    });
    use wgpu::util::DeviceExt;
    let pbuf = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("p"),
        contents: bytemuck::cast_slice(&[n, m, w, 0u32]),
        usage: wgpu::BufferUsages::UNIFORM,
    });
    let data: Vec<f32> = (0..m * 4).map(|i| (i % 97) as f32 * 0.01).collect();
    let mk = |label: &str, usage| {
        dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: bytemuck::cast_slice(&data),
            usage,
        })
    };
    let st = wgpu::BufferUsages::STORAGE;
    let out = dev.create_buffer(&wgpu::BufferDescriptor {
        label: Some("out"),
        size: n as u64 * 16,
        usage: st,
        mapped_at_creation: false,
    });
    let rw = mk("rw", st);
    let ro = mk("ro", st);
    let ub = dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("ub"),
        contents: bytemuck::cast_slice(&data[..4096]),
        usage: wgpu::BufferUsages::UNIFORM,
    });
    // One rgba32float texture of `width` x `height` texels from the start of `data`.
    let texture = |label: &str, dim, (width, height): (u32, u32), usage| {
        let t = dev.create_texture_with_data(
            q,
            &wgpu::TextureDescriptor {
                label: Some(label),
                size: wgpu::Extent3d {
                    width,
                    height,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: dim,
                format: wgpu::TextureFormat::Rgba32Float,
                usage,
                view_formats: &[],
            },
            wgpu::util::TextureDataOrder::LayerMajor,
            bytemuck::cast_slice(&data[..(4 * width * height) as usize]),
        );
        t.create_view(&Default::default())
    };
    use wgpu::{TextureDimension as Dim, TextureUsages as Tu};
    let tv = texture("tex", Dim::D2, (w, m / w), Tu::TEXTURE_BINDING);
    let iv = texture("img", Dim::D2, (w, m / w), Tu::STORAGE_BINDING);
    let t1v = texture("tex1", Dim::D1, (8192, 1), Tu::TEXTURE_BINDING);
    for entry in [
        "k_rw",
        "k_ro",
        "k_tex",
        "k_ubo",
        "k_rw_bcast",
        "k_tex_bcast",
        "k_ubo_bcast",
        "k_store",
        "k_img",
        "k_tex1d",
    ] {
        let pipe = dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(entry),
            layout: None,
            module: &module,
            entry_point: Some(entry),
            compilation_options: Default::default(),
            cache: None,
        });
        let bgl = pipe.get_bind_group_layout(0);
        let mut entries = vec![
            wgpu::BindGroupEntry {
                binding: 0,
                resource: pbuf.as_entire_binding(),
            },
            wgpu::BindGroupEntry {
                binding: 1,
                resource: out.as_entire_binding(),
            },
        ];
        match entry {
            "k_rw" | "k_rw_bcast" | "k_store" => entries.push(wgpu::BindGroupEntry {
                binding: 2,
                resource: rw.as_entire_binding(),
            }),
            "k_ro" => entries.push(wgpu::BindGroupEntry {
                binding: 3,
                resource: ro.as_entire_binding(),
            }),
            "k_img" => entries.push(wgpu::BindGroupEntry {
                binding: 6,
                resource: wgpu::BindingResource::TextureView(&iv),
            }),
            "k_tex1d" => entries.push(wgpu::BindGroupEntry {
                binding: 7,
                resource: wgpu::BindingResource::TextureView(&t1v),
            }),
            "k_tex" | "k_tex_bcast" => entries.push(wgpu::BindGroupEntry {
                binding: 4,
                resource: wgpu::BindingResource::TextureView(&tv),
            }),
            _ => entries.push(wgpu::BindGroupEntry {
                binding: 5,
                resource: ub.as_entire_binding(),
            }),
        }
        if entry == "k_store" {
            entries.remove(1);
        }
        let bg = dev.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(entry),
            layout: &bgl,
            entries: &entries,
        });
        let mut ts = Vec::new();
        for _ in 0..7 {
            let mut enc = dev.create_command_encoder(&Default::default());
            {
                let mut pass = enc.begin_compute_pass(&Default::default());
                pass.set_pipeline(&pipe);
                pass.set_bind_group(0, &bg, &[]);
                pass.dispatch_workgroups(n / 16, 1, 1);
            }
            let t0 = Instant::now();
            q.submit([enc.finish()]);
            dev.poll(wgpu::PollType::wait_indefinitely())?;
            ts.push(t0.elapsed().as_secs_f64());
        }
        let med = ivmp::util::median(&ts);
        let per = med / (n as f64 * 64.0) * 1e9;
        println!(
            "{entry:12} {:.2} ms, {per:.2} ns per lane vec4 access",
            med * 1e3
        );
    }
    Ok(())
}
