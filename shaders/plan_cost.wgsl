// plan_cost.wgsl: the planner's learned cost, one trajectory per invocation: the map term read
// bilinearly from the packed maps (map_pack.wgsl) at FP_LONG x FP_LAT points over the
// heading-rotated ego box (step k against map k), the route, lane-change and comfort terms, and
// a feasibility check. Footprint counts are override constants so that the point loops unroll.
// The storage loads live in the variant file after this one (plan_cost_u32.wgsl, or
// plan_cost_u64.wgsl where the adapter has SHADER_INT64: `traj4`, `map_words`). CPU reference:
// `plan::cost::evaluate`; keep the arithmetic in the same order.
//
// What it costs on llvmpipe, where every 32-bit component of a storage access is a scalar loop
// over the lanes: a uniform-buffer read with a per-lane index is a gather without that loop,
// so the route (read twice per state) comes from the params uniform there (ROUTE_UNIFORM;
// GPUs keep it in storage, where divergent uniform reads serialise); one bilinear read is one
// 24-byte entry; the trajectory is read as 15 vec4 and the costs written as 3 vec4.
// `store_costs` is also the variant file's.

override FP_LONG: u32 = 3u;
override FP_LAT: u32 = 2u;
// 1: the route points come from `cp.route` (software adapters), 0: from `pc_route` (storage).
override ROUTE_UNIFORM: u32 = 0u;

struct CostParams {
    n: u32,
    t_maps: u32,
    rows: u32,
    cols: u32,
    route_n: u32,
    pad_u0: u32,
    pad_u1: u32,
    pad_u2: u32,
    x_max: f32,
    y_max: f32,
    cell: f32,
    fp_len: f32,
    fp_wid: f32,
    fp_off: f32,
    route_s0: f32,
    route_ds: f32,
    goal_x: f32,
    goal_y: f32,
    lane_width: f32,
    d0: f32,
    w_veh: f32,
    w_ped: f32,
    w_nd: f32,
    w_route: f32,
    w_lane: f32,
    w_lon: f32,
    w_lat: f32,
    w_jerk: f32,
    w_curv: f32,
    thr_lon: f32,
    thr_lat: f32,
    thr_jerk: f32,
    thr_curv: f32,
    a0: f32,
    kappa_max: f32,
    a_min: f32,
    a_max: f32,
    v_max: f32,
    p_block: f32,
    ego_x: f32,
    ego_y: f32,
    pad0: f32,
    pad1: f32,
    pad2: f32,
    // The resampled route (x, y, heading, curvature) per point, the same as ctx[0..512]; read
    // when ROUTE_UNIFORM is 1.
    route: array<vec4<f32>, 128>,
}

const COST_STRIDE: u32 = 12u;
const KEY_INVALID: u32 = 0xffffffffu;

@group(0) @binding(0) var<uniform> cp: CostParams;
// Bindings 1 (pc_packed), 2 (pc_traj) and 4 (pc_costs) are declared by the variant file.
// ctx: route points (x, y, heading, curvature) first, then the sampler's tables.
@group(0) @binding(3) var<storage, read_write> pc_route: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> pc_keys: array<u32>;

fn non_finite(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7f800000u) == 0x7f800000u;
}

// The six words of one packed entry (map_pack.wgsl): the four taps' (p_vehicle, p_pedestrian)
// and the two rows' (1 - p_drivable) pairs.
struct MapWords {
    v: vec4<u32>,
    p: vec2<u32>,
}

// Bilinear read of packed map t at ego point (px, py), clamped to the edge cells outside the
// grid (no evidence there: neither a reward nor a penalty for leaving it). Clamping the cell
// coordinate to [0, n - 1] is the same as clamping each tap to the edge: at the clamp the far
// taps get weight 0 (and hold 0).
fn map_at(t: u32, px: f32, py: f32) -> vec3<f32> {
    let cc = clamp((cp.y_max - py) / cp.cell - 0.5, 0.0, f32(cp.cols - 1u));
    let rr = clamp((cp.x_max - px) / cp.cell - 0.5, 0.0, f32(cp.rows - 1u));
    let fc = floor(cc);
    let fr = floor(rr);
    let w = map_words((t * cp.rows + u32(fr)) * cp.cols + u32(fc));
    let n0 = unpack2x16unorm(w.p.x);
    let n1 = unpack2x16unorm(w.p.y);
    let top = mix(vec3<f32>(unpack2x16unorm(w.v.x), n0.x), vec3<f32>(unpack2x16unorm(w.v.y), n0.y),
        cc - fc);
    let bot = mix(vec3<f32>(unpack2x16unorm(w.v.z), n1.x), vec3<f32>(unpack2x16unorm(w.v.w), n1.y),
        cc - fc);
    return mix(top, bot, rr - fr);
}

fn route_point(idx: u32) -> vec4<f32> {
    if (ROUTE_UNIFORM != 0u) {
        return cp.route[idx];
    }
    return pc_route[idx];
}

// Arc length (.x) and signed lateral offset (.y) of (px, py) from the route: two Newton steps
// of the projection onto the 1 m polyline from the guess s.
fn route_project(px: f32, py: f32, s_in: f32) -> vec2<f32> {
    var s = s_in;
    var d = 0.0;
    let last = f32(cp.route_n - 2u);
    for (var it = 0u; it < 2u; it++) {
        let rs = (s - cp.route_s0) / cp.route_ds;
        let idx = u32(clamp(floor(rs), 0.0, last));
        let f = rs - f32(idx);
        let a = route_point(idx);
        let b = route_point(idx + 1u);
        let tx = (b.x - a.x) / cp.route_ds;
        let ty = (b.y - a.y) / cp.route_ds;
        let ex = px - (a.x + tx * f * cp.route_ds);
        let ey = py - (a.y + ty * f * cp.route_ds);
        s = s + ex * tx + ey * ty;
        d = tx * ey - ty * ex;
    }
    return vec2<f32>(s, d);
}

@compute @workgroup_size(64)
fn plan_cost(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= cp.n) { return; }
    let base = i * 15u;
    var acc = vec3<f32>(0.0);
    var pmax = 0.0;
    var f_lon = 0.0;
    var f_lat = 0.0;
    var f_jerk = 0.0;
    var f_curv = 0.0;
    var feasible = true;
    var a_prev = cp.a0;
    var s_guess = 0.0;
    var lane_prev = round(cp.d0 / cp.lane_width);
    var lanes = 0.0;
    let inv_pts = 1.0 / f32(FP_LONG * FP_LAT);
    var px_prev = cp.ego_x;
    var py_prev = cp.ego_y;
    // Ten states of six floats = 15 vec4: states 2 k2 and 2 k2 + 1 are vec4s 3 k2 .. 3 k2 + 2.
    for (var k2 = 0u; k2 < 5u; k2++) {
      let q0 = traj4(base + 3u * k2);
      let q1 = traj4(base + 3u * k2 + 1u);
      let q2 = traj4(base + 3u * k2 + 2u);
      for (var kk = 0u; kk < 2u; kk++) {
        let k = 2u * k2 + kk;
        let odd = kk == 1u;
        let x = select(q0.x, q1.z, odd);
        let y = select(q0.y, q1.w, odd);
        let h = select(q0.z, q2.x, odd);
        let kap = select(q0.w, q2.y, odd);
        let v = select(q1.x, q2.z, odd);
        let a = select(q1.y, q2.w, odd);
        let ch = cos(h);
        let sh = sin(h);
        var m = vec3<f32>(0.0);
        for (var il = 0u; il < FP_LONG; il++) {
            let lx = cp.fp_off + ((f32(il) + 0.5) / f32(FP_LONG) - 0.5) * cp.fp_len;
            for (var iw = 0u; iw < FP_LAT; iw++) {
                let ly = ((f32(iw) + 0.5) / f32(FP_LAT) - 0.5) * cp.fp_wid;
                let v3 = map_at(k + 1u, x + ch * lx - sh * ly, y + sh * lx + ch * ly);
                m = m + v3;
                pmax = max(pmax, max(v3.x, v3.y));
            }
        }
        acc = acc + m * inv_pts;
        f_lon = f_lon + max(abs(a) - cp.thr_lon, 0.0);
        f_lat = f_lat + max(abs(v * v * kap) - cp.thr_lat, 0.0);
        f_jerk = f_jerk + max(abs(a - a_prev) * 2.0 - cp.thr_jerk, 0.0);
        f_curv = f_curv + max(abs(kap) - cp.thr_curv, 0.0);
        a_prev = a;
        // Guess: the last projection advanced by the chord to this state.
        let pr = route_project(x, y, s_guess + length(vec2<f32>(x - px_prev, y - py_prev)));
        px_prev = x;
        py_prev = y;
        s_guess = pr.x;
        let lane = round(pr.y / cp.lane_width);
        lanes = lanes + abs(lane - lane_prev);
        lane_prev = lane;
        let ok = abs(kap) <= cp.kappa_max * 1.02 + 1e-3 && a >= cp.a_min - 0.05
            && a <= cp.a_max + 0.05 && v >= 0.0 && v <= cp.v_max + 0.05
            && !non_finite(x) && !non_finite(y) && !non_finite(h);
        feasible = feasible && ok;
      }
    }
    // The end point (state 9: x, y in components z, w of vec4 13).
    let qe = traj4(base + 13u);
    let ex = qe.z - cp.goal_x;
    let ey = qe.w - cp.goal_y;
    let t_veh = cp.w_veh * acc.x;
    let t_ped = cp.w_ped * acc.y;
    let t_nd = cp.w_nd * acc.z;
    let t_route = cp.w_route * sqrt(ex * ex + ey * ey);
    let t_lane = cp.w_lane * lanes;
    let t_lon = cp.w_lon * f_lon;
    let t_lat = cp.w_lat * f_lat;
    let t_jerk = cp.w_jerk * f_jerk;
    let t_curv = cp.w_curv * f_curv;
    let total = t_veh + t_ped + t_nd + t_route + t_lane + t_lon + t_lat + t_jerk + t_curv;
    store_costs(i, vec4<f32>(total, t_veh, t_ped, t_nd), vec4<f32>(t_route, t_lane, t_lon, t_lat),
        vec4<f32>(t_jerk, t_curv, pmax, select(0.0, 1.0, feasible)));
    // Order-preserving u32 of the total (negative floats flip all bits), so that the argmin is
    // an integer (key, index) minimum; infeasible or non-finite samples never win.
    let bits = bitcast<u32>(total);
    var key = select(bits | 0x80000000u, ~bits, (bits & 0x80000000u) != 0u);
    if (!feasible || non_finite(total)) { key = KEY_INVALID; }
    pc_keys[i] = key;
}
