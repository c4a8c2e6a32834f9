use std::path::{Path, PathBuf};

use image::GrayImage;

use crate::error::{Result, VideoError};
use crate::mask::{save_gray_png, EndoscopeMask};
use crate::specular::{weight_to_gray, WeightMap};

/// 255 where `mask` is valid, `specular` (from [`crate::specular_pixels`]) is 0 and the
/// specularity weight is at most `max_weight`; else 0.
pub fn combined_mask(
    mask: &EndoscopeMask,
    specular: &GrayImage,
    weights: &WeightMap,
    max_weight: f32,
) -> Result<GrayImage> {
    if mask.mask.dimensions() != weights.dimensions()
        || specular.dimensions() != weights.dimensions()
    {
        return Err(VideoError::InvalidOption(format!(
            "mask is {}x{}, the specularity map {}x{}",
            mask.width(),
            mask.height(),
            weights.width(),
            weights.height()
        )));
    }
    let data = mask
        .mask
        .as_raw()
        .iter()
        .zip(weights.as_raw())
        .zip(specular.as_raw())
        .map(|((&m, &w), &s)| {
            if m != 0 && s == 0 && w <= max_weight {
                255
            } else {
                0
            }
        })
        .collect();
    Ok(GrayImage::from_raw(mask.width(), mask.height(), data).expect("size"))
}

/// Writes the masks of a run into one folder (see the module docs).
///
/// `--save-masks`: mask PNGs for inspection and for COLMAP.
///
/// Layout under the chosen folder:
/// - `endoscope_mask.png`: the endoscope mask (255 valid, 0 ignored);
/// - `specular/<image name>.png`: the specularity weight of each frame, `round(255 w)`;
/// - `colmap/<image name>.png`: endoscope mask minus the (dilated) specular pixels and minus
///   pixels of specularity weight above [`MaskWriter::max_weight`], named as COLMAP's
///   `ImageReader.mask_path` expects (`<image name>.png`), so a COLMAP baseline run can use the
///   same masks.
#[derive(Debug, Clone)]
pub struct MaskWriter {
    dir: PathBuf,
    /// Specularity weight above which a pixel is dropped from the COLMAP mask.
    pub max_weight: f32,
}

impl MaskWriter {
    /// Creates `dir` (and its sub-folders) if needed.
    pub fn new(dir: &Path) -> Result<Self> {
        for d in [dir.to_path_buf(), dir.join("specular"), dir.join("colmap")] {
            std::fs::create_dir_all(&d).map_err(|e| VideoError::io(&d, e))?;
        }
        Ok(MaskWriter {
            dir: dir.to_path_buf(),
            max_weight: 0.5,
        })
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Writes `endoscope_mask.png`.
    pub fn write_endoscope(&self, mask: &EndoscopeMask) -> Result<PathBuf> {
        let p = self.dir.join("endoscope_mask.png");
        mask.save_png(&p)?;
        Ok(p)
    }

    /// Writes the specularity picture and the COLMAP mask of one frame; returns their paths.
    pub fn write_frame(
        &self,
        image_name: &str,
        mask: &EndoscopeMask,
        specular: &GrayImage,
        weights: &WeightMap,
    ) -> Result<(PathBuf, PathBuf)> {
        let spec = self.dir.join("specular").join(format!("{image_name}.png"));
        save_gray_png(&weight_to_gray(weights), &spec)?;
        let colmap = self.dir.join("colmap").join(format!("{image_name}.png"));
        save_gray_png(
            &combined_mask(mask, specular, weights, self.max_weight)?,
            &colmap,
        )?;
        Ok((spec, colmap))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::specular::{specular_pixels, specularity_weight};

    #[test]
    fn writes_the_documented_layout() {
        let d = tempfile::tempdir().unwrap();
        let w = MaskWriter::new(&d.path().join("masks")).unwrap();
        let mut gray = GrayImage::from_pixel(32, 24, image::Luma([100]));
        gray.put_pixel(16, 12, image::Luma([255]));
        let mut m = EndoscopeMask::full(32, 24);
        m.mask.put_pixel(0, 0, image::Luma([0]));
        let weights = specularity_weight(&gray);
        let endo = w.write_endoscope(&m).unwrap();
        let px = specular_pixels(&gray);
        let (spec, colmap) = w
            .write_frame("frame_000007.png", &m, &px, &weights)
            .unwrap();
        assert!(endo.ends_with("masks/endoscope_mask.png"));
        assert!(spec.ends_with("masks/specular/frame_000007.png.png"));
        assert!(colmap.ends_with("masks/colmap/frame_000007.png.png"));
        let c = image::open(&colmap).unwrap().to_luma8();
        assert_eq!(c.get_pixel(0, 0)[0], 0, "outside the endoscope mask");
        assert_eq!(c.get_pixel(16, 12)[0], 0, "on the highlight");
        assert_eq!(c.get_pixel(30, 2)[0], 255, "valid tissue");
        let s = image::open(&spec).unwrap().to_luma8();
        assert_eq!(s, weight_to_gray(&weights));
        assert_eq!(
            c.get_pixel(17, 13)[0],
            0,
            "next to the highlight (dilation)"
        );
        assert_eq!(c.pixels().filter(|p| p[0] == 0).count(), 1 + 9);
        assert!(combined_mask(&EndoscopeMask::full(3, 3), &px, &weights, 0.5).is_err());
    }
}
