//! BA on a colmap Reconstruction through the adapter matches BA on the plain problem.

use endosfm_colmap::Reconstruction;
use endosfm_colmap::{Image, Point2D, TrackElement};
use endosfm_sfm::bundle_adjustment::synthetic::{generate, SyntheticSpec};
use endosfm_sfm::bundle_adjustment::{
    global_bundle_adjustment, global_bundle_adjustment_reconstruction,
    local_bundle_adjustment_reconstruction, BaOptions, BaProblem, ReconstructionProblem,
};

/// Builds a reconstruction with ids offset from the problem indices (camera 7, images 11.., points
/// from add_point3d) plus one unregistered image, to exercise the id mapping.
fn to_reconstruction(p: &BaProblem) -> Reconstruction {
    let mut rec = Reconstruction::new();
    for (c, cam) in p.cameras.iter().enumerate() {
        rec.add_camera(7 + c as u32, cam.clone());
    }
    let mut per_image: Vec<Vec<(usize, Point2D)>> = vec![Vec::new(); p.images.len()];
    for o in &p.observations {
        per_image[o.image].push((o.point, Point2D::new(o.uv.x, o.uv.y)));
    }
    for (i, img) in p.images.iter().enumerate() {
        let pts = per_image[i].iter().map(|(_, q)| *q).collect();
        rec.add_image(Image::new(
            11 + i as u32,
            7 + img.camera as u32,
            format!("{i}.png"),
            pts,
        ))
        .unwrap();
        rec.register_image(11 + i as u32, img.cam_from_world)
            .unwrap();
    }
    rec.add_image(Image::new(
        999,
        7,
        "unregistered.png",
        vec![Point2D::new(1.0, 2.0)],
    ))
    .unwrap();
    let mut tracks: Vec<Vec<TrackElement>> = vec![Vec::new(); p.points.len()];
    for (i, list) in per_image.iter().enumerate() {
        for (k, (j, _)) in list.iter().enumerate() {
            tracks[*j].push(TrackElement {
                image_id: 11 + i as u32,
                point2d_idx: k as u32,
            });
        }
    }
    for (j, x) in p.points.iter().enumerate() {
        rec.add_point3d(*x, [0, 0, 0], tracks[j].clone()).unwrap();
    }
    rec
}

#[test]
fn adapter_round_trip_and_global_ba() {
    let syn = generate(&SyntheticSpec {
        num_images: 10,
        num_points: 200,
        seed: 8,
        ..Default::default()
    });
    let mut rec = to_reconstruction(&syn.initial);
    let rp = ReconstructionProblem::new(&rec);
    assert_eq!(rp.problem.images.len(), 10);
    assert_eq!(
        rp.problem.observations.len(),
        syn.initial.observations.len()
    );
    assert_eq!(rp.image_index(13), Some(2));
    assert_eq!(rp.image_index(999), None);

    let mut plain = syn.initial.clone();
    let opts = BaOptions::default();
    let a = global_bundle_adjustment(&mut plain, &opts).unwrap();
    let b = global_bundle_adjustment_reconstruction(&mut rec, &opts).unwrap();
    assert!(
        (a.final_cost - b.final_cost).abs() < 1e-9 * a.final_cost,
        "{} vs {}",
        a.final_cost,
        b.final_cost
    );
    assert_eq!(a.iterations, b.iterations);
    // Written back: poses, intrinsics, points, and the mean error matches the final cost.
    let back = ReconstructionProblem::new(&rec);
    assert!((back.problem.cost(opts.loss).0 - b.final_cost).abs() < 1e-9 * b.final_cost);
    assert_eq!(rec.cameras[&7].params, plain.cameras[0].params);
    assert!(rec.mean_reprojection_error() < 1.5);
    assert!(rec.image(999).unwrap().cam_from_world.is_none());
}

#[test]
fn local_ba_on_reconstruction_keeps_other_images() {
    let syn = generate(&SyntheticSpec {
        num_images: 10,
        num_points: 200,
        seed: 9,
        ..Default::default()
    });
    let mut rec = to_reconstruction(&syn.initial);
    let before = rec.clone();
    let s = local_bundle_adjustment_reconstruction(&mut rec, &[15, 16, 999], &BaOptions::default())
        .unwrap();
    assert!(s.final_cost < s.initial_cost);
    for (&id, img) in rec.images() {
        let old = before.image(id).unwrap();
        if id == 15 || id == 16 {
            assert_ne!(img.cam_from_world, old.cam_from_world);
        } else {
            assert_eq!(img.cam_from_world, old.cam_from_world, "image {id}");
        }
    }
}
