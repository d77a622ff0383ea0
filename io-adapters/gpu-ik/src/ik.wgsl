// Batched multi-seed IK: one invocation of `solve` per (problem, seed), then
// one invocation of `choose` per problem (`probe_distance` is a test entry
// point: sphere-primitive distances only). The CPU fallback
// (`teleop_gpu_ik::cpu`) is a line-by-line transcription of this file;
// keep the two in step.
//
// Matrices are column-major (`m[col][row]`), as in WGSL. Every joint of the
// rt-core model moves about (or along) its own +z after its origin transform:
//   frame_{i+1} = frame_i * origin_i * Rz(q_i)   (or * Tz(q_i)).
//
// Residuals (all stacked into one Gauss-Newton system over the joints):
//   pose       e = [p - p_t; log(R R_t^T)]               (rotation rows through J_l^-1)
//   posture    sqrt(w_k) (q - q_rest), w_k = w_posture posture_decay^k at iteration k
//              (q_rest = the problem's reference)
//   collision  sqrt(w_collision) max(0, d_safe - d)      per (sphere, obstacle) pair
// with d_safe = margin + activation; joint limits are a hard box (clamping).

struct Params {
    n_problems: u32,
    n_seeds: u32,
    dof: u32,
    max_iters: u32,
    tol_p: f32,
    tol_r: f32,
    lambda0: f32,
    lambda_min: f32,
    lambda_max: f32,
    lambda_up: f32,
    lambda_down: f32,
    max_step: f32,
    n_spheres: u32,
    n_obstacles: u32,
    w_posture: f32,
    w_collision: f32,
    d_safe: f32,
    margin: f32,
    // Iterations per dispatch of `solve` (see there).
    chunk: u32,
    // The posture weight is multiplied by this after every iteration.
    posture_decay: f32,
}

// origin rotation columns c0..c2 (xyz), origin position (xyz; w = 1 for a
// prismatic joint, 0 for a revolute one), limits (x = lower, y = upper).
struct Joint {
    c0: vec4<f32>,
    c1: vec4<f32>,
    c2: vec4<f32>,
    pos: vec4<f32>,
    lim: vec4<f32>,
}

// A robot collision sphere: c = (centre in its frame, radius), info.x = frame.
struct RobotSphere {
    c: vec4<f32>,
    info: vec4<u32>,
}

struct Model {
    joints: array<Joint, 8>,
    tip: Joint,
    spheres: array<RobotSphere, 64>,
}

// An obstacle primitive, world frame. kind.x: 0 sphere (a = centre, a.w =
// radius), 1 capsule (a, b = axis ends, a.w = radius), 2 box (a = centre, b =
// half extents, c0..c2 = rotation columns), 3 half-space (a = normal, a.w =
// offset).
struct Obstacle {
    kind: vec4<u32>,
    a: vec4<f32>,
    b: vec4<f32>,
    c0: vec4<f32>,
    c1: vec4<f32>,
    c2: vec4<f32>,
}

struct Target {
    c0: vec4<f32>,
    c1: vec4<f32>,
    c2: vec4<f32>,
    pos: vec4<f32>,
}

// q[0..4] in q0, q[4..8] in q1.
struct Config {
    q0: vec4<f32>,
    q1: vec4<f32>,
}

// err = (position error m, rotation error rad, iterations, converged 0/1);
// ext = (clearance m, 1e30 when nothing is measured; lambda; done 0/1; posture weight).
// Between dispatches of `solve` this is the seed's state.
struct SeedResult {
    q0: vec4<f32>,
    q1: vec4<f32>,
    err: vec4<f32>,
    ext: vec4<f32>,
}

// info = (chosen seed, converged 0/1, converged seeds, iterations of all seeds).
struct Best {
    q0: vec4<f32>,
    q1: vec4<f32>,
    err: vec4<f32>,
    ext: vec4<f32>,
    info: vec4<u32>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> model: Model;
@group(0) @binding(2) var<storage, read> targets: array<Target>;
@group(0) @binding(3) var<storage, read> seeds: array<Config>;
@group(0) @binding(4) var<storage, read> refs: array<Config>;
@group(0) @binding(5) var<storage, read_write> results: array<SeedResult>;
@group(0) @binding(6) var<storage, read_write> best: array<Best>;
@group(0) @binding(7) var<storage, read> obstacles: array<Obstacle, 64>;

// Joint axes and origins (world), frames 0..dof of the last `fk` call.
var<private> axes: array<vec3<f32>, 8>;
var<private> origins: array<vec3<f32>, 8>;
var<private> frame_r: array<mat3x3<f32>, 9>;
var<private> frame_p: array<vec3<f32>, 9>;
// Gauss-Newton Hessian (lower triangle, row-major 8 x 8) and gradient.
var<private> hess: array<f32, 64>;
var<private> grad: array<f32, 8>;

struct Pose {
    r: mat3x3<f32>,
    p: vec3<f32>,
}

fn mat_of(c0: vec4<f32>, c1: vec4<f32>, c2: vec4<f32>) -> mat3x3<f32> {
    return mat3x3<f32>(c0.xyz, c1.xyz, c2.xyz);
}

fn mv(m: mat3x3<f32>, v: vec3<f32>) -> vec3<f32> {
    return m[0] * v.x + m[1] * v.y + m[2] * v.z;
}

fn mm(a: mat3x3<f32>, b: mat3x3<f32>) -> mat3x3<f32> {
    return mat3x3<f32>(mv(a, b[0]), mv(a, b[1]), mv(a, b[2]));
}

fn fk(q: array<f32, 8>) -> Pose {
    var qq = q;
    var r = mat3x3<f32>(vec3<f32>(1.0, 0.0, 0.0), vec3<f32>(0.0, 1.0, 0.0), vec3<f32>(0.0, 0.0, 1.0));
    var p = vec3<f32>(0.0, 0.0, 0.0);
    frame_r[0] = r;
    frame_p[0] = p;
    for (var i = 0u; i < params.dof; i = i + 1u) {
        let jt = model.joints[i];
        p = p + mv(r, jt.pos.xyz);
        r = mm(r, mat_of(jt.c0, jt.c1, jt.c2));
        if (jt.pos.w > 0.5) {
            p = p + r[2] * qq[i];
        } else {
            let c = cos(qq[i]);
            let s = sin(qq[i]);
            let a = r[0];
            let b = r[1];
            r = mat3x3<f32>(a * c + b * s, b * c - a * s, r[2]);
        }
        axes[i] = r[2];
        origins[i] = p;
        frame_r[i + 1u] = r;
        frame_p[i + 1u] = p;
    }
    let t = model.tip;
    return Pose(mm(r, mat_of(t.c0, t.c1, t.c2)), p + mv(r, t.pos.xyz));
}

// Unit quaternion (x, y, z, w), w >= 0, of a rotation (Shepperd).
fn quat_of(m: mat3x3<f32>) -> vec4<f32> {
    let tr = m[0][0] + m[1][1] + m[2][2];
    var q: vec4<f32>;
    if (tr > 0.0) {
        let s = sqrt(tr + 1.0) * 2.0;
        q = vec4<f32>((m[1][2] - m[2][1]) / s, (m[2][0] - m[0][2]) / s, (m[0][1] - m[1][0]) / s, 0.25 * s);
    } else if (m[0][0] > m[1][1] && m[0][0] > m[2][2]) {
        let s = sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]) * 2.0;
        q = vec4<f32>(0.25 * s, (m[1][0] + m[0][1]) / s, (m[2][0] + m[0][2]) / s, (m[1][2] - m[2][1]) / s);
    } else if (m[1][1] > m[2][2]) {
        let s = sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]) * 2.0;
        q = vec4<f32>((m[1][0] + m[0][1]) / s, 0.25 * s, (m[2][1] + m[1][2]) / s, (m[2][0] - m[0][2]) / s);
    } else {
        let s = sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]) * 2.0;
        q = vec4<f32>((m[2][0] + m[0][2]) / s, (m[2][1] + m[1][2]) / s, 0.25 * s, (m[0][1] - m[1][0]) / s);
    }
    if (q.w < 0.0) {
        q = -q;
    }
    return q;
}

// SO(3) logarithm (rotation vector), stable near 0 and near pi.
fn so3_log(m: mat3x3<f32>) -> vec3<f32> {
    let tr = m[0][0] + m[1][1] + m[2][2];
    let cos_t = clamp((tr - 1.0) * 0.5, -1.0, 1.0);
    let v = vec3<f32>(m[1][2] - m[2][1], m[2][0] - m[0][2], m[0][1] - m[1][0]);
    let sin_t = 0.5 * sqrt(dot(v, v));
    let theta = atan2(sin_t, cos_t);
    if (cos_t > -0.99) {
        var f = 0.5 * theta / sin_t;
        if (sin_t < 1e-6) {
            f = 0.5 + theta * theta / 12.0;
        }
        return v * f;
    }
    let q = quat_of(m);
    let qv = q.xyz;
    let n = sqrt(dot(qv, qv));
    if (n < 1e-30) {
        return vec3<f32>(0.0, 0.0, 0.0);
    }
    let angle = 2.0 * atan2(n, q.w);
    return qv * (angle / n);
}

// Inverse of the SO(3) left Jacobian at the rotation vector `phi`:
// I - [phi]x / 2 + (1 / theta^2 - cot(theta / 2) / (2 theta)) [phi]x^2.
fn jl_inv(phi: vec3<f32>) -> mat3x3<f32> {
    let t2 = dot(phi, phi);
    let theta = sqrt(t2);
    var c = 1.0 / 12.0 + t2 / 720.0;
    if (theta > 1e-2) {
        let h = 0.5 * theta;
        c = 1.0 / t2 - cos(h) / (2.0 * theta * sin(h));
    }
    let k = mat3x3<f32>(vec3<f32>(0.0, phi.z, -phi.y), vec3<f32>(-phi.z, 0.0, phi.x), vec3<f32>(phi.y, -phi.x, 0.0));
    let k2 = mm(k, k);
    let id = mat3x3<f32>(vec3<f32>(1.0, 0.0, 0.0), vec3<f32>(0.0, 1.0, 0.0), vec3<f32>(0.0, 0.0, 1.0));
    return mat3x3<f32>(
        id[0] - 0.5 * k[0] + c * k2[0],
        id[1] - 0.5 * k[1] + c * k2[1],
        id[2] - 0.5 * k[2] + c * k2[2],
    );
}

struct PoseError {
    ep: vec3<f32>,
    er: vec3<f32>,
}

fn pose_error(x: Pose, t: Target) -> PoseError {
    let rt = mat_of(t.c0, t.c1, t.c2);
    return PoseError(x.p - t.pos.xyz, so3_log(mm(x.r, transpose(rt))));
}

fn load_q(c: Config) -> array<f32, 8> {
    return array<f32, 8>(c.q0.x, c.q0.y, c.q0.z, c.q0.w, c.q1.x, c.q1.y, c.q1.z, c.q1.w);
}

// A unit vector perpendicular to the non-zero `v` (as rt-core's any_perpendicular).
fn any_perpendicular(v: vec3<f32>) -> vec3<f32> {
    let a = abs(v);
    var axis = vec3<f32>(0.0, 0.0, 1.0);
    if (a.x <= a.y && a.x <= a.z) {
        axis = vec3<f32>(1.0, 0.0, 0.0);
    } else if (a.y <= a.z) {
        axis = vec3<f32>(0.0, 1.0, 0.0);
    }
    let p = cross(v, axis);
    return p / sqrt(dot(p, p));
}

const GRADIENT_EPS: f32 = 1e-7;

// Signed distance (x) and unit gradient w.r.t. the centre (yzw) from the
// sphere (`c`, `radius`) to obstacle `o`: rt-core's geometry in f32.
fn sphere_distance(c: vec3<f32>, radius: f32, o: Obstacle) -> vec4<f32> {
    let kind = o.kind.x;
    if (kind == 0u) {
        let d = c - o.a.xyz;
        let len = sqrt(dot(d, d));
        var g = vec3<f32>(0.0, 0.0, 1.0);
        if (len > GRADIENT_EPS) {
            g = d / len;
        }
        return vec4<f32>(len - o.a.w - radius, g);
    }
    if (kind == 1u) {
        let ab = o.b.xyz - o.a.xyz;
        let ac = c - o.a.xyz;
        let ab2 = dot(ab, ab);
        var t = 0.0;
        if (ab2 > 0.0) {
            t = clamp(dot(ac, ab) / ab2, 0.0, 1.0);
        }
        let d = c - (o.a.xyz + ab * t);
        let len = sqrt(dot(d, d));
        var g = vec3<f32>(0.0, 0.0, 1.0);
        if (len > GRADIENT_EPS) {
            g = d / len;
        } else if (ab2 > GRADIENT_EPS * GRADIENT_EPS) {
            g = any_perpendicular(ab);
        }
        return vec4<f32>(len - o.a.w - radius, g);
    }
    if (kind == 2u) {
        let rot = mat_of(o.c0, o.c1, o.c2);
        let pb = transpose(rot) * (c - o.a.xyz);
        let h = o.b.xyz;
        let q = abs(pb) - h;
        let outside = max(q, vec3<f32>(0.0, 0.0, 0.0));
        let outside_len = sqrt(dot(outside, outside));
        let inside = min(max(q.x, max(q.y, q.z)), 0.0);
        let s = select(vec3<f32>(1.0, 1.0, 1.0), vec3<f32>(-1.0, -1.0, -1.0), pb < vec3<f32>(0.0, 0.0, 0.0));
        var gb: vec3<f32>;
        if (outside_len > GRADIENT_EPS) {
            gb = outside * s / outside_len;
        } else if (q.x >= q.y && q.x >= q.z) {
            gb = vec3<f32>(s.x, 0.0, 0.0);
        } else if (q.y >= q.z) {
            gb = vec3<f32>(0.0, s.y, 0.0);
        } else {
            gb = vec3<f32>(0.0, 0.0, s.z);
        }
        return vec4<f32>(outside_len + inside - radius, mv(rot, gb));
    }
    return vec4<f32>(dot(o.a.xyz, c) - o.a.w - radius, o.a.xyz);
}

// The collision cost at the frames of the last `fk` (tip at `tip_p`
// unused): sum of w_collision max(0, d_safe - d)^2 over the pairs measured
// (spheres on moving frames; the half-space not against frame 1, as in
// rt-core's solver). With `lin`, adds the Gauss-Newton terms to hess/grad.
// Returns (cost, clearance: the smallest distance measured, 1e30 if none).
fn collision(lin: bool) -> vec2<f32> {
    var clearance = 1e30;
    var cost = 0.0;
    for (var s = 0u; s < params.n_spheres; s = s + 1u) {
        let sp = model.spheres[s];
        let f = sp.info.x;
        if (f == 0u || f > params.dof) {
            continue;
        }
        let c = frame_p[f] + mv(frame_r[f], sp.c.xyz);
        for (var k = 0u; k < params.n_obstacles; k = k + 1u) {
            let o = obstacles[k];
            if (o.kind.x == 3u && f <= 1u) {
                continue;
            }
            let sd = sphere_distance(c, sp.c.w, o);
            clearance = min(clearance, sd.x);
            if (sd.x >= params.d_safe) {
                continue;
            }
            let r = params.d_safe - sd.x;
            cost = cost + params.w_collision * r * r;
            if (lin) {
                let u = sd.yzw;
                var a: array<f32, 8>;
                for (var j = 0u; j < f; j = j + 1u) {
                    if (model.joints[j].pos.w > 0.5) {
                        a[j] = dot(u, axes[j]);
                    } else {
                        a[j] = dot(u, cross(axes[j], c - origins[j]));
                    }
                }
                for (var i = 0u; i < f; i = i + 1u) {
                    grad[i] = grad[i] - params.w_collision * r * a[i];
                    for (var jj = 0u; jj <= i; jj = jj + 1u) {
                        hess[i * 8u + jj] = hess[i * 8u + jj] + params.w_collision * a[i] * a[jj];
                    }
                }
            }
        }
    }
    return vec2<f32>(cost, clearance);
}

fn posture_cost(q: array<f32, 8>, q_rest: array<f32, 8>, w: f32) -> f32 {
    var qq = q;
    var rr = q_rest;
    var s = 0.0;
    for (var i = 0u; i < params.dof; i = i + 1u) {
        let d = qq[i] - rr[i];
        s = s + d * d;
    }
    return w * s;
}

// Total cost at `q` (runs FK); returns the pose error through `e_out`.
fn cost_at(q: array<f32, 8>, q_rest: array<f32, 8>, w_post: f32, t: Target, e_out: ptr<function, PoseError>) -> f32 {
    let e = pose_error(fk(q), t);
    *e_out = e;
    return dot(e.ep, e.ep) + dot(e.er, e.er) + posture_cost(q, q_rest, w_post) + collision(false).x;
}

// The seed's starting state: the seed clamped into the box, lambda0, w_posture, 0 iterations.
@compute @workgroup_size(64)
fn init(@builtin(global_invocation_id) gid: vec3<u32>) {
    let idx = gid.x;
    if (idx >= params.n_problems * params.n_seeds) {
        return;
    }
    var q = load_q(seeds[idx]);
    for (var i = 0u; i < params.dof; i = i + 1u) {
        q[i] = clamp(q[i], model.joints[i].lim.x, model.joints[i].lim.y);
    }
    results[idx] = SeedResult(
        vec4<f32>(q[0], q[1], q[2], q[3]),
        vec4<f32>(q[4], q[5], q[6], q[7]),
        vec4<f32>(0.0, 0.0, 0.0, 0.0),
        vec4<f32>(1e30, params.lambda0, 0.0, params.w_posture),
    );
}

// Up to `chunk` iterations of one seed, continuing from its state in
// `results`; the host dispatches it until every seed is done. (Mesa's
// llvmpipe/lavapipe ends a shader's loops after a fixed budget of loop
// iterations, which the collision loops would exhaust within one long
// dispatch; the result is the same as one uninterrupted loop.)
@compute @workgroup_size(64)
fn solve(@builtin(global_invocation_id) gid: vec3<u32>) {
    let idx = gid.x;
    if (idx >= params.n_problems * params.n_seeds) {
        return;
    }
    let state = results[idx];
    if (state.ext.z > 0.5) {
        return;
    }
    let p_idx = idx / params.n_seeds;
    let target_pose = targets[p_idx];
    var q_rest = load_q(refs[p_idx]);
    let dof = params.dof;
    var q = load_q(Config(state.q0, state.q1));
    var lambda = state.ext.y;
    var w_post = state.ext.w;
    var iters = u32(state.err.z);
    let stop_at = min(iters + params.chunk, params.max_iters);
    var done = false;
    var converged = false;
    var e: PoseError;
    var clear_q = 1e30;
    loop {
        // FK at the current iterate (its error, its frames, its clearance).
        let x = fk(q);
        e = pose_error(x, target_pose);
        // The posture weight w_post fades on a fixed schedule (times
        // posture_decay after every iteration, accepted or not): it steers
        // the early steps through the null space and leaves no bias on the
        // converged pose. (Tied to the damping, it faded only while steps
        // were accepted, and a seed stalled at the biased minimum.)
        for (var i = 0u; i < 64u; i = i + 1u) {
            hess[i] = 0.0;
        }
        for (var i = 0u; i < 8u; i = i + 1u) {
            grad[i] = 0.0;
        }
        let coll = collision(true);
        let cost = dot(e.ep, e.ep) + dot(e.er, e.er) + posture_cost(q, q_rest, w_post) + coll.x;
        clear_q = coll.y;
        converged = length(e.ep) <= params.tol_p && length(e.er) <= params.tol_r && clear_q >= params.margin;
        if (converged || iters >= params.max_iters) {
            done = true;
            break;
        }
        if (iters >= stop_at) {
            break;
        }
        iters = iters + 1u;
        // Pose rows: linear velocity rows as they are, rotation rows through J_l^-1(e_r).
        let jli = jl_inv(e.er);
        var jac: array<array<f32, 6>, 8>;
        for (var j = 0u; j < dof; j = j + 1u) {
            let z = axes[j];
            var lin = z;
            var ang = vec3<f32>(0.0, 0.0, 0.0);
            if (model.joints[j].pos.w <= 0.5) {
                lin = cross(z, x.p - origins[j]);
                ang = mv(jli, z);
            }
            jac[j] = array<f32, 6>(lin.x, lin.y, lin.z, ang.x, ang.y, ang.z);
        }
        var ev = array<f32, 6>(e.ep.x, e.ep.y, e.ep.z, e.er.x, e.er.y, e.er.z);
        // Normal equations (J^T J + w_post I + collision + lambda I) dq = -g, by Cholesky.
        for (var r = 0u; r < dof; r = r + 1u) {
            var gs = 0.0;
            for (var k = 0u; k < 6u; k = k + 1u) {
                gs = gs + jac[r][k] * ev[k];
            }
            grad[r] = grad[r] + gs + w_post * (q[r] - q_rest[r]);
            for (var c = 0u; c <= r; c = c + 1u) {
                var s = hess[r * 8u + c];
                for (var k = 0u; k < 6u; k = k + 1u) {
                    s = s + jac[r][k] * jac[c][k];
                }
                if (r == c) {
                    s = s + w_post + lambda;
                }
                hess[r * 8u + c] = s;
            }
        }
        for (var c = 0u; c < dof; c = c + 1u) {
            var d = hess[c * 8u + c];
            for (var k = 0u; k < c; k = k + 1u) {
                d = d - hess[c * 8u + k] * hess[c * 8u + k];
            }
            d = sqrt(max(d, 1e-30));
            hess[c * 8u + c] = d;
            for (var r = c + 1u; r < dof; r = r + 1u) {
                var s = hess[r * 8u + c];
                for (var k = 0u; k < c; k = k + 1u) {
                    s = s - hess[r * 8u + k] * hess[c * 8u + k];
                }
                hess[r * 8u + c] = s / d;
            }
        }
        var y: array<f32, 8>;
        for (var r = 0u; r < dof; r = r + 1u) {
            var s = -grad[r];
            for (var k = 0u; k < r; k = k + 1u) {
                s = s - hess[r * 8u + k] * y[k];
            }
            y[r] = s / hess[r * 8u + r];
        }
        for (var rr = 0u; rr < dof; rr = rr + 1u) {
            let r = dof - 1u - rr;
            var s = y[r];
            for (var k = r + 1u; k < dof; k = k + 1u) {
                s = s - hess[k * 8u + r] * y[k];
            }
            y[r] = s / hess[r * 8u + r];
        }
        var biggest = 0.0;
        for (var j = 0u; j < dof; j = j + 1u) {
            biggest = max(biggest, abs(y[j]));
        }
        var scale = 1.0;
        if (biggest > params.max_step) {
            scale = params.max_step / biggest;
        }
        var cand = q;
        for (var j = 0u; j < dof; j = j + 1u) {
            cand[j] = clamp(q[j] + scale * y[j], model.joints[j].lim.x, model.joints[j].lim.y);
        }
        var ec: PoseError;
        let cost_c = cost_at(cand, q_rest, w_post, target_pose, &ec);
        if (cost_c < cost) {
            q = cand;
            lambda = max(lambda * params.lambda_down, params.lambda_min);
        } else {
            lambda = min(lambda * params.lambda_up, params.lambda_max);
        }
        w_post = w_post * params.posture_decay;
    }
    var conv_flag = 0.0;
    if (converged) {
        conv_flag = 1.0;
    }
    var done_flag = 0.0;
    if (done) {
        done_flag = 1.0;
    }
    results[idx] = SeedResult(
        vec4<f32>(q[0], q[1], q[2], q[3]),
        vec4<f32>(q[4], q[5], q[6], q[7]),
        vec4<f32>(length(e.ep), length(e.er), f32(iters), conv_flag),
        vec4<f32>(clear_q, lambda, done_flag, w_post),
    );
}

// The seed choice rule: a converged seed beats any other; among converged
// seeds the one closest (squared joint distance) to the problem's reference
// wins, among the others the smallest max(position / tol_p, rotation / tol_r,
// (margin - clearance) / tol_p); ties keep the lower seed index.
@compute @workgroup_size(64)
fn choose(@builtin(global_invocation_id) gid: vec3<u32>) {
    let p = gid.x;
    if (p >= params.n_problems) {
        return;
    }
    let reference = load_q(refs[p]);
    var best_k = 0u;
    var best_conv = false;
    var best_score = 0.0;
    var n_conv = 0u;
    var total_iters = 0u;
    for (var k = 0u; k < params.n_seeds; k = k + 1u) {
        let r = results[p * params.n_seeds + k];
        let conv = r.err.w > 0.5;
        total_iters = total_iters + u32(r.err.z);
        var score = 0.0;
        if (conv) {
            n_conv = n_conv + 1u;
            let q = load_q(Config(r.q0, r.q1));
            for (var j = 0u; j < params.dof; j = j + 1u) {
                let d = q[j] - reference[j];
                score = score + d * d;
            }
        } else {
            score = max(max(r.err.x / params.tol_p, r.err.y / params.tol_r), (params.margin - r.ext.x) / params.tol_p);
        }
        if (k == 0u || (conv && !best_conv) || (conv == best_conv && score < best_score)) {
            best_k = k;
            best_conv = conv;
            best_score = score;
        }
    }
    let b = results[p * params.n_seeds + best_k];
    var conv_u = 0u;
    if (best_conv) {
        conv_u = 1u;
    }
    best[p] = Best(b.q0, b.q1, b.err, b.ext, vec4<u32>(best_k, conv_u, n_conv, total_iters));
}

// Test entry point: invocation i = (query p, obstacle k), p = i / n_seeds,
// k = i % n_seeds; the query sphere is targets[p].pos (xyz centre, w radius).
// Writes (distance, gradient) to results[i].err.
@compute @workgroup_size(64)
fn probe_distance(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= params.n_problems * params.n_seeds) {
        return;
    }
    let t = targets[i / params.n_seeds];
    let d = sphere_distance(t.pos.xyz, t.pos.w, obstacles[i % params.n_seeds]);
    results[i] = SeedResult(vec4<f32>(0.0), vec4<f32>(0.0), d, vec4<f32>(0.0));
}
