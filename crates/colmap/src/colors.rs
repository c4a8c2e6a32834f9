use std::collections::BTreeMap;

use image::RgbImage;

use crate::error::{Error, Result};
use crate::reconstruction::Reconstruction;

/// Bilinear RGB sample at `(x, y)` in COLMAP image coordinates (top-left pixel centre at
/// (0.5, 0.5)), or `None` when one of the four neighbouring pixel centres lies outside the image
/// (COLMAP skips such observations rather than clamping).
pub fn sample_bilinear(image: &RgbImage, x: f64, y: f64) -> Option<[f64; 3]> {
    // Pixel-centre coordinates: pixel (i, j) has its centre at (i, j).
    let (u, v) = (x - 0.5, y - 0.5);
    if !(u.is_finite() && v.is_finite()) {
        return None;
    }
    let (u0, v0) = (u.floor(), v.floor());
    let (w, h) = (image.width() as f64, image.height() as f64);
    if u0 < 0.0 || v0 < 0.0 || u0 + 1.0 >= w || v0 + 1.0 >= h {
        return None;
    }
    let (du, dv) = (u - u0, v - v0);
    let (i, j) = (u0 as u32, v0 as u32);
    let px = |a: u32, b: u32| image.get_pixel(a, b).0;
    let (p00, p10, p01, p11) = (px(i, j), px(i + 1, j), px(i, j + 1), px(i + 1, j + 1));
    Some(std::array::from_fn(|k| {
        let top = p00[k] as f64 * (1.0 - du) + p10[k] as f64 * du;
        let bottom = p01[k] as f64 * (1.0 - du) + p11[k] as f64 * du;
        top * (1.0 - dv) + bottom * dv
    }))
}

/// Sums of colour samples per 3D point of one reconstruction.
///
/// Point colours from the images, as COLMAP's mapper extracts them: every observation of a point
/// samples its image bilinearly at the keypoint, and the point gets the rounded mean of its
/// samples. Images are added one at a time, so a caller can stream frames (e.g. a second decode of
/// a video) without holding them all.
#[derive(Debug, Clone, Default)]
pub struct ColorAccumulator {
    sums: BTreeMap<u64, ([f64; 3], u32)>,
    images: usize,
}

impl ColorAccumulator {
    /// No samples yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Samples `rgb` at every triangulated 2D point of image `image_id`; returns the number of
    /// samples taken. The image must have its camera's size: keypoints are in that frame, and a
    /// differently sized file (e.g. the source video before `--max-side`) would give wrong colours
    /// silently.
    pub fn add_image(
        &mut self,
        rec: &Reconstruction,
        image_id: u32,
        rgb: &RgbImage,
    ) -> Result<usize> {
        let image = rec
            .image(image_id)
            .ok_or_else(|| Error::Invalid(format!("colours: no image with id {image_id}")))?;
        let camera = rec.cameras.get(&image.camera_id).ok_or_else(|| {
            Error::Invalid(format!(
                "colours: image {} refers to missing camera {}",
                image.name, image.camera_id
            ))
        })?;
        if (rgb.width() as u64, rgb.height() as u64) != (camera.width, camera.height) {
            return Err(Error::Invalid(format!(
                "colours: image {} is {}x{} but its camera (and keypoints) are {}x{}",
                image.name,
                rgb.width(),
                rgb.height(),
                camera.width,
                camera.height
            )));
        }
        let mut n = 0;
        for p in &image.points2d {
            let Some(pid) = p.point3d_id else { continue };
            let Some(c) = sample_bilinear(rgb, p.xy.x, p.xy.y) else {
                continue;
            };
            let e = self.sums.entry(pid).or_insert(([0.0; 3], 0));
            for k in 0..3 {
                e.0[k] += c[k];
            }
            e.1 += 1;
            n += 1;
        }
        self.images += 1;
        Ok(n)
    }

    /// Number of images added.
    pub fn num_images(&self) -> usize {
        self.images
    }

    /// Sets every sampled point's colour to the rounded mean of its samples; points without a
    /// sample (every observation at the border, or their images missing) keep their colour.
    /// Returns the number of points coloured.
    pub fn apply(&self, rec: &mut Reconstruction) -> usize {
        let mut n = 0;
        for (id, _, color, _) in rec.points3d_mut() {
            if let Some((sum, count)) = self.sums.get(&id) {
                *color = std::array::from_fn(|k| {
                    (sum[k] / *count as f64).round().clamp(0.0, 255.0) as u8
                });
                n += 1;
            }
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reconstruction::{Image, Point2D, TrackElement};
    use endosfm_geometry::{Camera, CameraModelId, Rigid3};
    use nalgebra::Vector3;

    /// An image whose channels are affine in the pixel centre (i, j): bilinear interpolation of
    /// an affine function is exact, so every sample has a closed-form truth.
    fn affine_image(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |i, j| {
            image::Rgb([(2 * i) as u8, (3 * j) as u8, (i + j) as u8])
        })
    }

    fn truth(x: f64, y: f64) -> [f64; 3] {
        let (u, v) = (x - 0.5, y - 0.5);
        [2.0 * u, 3.0 * v, u + v]
    }

    #[test]
    fn bilinear_is_exact_on_affine_images_and_rejects_the_border() {
        let img = affine_image(40, 30);
        for &(x, y) in &[(0.5, 0.5), (1.25, 7.75), (20.0, 10.3), (39.49, 29.49)] {
            let c = sample_bilinear(&img, x, y).unwrap();
            let t = truth(x, y);
            for k in 0..3 {
                assert!((c[k] - t[k]).abs() < 1e-9, "{x},{y}: {c:?} vs {t:?}");
            }
        }
        // Pixel centres: exact pixel values.
        assert_eq!(sample_bilinear(&img, 3.5, 4.5).unwrap(), [6.0, 12.0, 7.0]);
        for &(x, y) in &[
            (0.49, 5.0),
            (5.0, 0.4),
            (39.5, 5.0),
            (5.0, 29.5),
            (f64::NAN, 1.0),
        ] {
            assert!(sample_bilinear(&img, x, y).is_none(), "{x},{y}");
        }
    }

    #[test]
    fn mean_of_observations_rounded_and_size_checked() {
        let mut rec = Reconstruction::new();
        rec.add_camera(
            1,
            Camera::new(CameraModelId::Pinhole, 40, 30, vec![30.0, 30.0, 20.0, 15.0]).unwrap(),
        );
        let obs = [(1u32, 10.2, 5.7), (2, 12.9, 6.1), (3, 0.2, 0.2)];
        for &(id, x, y) in &obs {
            rec.add_image(Image::new(
                id,
                1,
                format!("im{id}.png"),
                vec![Point2D::new(x, y)],
            ))
            .unwrap();
            rec.register_image(id, Rigid3::identity()).unwrap();
        }
        let track: Vec<TrackElement> = obs
            .iter()
            .map(|o| TrackElement {
                image_id: o.0,
                point2d_idx: 0,
            })
            .collect();
        let pid = rec
            .add_point3d(Vector3::new(0.0, 0.0, 1.0), [128; 3], track)
            .unwrap();
        let lonely = rec
            .add_point3d(Vector3::new(0.0, 0.0, 2.0), [128; 3], vec![])
            .unwrap();
        let img = affine_image(40, 30);
        let mut acc = ColorAccumulator::new();
        assert_eq!(acc.add_image(&rec, 1, &img).unwrap(), 1);
        assert_eq!(acc.add_image(&rec, 2, &img).unwrap(), 1);
        // The third observation is outside the interpolation domain: no sample.
        assert_eq!(acc.add_image(&rec, 3, &img).unwrap(), 0);
        assert_eq!(acc.apply(&mut rec), 1);
        let (a, b) = (truth(10.2, 5.7), truth(12.9, 6.1));
        let expect: [u8; 3] = std::array::from_fn(|k| ((a[k] + b[k]) / 2.0).round() as u8);
        assert_eq!(rec.point3d(pid).unwrap().color, expect);
        assert_eq!(rec.point3d(lonely).unwrap().color, [128; 3]);

        let small = affine_image(20, 30);
        let err = acc.add_image(&rec, 1, &small).unwrap_err().to_string();
        assert!(err.contains("20x30") && err.contains("40x30"), "{err}");
        assert!(acc.add_image(&rec, 99, &img).is_err());
    }
}
