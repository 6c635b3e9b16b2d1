//! The six-camera rig: per camera intrinsics (fx, fy, cx, cy, width, height) and camera-to-ego
//! extrinsics (quaternion w,x,y,z + translation, metres). Ego frame: x forward, y left, z up;
//! camera frame: z forward, x right, y down (nuScenes). `project` takes an ego point `[3]` and
//! gives (camera, u, v, depth); `unproject` is its inverse. Loads from / saves to JSON.

use std::path::Path;

use glam::{Mat3, Quat, Vec3};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Cameras in a rig.
pub const NUM_CAMERAS: usize = 6;

/// Camera order used everywhere (images, rig files, tensors).
pub const CAMERA_NAMES: [&str; NUM_CAMERAS] = [
    "CAM_FRONT",
    "CAM_FRONT_LEFT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_BACK_RIGHT",
];

/// Pinhole intrinsics in pixels; pixel centres are at integer + 0.5.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Focal length along u (pixels).
    pub fx: f32,
    /// Focal length along v (pixels).
    pub fy: f32,
    /// Principal point u (pixels from the left edge).
    pub cx: f32,
    /// Principal point v (pixels from the top edge).
    pub cy: f32,
    /// Image width (pixels).
    pub width: u32,
    /// Image height (pixels).
    pub height: u32,
}

/// Camera-to-ego transform: p_ego = R * p_cam + t.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Extrinsics {
    /// Unit quaternion [w, x, y, z] (nuScenes order).
    pub rotation: [f32; 4],
    /// Camera position in the ego frame (m; x forward, y left, z up from the ego origin).
    pub translation: [f32; 3],
}

impl Extrinsics {
    /// The rotation as a normalised glam quaternion.
    pub fn quat(&self) -> Quat {
        let [w, x, y, z] = self.rotation;
        Quat::from_xyzw(x, y, z, w).normalize()
    }
    /// The rotation matrix R (camera axes -> ego axes).
    pub fn rot(&self) -> Mat3 {
        Mat3::from_quat(self.quat())
    }
    /// The translation t (m).
    pub fn t(&self) -> Vec3 {
        Vec3::from(self.translation)
    }
}

/// One camera of the rig.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// nuScenes channel name, e.g. `CAM_FRONT` (see [`CAMERA_NAMES`]).
    pub name: String,
    /// Pinhole intrinsics at the rig's image size.
    pub intrinsics: Intrinsics,
    /// Camera-to-ego transform.
    pub extrinsics: Extrinsics,
}

/// Where an ego point lands in the rig.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// Index of the camera in rig order.
    pub cam: usize,
    /// Horizontal image coordinate (pixels from the left edge; pixel centres at +0.5).
    pub u: f32,
    /// Vertical image coordinate (pixels from the top edge, y down).
    pub v: f32,
    /// Metric depth along the optical axis (camera z), as nuScenes and Lift-Splat use it.
    pub depth: f32,
}

/// The camera rig: six cameras in [`CAMERA_NAMES`] order, all at one image size (checked by
/// [`Rig::validate`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Rig {
    /// The cameras, in rig order.
    pub cameras: Vec<Camera>,
}

/// Rotation taking camera axes (x right, y down, z forward) to ego axes for a camera looking
/// along ego yaw `yaw` (radians, left positive), level with the ground.
fn level_camera_rotation(yaw: f32) -> Quat {
    // Columns are the camera axes expressed in ego coordinates at yaw 0.
    let base = Mat3::from_cols(
        Vec3::new(0.0, -1.0, 0.0),
        Vec3::new(0.0, 0.0, -1.0),
        Vec3::X,
    );
    (Quat::from_rotation_z(yaw) * Quat::from_mat3(&base)).normalize()
}

impl Rig {
    /// A nuScenes-like rig: six level cameras ~1.5 m high, 70 deg horizontal field of view
    /// (110 deg for CAM_BACK), as a 1600 x 900 sensor resized to `width` and cropped from the
    /// top to `height` the way Lift-Splat does it (the sky rows go, the road stays).
    pub fn nuscenes_like(width: u32, height: u32) -> Rig {
        let (sw, sh) = (1600.0f32, 900.0f32);
        // (name, yaw deg, hfov deg, x, y, z)
        let spec: [(f32, f32, f32, f32, f32); NUM_CAMERAS] = [
            (0.0, 70.0, 1.6, 0.0, 1.55),
            (55.0, 70.0, 1.4, 0.5, 1.55),
            (-55.0, 70.0, 1.4, -0.5, 1.55),
            (180.0, 110.0, -1.8, 0.0, 1.60),
            (110.0, 70.0, -0.3, 0.5, 1.55),
            (-110.0, 70.0, -0.3, -0.5, 1.55),
        ];
        let cameras = spec
            .iter()
            .zip(CAMERA_NAMES)
            .map(|(&(yaw, hfov, x, y, z), name)| {
                let f = 0.5 * sw / (0.5 * hfov.to_radians()).tan();
                let q = level_camera_rotation(yaw.to_radians());
                Camera {
                    name: name.to_string(),
                    intrinsics: Intrinsics {
                        fx: f,
                        fy: f,
                        cx: 0.5 * sw,
                        cy: 0.5 * sh,
                        width: sw as u32,
                        height: sh as u32,
                    },
                    extrinsics: Extrinsics {
                        rotation: [q.w, q.x, q.y, q.z],
                        translation: [x, y, z],
                    },
                }
            })
            .collect();
        let full = Rig { cameras };
        let s = width as f32 / sw;
        let resized_h = sh * s;
        let top = (resized_h - height as f32).max(0.0);
        // When the target is taller than the resized image, centre it instead (padding).
        let top = if height as f32 > resized_h {
            -(height as f32 - resized_h) * 0.5
        } else {
            top
        };
        full.crop_resize(s, s, 0.0, top, width, height)
    }

    /// The rig after resizing every image by (sx, sy) and then cropping the window whose
    /// top-left corner is (crop_x, crop_y) in the resized image, `width` x `height` pixels
    /// (Lift-Splat's post-rotation/translation without flips): fx' = sx*fx, cx' = sx*cx - crop_x.
    pub fn crop_resize(
        &self,
        sx: f32,
        sy: f32,
        crop_x: f32,
        crop_y: f32,
        width: u32,
        height: u32,
    ) -> Rig {
        let mut r = self.clone();
        for c in &mut r.cameras {
            let k = &mut c.intrinsics;
            k.fx *= sx;
            k.fy *= sy;
            k.cx = k.cx * sx - crop_x;
            k.cy = k.cy * sy - crop_y;
            k.width = width;
            k.height = height;
        }
        r
    }

    /// Number of cameras.
    pub fn len(&self) -> usize {
        self.cameras.len()
    }
    /// Whether the rig has no cameras.
    pub fn is_empty(&self) -> bool {
        self.cameras.is_empty()
    }

    /// (width, height) of camera 0; `validate` guarantees all cameras agree.
    pub fn image_size(&self) -> (u32, u32) {
        let k = &self.cameras[0].intrinsics;
        (k.width, k.height)
    }

    /// An ego point in camera `cam`'s frame.
    pub fn ego_to_cam(&self, cam: usize, p: Vec3) -> Vec3 {
        let e = &self.cameras[cam].extrinsics;
        e.rot().transpose() * (p - e.t())
    }
    /// A camera-frame point of camera `cam` in the ego frame.
    pub fn cam_to_ego(&self, cam: usize, p: Vec3) -> Vec3 {
        let e = &self.cameras[cam].extrinsics;
        e.rot() * p + e.t()
    }

    /// Pixel and depth of an ego point in one camera, if it is in front and inside the image.
    pub fn project_cam(&self, cam: usize, p: Vec3) -> Option<(f32, f32, f32)> {
        let c = self.ego_to_cam(cam, p);
        if c.z <= 1e-3 {
            return None;
        }
        let k = &self.cameras[cam].intrinsics;
        let u = k.fx * c.x / c.z + k.cx;
        let v = k.fy * c.y / c.z + k.cy;
        (u >= 0.0 && v >= 0.0 && u < k.width as f32 && v < k.height as f32).then_some((u, v, c.z))
    }

    /// The camera that sees an ego point nearest its image centre (cameras overlap at the
    /// seams, and the centre is where the image is least distorted by cropping).
    pub fn project(&self, p: Vec3) -> Option<Projection> {
        let mut best: Option<(f32, Projection)> = None;
        for cam in 0..self.cameras.len() {
            if let Some((u, v, depth)) = self.project_cam(cam, p) {
                let k = &self.cameras[cam].intrinsics;
                let du = (u - 0.5 * k.width as f32) / k.width as f32;
                let dv = (v - 0.5 * k.height as f32) / k.height as f32;
                let score = du * du + dv * dv;
                if best.is_none_or(|(s, _)| score < s) {
                    best = Some((score, Projection { cam, u, v, depth }));
                }
            }
        }
        best.map(|(_, p)| p)
    }

    /// The ego point at pixel (u, v) of camera `cam` with metric depth `depth` (camera z).
    pub fn unproject(&self, cam: usize, u: f32, v: f32, depth: f32) -> Vec3 {
        self.cam_to_ego(cam, self.ray_cam(cam, u, v) * depth)
    }

    /// Camera-frame direction through pixel (u, v), scaled so its z is 1.
    pub fn ray_cam(&self, cam: usize, u: f32, v: f32) -> Vec3 {
        let k = &self.cameras[cam].intrinsics;
        Vec3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0)
    }

    /// Checks names, order, finiteness and sizes; errors name the camera and the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |cam: &str, field: &str, why: String| Error::Rig {
            camera: cam.to_string(),
            field: field.to_string(),
            reason: why,
        };
        if self.cameras.len() != NUM_CAMERAS {
            return Err(bad(
                "-",
                "cameras",
                format!(
                    "expected {NUM_CAMERAS} cameras {CAMERA_NAMES:?}, found {}",
                    self.cameras.len()
                ),
            ));
        }
        let (w0, h0) = self.image_size();
        for (i, c) in self.cameras.iter().enumerate() {
            if c.name != CAMERA_NAMES[i] {
                return Err(bad(
                    &c.name,
                    "name",
                    format!(
                        "camera {i} must be {} (order {CAMERA_NAMES:?})",
                        CAMERA_NAMES[i]
                    ),
                ));
            }
            let k = &c.intrinsics;
            for (f, v) in [("fx", k.fx), ("fy", k.fy)] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(bad(
                        &c.name,
                        &format!("intrinsics.{f}"),
                        format!("must be finite and > 0, found {v}"),
                    ));
                }
            }
            for (f, v) in [("cx", k.cx), ("cy", k.cy)] {
                if !v.is_finite() {
                    return Err(bad(
                        &c.name,
                        &format!("intrinsics.{f}"),
                        format!("must be finite, found {v}"),
                    ));
                }
            }
            if k.width == 0 || k.height == 0 || (k.width, k.height) != (w0, h0) {
                return Err(bad(
                    &c.name,
                    "intrinsics.width/height",
                    format!(
                        "{}x{} must be non-zero and equal for all cameras ({w0}x{h0})",
                        k.width, k.height
                    ),
                ));
            }
            let q = c.extrinsics.rotation;
            let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
            if !q.iter().all(|v| v.is_finite()) || (n - 1.0).abs() > 1e-3 {
                return Err(bad(
                    &c.name,
                    "extrinsics.rotation",
                    format!("must be a unit quaternion [w,x,y,z], found {q:?} (norm {n})"),
                ));
            }
            if !c.extrinsics.translation.iter().all(|v| v.is_finite()) {
                return Err(bad(
                    &c.name,
                    "extrinsics.translation",
                    format!("must be finite, found {:?}", c.extrinsics.translation),
                ));
            }
        }
        Ok(())
    }

    /// Parses and validates rig JSON (`{"cameras": [...]}`); `path` names the source in errors,
    /// which are `Error::File` naming the camera and field.
    pub fn from_json_str(s: &str, path: &Path) -> Result<Rig> {
        let bad = |reason: String| Error::File {
            path: path.to_path_buf(),
            reason,
        };
        let v: serde_json::Value =
            serde_json::from_str(s).map_err(|e| bad(format!("not valid JSON: {e}")))?;
        let list = v
            .get("cameras")
            .and_then(|c| c.as_array())
            .ok_or_else(|| bad("field `cameras`: missing or not a list of cameras".into()))?;
        // Per camera, so the error names the camera whose field is wrong.
        let mut cameras = Vec::with_capacity(list.len());
        for (i, c) in list.iter().enumerate() {
            let name = c
                .get("name")
                .and_then(|n| n.as_str())
                .map_or(format!("#{i}"), str::to_string);
            cameras.push(
                serde_json::from_value::<Camera>(c.clone())
                    .map_err(|e| bad(format!("camera {name}: {e}")))?,
            );
        }
        let rig = Rig { cameras };
        rig.validate().map_err(|e| bad(e.to_string()))?;
        Ok(rig)
    }

    /// Reads and validates a rig JSON file.
    pub fn load(path: &Path) -> Result<Rig> {
        let s = std::fs::read_to_string(path).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Rig::from_json_str(&s, path)
    }

    /// Validates the rig and writes it as pretty JSON.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.validate()?;
        let s =
            serde_json::to_string_pretty(self).map_err(|e| Error::param("rig", e.to_string()))?;
        std::fs::write(path, s).map_err(|source| Error::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Per camera 16 floats: rows of M = R K^-1 (xyz + pad) and the translation t: an ego point
/// is `p = d * M (u, v, 1) + t`. The shader and the CPU references use exactly this formula.
pub fn rig_matrices(rig: &Rig) -> Vec<f32> {
    let mut out = Vec::with_capacity(rig.len() * 16);
    for cam in &rig.cameras {
        let k = &cam.intrinsics;
        let kinv = glam::Mat3::from_cols(
            glam::Vec3::new(1.0 / k.fx, 0.0, 0.0),
            glam::Vec3::new(0.0, 1.0 / k.fy, 0.0),
            glam::Vec3::new(-k.cx / k.fx, -k.cy / k.fy, 1.0),
        );
        let m = cam.extrinsics.rot() * kinv;
        for r in 0..3 {
            let row = m.row(r);
            out.extend_from_slice(&[row.x, row.y, row.z, 0.0]);
        }
        let t = cam.extrinsics.t();
        out.extend_from_slice(&[t.x, t.y, t.z, 0.0]);
    }
    out
}

/// Ego point of (u, v) at depth d through camera matrices `m` (16 floats), as the shader does.
pub fn point_ego(m: &[f32], u: f32, v: f32, d: f32) -> glam::Vec3 {
    let dot = |r: usize| m[4 * r] * u + m[4 * r + 1] * v + m[4 * r + 2];
    glam::Vec3::new(d * dot(0) + m[12], d * dot(1) + m[13], d * dot(2) + m[14])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_follow_nuscenes() {
        let rig = Rig::nuscenes_like(176, 64);
        rig.validate().unwrap();
        // A point 10 m straight ahead at camera height lands on CAM_FRONT's principal column.
        let p = rig.project(Vec3::new(11.6, 0.0, 1.55)).unwrap();
        assert_eq!(p.cam, 0);
        let k = rig.cameras[0].intrinsics;
        assert!(
            (p.u - k.cx).abs() < 1e-3 && (p.v - k.cy).abs() < 1e-3,
            "{p:?}"
        );
        assert!((p.depth - 10.0).abs() < 1e-4);
        // Left of the car is seen by a left camera, right side by a right one, behind by a back one.
        assert!([1, 4].contains(&rig.project(Vec3::new(0.5, 10.0, 0.5)).unwrap().cam));
        assert!([2, 5].contains(&rig.project(Vec3::new(0.5, -10.0, 0.5)).unwrap().cam));
        assert_eq!(rig.project(Vec3::new(-15.0, 0.0, 0.5)).unwrap().cam, 3);
        // The ground ahead is below the principal point (image y down).
        let g = rig.project(Vec3::new(12.0, 0.0, 0.0)).unwrap();
        assert!(g.v > k.cy);
        // Something left of centre in the front camera has u < cx (x right).
        let l = rig.project_cam(0, Vec3::new(12.0, 1.0, 1.0)).unwrap();
        assert!(l.0 < k.cx);
    }

    #[test]
    fn project_unproject_roundtrip() {
        let rig = Rig::nuscenes_like(352, 128);
        let mut rng = crate::util::Rng::new(3);
        for _ in 0..500 {
            let p = Vec3::new(
                rng.range(-40.0, 40.0),
                rng.range(-40.0, 40.0),
                rng.range(0.0, 3.0),
            );
            if let Some(pr) = rig.project(p) {
                let q = rig.unproject(pr.cam, pr.u, pr.v, pr.depth);
                assert!(
                    (q - p).length() < 1e-3 * (1.0 + p.length()),
                    "{p} -> {pr:?} -> {q}"
                );
            }
        }
    }

    #[test]
    fn crop_resize_moves_pixels_consistently() {
        let rig = Rig::nuscenes_like(352, 198);
        let small = rig.crop_resize(0.5, 0.5, 10.0, 20.0, 150, 70);
        let p = Vec3::new(20.0, 2.0, 0.3);
        let (u, v, d) = rig.project_cam(0, p).unwrap();
        let (u2, v2, d2) = small.project_cam(0, p).unwrap();
        assert!((u2 - (u * 0.5 - 10.0)).abs() < 1e-3 && (v2 - (v * 0.5 - 20.0)).abs() < 1e-3);
        assert_eq!(d, d2);
    }

    #[test]
    fn json_roundtrip_and_errors() {
        let dir = std::env::temp_dir().join(format!("ivmp_rig_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("rig.json");
        let rig = Rig::nuscenes_like(176, 64);
        rig.save(&path).unwrap();
        assert_eq!(Rig::load(&path).unwrap(), rig);
        let mut bad = rig.clone();
        bad.cameras[3].intrinsics.fx = -1.0;
        std::fs::write(&path, serde_json::to_string(&bad).unwrap()).unwrap();
        let e = Rig::load(&path).unwrap_err().to_string();
        assert!(
            e.contains("rig.json") && e.contains("CAM_BACK") && e.contains("fx"),
            "{e}"
        );
        std::fs::write(&path, "{\"cameras\": 3}").unwrap();
        let e = Rig::load(&path).unwrap_err().to_string();
        assert!(e.contains("rig.json") && e.contains("cameras"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
