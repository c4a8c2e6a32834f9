//! The refinement stage on in-memory data: aligns the pairs' inliers as the frames stream past,
//! solves the displacements, filters the unconfirmed inliers and returns the refined keypoints.
//! The database reads and the one write are the caller's (`endosfm-controllers`' refine).

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::time::Instant;

use endosfm_colmap::{DbImage as Image, Keypoints, TwoViewGeometry};
use image::GrayImage;
use rayon::prelude::*;

use super::{
    bridging_pairs, local_affines, residual, solve_displacements, AlignedPair, Alignment,
    Constraint, FrameError, Intensity, RefineOptions, RefineSummary, Rejection, Template,
};
use crate::MatchError;
use endosfm_progress::Progress;

/// A frame waiting for its later partners.
struct Cached {
    image: Intensity,
    arrival: usize,
    pending: usize,
}

/// What refining a database's verified pairs reads from it (see [`refine_pairs`]).
#[derive(Debug, Clone, Default)]
pub struct RefineInput {
    /// Every image of the database, in id order.
    pub images: Vec<Image>,
    /// The pairs to refine ([`pairs_to_refine`]) as (smaller id, larger id), each with its
    /// verified geometry from the smaller id to the larger.
    pub pairs: Vec<((u32, u32), TwoViewGeometry)>,
    /// The keypoints of every image in `pairs`.
    pub keypoints: HashMap<u32, Keypoints>,
    /// The camera size (width, height) of every image in `pairs`.
    pub sizes: HashMap<u32, (u32, u32)>,
}

/// What [`refine_pairs`] produced, for the caller to write in one transaction.
#[derive(Debug, Default)]
pub struct Refinement {
    /// The counters and timings of the run.
    pub summary: RefineSummary,
    /// The refined keypoints of every image whose keypoints moved, by image id.
    pub keypoints: Vec<(u32, Keypoints)>,
    /// The pairs whose unconfirmed inliers were removed, as (earlier frame, later frame, the
    /// geometry oriented so).
    pub geometries: Vec<(u32, u32, TwoViewGeometry)>,
}

/// The images of the pairs to refine: partners, keypoints, first unknown and camera size of each,
/// and the pairs' geometries.
struct Paired {
    partners: HashMap<u32, Vec<u32>>,
    keypoints: HashMap<u32, Keypoints>,
    offsets: HashMap<u32, u32>,
    sizes: HashMap<u32, (u32, u32)>,
    /// Number of keypoints (unknowns) over all paired images.
    num: usize,
    /// Verified geometry by (smaller id, larger id).
    geometries: HashMap<(u32, u32), TwoViewGeometry>,
}

impl Paired {
    /// The verified geometry of pair (`a`, `b`), oriented from `a` to `b`.
    fn geometry(&self, a: u32, b: u32) -> Result<Cow<'_, TwoViewGeometry>, MatchError> {
        let g = self.geometries.get(&(a.min(b), a.max(b))).ok_or_else(|| {
            MatchError::Invalid(format!("pair ({a}, {b}) has no two-view geometry"))
        })?;
        Ok(if a > b {
            Cow::Owned(g.inverted())
        } else {
            Cow::Borrowed(g)
        })
    }
}

/// What the alignment pass produced: one constraint per converged alignment, the aligned pairs,
/// the stream position of each delivered image and Σ|r|² of the constraints.
#[derive(Default)]
struct Aligned {
    constraints: Vec<Constraint>,
    pairs: Vec<AlignedPair>,
    arrived: HashMap<u32, usize>,
    r2_before: f64,
}

/// The solved displacements: `x` per touched keypoint (`compact` maps keypoint → slot), and per
/// match edge whether its constraint survived (photometrically confirmed).
struct Solved {
    compact: Vec<u32>,
    x: Vec<[f64; 2]>,
    confirmed: Vec<bool>,
}

/// `compact` slot of a keypoint no constraint touches.
const UNTOUCHED: u32 = u32::MAX;

impl Solved {
    /// The solved displacement of a keypoint (zero where nothing constrained it).
    fn displacement(&self, node: usize) -> [f64; 2] {
        match self.compact[node] {
            UNTOUCHED => [0.0, 0.0],
            i => self.x[i as usize],
        }
    }

    fn moved_too_far(&self, node: usize, max_shift: f64) -> bool {
        let d = self.displacement(node);
        d[0].hypot(d[1]) > max_shift
    }
}

/// Refines the keypoints of every image of `input`'s pairs, using the frames delivered by
/// `frames` as (database image name, gray image) in stream order; frames no image names are
/// skipped. `mask` (non-zero = valid, the frames' size) excludes the endoscope's border. With
/// [`RefineOptions::drop_unconfirmed`] the pairs' unconfirmed inliers are removed. `progress`
/// counts the paired frames decoded, out of the database's images.
pub fn refine_pairs<I>(
    input: RefineInput,
    frames: I,
    mask: Option<&GrayImage>,
    opts: &RefineOptions,
    progress: &dyn Progress,
) -> Result<Refinement, MatchError>
where
    I: IntoIterator<Item = Result<(String, GrayImage), FrameError>>,
{
    opts.validate()?;
    let images = &input.images;
    let mut summary = RefineSummary {
        images: images.len(),
        pairs: input.pairs.len(),
        ..Default::default()
    };
    if input.pairs.is_empty() {
        return Ok(Refinement {
            summary,
            ..Default::default()
        });
    }
    let paired = paired_images(
        &input.images,
        input.pairs,
        input.keypoints,
        input.sizes,
        mask,
    )?;
    progress.set_total(images.len() as u64);

    let t_align = Instant::now();
    let aligned = align_stream(frames, images, &paired, mask, opts, progress, &mut summary)?;
    summary.images_missing = images
        .iter()
        .filter(|im| {
            paired.partners.contains_key(&im.image_id)
                && !aligned.arrived.contains_key(&im.image_id)
        })
        .map(|im| im.name.clone())
        .collect();
    summary.align_s = t_align.elapsed().as_secs_f64();
    summary.residual_rms_before_px = if aligned.constraints.is_empty() {
        0.0
    } else {
        (aligned.r2_before / aligned.constraints.len() as f64).sqrt()
    };

    let t_solve = Instant::now();
    let solved = solve_constraints(aligned.constraints, paired.num, opts, &mut summary);
    summary.solve_s = t_solve.elapsed().as_secs_f64();

    let geometries = if opts.drop_unconfirmed {
        filter_unconfirmed(&aligned.pairs, &paired, &solved, opts, &mut summary)?
    } else {
        Vec::new()
    };
    let keypoints = refined_keypoints(paired, &solved, opts, &mut summary)?;
    Ok(Refinement {
        summary,
        keypoints,
        geometries,
    })
}

/// The verified pairs to refine: all of `pairs`, or those whose two images are in
/// [`RefineOptions::only_images`].
pub fn pairs_to_refine(
    mut pairs: Vec<(u32, u32)>,
    images: &[Image],
    opts: &RefineOptions,
) -> Vec<(u32, u32)> {
    if let Some(only) = &opts.only_images {
        let listed: HashSet<u32> = images
            .iter()
            .filter(|im| only.contains(&im.name))
            .map(|im| im.image_id)
            .collect();
        pairs.retain(|(i, j)| listed.contains(i) && listed.contains(j));
    }
    pairs
}

/// Partners and first unknown of every image in `pairs`, in `images`' order; checks that each
/// has keypoints and a camera size, that the keypoints fit the solver's u32 indices and that
/// `mask` has the cameras' size.
fn paired_images(
    images: &[Image],
    pairs: Vec<((u32, u32), TwoViewGeometry)>,
    keypoints: HashMap<u32, Keypoints>,
    sizes: HashMap<u32, (u32, u32)>,
    mask: Option<&GrayImage>,
) -> Result<Paired, MatchError> {
    let mut partners: HashMap<u32, Vec<u32>> = HashMap::new();
    for &((i, j), _) in &pairs {
        partners.entry(i).or_default().push(j);
        partners.entry(j).or_default().push(i);
    }
    let mut offsets: HashMap<u32, u32> = HashMap::new();
    let mut num = 0usize;
    for im in images {
        if !partners.contains_key(&im.image_id) {
            continue;
        }
        let kp = keypoints.get(&im.image_id).ok_or_else(|| {
            MatchError::Invalid(format!(
                "image '{}' (id {}) is in a verified pair but has no keypoints",
                im.name, im.image_id
            ))
        })?;
        if !sizes.contains_key(&im.image_id) {
            return Err(MatchError::Invalid(format!(
                "image '{}' refers to missing camera {}",
                im.name, im.camera_id
            )));
        }
        offsets.insert(im.image_id, num as u32);
        num += kp.len();
    }
    if num > u32::MAX as usize {
        return Err(MatchError::Invalid(format!(
            "{num} keypoints in paired images: more than refinement can index"
        )));
    }
    if let Some(m) = mask {
        if let Some((&id, &(w, h))) = sizes.iter().next() {
            if (m.width(), m.height()) != (w, h) {
                return Err(MatchError::Invalid(format!(
                    "the mask is {}x{} but image {id}'s camera is {w}x{h}",
                    m.width(),
                    m.height()
                )));
            }
        }
    }
    Ok(Paired {
        partners,
        keypoints,
        offsets,
        sizes,
        num,
        geometries: pairs.into_iter().collect(),
    })
}

/// Streams the frames and aligns each pair's inliers when its later frame arrives, keeping each
/// frame until its last later partner (or [`RefineOptions::max_frame_gap`] frames).
fn align_stream<I>(
    frames: I,
    images: &[Image],
    paired: &Paired,
    mask: Option<&GrayImage>,
    opts: &RefineOptions,
    progress: &dyn Progress,
    summary: &mut RefineSummary,
) -> Result<Aligned, MatchError>
where
    I: IntoIterator<Item = Result<(String, GrayImage), FrameError>>,
{
    let by_name: HashMap<&str, u32> = images
        .iter()
        .map(|im| (im.name.as_str(), im.image_id))
        .collect();
    let mut out = Aligned::default();
    let mut cache: HashMap<u32, Cached> = HashMap::new();
    for (arrival, item) in frames.into_iter().enumerate() {
        let (name, image) = item.map_err(MatchError::Frames)?;
        let Some(&id) = by_name.get(name.as_str()) else {
            continue;
        };
        let Some(mine) = paired.partners.get(&id) else {
            continue;
        };
        if out.arrived.contains_key(&id) {
            return Err(MatchError::Invalid(format!(
                "frame '{name}' was delivered twice"
            )));
        }
        let (w, h) = paired.sizes[&id];
        if (image.width(), image.height()) != (w, h) {
            return Err(MatchError::Invalid(format!(
                "frame '{name}' is {}x{} but its camera in the database is {w}x{h} (decode with \
                 the crop and size used for extraction)",
                image.width(),
                image.height()
            )));
        }
        out.arrived.insert(id, arrival);
        let image = Intensity::from(&image);
        summary.images_decoded += 1;
        progress.set_done(summary.images_decoded as u64);
        let mut later = 0;
        for &other in mine {
            if !out.arrived.contains_key(&other) {
                later += 1;
                continue;
            }
            let Some(earlier) = cache.get_mut(&other) else {
                summary.pairs_out_of_window += 1;
                continue;
            };
            let pair = (other, id);
            align_pair(
                pair,
                &earlier.image,
                &image,
                paired,
                mask,
                opts,
                summary,
                &mut out,
            )?;
            earlier.pending -= 1;
            if earlier.pending == 0 {
                cache.remove(&other);
            }
        }
        // Frames waited for longer than the window allows give up their remaining pairs.
        cache.retain(|_, c| arrival - c.arrival < opts.max_frame_gap);
        if later > 0 {
            cache.insert(
                id,
                Cached {
                    image,
                    arrival,
                    pending: later,
                },
            );
        }
    }
    Ok(out)
}

/// Aligns the inliers of pair (`earlier`, `later`) from image `a_img` into `b_img`: one
/// constraint per converged alignment into `out`, the rejections counted in `summary`.
#[allow(clippy::too_many_arguments)]
fn align_pair(
    (other, id): (u32, u32),
    a_img: &Intensity,
    image: &Intensity,
    paired: &Paired,
    mask: Option<&GrayImage>,
    opts: &RefineOptions,
    summary: &mut RefineSummary,
    out: &mut Aligned,
) -> Result<(), MatchError> {
    let geometry = paired.geometry(other, id)?;
    let (kpa, kpb) = (&paired.keypoints[&other], &paired.keypoints[&id]);
    let mut pa = Vec::with_capacity(geometry.inlier_matches.len());
    let mut pb = Vec::with_capacity(geometry.inlier_matches.len());
    for &[ia, ib] in &geometry.inlier_matches {
        if ia as usize >= kpa.len() || ib as usize >= kpb.len() {
            return Err(MatchError::Invalid(format!(
                "pair ({other}, {id}): match ({ia}, {ib}) beyond the images' {} and {} \
                 keypoints",
                kpa.len(),
                kpb.len()
            )));
        }
        pa.push(kpa.xy(ia as usize));
        pb.push(kpb.xy(ib as usize));
    }
    let (w, h) = paired.sizes[&id];
    let (wf, hf) = (w as f32, h as f32);
    let density_radius = (wf * hf / pa.len().max(1) as f32).sqrt() * 3.0;
    let radius = density_radius.max(3.0 * opts.patch_radius as f32);
    let affines = local_affines(&pa, &pb, radius);
    let aligned: Vec<Result<Alignment, Rejection>> = (0..pa.len())
        .into_par_iter()
        .map(|k| {
            Template::new(a_img, mask, pa[k], opts)?.align(image, mask, pb[k], affines[k], opts)
        })
        .collect();
    let (oa, ob) = (paired.offsets[&other], paired.offsets[&id]);
    let first_edge = u32::try_from(summary.matches)
        .ok()
        .filter(|e| e.checked_add(pa.len() as u32).is_some())
        .ok_or_else(|| MatchError::Invalid("more than 2^32 inlier matches to refine".into()))?;
    for (k, (&[ia, ib], (al, &b0))) in geometry
        .inlier_matches
        .iter()
        .zip(aligned.iter().zip(&pb))
        .enumerate()
    {
        let al = match al {
            Ok(al) => al,
            Err(why) => {
                *summary.rejections.entry(*why).or_default() += 1;
                continue;
            }
        };
        let r = [al.position[0] - b0[0], al.position[1] - b0[1]];
        out.r2_before += (r[0] * r[0] + r[1] * r[1]) as f64;
        out.constraints.push(Constraint {
            a: oa + ia,
            b: ob + ib,
            affine: al.affine,
            r,
            edge: first_edge + k as u32,
        });
    }
    out.pairs.push(AlignedPair {
        earlier: other,
        later: id,
        first_edge,
        len: pa.len() as u32,
    });
    summary.pairs_aligned += 1;
    summary.matches += pa.len() as u64;
    summary.alignments += aligned.iter().filter(|a| a.is_ok()).count() as u64;
    Ok(())
}

/// Solves the constraints over the `num` keypoints, dropping those the solution disagrees with
/// at a tightening threshold and solving again.
fn solve_constraints(
    mut constraints: Vec<Constraint>,
    num: usize,
    opts: &RefineOptions,
    summary: &mut RefineSummary,
) -> Solved {
    // Unknowns only for the keypoints some constraint touches (a third to a half of them): the
    // solver's vectors are what this stage's memory grows with.
    let mut compact = vec![UNTOUCHED; num];
    let mut touched = 0u32;
    for c in constraints.iter_mut() {
        for node in [&mut c.a, &mut c.b] {
            let slot = &mut compact[*node as usize];
            if *slot == UNTOUCHED {
                *slot = touched;
                touched += 1;
            }
            *node = *slot;
        }
    }
    let mut x = vec![[0f64; 2]; touched as usize];
    summary.solver_iterations = solve_displacements(&constraints, opts.regularization, &mut x, 500);
    // Drop the constraints the solution disagrees with (misaligned patches, wrong matches) and
    // solve again from there, with a tightening threshold: one wrong constraint spreads its error
    // over its neighbours in the first solve, so a single cut at the final threshold would also
    // drop good constraints near it.
    let final_r = opts.max_constraint_residual as f64;
    for threshold in [4.0 * final_r, 2.0 * final_r, final_r] {
        let max_r2 = threshold * threshold;
        let before = constraints.len();
        constraints.retain(|c| {
            let e = residual(c, &x);
            e[0] * e[0] + e[1] * e[1] <= max_r2
        });
        if constraints.len() < before {
            summary.solver_iterations +=
                solve_displacements(&constraints, opts.regularization, &mut x, 500);
        }
    }
    summary.constraints_used = constraints.len() as u64;
    if !constraints.is_empty() {
        let r2: f64 = constraints
            .iter()
            .map(|c| {
                let e = residual(c, &x);
                e[0] * e[0] + e[1] * e[1]
            })
            .sum();
        summary.residual_rms_after_px = (r2 / constraints.len() as f64).sqrt();
    }
    // The matches whose constraint survived: photometrically confirmed.
    let mut confirmed = vec![false; summary.matches as usize];
    for c in &constraints {
        confirmed[c.edge as usize] = true;
    }
    Solved {
        compact,
        x,
        confirmed,
    }
}

/// The pairs' inliers without the unconfirmed matches (those whose constraint did not survive
/// or whose keypoint moved too far), except for bridging pairs and pairs of weak images.
fn filter_unconfirmed(
    aligned_pairs: &[AlignedPair],
    paired: &Paired,
    solved: &Solved,
    opts: &RefineOptions,
    summary: &mut RefineSummary,
) -> Result<Vec<(u32, u32, TwoViewGeometry)>, MatchError> {
    let max_shift = opts.max_shift as f64;
    let mut keeps: Vec<Vec<bool>> = Vec::with_capacity(aligned_pairs.len());
    for p in aligned_pairs {
        let (oa, ob) = (
            paired.offsets[&p.earlier] as usize,
            paired.offsets[&p.later] as usize,
        );
        let g = paired.geometry(p.earlier, p.later)?;
        debug_assert_eq!(
            g.inlier_matches.len(),
            p.len as usize,
            "one edge per inlier"
        );
        keeps.push(
            g.inlier_matches
                .iter()
                .enumerate()
                .map(|(k, &[ia, ib])| {
                    solved.confirmed[p.first_edge as usize + k]
                        && !solved.moved_too_far(oa + ia as usize, max_shift)
                        && !solved.moved_too_far(ob + ib as usize, max_shift)
                })
                .collect(),
        );
    }
    let kept: Vec<usize> = keeps
        .iter()
        .map(|k| k.iter().filter(|&&f| f).count())
        .collect();
    let mut unchanged = bridging_pairs(aligned_pairs, &kept, opts.min_confirmed_matches);
    summary.pairs_bridging = unchanged.iter().filter(|&&u| u).count();
    // An image with little confirmed support over all its pairs (a specular, blurred or fast
    // stretch) keeps all its pairs whole: with only its few confirmed matches it would not
    // register, and the model would split there.
    let mut support: HashMap<u32, usize> = HashMap::new();
    for (p, &n) in aligned_pairs.iter().zip(&kept) {
        *support.entry(p.earlier).or_default() += n;
        *support.entry(p.later).or_default() += n;
    }
    let weak = |id: u32| support[&id] < opts.min_image_confirmed;
    summary.images_weak = support.keys().filter(|&&id| weak(id)).count();
    for (p, u) in aligned_pairs.iter().zip(unchanged.iter_mut()) {
        if !*u && (weak(p.earlier) || weak(p.later)) {
            *u = true;
            summary.pairs_weak_image += 1;
        }
    }
    let mut filtered = Vec::new();
    for ((p, keep), (&n, &bridge)) in aligned_pairs
        .iter()
        .zip(&keeps)
        .zip(kept.iter().zip(&unchanged))
    {
        if bridge || n == keep.len() {
            continue;
        }
        let mut g = paired.geometry(p.earlier, p.later)?.into_owned();
        let mut k = keep.iter();
        g.inlier_matches
            .retain(|_| *k.next().expect("one flag per match"));
        summary.pairs_filtered += 1;
        summary.matches_dropped += (keep.len() - n) as u64;
        filtered.push((p.earlier, p.later, g));
    }
    Ok(filtered)
}

/// The moved keypoints of every paired image (those that moved at all, by image id), and the
/// shift statistics into `summary`.
fn refined_keypoints(
    mut paired: Paired,
    solved: &Solved,
    opts: &RefineOptions,
    summary: &mut RefineSummary,
) -> Result<Vec<(u32, Keypoints)>, MatchError> {
    let max_shift = opts.max_shift as f64;
    let mut shifts = Vec::new();
    let mut ids: Vec<u32> = paired.keypoints.keys().copied().collect();
    ids.sort_unstable();
    let mut refined = Vec::new();
    for id in ids {
        // Taken out of `paired` as it is replaced: the keypoints are held once, not twice.
        let kp = paired.keypoints.remove(&id).expect("listed above");
        let start = paired.offsets[&id] as usize;
        let cols = kp.cols();
        let mut data = kp.data().to_vec();
        drop(kp);
        let mut changed = false;
        for k in 0..data.len() / cols {
            let d = solved.displacement(start + k);
            let len = d[0].hypot(d[1]);
            if len == 0.0 {
                continue;
            }
            if len > max_shift {
                summary.keypoints_rejected += 1;
                continue;
            }
            data[k * cols] += d[0] as f32;
            data[k * cols + 1] += d[1] as f32;
            shifts.push(len);
            changed = true;
        }
        if changed {
            refined.push((id, Keypoints::new(cols, data)?));
        }
    }
    summary.keypoints_moved = shifts.len() as u64;
    if !shifts.is_empty() {
        shifts.sort_by(f64::total_cmp);
        summary.shift_median_px = shifts[shifts.len() / 2];
        summary.shift_p95_px = shifts[(shifts.len() * 95 / 100).min(shifts.len() - 1)];
    }
    Ok(refined)
}
