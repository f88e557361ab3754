//! A pinhole camera that renders a [`Scene`] by ray casting: RGB with Lambert shading per
//! collider color, and depth; colliders marked hidden are transparent to it (CubeDrop: a cube
//! in the bowl vanishes). Also projects world points to pixels (the oracle labeler points
//! with it).
//!
//! Camera frame as OpenCV's: x right, y down, z forward (optical axis); pixel (u, v) with u
//! along x and v along y, pixel centres at integer + 0.5.

use ::nalgebra::{Isometry3, Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};
use rapier3d::prelude::*;

use super::scene::{Scene, from_vec, to_vec};

/// Pinhole intrinsics, pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Focal lengths.
    pub fx: f64,
    /// Focal lengths.
    pub fy: f64,
    /// Principal point.
    pub cx: f64,
    /// Principal point.
    pub cy: f64,
}

impl Intrinsics {
    /// Square pixels, principal point at the centre, vertical field of view `fov_y` degrees.
    pub fn from_fov(width: usize, height: usize, fov_y: f64) -> Self {
        let f = height as f64 / 2.0 / (fov_y.to_radians() / 2.0).tan();
        Self { width, height, fx: f, fy: f, cx: width as f64 / 2.0, cy: height as f64 / 2.0 }
    }
}

/// A rendered frame: RGB (row-major, 3 bytes a pixel) and depth along the optical axis in
/// metres (infinity where the ray hit nothing).
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width * 3` bytes.
    pub rgb: Vec<u8>,
    /// `height * width` metres.
    pub depth: Vec<f32>,
}

/// A pinhole camera at a pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Intrinsics.
    pub intrinsics: Intrinsics,
    /// Camera-to-world pose (extrinsics inverted).
    pub pose: Isometry3<f64>,
}

/// The light: direction toward it and the ambient share.
const LIGHT: [f64; 3] = [0.3, -0.4, 0.87];
const AMBIENT: f32 = 0.35;
const SKY: [u8; 3] = [200, 215, 235];

impl Camera {
    /// A camera at `eye` looking at `target`, with image "up" toward `up`.
    pub fn look_at(intrinsics: Intrinsics, eye: Vector3<f64>, target: Vector3<f64>, up: Vector3<f64>) -> Self {
        let z = (target - eye).normalize();
        let x = z.cross(&up).normalize(); // image right
        let y = z.cross(&x); // image down
        let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z])));
        Self { intrinsics, pose: Isometry3::from_parts(eye.into(), rot) }
    }

    /// Pixel coordinates (u, v) of a world point, or `None` behind the camera.
    pub fn project(&self, world: &Vector3<f64>) -> Option<[f64; 2]> {
        let p = self.pose.inverse() * Point3::from(*world);
        if p.z <= 1e-9 {
            return None;
        }
        let k = &self.intrinsics;
        Some([k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy])
    }

    /// `project` divided by the image size: [0, 1] inside the image (the VLM point format).
    pub fn project_normalized(&self, world: &Vector3<f64>) -> Option<[f64; 2]> {
        self.project(world).map(|[u, v]| [u / self.intrinsics.width as f64, v / self.intrinsics.height as f64])
    }

    /// Renders the scene.
    pub fn render(&self, scene: &Scene) -> Image {
        let k = self.intrinsics;
        let (w, h) = (k.width, k.height);
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![f32::INFINITY; w * h];
        let visible = |handle: ColliderHandle, _: &Collider| scene.look(handle).is_some_and(|l| !l.hidden);
        let filter = QueryFilter::default().predicate(&visible);
        let query = scene.physics.query_pipeline_with_filter(filter);
        let origin = to_vec(&self.pose.translation.vector);
        let rot = self.pose.rotation;
        let light = Vector3::from(LIGHT).normalize();
        for v in 0..h {
            for u in 0..w {
                let dir_cam = Vector3::new((u as f64 + 0.5 - k.cx) / k.fx, (v as f64 + 0.5 - k.cy) / k.fy, 1.0);
                let dir = rot * dir_cam;
                let ray = Ray::new(origin, to_vec(&dir));
                let px = v * w + u;
                match query.cast_ray_and_get_normal(&ray, 20.0, true) {
                    Some((handle, hit)) => {
                        let color = scene.look(handle).map_or([1.0; 3], |l| l.color);
                        let mut n = from_vec(hit.normal);
                        if n.dot(&dir) > 0.0 {
                            n = -n;
                        }
                        let shade = AMBIENT + (1.0 - AMBIENT) * n.dot(&light).max(0.0) as f32;
                        for c in 0..3 {
                            rgb[px * 3 + c] = (color[c] * shade * 255.0).round().clamp(0.0, 255.0) as u8;
                        }
                        // dir_cam has z = 1, so time of impact along `dir` scales to depth by 1.
                        depth[px] = hit.time_of_impact;
                    }
                    None => rgb[px * 3..px * 3 + 3].copy_from_slice(&SKY),
                }
            }
        }
        Image { width: w, height: h, rgb, depth }
    }
}

impl Image {
    /// PNG bytes of the RGB image.
    pub fn png(&self) -> Vec<u8> {
        encode_png(&self.rgb, self.width, self.height)
    }
}

/// PNG bytes of an 8-bit RGB image (fast compression: collection speed matters more than size).
pub fn encode_png(rgb: &[u8], width: usize, height: usize) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        let mut writer = enc.write_header().expect("PNG header into memory");
        writer.write_image_data(rgb).expect("PNG data into memory");
    }
    out
}

/// Decodes PNG bytes into (RGB bytes, width, height); `what` names the source in errors.
pub fn decode_png(bytes: &[u8], what: &str) -> crate::Result<(Vec<u8>, usize, usize)> {
    let bad = |e: String| crate::Error::Data { location: crate::Location::default(), message: format!("{what}: not a readable PNG: {e}") };
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().map_err(|e| bad(e.to_string()))?;
    // The header is untrusted: refuse a size we would not render before allocating for it.
    let (w, h) = reader.info().size();
    if w as usize > crate::core::schema::MAX_IMAGE_SIDE || h as usize > crate::core::schema::MAX_IMAGE_SIDE {
        return Err(bad(format!("the header declares {w}x{h} pixels, more than {} a side", crate::core::schema::MAX_IMAGE_SIDE)));
    }
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).map_err(|e| bad(e.to_string()))?;
    if info.color_type != png::ColorType::Rgb || info.bit_depth != png::BitDepth::Eight {
        return Err(bad(format!("expected 8-bit RGB, found {:?} {:?}", info.color_type, info.bit_depth)));
    }
    buf.truncate(info.buffer_size());
    Ok((buf, info.width as usize, info.height as usize))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::scene::colors;

    #[test]
    fn a_png_header_declaring_a_huge_image_is_refused_before_allocating() {
        fn crc32(bytes: &[u8]) -> u32 {
            let mut c = !0u32;
            for &b in bytes {
                c ^= u32::from(b);
                for _ in 0..8 {
                    c = if c & 1 == 1 { (c >> 1) ^ 0xEDB8_8320 } else { c >> 1 };
                }
            }
            !c
        }
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut ihdr = b"IHDR".to_vec();
        ihdr.extend(100_000u32.to_be_bytes());
        ihdr.extend(100_000u32.to_be_bytes());
        ihdr.extend([8, 2, 0, 0, 0]); // 8-bit RGB
        png.extend(13u32.to_be_bytes());
        png.extend(&ihdr);
        png.extend(crc32(&ihdr).to_be_bytes());
        for chunk in [&b"IDAT"[..], &b"IEND"[..]] {
            png.extend(0u32.to_be_bytes());
            png.extend(chunk);
            png.extend(crc32(chunk).to_be_bytes());
        }
        let err = decode_png(&png, "frame 3").unwrap_err().to_string();
        assert!(err.contains("frame 3") && err.contains("100000x100000"), "{err}");
    }

    #[test]
    fn projection_inverts_the_pixel_ray() {
        let cam = Camera::look_at(Intrinsics::from_fov(64, 48, 60.0), Vector3::new(1.0, 0.5, 1.2), Vector3::zeros(), Vector3::z());
        // The target sits on the optical axis: the image centre.
        let c = cam.project(&Vector3::zeros()).unwrap();
        assert!((c[0] - 32.0).abs() < 1e-9 && (c[1] - 24.0).abs() < 1e-9, "{c:?}");
        // A point above the target appears above the centre (smaller v).
        assert!(cam.project(&Vector3::new(0.0, 0.0, 0.1)).unwrap()[1] < 24.0);
        assert!(cam.project(&Vector3::new(3.0, 1.5, 3.6)).is_none());
    }

    #[test]
    fn renders_a_box_where_it_projects_and_hides_it() {
        let mut scene = Scene::new(0.002);
        let (body, _) = scene.fixed_box(Vector3::new(0.2, 0.2, 0.2), Isometry3::translation(0.0, 0.0, 0.1), colors::YELLOW);
        scene.step(); // fills the broad phase the rays query
        let cam = Camera::look_at(Intrinsics::from_fov(32, 32, 60.0), Vector3::new(0.0, 0.0, 1.0), Vector3::zeros(), Vector3::y());
        let img = cam.render(&scene);
        let centre = (16 * 32 + 16) * 3;
        assert!(img.rgb[centre] > 150 && img.rgb[centre + 2] < 60, "yellow at the centre: {:?}", &img.rgb[centre..centre + 3]);
        assert!((img.depth[16 * 32 + 16] - 0.8).abs() < 1e-3, "depth to the top face {}", img.depth[16 * 32 + 16]);
        assert_eq!(&img.rgb[0..3], &SKY, "corner sees the sky");
        scene.set_hidden(body, true);
        let hidden = cam.render(&scene);
        assert_eq!(&hidden.rgb[centre..centre + 3], &SKY);
        let (rgb, w, h) = decode_png(&img.png(), "test").unwrap();
        assert_eq!((w, h), (32, 32));
        assert_eq!(rgb, img.rgb);
    }
}
