//! Calibrated pinhole depth cameras and the depth frames they produce.
//!
//! Camera frames use the optical convention: `+x` right, `+y` down, `+z`
//! forward. A pixel `(u, v)` (column, row, pixel centres at integer
//! coordinates) sees the ray `((u - cx) / fx, (v - cy) / fy, 1)` in the camera
//! frame; depth is planar (the camera-frame `z` of the surface point, not the
//! ray length). A depth of 0 means "no reading".

use rt_core::math::{Mat3, Transform, Vec3};
use rt_core::target::QUATERNION_NORM_TOLERANCE;

/// One calibrated depth camera: intrinsics and its pose in the world (the
/// robot's base frame).
#[derive(Clone, Debug, PartialEq)]
pub struct CameraModel {
    /// Name (matches `frames[].camera` in `frames.json`).
    pub name: String,
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Depth units per metre in depth files (1000: millimetre PNG).
    pub depth_scale: f64,
    /// `world_T_camera` (optical frame).
    pub world_t_camera: Transform,
}

impl CameraModel {
    /// A camera with the given intrinsics at `world_t_camera`, depth in millimetres.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        name: &str,
        width: usize,
        height: usize,
        fx: f64,
        fy: f64,
        cx: f64,
        cy: f64,
        world_t_camera: Transform,
    ) -> Self {
        Self { name: name.to_string(), width, height, fx, fy, cx, cy, depth_scale: 1000.0, world_t_camera }
    }

    /// A camera with a horizontal field of view `hfov_rad`, square pixels and
    /// the principal point at the image centre.
    pub fn with_fov(name: &str, width: usize, height: usize, hfov_rad: f64, world_t_camera: Transform) -> Self {
        let f = 0.5 * width as f64 / (0.5 * hfov_rad).tan();
        Self::new(name, width, height, f, f, 0.5 * (width as f64 - 1.0), 0.5 * (height as f64 - 1.0), world_t_camera)
    }

    /// Pixel count, `width * height`.
    pub fn pixels(&self) -> usize {
        self.width * self.height
    }

    /// Check every field: positive size, finite positive focal lengths,
    /// finite principal point, positive depth scale, finite pose with a proper
    /// rotation. The error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 || self.width > 16384 || self.height > 16384 {
            return Err(format!("image size {}x{} is not in 1..=16384", self.width, self.height));
        }
        for (what, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{what} = {v} is not a finite positive number"));
            }
        }
        for (what, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(format!("{what} = {v} is not a finite number"));
            }
        }
        if !(self.depth_scale.is_finite() && self.depth_scale > 0.0) {
            return Err(format!("depth_scale = {} is not a finite positive number", self.depth_scale));
        }
        if !self.world_t_camera.is_finite() {
            return Err("world_T_camera is not finite".into());
        }
        let r = &self.world_t_camera.rot;
        let e = r.transpose() * r - Mat3::identity();
        if e.iter().any(|x| x.abs() > 1e-6) || r.determinant() <= 0.0 {
            return Err("world_T_camera rotation is not a proper rotation".into());
        }
        Ok(())
    }

    /// Project a camera-frame point to continuous pixel coordinates; `None`
    /// behind the camera (`z <= 0`).
    pub fn project(&self, p_camera: &Vec3) -> Option<(f64, f64)> {
        if p_camera.z <= 0.0 {
            return None;
        }
        Some((self.fx * p_camera.x / p_camera.z + self.cx, self.fy * p_camera.y / p_camera.z + self.cy))
    }

    /// The camera-frame ray of pixel `(u, v)`, scaled to `z = 1`.
    pub fn pixel_ray(&self, u: usize, v: usize) -> Vec3 {
        Vec3::new((u as f64 - self.cx) / self.fx, (v as f64 - self.cy) / self.fy, 1.0)
    }

    /// The pixel rectangle `(u0, u1, v0, v1)` (inclusive, clipped to the image)
    /// that contains the image of the ball (`center_camera`, `radius`); the
    /// whole image when the ball reaches closer than `near` to the camera
    /// plane, `None` when it is entirely behind the camera or off the image.
    ///
    /// Conservative: the image of the ball lies inside the image of its
    /// bounding cube, which is the convex hull of the images of the cube's
    /// corners.
    pub fn ball_rect(&self, center_camera: &Vec3, radius: f64, near: f64) -> Option<(usize, usize, usize, usize)> {
        let c = center_camera;
        if c.z + radius <= near {
            return None;
        }
        let (w, h) = (self.width as f64, self.height as f64);
        let (mut u0, mut u1, mut v0, mut v1) = (0.0, w - 1.0, 0.0, h - 1.0);
        if c.z - radius > near {
            let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
            for z in [c.z - radius, c.z + radius] {
                for x in [c.x - radius, c.x + radius] {
                    xmin = xmin.min(x / z);
                    xmax = xmax.max(x / z);
                }
                for y in [c.y - radius, c.y + radius] {
                    ymin = ymin.min(y / z);
                    ymax = ymax.max(y / z);
                }
            }
            u0 = (self.fx * xmin + self.cx).ceil().max(0.0);
            u1 = (self.fx * xmax + self.cx).floor().min(w - 1.0);
            v0 = (self.fy * ymin + self.cy).ceil().max(0.0);
            v1 = (self.fy * ymax + self.cy).floor().min(h - 1.0);
        }
        if !(u0 <= u1 && v0 <= v1) {
            return None;
        }
        Some((u0 as usize, u1 as usize, v0 as usize, v1 as usize))
    }
}

/// `world_T_camera` for a camera at `eye` looking at `target` with the
/// image's "up" towards `up` (optical convention: `+z` forward, `+y` down).
/// `up` must not be parallel to the viewing direction.
pub fn look_at(eye: Vec3, target: Vec3, up: Vec3) -> Transform {
    let z = (target - eye).normalize();
    let x = z.cross(&up).normalize();
    let y = z.cross(&x);
    Transform::new(Mat3::from_columns(&[x, y, z]), eye)
}

/// A pose from a position and a quaternion `[x, y, z, w]`, refusing a
/// non-finite value or a quaternion whose norm is off 1 by more than
/// [`QUATERNION_NORM_TOLERANCE`].
pub fn pose_from_position_quaternion(position: [f64; 3], q_xyzw: [f64; 4]) -> Result<Transform, String> {
    if position.iter().chain(q_xyzw.iter()).any(|v| !v.is_finite()) {
        return Err("pose contains a non-finite number".into());
    }
    let n = q_xyzw.iter().map(|v| v * v).sum::<f64>().sqrt();
    if (n - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(format!("quaternion_xyzw norm {n} is not 1 (tolerance {QUATERNION_NORM_TOLERANCE})"));
    }
    Ok(Transform::from_position_quaternion(position, q_xyzw))
}

/// One depth image of one camera of a [`super::PerceptionConfig`], borrowed.
#[derive(Clone, Copy, Debug)]
pub struct DepthFrame<'a> {
    /// Index of the camera in [`super::PerceptionConfig::cameras`].
    pub camera: usize,
    /// Capture time, nanoseconds (the clock of the robot states).
    pub stamp_ns: u64,
    /// Planar depth in metres, row-major, `width * height` values; 0 (or
    /// non-finite) = no reading.
    pub depth_m: &'a [f32],
}

/// Per-camera tables computed once: the pixel rays and `camera_T_world`.
#[derive(Clone, Debug)]
pub(crate) struct CameraCache {
    /// `(u - cx) / fx` per column.
    pub ray_x: Vec<f32>,
    /// `(v - cy) / fy` per row.
    pub ray_y: Vec<f32>,
    /// `camera_T_world`.
    pub camera_t_world: Transform,
}

impl CameraCache {
    pub fn new(cam: &CameraModel) -> Self {
        Self {
            ray_x: (0..cam.width).map(|u| ((u as f64 - cam.cx) / cam.fx) as f32).collect(),
            ray_y: (0..cam.height).map(|v| ((v as f64 - cam.cy) / cam.fy) as f32).collect(),
            camera_t_world: cam.world_t_camera.inverse(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn look_at_is_optical_and_projects_the_target_to_the_centre() {
        let t = look_at(Vec3::new(1.5, 0.3, 1.0), Vec3::new(0.4, 0.0, 0.2), Vec3::z());
        let cam = CameraModel::with_fov("c", 640, 480, 1.0, t);
        cam.validate().unwrap();
        let p = t.inverse().transform_point(&Vec3::new(0.4, 0.0, 0.2));
        let (u, v) = cam.project(&p).unwrap();
        assert!((u - cam.cx).abs() < 1e-9 && (v - cam.cy).abs() < 1e-9);
        // World up appears towards the top of the image (smaller v).
        let up = t.inverse().transform_point(&Vec3::new(0.4, 0.0, 0.3));
        assert!(cam.project(&up).unwrap().1 < cam.cy);
    }

    #[test]
    fn ball_rect_contains_the_ball_image() {
        let cam = CameraModel::with_fov("c", 320, 240, 1.2, Transform::IDENTITY);
        let c = Vec3::new(0.1, -0.05, 0.8);
        let (u0, u1, v0, v1) = cam.ball_rect(&c, 0.1, 0.05).unwrap();
        for v in 0..240 {
            for u in 0..320 {
                let d = cam.pixel_ray(u, v);
                // Closest approach of the ray to the centre.
                let t = d.dot(&c) / d.norm_squared();
                if (d * t - c).norm() < 0.1 {
                    assert!(u >= u0 && u <= u1 && v >= v0 && v <= v1, "{u} {v}");
                }
            }
        }
        assert_eq!(cam.ball_rect(&Vec3::new(0.0, 0.0, -1.0), 0.1, 0.05), None);
        assert_eq!(cam.ball_rect(&Vec3::new(0.0, 0.0, 0.05), 0.1, 0.05), Some((0, 319, 0, 239)));
    }

    #[test]
    fn pose_validation() {
        assert!(pose_from_position_quaternion([0.0; 3], [0.0, 0.0, 0.0, 1.0]).is_ok());
        assert!(pose_from_position_quaternion([0.0; 3], [0.0, 0.0, 0.0, 2.0]).unwrap_err().contains("norm"));
        assert!(pose_from_position_quaternion([f64::NAN, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]).is_err());
    }
}
