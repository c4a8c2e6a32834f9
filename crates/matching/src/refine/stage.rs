//! The refinement stage on in-memory data: aligns the pairs' inliers as the frames stream past,
//! solves the displacements, filters the unconfirmed inliers and returns the refined keypoints.
//! The database reads and the one write are the caller's (`endosfm-controllers`' refine).

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::time::Instant;

use endosfm_colmap::{DbCamera, DbImage as Image, Keypoints, TwoViewConfig, TwoViewGeometry};
use image::GrayImage;
use rayon::prelude::*;

use super::{
    bridging_pairs, local_affines, residual, solve_displacements, AlignedPair, Alignment,
    Constraint, FrameError, Intensity, RefineOptions, RefineSummary, Rejection, Template,
};
use crate::pipeline::pair_seed;
use crate::verify::{verify_pair, VerifyOptions};
use crate::MatchError;
use endosfm_progress::Progress;

/// A frame waiting for its later partners.
struct Cached {
    image: Intensity,
    arrival: usize,
    pending: usize,
    /// The patches of its keypoints prepared so far, by keypoint index: a keypoint matched in
    /// several later frames is prepared once (memory_2000's fast preset: 4.6 M templates for
    /// 8.0 M alignments).
    templates: Vec<Option<Result<Template, Rejection>>>,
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
    /// The camera of every image in `pairs`.
    pub cameras: HashMap<u32, DbCamera>,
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
    cameras: HashMap<u32, DbCamera>,
    /// Number of keypoints (unknowns) over all paired images.
    num: usize,
    /// Verified geometry by (smaller id, larger id).
    geometries: HashMap<(u32, u32), TwoViewGeometry>,
}

/// A camera's (width, height) in pixels.
fn camera_size(c: &DbCamera) -> (u32, u32) {
    (c.camera.width as u32, c.camera.height as u32)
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
    let mut paired = paired_images(
        &input.images,
        input.pairs,
        input.keypoints,
        input.cameras,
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

    let (mut geometries, whole) = if opts.drop_unconfirmed {
        let mapped: Option<HashSet<u32>> = opts.mapped_images.as_ref().map(|names| {
            images
                .iter()
                .filter(|im| names.contains(&im.name))
                .map(|im| im.image_id)
                .collect()
        });
        filter_unconfirmed(
            &aligned.pairs,
            &paired,
            &solved,
            mapped.as_ref(),
            opts,
            &mut summary,
        )?
    } else {
        (Vec::new(), Vec::new())
    };
    let moved = refine_in_place(&mut paired, &solved, opts, &mut summary)?;
    if opts.whole_pair_max_error_px > 0.0 {
        geometries.extend(verify_whole_pairs(whole, &paired, opts, &mut summary)?);
    }
    let keypoints = moved
        .into_iter()
        .map(|id| {
            (
                id,
                paired
                    .keypoints
                    .remove(&id)
                    .expect("moved images are paired"),
            )
        })
        .collect();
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
    cameras: HashMap<u32, DbCamera>,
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
        if !cameras.contains_key(&im.image_id) {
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
        if let Some((&id, (w, h))) = cameras.iter().next().map(|(id, c)| (id, camera_size(c))) {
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
        cameras,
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
        let (w, h) = camera_size(&paired.cameras[&id]);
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
                (&earlier.image, &mut earlier.templates),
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
                    templates: Vec::new(),
                },
            );
        }
    }
    Ok(out)
}

/// Aligns the inliers of pair (`earlier`, `later`) from image `a_img` (with the templates of its
/// keypoints prepared so far, extended here) into `b_img`: one constraint per converged
/// alignment into `out`, the rejections counted in `summary`.
#[allow(clippy::too_many_arguments)]
fn align_pair(
    (other, id): (u32, u32),
    (a_img, templates): (&Intensity, &mut Vec<Option<Result<Template, Rejection>>>),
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
    let (w, h) = camera_size(&paired.cameras[&id]);
    let (wf, hf) = (w as f32, h as f32);
    let density_radius = (wf * hf / pa.len().max(1) as f32).sqrt() * 3.0;
    let radius = density_radius.max(3.0 * opts.patch_radius as f32);
    let affines = local_affines(&pa, &pb, radius);
    templates.resize_with(kpa.len(), || None);
    let mut missing: Vec<u32> = geometry
        .inlier_matches
        .iter()
        .map(|&[ia, _]| ia)
        .filter(|&ia| templates[ia as usize].is_none())
        .collect();
    missing.sort_unstable();
    missing.dedup();
    let prepared: Vec<(u32, Result<Template, Rejection>)> = missing
        .into_par_iter()
        .map(|ia| (ia, Template::new(a_img, mask, kpa.xy(ia as usize), opts)))
        .collect();
    for (ia, t) in prepared {
        templates[ia as usize] = Some(t);
    }
    let templates = &*templates;
    let aligned: Vec<Result<Alignment, Rejection>> = (0..pa.len())
        .into_par_iter()
        .map(|k| {
            let ia = geometry.inlier_matches[k][0];
            match templates[ia as usize].as_ref().expect("prepared above") {
                Ok(t) => t.align(image, mask, pb[k], affines[k], opts),
                Err(why) => Err(*why),
            }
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
///
/// The constraints tie keypoints along their tracks only, so the system falls apart into one
/// independent problem per connected component (a track, or tracks joined by a wrong match).
/// Each is solved on its own, in parallel: one global conjugate-gradient run went on until its
/// slowest component converged and passed over every constraint each time (61 of refine's 245 s
/// on memory_2000's 3.3 M constraints).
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
    let components = Components::of(&constraints, touched as usize);
    summary.components = components.members.len();
    summary.largest_component = components.members.iter().map(Vec::len).max().unwrap_or(0);
    let groups = components.split(constraints);
    let final_r = opts.max_constraint_residual as f64;
    let solved: Vec<SolvedComponent> = groups
        .into_par_iter()
        .zip(&components.members)
        .map(|(group, members)| solve_component(group, members.len(), opts.regularization, final_r))
        .collect();
    let mut x = vec![[0f64; 2]; touched as usize];
    let mut confirmed = vec![false; summary.matches as usize];
    let (mut used, mut r2, mut iterations) = (0u64, 0f64, 0usize);
    for (component, slots) in solved.iter().zip(&components.members) {
        for (&slot, &xi) in slots.iter().zip(&component.x) {
            x[slot as usize] = xi;
        }
        for &edge in &component.confirmed_edges {
            confirmed[edge as usize] = true;
        }
        used += component.confirmed_edges.len() as u64;
        r2 += component.r2;
        iterations += component.iterations;
    }
    summary.solver_iterations = iterations;
    summary.constraints_used = used;
    if used > 0 {
        summary.residual_rms_after_px = (r2 / used as f64).sqrt();
    }
    Solved {
        compact,
        x,
        confirmed,
    }
}

/// The connected components of the constraint graph over `n` unknowns.
struct Components {
    /// Component of each unknown, numbered by first appearance.
    of: Vec<u32>,
    /// Position of each unknown within its component.
    local: Vec<u32>,
    /// The unknowns of each component, in order of `local`.
    members: Vec<Vec<u32>>,
}

impl Components {
    fn of(constraints: &[Constraint], n: usize) -> Components {
        // Union-find with path halving; the smaller root becomes the parent, so that the result
        // does not depend on anything but the constraints.
        let mut parent: Vec<u32> = (0..n as u32).collect();
        fn root(parent: &mut [u32], mut i: u32) -> u32 {
            while parent[i as usize] != i {
                let grand = parent[parent[i as usize] as usize];
                parent[i as usize] = grand;
                i = grand;
            }
            i
        }
        for c in constraints {
            let (ra, rb) = (root(&mut parent, c.a), root(&mut parent, c.b));
            if ra != rb {
                parent[ra.max(rb) as usize] = ra.min(rb);
            }
        }
        let mut number = vec![u32::MAX; n];
        let mut of = vec![0u32; n];
        let mut local = vec![0u32; n];
        let mut members: Vec<Vec<u32>> = Vec::new();
        for i in 0..n as u32 {
            let r = root(&mut parent, i) as usize;
            if number[r] == u32::MAX {
                number[r] = members.len() as u32;
                members.push(Vec::new());
            }
            let k = number[r];
            of[i as usize] = k;
            local[i as usize] = members[k as usize].len() as u32;
            members[k as usize].push(i);
        }
        Components { of, local, members }
    }

    /// The constraints of each component, in their given order, on the component's own
    /// numbering of its unknowns.
    fn split(&self, constraints: Vec<Constraint>) -> Vec<Vec<Constraint>> {
        let mut counts = vec![0usize; self.members.len()];
        for c in &constraints {
            counts[self.of[c.a as usize] as usize] += 1;
        }
        let mut groups: Vec<Vec<Constraint>> = counts.into_iter().map(Vec::with_capacity).collect();
        for mut c in constraints {
            let k = self.of[c.a as usize] as usize;
            c.a = self.local[c.a as usize];
            c.b = self.local[c.b as usize];
            groups[k].push(c);
        }
        groups
    }
}

/// One component's solution: its unknowns' displacements, the edges whose constraints survived,
/// their Σ|r|² and the conjugate-gradient iterations spent.
struct SolvedComponent {
    x: Vec<[f64; 2]>,
    confirmed_edges: Vec<u32>,
    r2: f64,
    iterations: usize,
}

/// Solves one component (its `n` unknowns), then drops the constraints the solution disagrees
/// with (misaligned patches, wrong matches) and solves again from there, with a tightening
/// threshold ending at `final_r`: one wrong constraint spreads its error over its neighbours in the first solve, so
/// a single cut at the final threshold would also drop good constraints near it.
fn solve_component(
    mut constraints: Vec<Constraint>,
    n: usize,
    lambda: f64,
    final_r: f64,
) -> SolvedComponent {
    let mut x = vec![[0f64; 2]; n];
    let mut iterations = solve_displacements(&constraints, lambda, &mut x, 500);
    for threshold in [4.0 * final_r, 2.0 * final_r, final_r] {
        let max_r2 = threshold * threshold;
        let before = constraints.len();
        constraints.retain(|c| {
            let e = residual(c, &x);
            e[0] * e[0] + e[1] * e[1] <= max_r2
        });
        if constraints.len() < before {
            iterations += solve_displacements(&constraints, lambda, &mut x, 500);
        }
    }
    let r2 = constraints
        .iter()
        .map(|c| {
            let e = residual(c, &x);
            e[0] * e[0] + e[1] * e[1]
        })
        .sum();
    SolvedComponent {
        x,
        confirmed_edges: constraints.iter().map(|c| c.edge).collect(),
        r2,
        iterations,
    }
}

/// The pairs' inliers without the unconfirmed matches (those whose constraint did not survive
/// or whose keypoint moved too far), except for bridging pairs and pairs of weak images.
fn filter_unconfirmed(
    aligned_pairs: &[AlignedPair],
    paired: &Paired,
    solved: &Solved,
    mapped: Option<&HashSet<u32>>,
    opts: &RefineOptions,
    summary: &mut RefineSummary,
) -> Result<FilteredPairs, MatchError> {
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
    // The mapper sees only the pairs of two mapped images: those are judged among themselves,
    // the others (a localised frame with a keyframe) among all pairs.
    let mapped_pair: Vec<bool> = aligned_pairs
        .iter()
        .map(|p| mapped.map_or(true, |m| m.contains(&p.earlier) && m.contains(&p.later)))
        .collect();
    let all = vec![true; aligned_pairs.len()];
    let min_confirmed = opts.min_confirmed_matches;
    let mut unchanged = bridging_pairs(aligned_pairs, &kept, min_confirmed, &all);
    if mapped.is_some() {
        let among_mapped = bridging_pairs(aligned_pairs, &kept, min_confirmed, &mapped_pair);
        for ((u, &m), &b) in unchanged.iter_mut().zip(&mapped_pair).zip(&among_mapped) {
            if m {
                *u = b;
            }
        }
    }
    summary.pairs_bridging = unchanged.iter().filter(|&&u| u).count();
    // An image with little confirmed support over all its pairs (a specular, blurred or fast
    // stretch) keeps all its pairs whole: with only its few confirmed matches it would not
    // register, and the model would split there. A mapped image's support for its pairs with
    // mapped images counts those pairs only: confirmed matches with the frames between
    // keyframes do not register it.
    let mut support: HashMap<u32, usize> = HashMap::new();
    let mut mapped_support: HashMap<u32, usize> = HashMap::new();
    for ((p, &n), &m) in aligned_pairs.iter().zip(&kept).zip(&mapped_pair) {
        *support.entry(p.earlier).or_default() += n;
        *support.entry(p.later).or_default() += n;
        if m {
            *mapped_support.entry(p.earlier).or_default() += n;
            *mapped_support.entry(p.later).or_default() += n;
        }
    }
    let weak = |id: u32, among_mapped: bool| {
        let s = if among_mapped && mapped.is_some() {
            &mapped_support
        } else {
            &support
        };
        s[&id] < opts.min_image_confirmed
    };
    let mut weak_images: HashSet<u32> = HashSet::new();
    for (p, (u, &m)) in aligned_pairs
        .iter()
        .zip(unchanged.iter_mut().zip(&mapped_pair))
    {
        for id in [p.earlier, p.later] {
            if weak(id, m) {
                weak_images.insert(id);
            }
        }
        if !*u && (weak(p.earlier, m) || weak(p.later, m)) {
            *u = true;
            summary.pairs_weak_image += 1;
        }
    }
    summary.images_weak = weak_images.len();
    let mut filtered = Vec::new();
    let mut whole = Vec::new();
    for ((p, keep), (&n, &bridge)) in aligned_pairs
        .iter()
        .zip(&keeps)
        .zip(kept.iter().zip(&unchanged))
    {
        if n == keep.len() {
            continue;
        }
        let mut g = paired.geometry(p.earlier, p.later)?.into_owned();
        let mut k = keep.iter();
        g.inlier_matches
            .retain(|_| *k.next().expect("one flag per match"));
        if bridge {
            whole.push((p.earlier, p.later, g));
            continue;
        }
        summary.pairs_filtered += 1;
        summary.matches_dropped += (keep.len() - n) as u64;
        filtered.push((p.earlier, p.later, g));
    }
    Ok((filtered, whole))
}

/// The pairs with unconfirmed inliers removed, and the pairs left whole with their confirmed
/// inliers alone, each as (earlier frame, later frame, the geometry oriented so).
type FilteredPairs = (
    Vec<(u32, u32, TwoViewGeometry)>,
    Vec<(u32, u32, TwoViewGeometry)>,
);

/// The new geometries of the pairs left whole (`whole`, with their confirmed inliers): the
/// verification of all their inliers at [`RefineOptions::whole_pair_max_error_px`] on the
/// refined keypoints where it keeps at least [`RefineOptions::min_confirmed_matches`]; the
/// confirmed inliers alone where, for two calibrated cameras, only a fundamental matrix explains
/// them; none (the pair stays as verified) where too few inliers remain, as in a blurred stretch
/// whose keypoints are a pixel or more off.
/// On `long`'s turn the pairs of a weakly confirmed keyframe with keyframes 15-23° away kept 125-171
/// inliers at 1 px 29-34 px from the true epipolar lines, all as UNCALIBRATED (F only) on a
/// calibrated camera; a true pair there verifies as CALIBRATED.
fn verify_whole_pairs(
    whole: Vec<(u32, u32, TwoViewGeometry)>,
    paired: &Paired,
    opts: &RefineOptions,
    summary: &mut RefineSummary,
) -> Result<Vec<(u32, u32, TwoViewGeometry)>, MatchError> {
    let verify = VerifyOptions {
        max_error_px: opts.whole_pair_max_error_px,
        min_e_f_inlier_ratio: opts.whole_pair_min_e_f_ratio,
        ..Default::default()
    };
    let verified: Vec<Option<(u32, u32, TwoViewGeometry, usize, bool)>> = whole
        .into_par_iter()
        .map(|(a, b, confirmed)| {
            let g = paired.geometry(a, b)?;
            let (ca, cb) = (&paired.cameras[&a], &paired.cameras[&b]);
            let v = verify_pair(
                ca,
                &paired.keypoints[&a],
                cb,
                &paired.keypoints[&b],
                &g.inlier_matches,
                None,
                &verify,
                pair_seed(opts.seed, a, b),
            )?;
            let n = v.geometry.inlier_matches.len();
            let calibrated = ca.has_prior_focal_length && cb.has_prior_focal_length;
            tracing::debug!(
                "refine: pair {a}-{b} left whole: {} inliers, {} confirmed; at {} px {:?} with {n} (E {}, F {}, H {})",
                g.inlier_matches.len(),
                confirmed.inlier_matches.len(),
                opts.whole_pair_max_error_px,
                v.geometry.config,
                v.num_e_inliers,
                v.num_f_inliers,
                v.num_h_inliers
            );
            Ok(
                if calibrated && v.geometry.config == TwoViewConfig::Uncalibrated {
                    let removed = g.inlier_matches.len() - confirmed.inlier_matches.len();
                    Some((a, b, confirmed, removed, false))
                } else if n >= opts.min_confirmed_matches.max(1) {
                    Some((a, b, v.geometry, g.inlier_matches.len() - n, true))
                } else {
                    None
                },
            )
        })
        .collect::<Result<_, MatchError>>()?;
    let mut out = Vec::with_capacity(verified.len());
    for (a, b, g, removed, verified) in verified.into_iter().flatten() {
        if verified {
            summary.pairs_reverified += 1;
            summary.matches_reverified_out += removed as u64;
        } else {
            summary.pairs_whole_unverified += 1;
            summary.matches_dropped += removed as u64;
        }
        out.push((a, b, g));
    }
    Ok(out)
}

/// Moves the paired images' keypoints by their solved displacements, in place, and returns the
/// ids of the images whose keypoints moved at all; the shift statistics go into `summary`.
fn refine_in_place(
    paired: &mut Paired,
    solved: &Solved,
    opts: &RefineOptions,
    summary: &mut RefineSummary,
) -> Result<Vec<u32>, MatchError> {
    let max_shift = opts.max_shift as f64;
    let mut shifts = Vec::new();
    let mut ids: Vec<u32> = paired.keypoints.keys().copied().collect();
    ids.sort_unstable();
    let mut refined = Vec::new();
    for id in ids {
        let kp = paired.keypoints.remove(&id).expect("listed above");
        let start = paired.offsets[&id] as usize;
        let cols = kp.cols();
        // Copied on the first move only: an image whose keypoints stay keeps its own.
        let mut moved: Option<Vec<f32>> = None;
        for k in 0..kp.len() {
            let d = solved.displacement(start + k);
            let len = d[0].hypot(d[1]);
            if len == 0.0 {
                continue;
            }
            if len > max_shift {
                summary.keypoints_rejected += 1;
                continue;
            }
            let data = moved.get_or_insert_with(|| kp.data().to_vec());
            data[k * cols] += d[0] as f32;
            data[k * cols + 1] += d[1] as f32;
            shifts.push(len);
        }
        let kp = match moved {
            Some(data) => {
                refined.push(id);
                Keypoints::new(cols, data)?
            }
            None => kp,
        };
        paired.keypoints.insert(id, kp);
    }
    summary.keypoints_moved = shifts.len() as u64;
    if !shifts.is_empty() {
        shifts.sort_by(f64::total_cmp);
        summary.shift_median_px = shifts[shifts.len() / 2];
        summary.shift_p95_px = shifts[(shifts.len() * 95 / 100).min(shifts.len() - 1)];
    }
    Ok(refined)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A chain of `len` keypoints from `first` on, each displaced by `d(k)` and tied to the next
    /// by an exact constraint under a slight zoom.
    fn chain(first: u32, len: u32, edge: &mut u32, d: impl Fn(u32) -> [f32; 2]) -> Vec<Constraint> {
        (first..first + len - 1)
            .map(|k| {
                let s = 1.05;
                let (da, db) = (d(k), d(k + 1));
                *edge += 1;
                Constraint {
                    a: k,
                    b: k + 1,
                    affine: [s, 0.0, 0.0, s],
                    r: [db[0] - s * da[0], db[1] - s * da[1]],
                    edge: *edge - 1,
                }
            })
            .collect()
    }

    #[test]
    fn tracks_are_solved_apart_as_together() {
        // Three independent tracks, interleaved in the constraint list as pairs deliver them,
        // and one wrong constraint in the second, which the tightening cuts must drop.
        let mut edge = 0;
        let d = |k: u32| [0.1 * (k % 5) as f32, -0.07 * (k % 3) as f32];
        let mut all = chain(0, 6, &mut edge, d);
        all.extend(chain(6, 9, &mut edge, d));
        all.extend(chain(15, 3, &mut edge, d));
        let wrong = edge;
        all.push(Constraint {
            a: 7,
            b: 10,
            affine: [1.0, 0.0, 0.0, 1.0],
            r: [3.0, -2.5],
            edge: wrong,
        });
        all.swap(2, 12);
        let opts = RefineOptions::default();
        let mut summary = RefineSummary {
            matches: (wrong + 1) as u64,
            ..Default::default()
        };
        let solved = solve_constraints(all.clone(), 20, &opts, &mut summary);
        assert_eq!(summary.components, 3);
        assert_eq!(summary.largest_component, 9);
        assert!(
            !solved.confirmed[wrong as usize],
            "the wrong constraint survived"
        );
        // Against the same cuts on one solve of everything together (how the stage solved
        // before): the same surviving constraints and displacements.
        let mut together = all.clone();
        let mut x = vec![[0f64; 2]; 18];
        solve_displacements(&together, opts.regularization, &mut x, 500);
        let final_r = opts.max_constraint_residual as f64;
        for threshold in [4.0 * final_r, 2.0 * final_r, final_r] {
            together.retain(|c| {
                let e = residual(c, &x);
                e[0] * e[0] + e[1] * e[1] <= threshold * threshold
            });
            solve_displacements(&together, opts.regularization, &mut x, 500);
        }
        let mut kept: Vec<u32> = together.iter().map(|c| c.edge).collect();
        kept.sort_unstable();
        let confirmed: Vec<u32> = (0..=wrong)
            .filter(|&e| solved.confirmed[e as usize])
            .collect();
        assert_eq!(confirmed, kept);
        assert_eq!(summary.constraints_used, kept.len() as u64);
        for (k, xk) in x.iter().enumerate() {
            let got = solved.displacement(k);
            assert!(
                (got[0] - xk[0]).abs() < 1e-6 && (got[1] - xk[1]).abs() < 1e-6,
                "keypoint {k}: {got:?} against {xk:?}"
            );
        }
        // Keypoints 18 and 19 are in no constraint.
        assert_eq!(solved.displacement(19), [0.0, 0.0]);
    }
}
