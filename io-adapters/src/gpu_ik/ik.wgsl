// Batched multi-seed IK: one invocation of `solve` per (problem, seed), then
// one invocation of `choose` per problem. The CPU fallback
// (`io_adapters::gpu_ik::cpu`) is a line-by-line transcription of this file;
// keep the two in step.
//
// Matrices are column-major (`m[col][row]`), as in WGSL. Every joint of the
// rt-core model moves about (or along) its own +z after its origin transform:
//   frame_{i+1} = frame_i * origin_i * Rz(q_i)   (or * Tz(q_i)).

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

struct Model {
    joints: array<Joint, 8>,
    tip: Joint,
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

// err = (position error m, rotation error rad, iterations, converged 0/1).
struct SeedResult {
    q0: vec4<f32>,
    q1: vec4<f32>,
    err: vec4<f32>,
}

// info = (chosen seed, converged 0/1, converged seeds, iterations of all seeds).
struct Best {
    q0: vec4<f32>,
    q1: vec4<f32>,
    err: vec4<f32>,
    info: vec4<u32>,
}

@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> model: Model;
@group(0) @binding(2) var<storage, read> targets: array<Target>;
@group(0) @binding(3) var<storage, read> seeds: array<Config>;
@group(0) @binding(4) var<storage, read> refs: array<Config>;
@group(0) @binding(5) var<storage, read_write> results: array<SeedResult>;
@group(0) @binding(6) var<storage, read_write> best: array<Best>;

// Joint axes and origins (world) of the last `fk` call.
var<private> axes: array<vec3<f32>, 8>;
var<private> origins: array<vec3<f32>, 8>;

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

struct PoseError {
    ep: vec3<f32>,
    er: vec3<f32>,
}

fn pose_error(x: Pose, t: Target) -> PoseError {
    let rt = mat_of(t.c0, t.c1, t.c2);
    return PoseError(x.p - t.pos.xyz, so3_log(mm(x.r, transpose(rt))));
}

fn cost_of(e: PoseError) -> f32 {
    return dot(e.ep, e.ep) + dot(e.er, e.er);
}

fn load_q(c: Config) -> array<f32, 8> {
    return array<f32, 8>(c.q0.x, c.q0.y, c.q0.z, c.q0.w, c.q1.x, c.q1.y, c.q1.z, c.q1.w);
}

@compute @workgroup_size(64)
fn solve(@builtin(global_invocation_id) gid: vec3<u32>) {
    let idx = gid.x;
    if (idx >= params.n_problems * params.n_seeds) {
        return;
    }
    let target_pose = targets[idx / params.n_seeds];
    let dof = params.dof;
    var q = load_q(seeds[idx]);
    for (var i = 0u; i < dof; i = i + 1u) {
        q[i] = clamp(q[i], model.joints[i].lim.x, model.joints[i].lim.y);
    }
    var lambda = params.lambda0;
    var iters = 0u;
    var converged = false;
    var e: PoseError;
    loop {
        // FK at the current iterate (its error and, in `axes`/`origins`, its frames).
        let x = fk(q);
        e = pose_error(x, target_pose);
        if (length(e.ep) <= params.tol_p && length(e.er) <= params.tol_r) {
            converged = true;
            break;
        }
        if (iters >= params.max_iters) {
            break;
        }
        iters = iters + 1u;
        let cost = cost_of(e);
        // Geometric Jacobian, rows vx vy vz wx wy wz, one column per joint.
        var jac: array<array<f32, 6>, 8>;
        for (var j = 0u; j < dof; j = j + 1u) {
            let z = axes[j];
            var lin = z;
            var ang = vec3<f32>(0.0, 0.0, 0.0);
            if (model.joints[j].pos.w <= 0.5) {
                lin = cross(z, x.p - origins[j]);
                ang = z;
            }
            jac[j] = array<f32, 6>(lin.x, lin.y, lin.z, ang.x, ang.y, ang.z);
        }
        // Damped least squares: dq = -J^T (J J^T + lambda I)^-1 e, by Cholesky.
        var a: array<f32, 36>;
        for (var r = 0u; r < 6u; r = r + 1u) {
            for (var c = 0u; c <= r; c = c + 1u) {
                var s = 0.0;
                for (var j = 0u; j < dof; j = j + 1u) {
                    s = s + jac[j][r] * jac[j][c];
                }
                if (r == c) {
                    s = s + lambda;
                }
                a[r * 6u + c] = s;
            }
        }
        for (var c = 0u; c < 6u; c = c + 1u) {
            var d = a[c * 6u + c];
            for (var k = 0u; k < c; k = k + 1u) {
                d = d - a[c * 6u + k] * a[c * 6u + k];
            }
            d = sqrt(max(d, 1e-30));
            a[c * 6u + c] = d;
            for (var r = c + 1u; r < 6u; r = r + 1u) {
                var s = a[r * 6u + c];
                for (var k = 0u; k < c; k = k + 1u) {
                    s = s - a[r * 6u + k] * a[c * 6u + k];
                }
                a[r * 6u + c] = s / d;
            }
        }
        var y = array<f32, 6>(e.ep.x, e.ep.y, e.ep.z, e.er.x, e.er.y, e.er.z);
        for (var r = 0u; r < 6u; r = r + 1u) {
            var s = y[r];
            for (var k = 0u; k < r; k = k + 1u) {
                s = s - a[r * 6u + k] * y[k];
            }
            y[r] = s / a[r * 6u + r];
        }
        for (var rr = 0u; rr < 6u; rr = rr + 1u) {
            let r = 5u - rr;
            var s = y[r];
            for (var k = r + 1u; k < 6u; k = k + 1u) {
                s = s - a[k * 6u + r] * y[k];
            }
            y[r] = s / a[r * 6u + r];
        }
        var dq: array<f32, 8>;
        var biggest = 0.0;
        for (var j = 0u; j < dof; j = j + 1u) {
            var s = 0.0;
            for (var k = 0u; k < 6u; k = k + 1u) {
                s = s - jac[j][k] * y[k];
            }
            dq[j] = s;
            biggest = max(biggest, abs(s));
        }
        var scale = 1.0;
        if (biggest > params.max_step) {
            scale = params.max_step / biggest;
        }
        var cand = q;
        for (var j = 0u; j < dof; j = j + 1u) {
            cand[j] = clamp(q[j] + scale * dq[j], model.joints[j].lim.x, model.joints[j].lim.y);
        }
        let ec = pose_error(fk(cand), target_pose);
        if (cost_of(ec) < cost) {
            q = cand;
            lambda = max(lambda * params.lambda_down, params.lambda_min);
        } else {
            lambda = min(lambda * params.lambda_up, params.lambda_max);
        }
    }
    var conv_flag = 0.0;
    if (converged) {
        conv_flag = 1.0;
    }
    results[idx] = SeedResult(
        vec4<f32>(q[0], q[1], q[2], q[3]),
        vec4<f32>(q[4], q[5], q[6], q[7]),
        vec4<f32>(length(e.ep), length(e.er), f32(iters), conv_flag),
    );
}

// The seed choice rule: a converged seed beats any other; among converged
// seeds the one closest (squared joint distance) to the problem's reference
// wins, among the others the smallest max(position / tol_p, rotation / tol_r);
// ties keep the lower seed index.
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
            score = max(r.err.x / params.tol_p, r.err.y / params.tol_r);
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
    best[p] = Best(b.q0, b.q1, b.err, vec4<u32>(best_k, conv_u, n_conv, total_iters));
}
