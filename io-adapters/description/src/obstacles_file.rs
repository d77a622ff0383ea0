//! The obstacles file format shared by `teleop ik` and perception. Not real-time.
//!
//! ```json
//! {"frame": "world", "obstacles": [
//!   {"kind": "sphere", "center": [x, y, z], "radius": r},
//!   {"kind": "capsule", "a": [x, y, z], "b": [x, y, z], "radius": r},
//!   {"kind": "box", "center": [x, y, z], "half_extents": [hx, hy, hz], "quaternion_xyzw": [x, y, z, w]},
//!   {"kind": "halfspace", "normal": [nx, ny, nz], "offset": d}
//! ]}
//! ```
//! Every obstacle may also carry `"id"` (u32) and `"velocity"` (m/s, world).
//! A half-space is the solid `{x : normal . x <= offset}` (the table: normal
//! `[0, 0, 1]`, offset = table height). Lengths in metres, world frame.
//!
//! Bounds (`crate::bounds`): every position coordinate (`center`, `a`, `b`)
//! and a half-space's offset (after normalising its normal) within
//! +-[`MAX_POSITION_M`]; every radius and half-extent in (0, [`MAX_EXTENT_M`]];
//! every velocity component within +-[`MAX_SPEED_M_S`]. Errors name the JSON
//! path and the value.

use crate::bounds::{check_abs, check_positive, show, MAX_EXTENT_M, MAX_POSITION_M, MAX_SPEED_M_S};
use rt_core::geometry::{Box3, Capsule, HalfSpace, Primitive, Sphere};
use rt_core::math::Vec3;
use rt_core::obstacles::{Obstacle, ObstacleBuffer, MAX_OBSTACLES};
use rt_core::target::QUATERNION_NORM_TOLERANCE;
use serde_json::{json, Map, Value};

/// Parse an obstacles document. Errors name the JSON path of the bad value.
pub fn parse(text: &str) -> Result<ObstacleBuffer, String> {
    let v: Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
    from_value(&v)
}

/// Read and parse an obstacles file.
pub fn read(path: &std::path::Path) -> Result<ObstacleBuffer, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
    parse(&text).map_err(|e| format!("{}: {e}", path.display()))
}

fn vec3(o: &Map<String, Value>, key: &str, at: &str) -> Result<Vec3, String> {
    let arr = o.get(key).and_then(|v| v.as_array()).ok_or_else(|| format!("{at}.{key}: missing or not an array"))?;
    if arr.len() != 3 {
        return Err(format!("{at}.{key}: expected 3 numbers, got {}", arr.len()));
    }
    let mut out = [0.0; 3];
    for (i, x) in arr.iter().enumerate() {
        out[i] = x.as_f64().filter(|f| f.is_finite()).ok_or_else(|| format!("{at}.{key}[{i}]: not a finite number"))?;
    }
    Ok(Vec3::new(out[0], out[1], out[2]))
}

/// A vector whose every component lies within `+-max`.
fn bounded3(o: &Map<String, Value>, key: &str, at: &str, max: f64, unit: &str) -> Result<Vec3, String> {
    let v = vec3(o, key, at)?;
    for i in 0..3 {
        if let Some(m) = check_abs(v[i], max, unit) {
            return Err(format!("{at}.{key}[{i}]: {m}"));
        }
    }
    Ok(v)
}

fn position(o: &Map<String, Value>, key: &str, at: &str) -> Result<Vec3, String> {
    bounded3(o, key, at, MAX_POSITION_M, " m")
}

/// A radius in (0, [`MAX_EXTENT_M`]].
fn radius(o: &Map<String, Value>, at: &str) -> Result<f64, String> {
    let r = positive(num(o, "radius", at)?, "radius", at)?;
    match check_positive(r, MAX_EXTENT_M, " m") {
        None => Ok(r),
        Some(m) => Err(format!("{at}.radius: {m}")),
    }
}

fn num(o: &Map<String, Value>, key: &str, at: &str) -> Result<f64, String> {
    o.get(key)
        .and_then(|v| v.as_f64())
        .filter(|f| f.is_finite())
        .ok_or_else(|| format!("{at}.{key}: missing or not a finite number"))
}

fn positive(v: f64, key: &str, at: &str) -> Result<f64, String> {
    if v > 0.0 {
        Ok(v)
    } else {
        Err(format!("{at}.{key}: must be > 0, got {v}"))
    }
}

/// Convert a parsed JSON value.
pub fn from_value(v: &Value) -> Result<ObstacleBuffer, String> {
    let top = v.as_object().ok_or("top level: expected an object")?;
    match top.get("frame").and_then(|f| f.as_str()) {
        Some("world") => {}
        Some(other) => return Err(format!("frame: only \"world\" is accepted, got \"{other}\"")),
        None => return Err("frame: missing (expected \"world\")".into()),
    }
    let list = top.get("obstacles").and_then(|o| o.as_array()).ok_or("obstacles: missing or not an array")?;
    if list.len() > MAX_OBSTACLES {
        return Err(format!("obstacles: {} given, at most {MAX_OBSTACLES} fit", list.len()));
    }
    let mut buf = ObstacleBuffer::new();
    for (i, item) in list.iter().enumerate() {
        let at = format!("obstacles[{i}]");
        let o = item.as_object().ok_or_else(|| format!("{at}: expected an object"))?;
        let kind = o.get("kind").and_then(|k| k.as_str()).ok_or_else(|| format!("{at}.kind: missing"))?;
        let primitive = match kind {
            "sphere" => Primitive::Sphere(Sphere { center: position(o, "center", &at)?, radius: radius(o, &at)? }),
            "capsule" => Primitive::Capsule(Capsule {
                a: position(o, "a", &at)?,
                b: position(o, "b", &at)?,
                radius: radius(o, &at)?,
            }),
            "box" => {
                let he = vec3(o, "half_extents", &at)?;
                if he.iter().any(|h| *h <= 0.0) {
                    return Err(format!("{at}.half_extents: every value must be > 0"));
                }
                for i in 0..3 {
                    if let Some(m) = check_positive(he[i], MAX_EXTENT_M, " m") {
                        return Err(format!("{at}.half_extents[{i}]: {m}"));
                    }
                }
                let q = match o.get("quaternion_xyzw") {
                    None => [0.0, 0.0, 0.0, 1.0],
                    Some(_) => {
                        let arr = o["quaternion_xyzw"]
                            .as_array()
                            .filter(|a| a.len() == 4)
                            .ok_or_else(|| format!("{at}.quaternion_xyzw: expected 4 numbers"))?;
                        let mut q = [0.0; 4];
                        for (k, x) in arr.iter().enumerate() {
                            q[k] = x
                                .as_f64()
                                .filter(|f| f.is_finite())
                                .ok_or_else(|| format!("{at}.quaternion_xyzw[{k}]: not a finite number"))?;
                        }
                        let n = (q.iter().map(|x| x * x).sum::<f64>()).sqrt();
                        if (n - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
                            return Err(format!("{at}.quaternion_xyzw: norm {n} is not 1"));
                        }
                        q
                    }
                };
                Primitive::Box(Box3 {
                    center: position(o, "center", &at)?,
                    half_extents: he,
                    rot: rt_core::math::rot_from_quaternion(q),
                })
            }
            "halfspace" => {
                let n = vec3(o, "normal", &at)?;
                // Scaled by its largest component first, so 1e308 does not overflow the norm.
                let big = n.amax();
                if big < 1e-9 {
                    return Err(format!("{at}.normal: zero vector"));
                }
                let norm = (n / big).norm() * big;
                let offset = num(o, "offset", &at)? / norm;
                if let Some(m) = check_abs(offset, MAX_POSITION_M, " m") {
                    return Err(format!("{at}.offset: {m} (after normalising the normal, norm {})", show(norm)));
                }
                Primitive::HalfSpace(HalfSpace { normal: (n / big) / (n / big).norm(), offset })
            }
            other => return Err(format!("{at}.kind: unknown kind \"{other}\" (sphere, capsule, box, halfspace)")),
        };
        let id = match o.get("id") {
            None => i as u32,
            Some(v) => {
                v.as_u64().filter(|x| *x <= u32::MAX as u64).ok_or_else(|| format!("{at}.id: not a u32"))? as u32
            }
        };
        let velocity = if o.contains_key("velocity") {
            bounded3(o, "velocity", &at, MAX_SPEED_M_S, " m/s")?
        } else {
            Vec3::zeros()
        };
        buf.push(Obstacle { id, primitive, velocity }).map_err(|e| format!("{at}: {e}"))?;
    }
    Ok(buf)
}

fn arr3(v: &Vec3) -> Value {
    json!([v.x, v.y, v.z])
}

/// One obstacle as JSON (with `id` and `velocity`).
pub fn obstacle_json(o: &Obstacle) -> Value {
    let mut v = match &o.primitive {
        Primitive::Sphere(s) => json!({"kind": "sphere", "center": arr3(&s.center), "radius": s.radius}),
        Primitive::Capsule(c) => json!({"kind": "capsule", "a": arr3(&c.a), "b": arr3(&c.b), "radius": c.radius}),
        Primitive::Box(b) => json!({"kind": "box", "center": arr3(&b.center), "half_extents": arr3(&b.half_extents),
            "quaternion_xyzw": rt_core::math::quaternion_from_rot(&b.rot)}),
        Primitive::HalfSpace(h) => json!({"kind": "halfspace", "normal": arr3(&h.normal), "offset": h.offset}),
    };
    v["id"] = json!(o.id);
    v["velocity"] = arr3(&o.velocity);
    v
}

/// A buffer as an obstacles document.
pub fn to_value(buf: &ObstacleBuffer) -> Value {
    json!({"frame": "world", "obstacles": buf.as_slice().iter().map(obstacle_json).collect::<Vec<_>>()})
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors_name_the_field() {
        let text = r#"{"frame": "world", "obstacles": [
            {"kind": "sphere", "center": [0.5, 0, 0.3], "radius": 0.05, "id": 9, "velocity": [0, 0.3, 0]},
            {"kind": "capsule", "a": [0, 0, 0], "b": [0, 0, 1], "radius": 0.02},
            {"kind": "box", "center": [0.4, 0.1, 0.2], "half_extents": [0.1, 0.2, 0.3], "quaternion_xyzw": [0, 0, 0.7071068, 0.7071068]},
            {"kind": "halfspace", "normal": [0, 0, 1], "offset": 0.0}]}"#;
        let b = parse(text).unwrap();
        assert_eq!(b.len(), 4);
        assert_eq!(b.as_slice()[0].id, 9);
        let again = from_value(&to_value(&b)).unwrap();
        assert_eq!(again.len(), 4);
        for (x, y) in b.as_slice().iter().zip(again.as_slice()) {
            let p = Vec3::new(0.3, 0.2, 0.1);
            assert!(
                (x.primitive.distance_to_sphere(&p, 0.01).distance - y.primitive.distance_to_sphere(&p, 0.01).distance)
                    .abs()
                    < 1e-9
            );
        }
        for (bad, want) in [
            (r#"{"frame": "camera", "obstacles": []}"#, "frame"),
            (
                r#"{"frame": "world", "obstacles": [{"kind": "sphere", "center": [0, 0], "radius": 1}]}"#,
                "obstacles[0].center",
            ),
            (
                r#"{"frame": "world", "obstacles": [{"kind": "sphere", "center": [0, 0, 0], "radius": -1}]}"#,
                "obstacles[0].radius",
            ),
            (
                r#"{"frame": "world", "obstacles": [{"kind": "box", "center": [0, 0, 0], "half_extents": [1, 1, 1], "quaternion_xyzw": [0, 0, 0, 2]}]}"#,
                "quaternion_xyzw",
            ),
            (r#"{"frame": "world", "obstacles": [{"kind": "cone"}]}"#, "unknown kind"),
            (r#"{"frame": "world", "obstacles": [{"kind": "halfspace", "normal": [0, 0, 0], "offset": 0}]}"#, "normal"),
            ("not json", "not JSON"),
        ] {
            let e = parse(bad).unwrap_err();
            assert!(e.contains(want), "{bad}: {e}");
        }
    }
}
