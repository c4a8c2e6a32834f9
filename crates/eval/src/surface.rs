//! The surface error of a reconstructed segment against a rendered scene's true wall. Each 3D
//! point, Sim3-aligned into the truth's frame, is compared with where the true wall lies along the
//! ray from the true camera of the point's first observation, at that frame's time: a deforming
//! wall is met where it was when the point was seen (issue #23: pose error and surface error
//! against the deformed ground truth). The error is the point's distance to the wall's tangent
//! plane at that hit (point-to-plane), not the gap along the ray, which grows without bound for
//! rays that graze the wall. Errors are in the truth's units (mm for rendered scenes).

use std::collections::HashMap;

use endosfm_colmap::Reconstruction;
use endosfm_geometry::{stats, Sim3};
use nalgebra::Vector3;

/// Where a ray meets the true wall of the frame named `image`: the distance along the unit
/// direction `dir` from `origin` and the wall's unit normal there; None when it misses or the
/// frame is unknown. Rays come grouped by frame (sorted by image name).
pub trait WallTruth {
    /// The ray's first hit of the wall at `image`'s time: (distance, normal).
    fn ray_hit(
        &self,
        image: &str,
        origin: &Vector3<f64>,
        dir: &Vector3<f64>,
    ) -> Option<(f64, Vector3<f64>)>;
}

/// The distances of a segment's points to the true wall where their first observation's ray meets it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SurfaceErrors {
    /// Points measured (those whose ray met the wall).
    pub points: usize,
    /// Points whose first observation's frame is not in the truth or whose ray missed the wall.
    pub unmeasured: usize,
    /// Median distance of a point to the wall's tangent plane where its ray meets the wall.
    pub median: f64,
    /// Its 90th percentile.
    pub p90: f64,
    /// Median of that distance divided by the ray's distance to the wall (a fraction of depth).
    pub median_relative: f64,
}

/// The surface errors of `model`'s points, aligned by `sim3` (estimate → truth), against `wall`;
/// the rays start at `truth`'s camera centres, found by image name. None when no point is
/// measured.
pub fn surface_errors(
    model: &Reconstruction,
    truth: &Reconstruction,
    sim3: &Sim3,
    wall: &dyn WallTruth,
) -> Option<SurfaceErrors> {
    let centres: HashMap<&str, Vector3<f64>> = truth
        .images()
        .values()
        .filter_map(|im| Some((im.name.as_str(), im.projection_center()?)))
        .collect();
    // Rays grouped by frame, so that a wall truth that builds one mesh per frame builds each once.
    let mut rays: Vec<(&str, Vector3<f64>, Vector3<f64>)> = Vec::new();
    let mut unmeasured = 0usize;
    for point in model.points3d().values() {
        let seen = point
            .track
            .first()
            .and_then(|e| model.image(e.image_id))
            .and_then(|im| Some((im.name.as_str(), *centres.get(im.name.as_str())?)));
        match seen {
            Some((name, centre)) => {
                rays.push((name, centre, sim3.transform_point(&point.xyz) - centre))
            }
            None => unmeasured += 1,
        }
    }
    rays.sort_by(|a, b| a.0.cmp(b.0));
    let (mut errors, mut relative) = (Vec::new(), Vec::new());
    for (name, centre, ray) in rays {
        let range = ray.norm();
        let dir = ray / range;
        match (range > 0.0)
            .then(|| wall.ray_hit(name, &centre, &dir))
            .flatten()
        {
            Some((depth, normal)) if depth > 0.0 => {
                let error = ((range - depth) * dir.dot(&normal)).abs();
                errors.push(error);
                relative.push(error / depth);
            }
            _ => unmeasured += 1,
        }
    }
    Some(SurfaceErrors {
        points: errors.len(),
        unmeasured,
        median: stats::median(&errors)?,
        p90: stats::percentile(&errors, 90.0)?,
        median_relative: stats::median(&relative)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use endosfm_colmap::{Image, Point2D, TrackElement};
    use endosfm_geometry::{Camera, CameraModelId, Rigid3};
    use nalgebra::UnitQuaternion;

    /// A wall that is the plane z = 10 of the truth's frame, for every frame but "gone.png".
    struct Plane;
    impl WallTruth for Plane {
        fn ray_hit(
            &self,
            image: &str,
            o: &Vector3<f64>,
            d: &Vector3<f64>,
        ) -> Option<(f64, Vector3<f64>)> {
            (image != "gone.png" && d.z > 1e-12).then(|| ((10.0 - o.z) / d.z, -Vector3::z()))
        }
    }

    /// A model with one camera at the origin (in its own frame) looking along +z and `points`
    /// seen by it; scaled and moved by `to_model` from the truth's frame.
    fn model(points: &[Vector3<f64>], name: &str, to_model: &Sim3) -> Reconstruction {
        let mut rec = Reconstruction::new();
        rec.add_camera(
            1,
            Camera::new(CameraModelId::Pinhole, 64, 64, vec![50.0, 50.0, 32.0, 32.0]).unwrap(),
        );
        let truth_pose = Rigid3::identity();
        let pose = to_model.transform_pose(&truth_pose);
        let p2d = points.iter().map(|_| Point2D::new(1.0, 1.0)).collect();
        rec.add_image(Image::new(1, 1, name, p2d)).unwrap();
        rec.register_image(1, pose).unwrap();
        for (k, p) in points.iter().enumerate() {
            let id = rec
                .add_point3d(to_model.transform_point(p), [0; 3], vec![])
                .unwrap();
            rec.add_observation(
                id,
                TrackElement {
                    image_id: 1,
                    point2d_idx: k as u32,
                },
            )
            .unwrap();
        }
        rec
    }

    #[test]
    fn points_on_the_wall_have_no_error_and_offsets_are_measured_in_truth_units() {
        let on_wall = [Vector3::new(0.0, 0.0, 10.0), Vector3::new(3.0, -2.0, 10.0)];
        let truth = model(&on_wall, "f.png", &Sim3::identity());
        // The estimate in a frame of its own: scale 0.5, rotated and moved.
        let to_model = Sim3::new(
            0.5,
            UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let mut points = on_wall.to_vec();
        // 1 mm in front of the wall, straight ahead of the camera at the origin.
        points.push(Vector3::new(0.0, 0.0, 9.0));
        // On an oblique ray, 2 units short of the wall along the ray: 2·cos 60° = 1 from its plane.
        let oblique = Vector3::new(3f64.sqrt(), 0.0, 1.0) / 2.0;
        points.push(oblique * (20.0 - 2.0));
        let estimate = model(&points, "f.png", &to_model);
        let e = surface_errors(&estimate, &truth, &to_model.inverse(), &Plane).unwrap();
        assert_eq!((e.points, e.unmeasured), (4, 0));
        // Errors 0, 0, 1, 1: median 0.5, p90 1.
        assert!((e.median - 0.5).abs() < 1e-9, "{e:?}");
        assert!((e.p90 - 1.0).abs() < 1e-9, "{e:?}");
        // A frame the wall truth does not know: counted, not measured.
        let lost = model(&on_wall, "gone.png", &Sim3::identity());
        let truth_lost = model(&on_wall, "gone.png", &Sim3::identity());
        assert!(surface_errors(&lost, &truth_lost, &Sim3::identity(), &Plane).is_none());
    }
}
