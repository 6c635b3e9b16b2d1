// plan_sample.wgsl: the planner's trajectory sampler. One invocation per trajectory writes ten
// states [x, y, heading, curvature, speed, accel] (0.5 s apart, ego frame of t0) to
// ps_traj[i * 60 ..]. Index 0 is the safe stop; 1 .. n_lattice-1 are route-relative lattice
// samples (quintic lateral offset x jerk-limited speed profile); the rest are clothoid +
// constant-acceleration samples. The CPU reference is `plan::sampler::sample_cpu`; keep the
// arithmetic in the same order.

struct SampleParams {
    n: u32,
    seed: u32,
    n_lattice: u32,
    n_off: u32,
    n_te: u32,
    n_lon: u32,
    route_n: u32,
    pad0: u32,
    route_s0: f32,
    route_ds: f32,
    d0: f32,
    dpsi: f32,
    v0: f32,
    a0: f32,
    k0: f32,
    v_max: f32,
    a_min: f32,
    a_max: f32,
    j_max: f32,
    kappa_max: f32,
    a_lat_max: f32,
    stop_decel: f32,
    lat_kappa: f32,
    kv_gain: f32,
    ego_x: f32,
    ego_y: f32,
    ego_h: f32,
    clo_a_min: f32,
    clo_a_max: f32,
    clo_t_min: f32,
    clo_t_max: f32,
    lane_width: f32,
}

// ctx layout (see plan::CTX_*): route points (x, y, heading, curvature) x 128, then lateral end
// offsets [8], end times [4], longitudinal profiles (target speed, accel magnitude) x 16.
const CTX_ROUTE: u32 = 0u;
const CTX_OFFS: u32 = 512u;
const CTX_TE: u32 = 520u;
const CTX_LON: u32 = 524u;
const SUBSTEPS: u32 = 50u;
const SUB_DT: f32 = 0.1;

@group(0) @binding(0) var<uniform> sp: SampleParams;
@group(0) @binding(1) var<storage, read_write> ps_ctx: array<f32>;
@group(0) @binding(2) var<storage, read_write> ps_traj: array<f32>;

fn pcg_hash(v: u32) -> u32 {
    let s = v * 747796405u + 2891336453u;
    let w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

// Uniform in [0, 1) from (seed, sample, draw); bit-identical to `sampler::rand01`.
fn rand01(i: u32, k: u32) -> f32 {
    return f32(pcg_hash(sp.seed ^ pcg_hash(i * 16u + k)) >> 8u) / 16777216.0;
}

fn put_state(i: u32, k: u32, x: f32, y: f32, h: f32, kap: f32, v: f32, a: f32) {
    let b = i * 60u + k * 6u;
    ps_traj[b] = x;
    ps_traj[b + 1u] = y;
    ps_traj[b + 2u] = h;
    ps_traj[b + 3u] = kap;
    ps_traj[b + 4u] = v;
    ps_traj[b + 5u] = a;
}

// One substep of the jerk-limited speed tracker: returns (v_new, a_applied).
fn lon_step(v: f32, a: f32, v_t: f32, a_m: f32) -> vec2<f32> {
    let a_des = clamp(sp.kv_gain * (v_t - v), max(-a_m, sp.a_min), min(a_m, sp.a_max));
    let jd = sp.j_max * SUB_DT;
    let a1 = a + clamp(a_des - a, -jd, jd);
    let vn = clamp(v + a1 * SUB_DT, 0.0, sp.v_max);
    return vec2<f32>(vn, (vn - v) / SUB_DT);
}

fn lattice(i: u32) {
    var d_t = 0.0;
    var t_e = ps_ctx[CTX_TE];
    var v_t = 0.0;
    var a_m = sp.stop_decel;
    if (i > 0u) {
        let j = i - 1u;
        let n_combo = sp.n_off * sp.n_te * sp.n_lon;
        let c = j % n_combo;
        let rep = j / n_combo;
        let il = c % sp.n_lon;
        let io = (c / sp.n_lon) % sp.n_off;
        let it = c / (sp.n_lon * sp.n_off);
        d_t = ps_ctx[CTX_OFFS + io];
        t_e = ps_ctx[CTX_TE + it];
        v_t = ps_ctx[CTX_LON + 2u * il];
        a_m = ps_ctx[CTX_LON + 2u * il + 1u];
        if (rep > 0u) {
            // Jittered copies fill N beyond the exact grid (the exact grid comes first).
            d_t = d_t + (rand01(i, 0u) - 0.5) * 0.6 * sp.lane_width;
            t_e = t_e * (0.75 + 0.5 * rand01(i, 1u));
            v_t = v_t + (rand01(i, 2u) - 0.5) * 3.0;
            a_m = a_m * (0.75 + 0.5 * rand01(i, 3u));
        }
        v_t = clamp(v_t, 0.0, sp.v_max);
    }
    // Lateral quintic in arc length over l_e metres, zero slope/curvature at the end; long
    // enough that its peak curvature 5.77 |dd| / l_e^2 stays under lat_kappa.
    let dd = abs(d_t - sp.d0);
    let l_e = max(max(sp.v0, 2.0) * t_e, sqrt(5.7735 * dd / sp.lat_kappa));
    let q1 = tan(clamp(sp.dpsi, -0.5, 0.5)) * l_e;
    let qa = d_t - sp.d0 - q1;
    let qb = -q1;
    let q3 = 10.0 * qa - 4.0 * qb;
    let q4 = -15.0 * qa + 7.0 * qb;
    let q5 = 6.0 * qa - 3.0 * qb;
    var v = sp.v0;
    var a = sp.a0;
    var s = 0.0;
    for (var st = 1u; st <= SUBSTEPS; st++) {
        let r = lon_step(v, a, v_t, a_m);
        s = s + 0.5 * (v + r.x) * SUB_DT;
        v = r.x;
        a = r.y;
        if (st % 5u == 0u) {
            let u = min(s / l_e, 1.0);
            let u2 = u * u;
            let d = sp.d0 + q1 * u + q3 * u2 * u + q4 * u2 * u2 + q5 * u2 * u2 * u;
            let d1 = (q1 + 3.0 * q3 * u2 + 4.0 * q4 * u2 * u + 5.0 * q5 * u2 * u2) / l_e;
            let d2 = (6.0 * q3 * u + 12.0 * q4 * u2 + 20.0 * q5 * u2 * u) / (l_e * l_e);
            let rs = (s - sp.route_s0) / sp.route_ds;
            let idx = u32(clamp(floor(rs), 0.0, f32(sp.route_n - 2u)));
            let f = rs - f32(idx);
            let fc = clamp(f, 0.0, 1.0);
            let b0 = CTX_ROUTE + 4u * idx;
            let px = mix(ps_ctx[b0], ps_ctx[b0 + 4u], f);
            let py = mix(ps_ctx[b0 + 1u], ps_ctx[b0 + 5u], f);
            let th = mix(ps_ctx[b0 + 2u], ps_ctx[b0 + 6u], fc);
            let kr = mix(ps_ctx[b0 + 3u], ps_ctx[b0 + 7u], fc);
            let g = 1.0 + d1 * d1;
            put_state(i, st / 5u - 1u, px - d * sin(th), py + d * cos(th), th + atan(d1),
                      kr + d2 / (g * sqrt(g)), v, a);
        }
    }
}

fn clothoid(i: u32) {
    // Curvature ramps linearly in time from k0 to k_t over t_r, then holds (a clothoid at
    // constant speed); acceleration ramps to a_c under the jerk limit, speed in [0, v_max].
    let k_lim = min(sp.kappa_max, sp.a_lat_max / max(sp.v0 * sp.v0, 1.0));
    let k0 = clamp(sp.k0, -sp.kappa_max, sp.kappa_max);
    let k_t = (2.0 * rand01(i, 0u) - 1.0) * k_lim;
    let t_r = mix(sp.clo_t_min, sp.clo_t_max, rand01(i, 1u));
    let a_c = mix(sp.clo_a_min, sp.clo_a_max, rand01(i, 2u));
    var x = sp.ego_x;
    var y = sp.ego_y;
    var h = sp.ego_h;
    var v = sp.v0;
    var a = sp.a0;
    for (var st = 1u; st <= SUBSTEPS; st++) {
        let t = f32(st) * SUB_DT;
        let km = k0 + (k_t - k0) * min((t - 0.5 * SUB_DT) / t_r, 1.0);
        let jd = sp.j_max * SUB_DT;
        let a1 = a + clamp(a_c - a, -jd, jd);
        let vn = clamp(v + a1 * SUB_DT, 0.0, sp.v_max);
        let vm = 0.5 * (v + vn);
        let hm = h + 0.5 * vm * km * SUB_DT;
        x = x + vm * cos(hm) * SUB_DT;
        y = y + vm * sin(hm) * SUB_DT;
        h = h + vm * km * SUB_DT;
        a = (vn - v) / SUB_DT;
        v = vn;
        if (st % 5u == 0u) {
            let kt = k0 + (k_t - k0) * min(t / t_r, 1.0);
            put_state(i, st / 5u - 1u, x, y, h, kt, v, a);
        }
    }
}

@compute @workgroup_size(64)
fn plan_sample(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= sp.n) { return; }
    if (i < sp.n_lattice) {
        lattice(i);
    } else {
        clothoid(i);
    }
}
