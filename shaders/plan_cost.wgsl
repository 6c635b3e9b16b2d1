// plan_cost.wgsl: the planner's learned cost. `plan_maps` packs the eleven maps
// [11, H, W, 8] (pairs (p_class, p_not) for drivable, lane divider, vehicle, pedestrian) into one
// vec4 per cell (p_vehicle, p_pedestrian, 1 - p_drivable, 0) and counts non-finite values per
// workgroup; `plan_cost` scores one trajectory per invocation: the map term read bilinearly at
// footprint points over the heading-rotated ego box (step k against map k), the route, lane
// change and comfort terms, and a feasibility check. CPU reference: `plan::cost::evaluate`.

struct CostParams {
    n: u32,
    n_long: u32,
    n_lat: u32,
    t_maps: u32,
    rows: u32,
    cols: u32,
    route_n: u32,
    prep_n: u32,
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
    pad0: f32,
}

const COST_STRIDE: u32 = 12u;
const KEY_INVALID: u32 = 0xffffffffu;

@group(0) @binding(0) var<uniform> cp: CostParams;
// binding 1: packed maps (both entry points).
@group(0) @binding(1) var<storage, read_write> pc_packed: array<vec4<f32>>;
// binding 2: raw maps in plan_maps, trajectories [N, 60] in plan_cost.
@group(0) @binding(2) var<storage, read_write> pc_b2: array<f32>;
// binding 3: per-workgroup non-finite counts in plan_maps, the ctx tensor in plan_cost.
@group(0) @binding(3) var<storage, read_write> pc_b3: array<f32>;
@group(0) @binding(4) var<storage, read_write> pc_costs: array<f32>;
@group(0) @binding(5) var<storage, read_write> pc_keys: array<u32>;

var<workgroup> pm_bad: atomic<u32>;

fn non_finite(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7f800000u) == 0x7f800000u;
}

@compute @workgroup_size(256)
fn plan_maps(@builtin(global_invocation_id) gid: vec3<u32>,
             @builtin(local_invocation_index) lid: u32,
             @builtin(workgroup_id) wid: vec3<u32>) {
    if (lid == 0u) { atomicStore(&pm_bad, 0u); }
    workgroupBarrier();
    let i = gid.x;
    if (i < cp.prep_n) {
        let b = i * 8u;
        var bad = 0u;
        for (var c = 0u; c < 8u; c++) {
            if (non_finite(pc_b2[b + c])) { bad = bad + 1u; }
        }
        if (bad > 0u) { atomicAdd(&pm_bad, bad); }
        pc_packed[i] = vec4<f32>(pc_b2[b + 4u], pc_b2[b + 6u], 1.0 - pc_b2[b], 0.0);
    }
    workgroupBarrier();
    if (lid == 0u) { pc_b3[wid.x] = f32(atomicLoad(&pm_bad)); }
}

// Bilinear read of packed map t at ego point (px, py), clamped to the edge cells outside the
// grid (no evidence there: neither a reward nor a penalty for leaving it).
fn map_at(t: u32, px: f32, py: f32) -> vec4<f32> {
    let cc = (cp.y_max - py) / cp.cell - 0.5;
    let rr = (cp.x_max - px) / cp.cell - 0.5;
    let fc = floor(cc);
    let fr = floor(rr);
    let tc = cc - fc;
    let tr = rr - fr;
    let c0 = u32(clamp(fc, 0.0, f32(cp.cols - 1u)));
    let c1 = u32(clamp(fc + 1.0, 0.0, f32(cp.cols - 1u)));
    let r0 = u32(clamp(fr, 0.0, f32(cp.rows - 1u)));
    let r1 = u32(clamp(fr + 1.0, 0.0, f32(cp.rows - 1u)));
    let base = t * cp.rows * cp.cols;
    let m00 = pc_packed[base + r0 * cp.cols + c0];
    let m01 = pc_packed[base + r0 * cp.cols + c1];
    let m10 = pc_packed[base + r1 * cp.cols + c0];
    let m11 = pc_packed[base + r1 * cp.cols + c1];
    return mix(mix(m00, m01, tc), mix(m10, m11, tc), tr);
}

// Lateral offset of (px, py) from the route: three Newton steps of the arc-length projection
// starting at s (returned as .x, offset as .y).
fn route_project(px: f32, py: f32, s_in: f32) -> vec2<f32> {
    var s = s_in;
    var d = 0.0;
    let last = f32(cp.route_n - 2u);
    for (var it = 0u; it < 3u; it++) {
        let rs = (s - cp.route_s0) / cp.route_ds;
        let idx = u32(clamp(floor(rs), 0.0, last));
        let f = rs - f32(idx);
        let b0 = 4u * idx;
        let ax = pc_b3[b0];
        let ay = pc_b3[b0 + 1u];
        let tx = (pc_b3[b0 + 4u] - ax) / cp.route_ds;
        let ty = (pc_b3[b0 + 5u] - ay) / cp.route_ds;
        let ex = px - (ax + tx * f * cp.route_ds);
        let ey = py - (ay + ty * f * cp.route_ds);
        s = s + ex * tx + ey * ty;
        d = tx * ey - ty * ex;
    }
    return vec2<f32>(s, d);
}

@compute @workgroup_size(64)
fn plan_cost(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 64u;
    if (i >= cp.n) { return; }
    let base = i * 60u;
    var acc = vec4<f32>(0.0);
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
    let inv_pts = 1.0 / f32(cp.n_long * cp.n_lat);
    for (var k = 0u; k < 10u; k++) {
        let b = base + 6u * k;
        let x = pc_b2[b];
        let y = pc_b2[b + 1u];
        let h = pc_b2[b + 2u];
        let kap = pc_b2[b + 3u];
        let v = pc_b2[b + 4u];
        let a = pc_b2[b + 5u];
        let ch = cos(h);
        let sh = sin(h);
        var m = vec4<f32>(0.0);
        for (var il = 0u; il < cp.n_long; il++) {
            let lx = cp.fp_off + ((f32(il) + 0.5) / f32(cp.n_long) - 0.5) * cp.fp_len;
            for (var iw = 0u; iw < cp.n_lat; iw++) {
                let ly = ((f32(iw) + 0.5) / f32(cp.n_lat) - 0.5) * cp.fp_wid;
                let v4 = map_at(k + 1u, x + ch * lx - sh * ly, y + sh * lx + ch * ly);
                m = m + v4;
                pmax = max(pmax, max(v4.x, v4.y));
            }
        }
        acc = acc + m * inv_pts;
        f_lon = f_lon + max(abs(a) - cp.thr_lon, 0.0);
        f_lat = f_lat + max(abs(v * v * kap) - cp.thr_lat, 0.0);
        f_jerk = f_jerk + max(abs(a - a_prev) * 2.0 - cp.thr_jerk, 0.0);
        f_curv = f_curv + max(abs(kap) - cp.thr_curv, 0.0);
        a_prev = a;
        let pr = route_project(x, y, s_guess);
        s_guess = pr.x;
        let lane = round(pr.y / cp.lane_width);
        lanes = lanes + abs(lane - lane_prev);
        lane_prev = lane;
        let ok = abs(kap) <= cp.kappa_max * 1.02 + 1e-3 && a >= cp.a_min - 0.05
            && a <= cp.a_max + 0.05 && v >= 0.0 && v <= cp.v_max + 0.05
            && !non_finite(x) && !non_finite(y) && !non_finite(h);
        feasible = feasible && ok;
    }
    let bl = base + 54u;
    let ex = pc_b2[bl] - cp.goal_x;
    let ey = pc_b2[bl + 1u] - cp.goal_y;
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
    let o = i * COST_STRIDE;
    pc_costs[o] = total;
    pc_costs[o + 1u] = t_veh;
    pc_costs[o + 2u] = t_ped;
    pc_costs[o + 3u] = t_nd;
    pc_costs[o + 4u] = t_route;
    pc_costs[o + 5u] = t_lane;
    pc_costs[o + 6u] = t_lon;
    pc_costs[o + 7u] = t_lat;
    pc_costs[o + 8u] = t_jerk;
    pc_costs[o + 9u] = t_curv;
    pc_costs[o + 10u] = pmax;
    pc_costs[o + 11u] = select(0.0, 1.0, feasible);
    // Order-preserving u32 of the total (negative floats flip all bits), so that the argmin is
    // an integer (key, index) minimum; infeasible or non-finite samples never win.
    let bits = bitcast<u32>(total);
    var key = select(bits | 0x80000000u, ~bits, (bits & 0x80000000u) != 0u);
    if (!feasible || non_finite(total)) { key = KEY_INVALID; }
    pc_keys[i] = key;
}
