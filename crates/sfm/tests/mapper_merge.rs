//! Segment merging (issue 9: "overlapping segments that share enough 3D points are merged by a
//! robust Sim3"), on a forward-moving tube with exact ground truth.
//!
//! The seam between frames 20 and 21 is thinned to three pairs of 20 true matches each: no image
//! on one side sees the 30 points of the other that registration needs, so the mapper builds two
//! segments, each in its own similarity frame (its own initial pair fixes scale and orientation).
//! The 60 linked point pairs are enough for the merge, which must map one segment into the other
//! by a Sim3 so that the single result matches the ground truth over all 40 frames.

use endosfm_progress::NoProgress;
use endosfm_sfm::mapper::{IncrementalMapper, MapperOptions};
use endosfm_sfm::tube::{generate, TubeProblem, TubeSpec};

mod common;
use common::{accuracy, poses};

const SEAM: u32 = 20;
/// The only pairs across the seam, each with this many true matches.
const SEAM_PAIRS: [(u32, u32); 3] = [(20, 21), (19, 22), (18, 23)];
const SEAM_MATCHES: usize = 20;

fn seam_problem() -> TubeProblem {
    let mut problem = generate(&TubeSpec {
        num_frames: 40,
        num_points: 5000,
        seed: 11,
        ..Default::default()
    });
    let kps = problem.keypoints.clone();
    problem
        .matches
        .retain(|&(a, b), _| (a <= SEAM) == (b <= SEAM) || SEAM_PAIRS.contains(&(a, b)));
    for &(a, b) in &SEAM_PAIRS {
        let m = problem
            .matches
            .get_mut(&(a, b))
            .expect("seam pair has matches");
        // True matches only (same ground-truth point), spread over the list.
        let truth: Vec<(u32, u32)> = m
            .iter()
            .copied()
            .filter(|&(i, j)| {
                let (pi, pj) = (kps[&a][i as usize].1, kps[&b][j as usize].1);
                pi.is_some() && pi == pj
            })
            .collect();
        assert!(
            truth.len() > 4 * SEAM_MATCHES,
            "seam pair {a}-{b}: {}",
            truth.len()
        );
        let stride = truth.len() / SEAM_MATCHES;
        *m = truth
            .into_iter()
            .step_by(stride)
            .take(SEAM_MATCHES)
            .collect();
    }
    problem
}

fn check_accuracy(seg: &endosfm_sfm::mapper::Segment, problem: &TubeProblem) {
    let (rot, ate, path) = accuracy(&poses(seg), &problem.poses).unwrap();
    eprintln!(
        "{} images: median rotation error {rot:.4} deg, ATE {ate:.5} on path {path:.3}",
        seg.images.len()
    );
    assert!(rot < 0.5, "rotation error {rot}");
    assert!(ate < 0.01 * path, "ATE {ate} vs path {path}");
}

#[test]
fn segments_linked_by_shared_points_merge_into_one_accurate_model() {
    let problem = seam_problem();
    let input = problem.to_input();

    // Control: with merging out of reach, the seam splits the run into its two halves.
    let split = IncrementalMapper::new(MapperOptions {
        merge_min_common_points: 10_000,
        ..Default::default()
    })
    .run(&input, &NoProgress);
    let sizes: Vec<usize> = split.segments.iter().map(|s| s.images.len()).collect();
    assert_eq!(sizes, vec![20, 20], "{:?}", split.summaries);
    assert_eq!(split.stats.num_merged_segments, 0);
    for seg in &split.segments {
        check_accuracy(seg, &problem);
    }

    let out = IncrementalMapper::new(MapperOptions::default()).run(&input, &NoProgress);
    eprintln!("{:?}\n{:?}", out.summaries, out.stats);
    assert_eq!(out.stats.num_merged_segments, 1);
    assert_eq!(out.segments.len(), 1);
    let seg = &out.segments[0];
    assert_eq!(seg.images.len(), 40);
    assert_eq!(out.summaries[0].first_image, "frame_000001.png");
    assert_eq!(out.summaries[0].last_image, "frame_000040.png");
    // One Sim3 for all 40 frames: a wrong merge transform would break this across the seam.
    check_accuracy(seg, &problem);
    assert!(seg.mean_reprojection_error() < 1.5);
}
