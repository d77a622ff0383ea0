//! SVG plots of a run: axis-wise target vs end effector over time, and the
//! paths in top (x-y) and side (y-z) views with the obstacles. Not real-time.

use rt_core::geometry::Primitive;
use rt_core::math::Vec3;
use rt_core::obstacles::ObstacleBuffer;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

fn polyline(points: &[(f64, f64)], map: &dyn Fn(f64, f64) -> (f64, f64), color: &str, dash: bool) -> String {
    let mut s = String::new();
    for (x, y) in points {
        let (px, py) = map(*x, *y);
        let _ = write!(s, "{px:.1},{py:.1} ");
    }
    let d = if dash { " stroke-dasharray=\"6,4\"" } else { "" };
    format!("<polyline fill=\"none\" stroke=\"{color}\" stroke-width=\"1.6\"{d} points=\"{s}\"/>\n")
}

fn range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in v {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if hi.is_nan() || lo.is_nan() || hi <= lo {
        return (lo - 0.05, lo + 0.05);
    }
    let pad = (hi - lo) * 0.08;
    (lo - pad, hi + pad)
}

/// Axis-wise plot: x, y, z of target (dashed) and end effector over time.
pub fn axes_svg(title: &str, series: &[(f64, Vec3, Vec3)]) -> String {
    let (w, h, ph) = (900.0, 640.0, 180.0);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"20\" y=\"22\" font-size=\"15\">{title}: target (dashed) vs end effector</text>\n"
    );
    let (t0, t1) = range(series.iter().map(|p| p.0));
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        let top = 40.0 + k as f64 * (ph + 20.0);
        let (lo, hi) = range(series.iter().flat_map(|p| [p.1[k], p.2[k]]));
        let map =
            move |t: f64, v: f64| (70.0 + (t - t0) / (t1 - t0) * (w - 100.0), top + ph - (v - lo) / (hi - lo) * ph);
        let _ = writeln!(
            s,
            "<rect x=\"70\" y=\"{top}\" width=\"{}\" height=\"{ph}\" fill=\"none\" stroke=\"#999\"/>",
            w - 100.0
        );
        let _ = writeln!(s, "<text x=\"10\" y=\"{}\">{axis} (m)</text>", top + ph / 2.0);
        let _ = writeln!(
            s,
            "<text x=\"72\" y=\"{}\" fill=\"#666\">{hi:.3}</text><text x=\"72\" y=\"{}\" fill=\"#666\">{lo:.3}</text>",
            top + 12.0,
            top + ph - 4.0
        );
        let ee: Vec<(f64, f64)> = series.iter().map(|p| (p.0, p.1[k])).collect();
        let tg: Vec<(f64, f64)> = series.iter().map(|p| (p.0, p.2[k])).collect();
        s += &polyline(&tg, &map, "#d62728", true);
        s += &polyline(&ee, &map, "#1f77b4", false);
    }
    let _ = writeln!(s, "<text x=\"{}\" y=\"{}\">time (s), {t0:.1} - {t1:.1}</text>", w / 2.0 - 60.0, h - 8.0);
    s.push_str("</svg>\n");
    s
}

/// Top (x-y) and side (y-z) views of the paths with the obstacles.
pub fn paths_svg(title: &str, series: &[(f64, Vec3, Vec3)], obstacles: &ObstacleBuffer) -> String {
    let (w, h) = (900.0, 480.0);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"20\" y=\"22\" font-size=\"15\">{title}: end effector (blue), target (red dashed), obstacles (orange)</text>\n"
    );
    for (view, (a, b), left) in [("top view x-y", (0usize, 1usize), 40.0), ("side view y-z", (1, 2), 470.0)] {
        let size = 390.0;
        let top = 50.0;
        let (mut lo_a, mut hi_a) = range(series.iter().flat_map(|p| [p.1[a], p.2[a]]));
        let (mut lo_b, mut hi_b) = range(series.iter().flat_map(|p| [p.1[b], p.2[b]]));
        // Same scale on both axes.
        let span = (hi_a - lo_a).max(hi_b - lo_b) * 1.2;
        let (ca, cb) = ((lo_a + hi_a) / 2.0, (lo_b + hi_b) / 2.0);
        lo_a = ca - span / 2.0;
        hi_a = ca + span / 2.0;
        lo_b = cb - span / 2.0;
        hi_b = cb + span / 2.0;
        let map = move |x: f64, y: f64| {
            (left + (x - lo_a) / (hi_a - lo_a) * size, top + size - (y - lo_b) / (hi_b - lo_b) * size)
        };
        let _ = writeln!(
            s,
            "<rect x=\"{left}\" y=\"{top}\" width=\"{size}\" height=\"{size}\" fill=\"none\" stroke=\"#999\"/>"
        );
        let _ = writeln!(s, "<text x=\"{left}\" y=\"{}\">{view} (m), span {span:.2} m</text>", top + size + 18.0);
        for o in obstacles.as_slice() {
            match &o.primitive {
                Primitive::Box(bx) => {
                    let (x0, y0) = map(bx.center[a] - bx.half_extents[a], bx.center[b] + bx.half_extents[b]);
                    let (x1, y1) = map(bx.center[a] + bx.half_extents[a], bx.center[b] - bx.half_extents[b]);
                    let _ = writeln!(s, "<rect x=\"{x0:.1}\" y=\"{y0:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"#ff7f0e\" fill-opacity=\"0.4\" stroke=\"#ff7f0e\"/>", x1 - x0, y1 - y0);
                }
                Primitive::Sphere(sp) => {
                    let (cx, cy) = map(sp.center[a], sp.center[b]);
                    let r = sp.radius / (hi_a - lo_a) * size;
                    let _ = writeln!(
                        s,
                        "<circle cx=\"{cx:.1}\" cy=\"{cy:.1}\" r=\"{r:.1}\" fill=\"#ff7f0e\" fill-opacity=\"0.4\"/>"
                    );
                }
                Primitive::Capsule(c) => {
                    let (x0, y0) = map(c.a[a], c.a[b]);
                    let (x1, y1) = map(c.b[a], c.b[b]);
                    let r = c.radius / (hi_a - lo_a) * size * 2.0;
                    let _ = writeln!(s, "<line x1=\"{x0:.1}\" y1=\"{y0:.1}\" x2=\"{x1:.1}\" y2=\"{y1:.1}\" stroke=\"#ff7f0e\" stroke-opacity=\"0.5\" stroke-width=\"{r:.1}\" stroke-linecap=\"round\"/>");
                }
                Primitive::HalfSpace(hs) => {
                    if b == 2 && hs.normal.z > 0.99 {
                        let (x0, y0) = map(lo_a, hs.offset);
                        let _ = writeln!(s, "<line x1=\"{x0:.1}\" y1=\"{y0:.1}\" x2=\"{:.1}\" y2=\"{y0:.1}\" stroke=\"#888\" stroke-width=\"2\"/>", x0 + size);
                    }
                }
            }
        }
        let ee: Vec<(f64, f64)> = series.iter().map(|p| (p.1[a], p.1[b])).collect();
        let tg: Vec<(f64, f64)> = series.iter().map(|p| (p.2[a], p.2[b])).collect();
        s += &polyline(&tg, &map, "#d62728", true);
        s += &polyline(&ee, &map, "#1f77b4", false);
    }
    s.push_str("</svg>\n");
    s
}

/// Write `scenario_X_axes.svg` and `scenario_X_paths.svg` into `dir`.
pub fn write_scenario_plots(
    dir: &Path,
    name: &str,
    series: &[(f64, Vec3, Vec3)],
    obstacles: &ObstacleBuffer,
) -> Result<Vec<PathBuf>, String> {
    let lower = name.to_lowercase();
    let a = dir.join(format!("scenario_{lower}_axes.svg"));
    let p = dir.join(format!("scenario_{lower}_paths.svg"));
    std::fs::write(&a, axes_svg(&format!("Scenario {name}"), series)).map_err(|e| format!("{}: {e}", a.display()))?;
    std::fs::write(&p, paths_svg(&format!("Scenario {name}"), series, obstacles))
        .map_err(|e| format!("{}: {e}", p.display()))?;
    Ok(vec![a, p])
}
