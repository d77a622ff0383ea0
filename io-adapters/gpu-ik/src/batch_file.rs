//! The batch file of `teleop ik --batch FILE`: target poses as one JSON object
//! per line (blank lines and lines starting with `#` are skipped) or as one
//! JSON array of such objects. Each object holds
//!
//! * the pose, either `"target": [x, y, z, qx, qy, qz, qw]` (or the same as
//!   the text `"x,y,z,qx,qy,qz,qw"`, exactly as `teleop ik --target` takes
//!   it), or `"position_m": [x, y, z]` with `"quaternion_xyzw": [qx, qy, qz,
//!   qw]` (as `teleop fk` prints them); metres, unit quaternion, tip in the
//!   base frame;
//! * optionally `"reference_q": [q1, ...]` (one value per joint): tried as
//!   the first seed, and the seed choice prefers the converged solution
//!   closest to it;
//! * optionally `"id"`: any JSON value, echoed in the result.
//!
//! Any other key is an error (it is most likely a misspelling). Errors name
//! the file and the line (JSON lines) or the element (array). Not
//! real-time; allocates.

use rt_core::math::Transform;
use rt_core::model::{JointVector, MAX_JOINTS};
use rt_core::target::validate_pose;
use serde_json::Value;

/// One target of a batch file.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchTarget {
    /// The validated pose (quaternion renormalised).
    pub target: Transform,
    /// The reference configuration, when given (checked against the DoF).
    pub reference: Option<JointVector>,
    /// The `id` field, when given.
    pub id: Option<Value>,
    /// Where it came from: `FILE:LINE` or `FILE: element N`.
    pub location: String,
}

fn numbers(v: &Value, key: &str, n: Option<usize>) -> Result<Vec<f64>, String> {
    let arr = v.as_array().ok_or_else(|| format!("\"{key}\" must be an array of numbers"))?;
    if let Some(n) = n {
        if arr.len() != n {
            return Err(format!("\"{key}\" must have {n} numbers, got {}", arr.len()));
        }
    }
    arr.iter()
        .enumerate()
        .map(|(i, x)| match x.as_f64() {
            Some(f) if f.is_finite() => Ok(f),
            _ => Err(format!("\"{key}\"[{i}] is not a finite number ({x})")),
        })
        .collect()
}

fn parse_object(v: &Value, dof: usize) -> Result<(Transform, Option<JointVector>, Option<Value>), String> {
    let obj = v.as_object().ok_or_else(|| "expected a JSON object".to_string())?;
    for key in obj.keys() {
        if !matches!(key.as_str(), "target" | "position_m" | "quaternion_xyzw" | "reference_q" | "id") {
            return Err(format!(
                "unknown key \"{key}\" (expected target, or position_m and quaternion_xyzw; optional reference_q, id)"
            ));
        }
    }
    let pose: Vec<f64> = match (obj.get("target"), obj.get("position_m"), obj.get("quaternion_xyzw")) {
        (Some(t), None, None) => match t {
            Value::String(s) => s
                .split(',')
                .enumerate()
                .map(|(i, x)| match x.trim().parse::<f64>() {
                    Ok(f) if f.is_finite() => Ok(f),
                    _ => Err(format!("\"target\" value {} ('{}') is not a finite number", i + 1, x.trim())),
                })
                .collect::<Result<Vec<_>, _>>()
                .and_then(|v| {
                    if v.len() == 7 {
                        Ok(v)
                    } else {
                        Err(format!("\"target\" must have 7 numbers x,y,z,qx,qy,qz,qw, got {}", v.len()))
                    }
                })?,
            _ => numbers(t, "target", Some(7))?,
        },
        (None, Some(p), Some(q)) => {
            let mut v = numbers(p, "position_m", Some(3))?;
            v.extend(numbers(q, "quaternion_xyzw", Some(4))?);
            v
        }
        (None, None, None) => return Err("missing the pose: \"target\" or \"position_m\" + \"quaternion_xyzw\"".into()),
        (Some(_), _, _) => {
            return Err("give either \"target\" or \"position_m\" + \"quaternion_xyzw\", not both".into())
        }
        (None, Some(_), None) => return Err("\"position_m\" without \"quaternion_xyzw\"".into()),
        (None, None, Some(_)) => return Err("\"quaternion_xyzw\" without \"position_m\"".into()),
    };
    let target =
        validate_pose([pose[0], pose[1], pose[2]], [pose[3], pose[4], pose[5], pose[6]]).map_err(|e| e.to_string())?;
    let reference = match obj.get("reference_q") {
        None => None,
        Some(r) => {
            let v = numbers(r, "reference_q", None)?;
            if v.len() != dof {
                return Err(format!("\"reference_q\" has {} values, the chain has {dof} joints", v.len()));
            }
            let mut q = [0.0; MAX_JOINTS];
            q[..dof].copy_from_slice(&v);
            Some(q)
        }
    };
    Ok((target, reference, obj.get("id").cloned()))
}

fn json_error(e: &serde_json::Error, text: &str) -> String {
    let lower = text.to_ascii_lowercase();
    let hint = if lower.contains("nan") || lower.contains("inf") {
        " (NaN and Infinity are not JSON numbers; every pose value must be finite)"
    } else {
        ""
    };
    format!("malformed JSON: {e}{hint}")
}

/// Parse a batch file's `text` (`source` names it in errors) for a chain of
/// `dof` joints. Returns the targets in file order, or the first error as
/// `SOURCE:LINE: what` (JSON lines) or `SOURCE: element N: what` (array;
/// `N` counts from 1). An empty file is an error.
pub fn parse_batch(text: &str, source: &str, dof: usize) -> Result<Vec<BatchTarget>, String> {
    let mut out = Vec::new();
    if text.trim_start().starts_with('[') {
        let v: Value = serde_json::from_str(text).map_err(|e| format!("{source}: {}", json_error(&e, text)))?;
        let arr = v.as_array().ok_or_else(|| format!("{source}: expected a JSON array of objects"))?;
        for (i, el) in arr.iter().enumerate() {
            let location = format!("{source}: element {}", i + 1);
            let (target, reference, id) = parse_object(el, dof).map_err(|e| format!("{location}: {e}"))?;
            out.push(BatchTarget { target, reference, id, location });
        }
    } else {
        for (i, line) in text.lines().enumerate() {
            let t = line.trim();
            if t.is_empty() || t.starts_with('#') {
                continue;
            }
            let location = format!("{source}:{}", i + 1);
            let v: Value = serde_json::from_str(t).map_err(|e| format!("{location}: {}", json_error(&e, t)))?;
            let (target, reference, id) = parse_object(&v, dof).map_err(|e| format!("{location}: {e}"))?;
            out.push(BatchTarget { target, reference, id, location });
        }
    }
    if out.is_empty() {
        return Err(format!("{source}: no targets"));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_pose_forms_and_both_layouts_parse_to_the_same_targets() {
        let lines = "# header\n{\"target\": [0.4, 0.1, 0.3, 1, 0, 0, 0], \"id\": \"a\"}\n\n\
                     {\"position_m\": [0.4, 0.1, 0.3], \"quaternion_xyzw\": [1, 0, 0, 0]}\n\
                     {\"target\": \"0.4,0.1,0.3,1,0,0,0\", \"reference_q\": [0,0,0,-1.5,0,1.5,0.7]}\n";
        let a = parse_batch(lines, "b.jsonl", 7).unwrap();
        assert_eq!(a.len(), 3);
        assert_eq!(a[0].target, a[1].target);
        assert_eq!(a[1].target, a[2].target);
        assert_eq!(a[0].id, Some(Value::String("a".into())));
        assert_eq!(a[2].location, "b.jsonl:5");
        assert_eq!(a[2].reference.unwrap()[3], -1.5);
        let arr = "[{\"target\": [0.4, 0.1, 0.3, 1, 0, 0, 0]}, {\"target\": [0.5, 0.1, 0.3, 0, 1, 0, 0]}]";
        let b = parse_batch(arr, "b.json", 7).unwrap();
        assert_eq!(b[0].target, a[0].target);
        assert_eq!(b[1].target.pos.x, 0.5);
        assert_eq!(b[1].location, "b.json: element 2");
    }

    #[test]
    fn errors_name_the_line_or_element_and_the_problem() {
        let err = |text: &str| parse_batch(text, "f", 7).unwrap_err();
        let ok = "{\"target\": [0.4, 0.1, 0.3, 1, 0, 0, 0]}\n";
        let e = err(&format!("{ok}{{\"target\": [0.4, 0.1, 0.3, 1, 0, 0\n"));
        assert!(e.starts_with("f:2: malformed JSON"), "{e}");
        let e = err(&format!("{ok}\n{{\"target\": [NaN, 0.1, 0.3, 1, 0, 0, 0]}}\n"));
        assert!(e.starts_with("f:3: malformed JSON") && e.contains("NaN"), "{e}");
        let e = err(&format!("{ok}{{\"target\": \"nan,0.1,0.3,1,0,0,0\"}}"));
        assert!(e.starts_with("f:2:") && e.contains("not a finite number"), "{e}");
        let e = err(&format!("{ok}{{\"target\": [0.4, 0.1, 0.3, 1, 0, 0, 1]}}"));
        assert!(e.starts_with("f:2:") && e.contains("norm"), "{e}");
        let e = err("[{\"target\": [0.4, 0.1, 0.3, 1, 0, 0, 0]}, {\"position_m\": [0.4, 0.1, 0.3]}]");
        assert!(e.starts_with("f: element 2:") && e.contains("without \"quaternion_xyzw\""), "{e}");
        let e = err("{\"target\": [0.4, 0.1, 0.3, 1, 0, 0, 0], \"reference_q\": [0, 0]}");
        assert!(e.starts_with("f:1:") && e.contains("2 values") && e.contains("7 joints"), "{e}");
        let e = err("{\"targte\": [0.4, 0.1, 0.3, 1, 0, 0, 0]}");
        assert!(e.contains("unknown key \"targte\""), "{e}");
        let e = err("{\"target\": [0.4, 0.1, 0.3, 1, 0, 0]}");
        assert!(e.contains("7 numbers, got 6"), "{e}");
        assert!(err("# nothing\n\n").contains("no targets"));
        assert!(err("[1, 2]").contains("element 1: expected a JSON object"));
    }
}
