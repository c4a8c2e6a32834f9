//! What the mapper reads: cameras, images with keypoints, and the correspondence graph of the
//! verified image pairs, built in memory (`endosfm-controllers`' `mapper_input` reads it from any
//! COLMAP database, ours or COLMAP's own).

use std::collections::{BTreeMap, BTreeSet};

use endosfm_geometry::Camera;
use nalgebra::Vector2;

use crate::correspondence::{CorrespondenceError, CorrespondenceGraph};

/// Why a database cannot be mapped.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// The database could not be read.
    #[error("reading the database: {0}")]
    Database(#[from] endosfm_colmap::Error),
    /// An image names a camera that is not in the `cameras` table.
    #[error("image {image_id} ('{name}') refers to camera {camera_id}, which is not in the cameras table")]
    UnknownCamera {
        /// The image's id.
        image_id: u32,
        /// The image's name.
        name: String,
        /// The camera id it names.
        camera_id: u32,
    },
    /// A camera model without projection functions.
    #[error("camera {camera_id}: model {model} is not supported by the mapper: {reason}")]
    UnsupportedCamera {
        /// The camera's id.
        camera_id: u32,
        /// Its COLMAP model name.
        model: String,
        /// Why the mapper cannot use it.
        reason: String,
    },
    /// A verified pair that contradicts the keypoints.
    #[error("two_view_geometries: {0}")]
    Correspondence(#[from] CorrespondenceError),
    /// An image list names an image the database does not have.
    #[error("{source_name}: line {line}: no image named '{name}' in the database")]
    UnknownListedImage {
        /// What names the list in messages (its path).
        source_name: String,
        /// 1-based line number.
        line: usize,
        /// The name on that line.
        name: String,
    },
}

/// Parses an image list (COLMAP's `image_list_path`: one image name per line, blank lines
/// ignored) against the database's images and returns the listed image ids. `source_name`
/// (usually the file's path) names the list in errors; an unknown name is an error with its line.
pub fn parse_image_list(
    text: &str,
    source_name: &str,
    images: &[(u32, String)],
) -> Result<BTreeSet<u32>, InputError> {
    let by_name: BTreeMap<&str, u32> = images.iter().map(|(id, n)| (n.as_str(), *id)).collect();
    let mut ids = BTreeSet::new();
    for (k, line) in text.lines().enumerate() {
        // Trailing spaces and CR (a list written on Windows) are not part of a name.
        let name = line.trim_end();
        if name.trim().is_empty() {
            continue;
        }
        match by_name.get(name) {
            Some(&id) => {
                ids.insert(id);
            }
            None => {
                return Err(InputError::UnknownListedImage {
                    source_name: source_name.to_string(),
                    line: k + 1,
                    name: name.to_string(),
                })
            }
        }
    }
    Ok(ids)
}

/// A camera and whether its intrinsics are trusted (calibration or prior focal length).
#[derive(Debug, Clone, PartialEq)]
pub struct InputCamera {
    /// Intrinsics.
    pub camera: Camera,
    /// True: hold the intrinsics fixed in bundle adjustment.
    pub calibrated: bool,
}

/// One image: its name, camera and keypoint positions (pixels, COLMAP convention; f32 as in
/// COLMAP databases, half the memory of f64 over thousands of keypoints per frame).
#[derive(Debug, Clone, PartialEq)]
pub struct InputImage {
    /// Name (usually the frame file name; frame order follows it).
    pub name: String,
    /// Camera id.
    pub camera_id: u32,
    /// Keypoint positions.
    pub keypoints: Vec<Vector2<f32>>,
}

/// Everything the incremental mapper needs.
#[derive(Debug, Clone, Default)]
pub struct MapperInput {
    /// Cameras by id.
    pub cameras: BTreeMap<u32, InputCamera>,
    /// Images by id.
    pub images: BTreeMap<u32, InputImage>,
    /// Verified correspondences.
    pub graph: CorrespondenceGraph,
    /// Number of two-view geometries read but not used (degenerate, watermark, too few inliers).
    pub num_skipped_pairs: usize,
}

impl MapperInput {
    /// An empty input.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds a camera.
    pub fn add_camera(&mut self, camera_id: u32, camera: Camera, calibrated: bool) {
        self.cameras
            .insert(camera_id, InputCamera { camera, calibrated });
    }

    /// Adds an image; its camera must have been added. Keypoints are stored as f32.
    pub fn add_image(
        &mut self,
        image_id: u32,
        name: &str,
        camera_id: u32,
        keypoints: Vec<Vector2<f64>>,
    ) -> Result<(), InputError> {
        let kps = keypoints.iter().map(|k| k.cast::<f32>()).collect();
        self.add_image_f32(image_id, name, camera_id, kps)
    }

    /// [`Self::add_image`] with f32 keypoints (a database's own precision).
    pub fn add_image_f32(
        &mut self,
        image_id: u32,
        name: &str,
        camera_id: u32,
        keypoints: Vec<Vector2<f32>>,
    ) -> Result<(), InputError> {
        if !self.cameras.contains_key(&camera_id) {
            return Err(InputError::UnknownCamera {
                image_id,
                name: name.to_string(),
                camera_id,
            });
        }
        self.graph.add_image(image_id, keypoints.len() as u32);
        self.images.insert(
            image_id,
            InputImage {
                name: name.to_string(),
                camera_id,
                keypoints,
            },
        );
        Ok(())
    }

    /// Adds the verified inlier matches of a pair.
    pub fn add_pair(
        &mut self,
        image1: u32,
        image2: u32,
        matches: &[(u32, u32)],
    ) -> Result<(), InputError> {
        Ok(self.graph.add_pair(image1, image2, matches)?)
    }

    /// Number of image pairs with verified correspondences.
    pub fn num_pairs(&self) -> usize {
        self.graph.pairs().count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn image_list_names_map_to_ids_and_unknown_names_name_their_line() {
        let images = vec![
            (1, "a.png".to_string()),
            (2, "b.png".to_string()),
            (3, "c d.png".to_string()),
        ];
        let ids = parse_image_list("a.png\r\n\nc d.png  \na.png\n", "list.txt", &images).unwrap();
        assert_eq!(ids.into_iter().collect::<Vec<_>>(), vec![1, 3]);
        let e = parse_image_list("a.png\nz.png\n", "keyframes.txt", &images).unwrap_err();
        assert_eq!(
            e.to_string(),
            "keyframes.txt: line 2: no image named 'z.png' in the database"
        );
    }
}
