use image::{GrayImage, ImageBuffer, Luma};

use crate::imgproc::{dilate3x3, gaussian_kernel, separable_blur};

/// A per-pixel weight image with values in [0, 1].
pub type WeightMap = ImageBuffer<Luma<f32>, Vec<f32>>;

/// The parameters of the specularity mask; `Default` is the paper's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpecularityParams {
    /// Threshold on gray / 255 (strictly greater is specular).
    pub threshold: f32,
    /// Apply the 3x3 dilation.
    pub dilate: bool,
    /// Gaussian kernel size (odd).
    pub kernel_size: usize,
    /// Gaussian standard deviation in pixels.
    pub sigma: f64,
}

impl Default for SpecularityParams {
    fn default() -> Self {
        SpecularityParams {
            threshold: 0.7,
            dilate: true,
            kernel_size: 9,
            sigma: 4.0,
        }
    }
}

impl SpecularityParams {
    /// The smallest 8-bit gray level counted as specular (256 when none is).
    pub fn threshold_level(&self) -> u16 {
        (0u16..=255)
            .find(|&v| v as f32 / 255.0 > self.threshold)
            .unwrap_or(256)
    }
}

/// Specular pixels with the paper's parameters: 255 where `gray / 255 > 0.7` after a 3x3 dilation,
/// else 0.
pub fn specular_pixels(gray: &GrayImage) -> GrayImage {
    specular_pixels_with(gray, &SpecularityParams::default())
}

/// [`specular_pixels`] with explicit parameters.
pub fn specular_pixels_with(gray: &GrayImage, p: &SpecularityParams) -> GrayImage {
    let t = p.threshold_level();
    let bin: Vec<u8> = gray
        .as_raw()
        .iter()
        .map(|&v| if (v as u16) >= t { 255 } else { 0 })
        .collect();
    let bin = GrayImage::from_raw(gray.width(), gray.height(), bin).expect("size");
    if p.dilate {
        dilate3x3(&bin)
    } else {
        bin
    }
}

/// The paper's specularity weight for every pixel of `gray`, in [0, 1].
///
/// The specularity mask of E-SuperPoint (Barbed et al.): pixels brighter than 0.7 (gray on
/// [0, 1]), dilated with a 3x3 square, then blurred with a 9x9 Gaussian of sigma 4. The result is a
/// weight in [0, 1] per pixel, 1 on and next to highlights, 0 far from them; the feature stage
/// drops (or down-weights) keypoints where it is high.
///
/// Borders use reflect-101 (OpenCV's default for `GaussianBlur`), the threshold is strict
/// (`v / 255 > 0.7`, i.e. gray level 179 and above).
pub fn specularity_weight(gray: &GrayImage) -> WeightMap {
    specularity_weight_with(gray, &SpecularityParams::default())
}

/// [`specularity_weight`] with explicit parameters.
pub fn specularity_weight_with(gray: &GrayImage, p: &SpecularityParams) -> WeightMap {
    let (w, h) = (gray.width() as usize, gray.height() as usize);
    let spec = specular_pixels_with(gray, p);
    if spec.as_raw().iter().all(|&v| v == 0) {
        return WeightMap::new(w as u32, h as u32);
    }
    let src: Vec<f32> = spec
        .as_raw()
        .iter()
        .map(|&v| if v != 0 { 1.0 } else { 0.0 })
        .collect();
    let k = gaussian_kernel(p.kernel_size.max(1) | 1, p.sigma);
    let mut out = separable_blur(&src, w, h, &k);
    // Float sums of a normalised kernel can exceed 1 by an ulp.
    for v in &mut out {
        *v = v.clamp(0.0, 1.0);
    }
    WeightMap::from_raw(w as u32, h as u32, out).expect("size")
}

/// An 8-bit picture of a weight map (`round(255 w)`), for `--save-masks`.
pub fn weight_to_gray(weights: &WeightMap) -> GrayImage {
    let data = weights
        .as_raw()
        .iter()
        .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    GrayImage::from_raw(weights.width(), weights.height(), data).expect("size")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::imgproc::reflect101;

    #[test]
    fn threshold_is_strict_at_0_7() {
        let p = SpecularityParams::default();
        assert_eq!(p.threshold_level(), 179); // 178/255 = 0.698, 179/255 = 0.702
        let g = GrayImage::from_raw(3, 1, vec![178, 179, 0]).unwrap();
        let s = specular_pixels_with(&g, &SpecularityParams { dilate: false, ..p });
        assert_eq!(s.as_raw(), &vec![0, 255, 0]);
    }

    /// Ground truth by the definition: threshold, 3x3 max filter, direct 9x9 Gaussian sum in f64.
    fn reference(g: &GrayImage) -> Vec<f64> {
        let (w, h) = (g.width() as i64, g.height() as i64);
        let bright = |x: i64, y: i64| -> bool {
            x >= 0
                && y >= 0
                && x < w
                && y < h
                && g.get_pixel(x as u32, y as u32)[0] as f64 / 255.0 > 0.7
        };
        let dil = |x: i64, y: i64| -> f64 {
            let any = (-1..=1).any(|dy| (-1..=1).any(|dx| bright(x + dx, y + dy)));
            if any {
                1.0
            } else {
                0.0
            }
        };
        let k: Vec<f64> = (0..9)
            .map(|i| (-((i as f64 - 4.0).powi(2)) / 32.0).exp())
            .collect();
        let ks: f64 = k.iter().sum();
        let mut out = vec![0.0; (w * h) as usize];
        for y in 0..h {
            for x in 0..w {
                let mut s = 0.0;
                for j in 0..9i64 {
                    for i in 0..9i64 {
                        let yy = reflect101((y + j - 4) as isize, h as usize) as i64;
                        let xx = reflect101((x + i - 4) as isize, w as usize) as i64;
                        s += k[j as usize] * k[i as usize] / (ks * ks) * dil(xx, yy);
                    }
                }
                out[(y * w + x) as usize] = s;
            }
        }
        out
    }

    #[test]
    fn weight_matches_the_definition() {
        // A highlight blob, a single bright pixel near the border and a 178 that must not count.
        let mut g = GrayImage::from_pixel(23, 17, image::Luma([90]));
        for (x, y) in [(10, 8), (11, 8), (10, 9), (0, 1)] {
            g.put_pixel(x, y, image::Luma([250]));
        }
        g.put_pixel(20, 15, image::Luma([178]));
        let w = specularity_weight(&g);
        let r = reference(&g);
        let mut max = 0f32;
        for (a, b) in w.as_raw().iter().zip(&r) {
            assert!((*a as f64 - b).abs() < 1e-6, "{a} vs {b}");
            max = max.max(*a);
        }
        assert!(max > 0.1 && max <= 1.0);
        // Far from every highlight the weight is exactly zero.
        assert_eq!(w.get_pixel(22, 16)[0], 0.0);
        // A fully saturated frame has weight 1 everywhere.
        let sat = specularity_weight(&GrayImage::from_pixel(12, 12, image::Luma([255])));
        assert!(sat.pixels().all(|p| (p[0] - 1.0).abs() < 1e-6));
        let pic = weight_to_gray(&sat);
        assert!(pic.pixels().all(|p| p[0] == 255));
    }
}
