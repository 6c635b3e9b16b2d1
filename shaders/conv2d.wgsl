// conv2d.wgsl: direct 2-D convolution on channels-last (NHWC) tensors with fused bias (BN folded
// at load), activation and optional residual add: y = act(conv(x, w) + b) [+ res].
// Input/output/residual are channel views (stride = total channels, offset = first channel), so
// a concat is two convs writing at different offsets.
//
// `conv2d` (dense, any groups): each invocation computes TP consecutive output pixels of one row
// x TC4 vec4 output channels of one group: the register tile that llvmpipe needs (see
// shared/notes/lavapipe-kernels.md). Weights are repacked [g][ky][kx][ci][cout_g4] (vec4,
// zero-padded), bias [g][cout_g4].
// `conv2d_dw` (depthwise, groups = C): TP pixels x TC4 vec4 channels; weights [ky][kx][C4].

struct ConvParams {
    n: u32,
    ih: u32,
    iw: u32,
    in_cs: u32,
    in_co: u32,
    oh: u32,
    ow: u32,
    out_cs: u32,
    out_co: u32,
    res_cs: u32,
    res_co: u32,
    cin_g: u32,
    cout_g: u32,
    cout_g4: u32,
    groups: u32,
    pad_y: u32,
    pad_x: u32,
    tiles_w: u32,
    cblocks: u32,
    pad0: u32,
}

override TP: u32 = 8u;
override TC4: u32 = 2u;
override KH: u32 = 3u;
override KW: u32 = 3u;
override STRIDE: u32 = 1u;
override DIL: u32 = 1u;
override ACT: u32 = 0u;
override RES: u32 = 0u;
override WG: u32 = 8u;

const MAX_TP: u32 = 16u;
const MAX_TC4: u32 = 8u;
const MAX_ACC: u32 = 64u;

@group(0) @binding(0) var<uniform> p: ConvParams;
@group(0) @binding(1) var<storage, read_write> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> wt: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<storage, read_write> res: array<f32>;

fn store_tile(img: u32, oy: u32, ox: u32, cbase: u32, cvalid: u32, v_in: vec4<f32>) {
    let pix = (img * p.oh + oy) * p.ow + ox;
    var v = v_in;
    if (RES != 0u) {
        let rb = pix * p.res_cs + p.res_co + cbase;
        for (var k = 0u; k < 4u; k++) {
            if (k < cvalid) { v[k] += res[rb + k]; }
        }
    }
    let ob = pix * p.out_cs + p.out_co + cbase;
    for (var k = 0u; k < 4u; k++) {
        if (k < cvalid) { y[ob + k] = v[k]; }
    }
}

@compute @workgroup_size(WG)
fn conv2d(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let t = gid.x;
    if (t >= p.n * p.oh * p.tiles_w) { return; }
    let tile = t % p.tiles_w;
    let row = t / p.tiles_w;
    let oy = row % p.oh;
    let img = row / p.oh;
    let ox0 = tile * TP;
    let g = wid.z / p.cblocks;
    let cb = wid.z % p.cblocks;

    var acc: array<vec4<f32>, MAX_ACC>;
    for (var i = 0u; i < TP * TC4; i++) { acc[i] = vec4<f32>(0.0); }

    let iy0 = i32(oy * STRIDE) - i32(p.pad_y);
    let cin_off = p.in_co + g * p.cin_g;
    for (var ky = 0u; ky < KH; ky++) {
        let iy = iy0 + i32(ky * DIL);
        if (iy < 0 || iy >= i32(p.ih)) { continue; }
        let rowbase = (img * p.ih + u32(iy)) * p.iw;
        for (var kx = 0u; kx < KW; kx++) {
            var xb: array<u32, MAX_TP>;
            var xok: array<bool, MAX_TP>;
            for (var pp = 0u; pp < TP; pp++) {
                let ix = i32((ox0 + pp) * STRIDE + kx * DIL) - i32(p.pad_x);
                let ok = ix >= 0 && ix < i32(p.iw);
                xok[pp] = ok;
                xb[pp] = select(0u, (rowbase + u32(ix)) * p.in_cs + cin_off, ok);
            }
            let wb = ((g * KH + ky) * KW + kx) * p.cin_g * p.cout_g4 + cb * TC4;
            for (var ci = 0u; ci < p.cin_g; ci++) {
                var wv: array<vec4<f32>, MAX_TC4>;
                let wrow = wb + ci * p.cout_g4;
                for (var j = 0u; j < TC4; j++) { wv[j] = wt[wrow + j]; }
                for (var pp = 0u; pp < TP; pp++) {
                    let xv = vec4<f32>(select(0.0, x[xb[pp] + ci], xok[pp]));
                    for (var j = 0u; j < TC4; j++) {
                        acc[pp * TC4 + j] = fma(xv, wv[j], acc[pp * TC4 + j]);
                    }
                }
            }
        }
    }

    for (var j = 0u; j < TC4; j++) {
        let c4 = cb * TC4 + j;
        let c0 = c4 * 4u;
        if (c0 >= p.cout_g) { break; }
        let cvalid = min(4u, p.cout_g - c0);
        let b = bias[g * p.cout_g4 + c4];
        for (var pp = 0u; pp < TP; pp++) {
            let ox = ox0 + pp;
            if (ox >= p.ow) { break; }
            store_tile(img, oy, ox, g * p.cout_g + c0, cvalid, activate4(acc[pp * TC4 + j] + b, ACT));
        }
    }
}

@compute @workgroup_size(WG)
fn conv2d_dw(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let t = gid.x;
    if (t >= p.n * p.oh * p.tiles_w) { return; }
    let tile = t % p.tiles_w;
    let row = t / p.tiles_w;
    let oy = row % p.oh;
    let img = row / p.oh;
    let ox0 = tile * TP;
    // Depthwise: groups = channels; cout_g4 holds the total vec4 channel count.
    let c = p.groups;

    var acc: array<vec4<f32>, MAX_ACC>;
    for (var i = 0u; i < TP * TC4; i++) { acc[i] = vec4<f32>(0.0); }
    let iy0 = i32(oy * STRIDE) - i32(p.pad_y);
    for (var ky = 0u; ky < KH; ky++) {
        let iy = iy0 + i32(ky * DIL);
        if (iy < 0 || iy >= i32(p.ih)) { continue; }
        let rowbase = (img * p.ih + u32(iy)) * p.iw;
        for (var kx = 0u; kx < KW; kx++) {
            let wb = (ky * KW + kx) * p.cout_g4 + wid.z * TC4;
            for (var pp = 0u; pp < TP; pp++) {
                let ix = i32((ox0 + pp) * STRIDE + kx * DIL) - i32(p.pad_x);
                if (ix < 0 || ix >= i32(p.iw)) { continue; }
                let xb = (rowbase + u32(ix)) * p.in_cs + p.in_co;
                for (var j = 0u; j < TC4; j++) {
                    let c0 = (wid.z * TC4 + j) * 4u;
                    var xv = vec4<f32>(0.0);
                    for (var k = 0u; k < 4u; k++) {
                        if (c0 + k < c) { xv[k] = x[xb + c0 + k]; }
                    }
                    acc[pp * TC4 + j] = fma(xv, wt[wb + j], acc[pp * TC4 + j]);
                }
            }
        }
    }
    for (var j = 0u; j < TC4; j++) {
        let c4 = wid.z * TC4 + j;
        let c0 = c4 * 4u;
        if (c0 >= c) { break; }
        let cvalid = min(4u, c - c0);
        let b = bias[c4];
        for (var pp = 0u; pp < TP; pp++) {
            let ox = ox0 + pp;
            if (ox >= p.ow) { break; }
            store_tile(img, oy, ox, c0, cvalid, activate4(acc[pp * TC4 + j] + b, ACT));
        }
    }
}
