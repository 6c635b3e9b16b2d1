// resample.wgsl: `upsample2x`: bilinear 2x (PyTorch align_corners=False, edge-clamped);
// `downsample2x`: 2x2 average (what bilinear 0.5x with align_corners=False computes on even
// sizes). Both read and write channel views of NHWC tensors.

struct ResampleParams {
    n: u32,
    ih: u32,
    iw: u32,
    c: u32,
    in_cs: u32,
    in_co: u32,
    oh: u32,
    ow: u32,
    out_cs: u32,
    out_co: u32,
    pad0: u32,
    pad1: u32,
}

@group(0) @binding(0) var<uniform> rs: ResampleParams;
// Bound as vec4s: with V4 (both views' stride and offset and the channel count multiples of 4)
// a pixel's channels move four per load and store, one lane loop each on llvmpipe instead of
// four. `xs`/`ys` address single channels otherwise.
@group(0) @binding(1) var<storage, read_write> rs_x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read_write> rs_y: array<vec4<f32>>;

override V4: u32 = 0u;

fn xs(i: u32) -> f32 {
    return rs_x[i >> 2u][i & 3u];
}

fn ys(i: u32, v: f32) {
    rs_y[i >> 2u][i & 3u] = v;
}

// One invocation per output pixel (x, y, image in gid.xyz), looping over channels: no integer
// division per element (scalarised on llvmpipe), interpolation weights computed once per pixel.
@compute @workgroup_size(8, 8)
fn upsample2x(@builtin(global_invocation_id) gid: vec3<u32>) {
    let ox = gid.x;
    let oy = gid.y;
    let img = gid.z;
    if (ox >= rs.ow || oy >= rs.oh) { return; }
    let ly = lerp_axis_clamp((f32(oy) + 0.5) * 0.5 - 0.5, rs.ih);
    let lx = lerp_axis_clamp((f32(ox) + 0.5) * 0.5 - 0.5, rs.iw);
    let b00 = ((img * rs.ih + u32(ly.x)) * rs.iw + u32(lx.x)) * rs.in_cs + rs.in_co;
    let b01 = ((img * rs.ih + u32(ly.x)) * rs.iw + u32(lx.y)) * rs.in_cs + rs.in_co;
    let b10 = ((img * rs.ih + u32(ly.y)) * rs.iw + u32(lx.x)) * rs.in_cs + rs.in_co;
    let b11 = ((img * rs.ih + u32(ly.y)) * rs.iw + u32(lx.y)) * rs.in_cs + rs.in_co;
    let ob = ((img * rs.oh + oy) * rs.ow + ox) * rs.out_cs + rs.out_co;
    if (V4 != 0u) {
        for (var c4 = 0u; c4 < rs.c / 4u; c4++) {
            let top = mix(rs_x[(b00 >> 2u) + c4], rs_x[(b01 >> 2u) + c4], lx.z);
            let bot = mix(rs_x[(b10 >> 2u) + c4], rs_x[(b11 >> 2u) + c4], lx.z);
            rs_y[(ob >> 2u) + c4] = mix(top, bot, ly.z);
        }
        return;
    }
    for (var c = 0u; c < rs.c; c++) {
        let top = mix(xs(b00 + c), xs(b01 + c), lx.z);
        let bot = mix(xs(b10 + c), xs(b11 + c), lx.z);
        ys(ob + c, mix(top, bot, ly.z));
    }
}

@compute @workgroup_size(8, 8)
fn downsample2x(@builtin(global_invocation_id) gid: vec3<u32>) {
    let ox = gid.x;
    let oy = gid.y;
    let img = gid.z;
    if (ox >= rs.ow || oy >= rs.oh) { return; }
    let b00 = ((img * rs.ih + 2u * oy) * rs.iw + 2u * ox) * rs.in_cs + rs.in_co;
    let b10 = b00 + rs.iw * rs.in_cs;
    let ob = ((img * rs.oh + oy) * rs.ow + ox) * rs.out_cs + rs.out_co;
    if (V4 != 0u) {
        let q00 = b00 >> 2u;
        let q01 = (b00 + rs.in_cs) >> 2u;
        let q10 = b10 >> 2u;
        let q11 = (b10 + rs.in_cs) >> 2u;
        for (var c4 = 0u; c4 < rs.c / 4u; c4++) {
            let s = rs_x[q00 + c4] + rs_x[q01 + c4] + rs_x[q10 + c4] + rs_x[q11 + c4];
            rs_y[(ob >> 2u) + c4] = 0.25 * s;
        }
        return;
    }
    for (var c = 0u; c < rs.c; c++) {
        let s = xs(b00 + c) + xs(b00 + rs.in_cs + c) + xs(b10 + c) + xs(b10 + rs.in_cs + c);
        ys(ob + c, 0.25 * s);
    }
}
