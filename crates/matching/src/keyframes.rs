//! Keyframes chosen by measured motion (`endosfm match --pairs keyframes`).
//!
//! Frames are walked in name (time) order. The current keyframe K starts at the first frame with
//! enough keypoints; each later frame i is matched against K and verified, and the pair gives
//! two measurements: the verified inliers and the median motion of the inlier keypoints (see
//! [`median_motion`]). While both are within bounds, i is *tracked* by K. When i exceeds them,
//! the last frame tracked by K becomes the new keyframe (ORB-SLAM's choice: every keyframe pair
//! then is one that passed the bounds, so consecutive keyframes stay well connected) and i is
//! measured again against it; when no frame was tracked since K, i itself becomes the keyframe.
//! A frame that cannot be verified against K and has no tracked frame before it starts a new
//! keyframe when it has enough keypoints (tracking lost); one with too few keypoints is left
//! without a reference, with its reason. Every frame gets a decision in one pass.
//!
//! [`select_keyframes`] is the decision logic on measurements alone (unit-tested on synthetic
//! motion); [`match_keyframes`] runs it on a [`MatchStore`], matching each measured pair once,
//! and writes the pairs the mapper and the localisation of non-keyframes need:
//! * keyframe ↔ keyframe within a window of `overlap` over the keyframe sequence, a window
//!   ending at its first pair whose inliers the chain through its earlier pairs does not confirm
//!   (`KeyframeOptions::min_chain_confirmed`);
//! * every tracked non-keyframe ↔ its previous keyframe (the pair measured during selection,
//!   written as it was computed, not matched again) and ↔ its next keyframe.

use std::collections::hash_map::Entry;
use std::collections::{BTreeSet, HashMap, HashSet};
use std::time::Instant;

use endosfm_colmap::{DbCamera, Keypoints};
use endosfm_progress::Progress;
use rayon::prelude::*;

use crate::error::MatchError;
use crate::matcher::DescriptorSet;
use crate::pipeline::{
    load_descriptors, load_images_and_cameras, write_pair_results, DescriptorCache, ImageData,
    MatchingOptions, MatchingSummary, PairContext, PairResult,
};
use crate::store::MatchStore;
use crate::verify::keypoint_ray;

/// [`KeyframeOptions::min_overlap`]'s default: on memory_2000's first 400 frames (forward motion,
/// 13.3 fps) motion alone left 47 keyframes, two segments at 36 % ATE; 0.5 gives 69 keyframes and
/// one segment at 0.35 %, 0.6 and 0.7 cost more for no better model (docs/BENCHMARKS.md,
/// "Keyframes by overlap").
pub const MIN_OVERLAP: f64 = 0.5;

/// Keyframe selection settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct KeyframeOptions {
    /// A frame whose median inlier motion against the keyframe exceeds this fraction of the
    /// longer image side is not tracked by it. 0.03 from the mapped result on `long` (120
    /// frames, docs/BENCHMARKS.md "The fast preset"): 0.05 left 10 keyframes and a model at 33 %
    /// ATE; 0.03 gives 40 keyframes at 0.27 %, 0.02 gives 86 at 0.26 %.
    pub max_motion: f64,
    /// A frame with fewer verified inliers against the keyframe is not tracked by it. Frames
    /// with fewer keypoints than this can neither be tracked nor start a keyframe.
    pub min_inliers: usize,
    /// Keyframe ↔ keyframe pairs: each keyframe with the next `overlap` keyframes.
    pub overlap: usize,
    /// A frame keeping fewer than this fraction of the inliers that the keyframe's first
    /// measured successor had is not tracked by it (0: no such bound). Forward motion in a tube
    /// loses the image border's points while the median parallax stays small, so motion alone
    /// spaces keyframes too far apart there (docs/BENCHMARKS.md, "Keyframes by overlap").
    #[serde(default)]
    pub min_overlap: f64,
    /// A keyframe's window ends at the first pair of which fewer than this fraction of the
    /// inliers are confirmed by the chain through the window's last kept pair: inlier x ↔ z of
    /// (a, b) is confirmed when a's last kept partner p matches x to some y and (p, b) matches y
    /// to z (0: no check). In a tube, wrong matches between keyframes that no longer share a
    /// view are displaced radially, and an essential matrix of forward motion verifies them
    /// with hundreds of inliers; on `long` and memory_2000 half of the window pairs were such
    /// (docs/BENCHMARKS.md, "Keyframe windows that end where the chain breaks"). Their inliers
    /// are confirmed at 2-19 %, the right pairs' at 17-34 % (5th percentile, median).
    #[serde(default = "default_min_chain_confirmed")]
    pub min_chain_confirmed: f64,
}

/// [`KeyframeOptions::min_chain_confirmed`]'s default.
pub const MIN_CHAIN_CONFIRMED: f64 = 0.2;

fn default_min_chain_confirmed() -> f64 {
    MIN_CHAIN_CONFIRMED
}

impl Default for KeyframeOptions {
    fn default() -> Self {
        Self {
            max_motion: 0.03,
            min_inliers: 60,
            overlap: 10,
            min_overlap: MIN_OVERLAP,
            min_chain_confirmed: MIN_CHAIN_CONFIRMED,
        }
    }
}

/// What one matched pair (keyframe, frame) measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// Mutual nearest-neighbour matches.
    pub matches: usize,
    /// Verified inliers (0 when the pair did not verify).
    pub inliers: usize,
    /// Whether the pair has a verified geometry.
    pub verified: bool,
    /// Median inlier motion as a fraction of the longer image side (None without inliers).
    pub motion: Option<f64>,
}

/// What the selection decided for one frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Mapped: a keyframe.
    Keyframe,
    /// Tracked by its reference keyframe (to be localised against the map).
    Tracked,
    /// Too few keypoints: no reference, no pairs.
    Unusable,
}

/// The decision for one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    /// Keyframe, tracked or unusable.
    pub role: Role,
    /// The keyframe it was measured against (a keyframe: the previous keyframe; None for the
    /// first keyframe of a run, after unusable frames only, and for unusable frames).
    pub reference: Option<usize>,
    /// The measurement against `reference`.
    pub measurement: Option<Measurement>,
    /// Why, in words ("motion 0.061 > 0.050", "inliers 41 < 60", ...).
    pub reason: String,
}

/// Why a measurement is not tracked (None when it is); `first_inliers`: the inliers of the
/// keyframe's first measured successor.
fn exceeds(
    m: &Measurement,
    opts: &KeyframeOptions,
    first_inliers: Option<usize>,
) -> Option<String> {
    if !m.verified {
        return Some(format!(
            "no verified geometry: {} matches, {} inliers",
            m.matches, m.inliers
        ));
    }
    if m.inliers < opts.min_inliers {
        return Some(format!("inliers {} < {}", m.inliers, opts.min_inliers));
    }
    if let Some(first) = first_inliers.filter(|_| opts.min_overlap > 0.0) {
        let kept = m.inliers as f64 / first.max(1) as f64;
        if kept < opts.min_overlap {
            return Some(format!(
                "overlap {kept:.2} < {:.2} (inliers {} of the first successor's {first})",
                opts.min_overlap, m.inliers
            ));
        }
    }
    match m.motion {
        Some(f) if f > opts.max_motion => Some(format!("motion {f:.3} > {:.3}", opts.max_motion)),
        _ => None,
    }
}

fn describe(m: &Measurement) -> String {
    match m.motion {
        Some(f) => format!("motion {f:.3}, inliers {}", m.inliers),
        None => format!("inliers {}", m.inliers),
    }
}

/// Chooses keyframes from measurements. `num_keypoints[i]` is frame i's keypoint count;
/// `measure(k, frames)` measures each of `frames` (ascending, all after `k`) against keyframe
/// `k`. It is asked for up to `batch` frames at once, the next ones a decision may need, so that
/// it can match them in parallel; results for a keyframe that is superseded before a frame's
/// turn are not used. The decisions depend on the measurements only, never on `batch`.
/// `label(i)` names frame i in the reasons (a keyframe's reason names the frame that ended it).
pub fn select_keyframes<E>(
    num_keypoints: &[usize],
    opts: &KeyframeOptions,
    batch: usize,
    mut measure: impl FnMut(usize, &[usize]) -> Result<Vec<Measurement>, E>,
    label: impl Fn(usize) -> String,
) -> Result<Vec<Decision>, E> {
    let n = num_keypoints.len();
    let usable = |i: usize| num_keypoints[i] >= opts.min_inliers.max(1);
    let mut out: Vec<Decision> = Vec::with_capacity(n);
    let mut memo: HashMap<(usize, usize), Measurement> = HashMap::new();
    let mut key: Option<usize> = None;
    // The last frame tracked by `key`: it becomes the keyframe when a later frame is not tracked.
    let mut last_tracked: Option<usize> = None;
    // The inliers of the first frame measured against `key` (what the keyframe can track).
    let mut first_inliers: Option<usize> = None;
    let mut i = 0;
    while i < n {
        if !usable(i) {
            out.push(Decision {
                role: Role::Unusable,
                reference: None,
                measurement: None,
                reason: format!(
                    "too few keypoints: {} < {}",
                    num_keypoints[i],
                    opts.min_inliers.max(1)
                ),
            });
            i += 1;
            continue;
        }
        let Some(k) = key else {
            out.push(Decision {
                role: Role::Keyframe,
                reference: None,
                measurement: None,
                reason: if i == 0 || out.iter().all(|d| d.role == Role::Unusable) {
                    "first frame with enough keypoints".into()
                } else {
                    "first frame with enough keypoints after lost tracking".into()
                },
            });
            key = Some(i);
            first_inliers = None;
            i += 1;
            continue;
        };
        if !memo.contains_key(&(k, i)) {
            let frames: Vec<usize> = (i..n).filter(|&j| usable(j)).take(batch.max(1)).collect();
            let got = measure(k, &frames)?;
            memo.retain(|&(mk, _), _| mk == k);
            for (&j, m) in frames.iter().zip(got) {
                memo.insert((k, j), m);
            }
        }
        // A measure that returned fewer results than asked is treated as unverified.
        let m = memo.get(&(k, i)).copied().unwrap_or(Measurement {
            matches: 0,
            inliers: 0,
            verified: false,
            motion: None,
        });
        let first = *first_inliers.get_or_insert(m.inliers);
        match exceeds(&m, opts, Some(first)) {
            None => {
                out.push(Decision {
                    role: Role::Tracked,
                    reference: Some(k),
                    measurement: Some(m),
                    reason: describe(&m),
                });
                last_tracked = Some(i);
                i += 1;
            }
            Some(why) => {
                if let Some(j) = last_tracked.take() {
                    // Promote the last tracked frame and measure i again against it.
                    let d = &mut out[j];
                    d.role = Role::Keyframe;
                    d.reason = format!("{}; next {}: {why}", d.reason, label(i));
                    key = Some(j);
                    first_inliers = None;
                } else if m.verified {
                    out.push(Decision {
                        role: Role::Keyframe,
                        reference: Some(k),
                        measurement: Some(m),
                        reason: why,
                    });
                    key = Some(i);
                    first_inliers = None;
                    i += 1;
                } else {
                    out.push(Decision {
                        role: Role::Keyframe,
                        reference: Some(k),
                        measurement: Some(m),
                        reason: format!("tracking lost: {why}"),
                    });
                    key = Some(i);
                    first_inliers = None;
                    i += 1;
                }
            }
        }
    }
    Ok(out)
}

/// The median motion of a verified pair's inliers as a fraction of the longer image side.
///
/// With a relative pose, the motion of an inlier is the angle between its ray in the second
/// image and its first-image ray rotated by the pose, times the focal length: the displacement
/// left after removing the rotation. A rotation moves keypoints without adding baseline (no
/// triangulation angle); what remains is the parallax of the translation, which in a tube (depth
/// varying across the image) is what a new keyframe needs. A homography would instead absorb
/// much of forward motion's expansion and under-measure it. Without a pose (no geometry that
/// gives one) it is the plain pixel displacement, which over-estimates: at worst an early
/// keyframe. Rays keep it valid for fisheye lenses.
pub fn median_motion(
    cam1: &DbCamera,
    kp1: &Keypoints,
    cam2: &DbCamera,
    kp2: &Keypoints,
    inliers: &[[u32; 2]],
    cam2_from_cam1: Option<&endosfm_geometry::Rigid3>,
) -> Option<f64> {
    let side = [
        cam1.camera.width,
        cam1.camera.height,
        cam2.camera.width,
        cam2.camera.height,
    ]
    .into_iter()
    .max()? as f64;
    if inliers.is_empty() || side <= 0.0 {
        return None;
    }
    let mut d: Vec<f64> = match cam2_from_cam1 {
        Some(pose) => {
            let f = 0.5 * (cam1.camera.mean_focal_length() + cam2.camera.mean_focal_length());
            inliers
                .iter()
                .filter_map(|m| {
                    let r1 = keypoint_ray(&cam1.camera, kp1, m[0] as usize)?;
                    let r2 = keypoint_ray(&cam2.camera, kp2, m[1] as usize)?;
                    Some((pose.rotation * r1).angle(&r2) * f)
                })
                .collect()
        }
        None => inliers
            .iter()
            .map(|m| {
                let ([x1, y1], [x2, y2]) = (kp1.xy(m[0] as usize), kp2.xy(m[1] as usize));
                ((x2 - x1) as f64).hypot((y2 - y1) as f64)
            })
            .collect(),
    };
    d.retain(|v| v.is_finite());
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*m / side)
}

/// One frame of a keyframe run.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRow {
    /// The image's `images.name`.
    pub name: String,
    /// Its image id.
    pub image_id: u32,
    /// The decision.
    pub decision: Decision,
    /// The name of the decision's reference keyframe.
    pub reference_name: Option<String>,
}

/// What a keyframe run did.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyframeRun {
    /// One row per image, in name order.
    pub frames: Vec<FrameRow>,
    /// The pairs written (the selection's reused pairs included).
    pub summary: MatchingSummary,
    /// Pairs matched during selection (written or superseded by a promotion).
    pub selection_pairs: usize,
    /// Pairs of the selection written as they were computed.
    pub reused_pairs: usize,
    /// Keyframe window pairs not written: cut by the chain check
    /// ([`KeyframeOptions::min_chain_confirmed`]).
    pub window_pairs_cut: usize,
    /// Seconds spent in selection.
    pub selection_seconds: f64,
}

impl KeyframeRun {
    /// The keyframes' names, in order.
    pub fn keyframe_names(&self) -> Vec<&str> {
        self.frames
            .iter()
            .filter(|f| f.decision.role == Role::Keyframe)
            .map(|f| f.name.as_str())
            .collect()
    }
}

/// The pairs (positions, a < b) to write for `decisions`: keyframes with the next `overlap`
/// keyframes, tracked frames with their previous and next keyframes.
pub fn keyframe_pairs(decisions: &[Decision], overlap: usize) -> Vec<(usize, usize)> {
    let keys: Vec<usize> = (0..decisions.len())
        .filter(|&i| decisions[i].role == Role::Keyframe)
        .collect();
    let mut set = BTreeSet::new();
    for (j, &a) in keys.iter().enumerate() {
        for &b in keys.iter().skip(j + 1).take(overlap) {
            set.insert((a, b));
        }
    }
    for (i, d) in decisions.iter().enumerate() {
        if d.role != Role::Tracked {
            continue;
        }
        if let Some(r) = d.reference {
            set.insert((r, i));
        }
        if let Some(&next) = keys.iter().find(|&&k| k > i) {
            set.insert((i, next));
        }
    }
    set.into_iter().collect()
}

/// The chain check of the keyframe windows ([`KeyframeOptions::min_chain_confirmed`]), on
/// keyframe indices. Fed every window pair (a, b) (a < b) in the order of b, the nearer a
/// first, it keeps (a, b) when enough of its inliers compose through a's last kept partner p:
/// (a, p) is older and (p, b), p's last kept pair now, comes just before in b's group. A pair that fails, or whose (p, b)
/// was not kept, closes a's window: its farther pairs are cut without being looked at.
#[derive(Debug, Default)]
struct WindowChain {
    /// 0: every pair is kept.
    min_confirmed: f64,
    /// The window length (keyframes), to forget windows that have ended.
    overlap: usize,
    /// Each open keyframe's last kept partner with that pair's inliers (keypoint in a → in it).
    /// In b's group, p's entry names b exactly when (p, b) was kept.
    last: HashMap<usize, (usize, HashMap<u32, u32>)>,
    /// The later keyframe of the current group, to forget ended windows once per group.
    group_b: usize,
    closed: HashSet<usize>,
    num_cut: usize,
}

impl WindowChain {
    fn new(min_confirmed: f64, overlap: usize) -> Self {
        WindowChain {
            min_confirmed,
            overlap,
            ..Default::default()
        }
    }

    fn is_closed(&self, a: usize) -> bool {
        self.closed.contains(&a)
    }

    /// Whether pair (a, b) is kept; `inliers`: its verified inlier matches (None: unverified,
    /// kept as it is).
    fn keep(&mut self, a: usize, b: usize, inliers: Option<&[[u32; 2]]>) -> bool {
        if self.min_confirmed <= 0.0 {
            return true;
        }
        if b != self.group_b {
            self.group_b = b;
            let overlap = self.overlap;
            self.last.retain(|&k, _| k + overlap >= b);
            self.closed.retain(|&k| k + overlap >= b);
        }
        if !self.closed.contains(&a) {
            if let (Some(m_ab), Some((p, m_ap))) = (inliers, self.last.get(&a)) {
                let m_pb = self.last.get(p).filter(|(q, _)| *q == b).map(|(_, m)| m);
                let confirmed = m_pb.map_or(0, |m_pb| {
                    m_ab.iter()
                        .filter(|[x, z]| m_ap.get(x).and_then(|y| m_pb.get(y)) == Some(z))
                        .count()
                });
                if (confirmed as f64) < self.min_confirmed * m_ab.len() as f64 {
                    self.closed.insert(a);
                }
            }
        }
        if self.closed.contains(&a) {
            self.num_cut += 1;
            return false;
        }
        if let Some(m) = inliers {
            self.last
                .insert(a, (b, m.iter().map(|&[x, z]| (x, z)).collect()));
        }
        true
    }
}

fn measurement_of(ctx: &PairContext, a: usize, b: usize, r: &PairResult) -> Measurement {
    let (da, db_) = (&ctx.images[a], &ctx.images[b]);
    let g = &r.verification.geometry;
    let verified = r.is_verified();
    let motion = if verified {
        median_motion(
            &ctx.cameras[&da.image.camera_id],
            &da.keypoints,
            &ctx.cameras[&db_.image.camera_id],
            &db_.keypoints,
            &g.inlier_matches,
            g.cam2_from_cam1.as_ref(),
        )
    } else {
        None
    };
    Measurement {
        matches: r.raw.len(),
        inliers: if verified { g.inlier_matches.len() } else { 0 },
        verified,
        motion,
    }
}

/// Matches the keyframe run's `pairs` not in `reused` (ordered so that each window pair's chain
/// check finds its pairs already judged), checks the window pairs with [`WindowChain`] and writes
/// the kept results chunk by chunk. Returns the summary of what was written and the count cut.
#[allow(clippy::too_many_arguments)]
fn write_keyframe_pairs<S: MatchStore + ?Sized>(
    store: &mut S,
    ctx: &PairContext,
    images: &[ImageData],
    decisions: &[Decision],
    pairs: &[(usize, usize)],
    mut reused: HashMap<(usize, usize), PairResult>,
    kf: &KeyframeOptions,
    options: &MatchingOptions,
    progress: &dyn Progress,
) -> Result<(MatchingSummary, usize), MatchError> {
    let format = options.descriptor_format;
    // Keyframe index of each keyframe's position; a pair of two keyframes is a window pair.
    let key_index: HashMap<usize, usize> = (0..decisions.len())
        .filter(|&i| decisions[i].role == Role::Keyframe)
        .enumerate()
        .map(|(k, i)| (i, k))
        .collect();
    let window_pair = |(a, b): (usize, usize)| Some((*key_index.get(&a)?, *key_index.get(&b)?));
    let mut chain = WindowChain::new(kf.min_chain_confirmed, kf.overlap);
    let mut summary = MatchingSummary {
        num_images: images.len(),
        ..Default::default()
    };
    let chunk_size = options.chunk_size.max(1);
    let chunks: Vec<&[(usize, usize)]> = pairs.chunks(chunk_size).collect();
    // The cache is told only about the pairs still to match (reused ones need no descriptors).
    let match_chunks: Vec<Vec<(usize, usize)>> = chunks
        .iter()
        .map(|c| {
            c.iter()
                .copied()
                .filter(|p| !reused.contains_key(p))
                .collect()
        })
        .collect();
    let refs: Vec<&[(usize, usize)]> = match_chunks.iter().map(|c| c.as_slice()).collect();
    let mut cache = DescriptorCache::new(images.len(), &refs);
    progress.set_total(pairs.len() as u64);
    let mut done = 0;
    for (c, chunk) in chunks.iter().enumerate() {
        cache.prepare(refs[c], |i| load_descriptors(store, &images[i], format))?;
        // Windows closed in earlier chunks need not be matched further.
        let to_match: Vec<(usize, usize)> = refs[c]
            .iter()
            .copied()
            .filter(|&p| !window_pair(p).is_some_and(|(a, _)| chain.is_closed(a)))
            .collect();
        let fresh: Vec<PairResult> = to_match
            .par_iter()
            .map(|&(a, b)| ctx.match_pair(a, b, cache.get(a), cache.get(b), true))
            .collect::<Result<_, _>>()?;
        let mut fresh: HashMap<(usize, usize), PairResult> =
            to_match.into_iter().zip(fresh).collect();
        let mut results = Vec::with_capacity(chunk.len());
        for &p in chunk.iter() {
            let result = reused.remove(&p).or_else(|| fresh.remove(&p));
            if let Some((a, b)) = window_pair(p) {
                let inliers = result
                    .as_ref()
                    .filter(|r| r.is_verified())
                    .map(|r| r.verification.geometry.inlier_matches.as_slice());
                if !chain.keep(a, b, inliers) {
                    continue;
                }
            }
            results.push(result.expect("every pair outside a closed window is matched"));
        }
        summary.num_pairs += results.len();
        write_pair_results(store, &results, &mut summary)?;
        cache.release(c);
        done += chunk.len();
        progress.set_done(done as u64);
    }
    if kf.min_chain_confirmed > 0.0 {
        tracing::info!(
            "{} keyframe window pairs cut: under {:.0} % of their inliers (or of an earlier pair's in the window) confirmed through the window's chain",
            chain.num_cut,
            100.0 * kf.min_chain_confirmed
        );
    }
    Ok((summary, chain.num_cut))
}

/// Selects keyframes on `store` and writes the keyframe pairs' matches and geometries
/// (replacing earlier results of those pairs; verified on the keypoints `store` gives, as in
/// [`crate::match_images`]). `options.pairs.mode` is not consulted; the matcher, verification,
/// predicted search, guided matching and seed are `options`'. `progress` counts the pairs to
/// write, updated after each written chunk.
pub fn match_keyframes<S: MatchStore + ?Sized>(
    store: &mut S,
    options: &MatchingOptions,
    kf: &KeyframeOptions,
    progress: &dyn Progress,
) -> Result<KeyframeRun, MatchError> {
    let start = Instant::now();
    let (images, cameras) = load_images_and_cameras(store)?;
    let ctx = PairContext::new(&images, &cameras, options);
    let format = options.descriptor_format;
    let num_keypoints: Vec<usize> = images.iter().map(|d| d.keypoints.len()).collect();

    // Selection: descriptors of the keyframe and of the frames being measured are held.
    let mut held: HashMap<usize, DescriptorSet> = HashMap::new();
    let mut computed: HashMap<(usize, usize), PairResult> = HashMap::new();
    let mut selection_pairs = 0usize;
    let batch = rayon::current_num_threads().max(1);
    let decisions = select_keyframes(
        &num_keypoints,
        kf,
        batch,
        |k, frames| {
            held.retain(|&i, _| i == k || frames.contains(&i));
            for &i in std::iter::once(&k).chain(frames) {
                if let Entry::Vacant(slot) = held.entry(i) {
                    slot.insert(load_descriptors(store, &images[i], format)?);
                }
            }
            let results: Vec<PairResult> = frames
                .par_iter()
                .map(|&i| ctx.match_pair(k, i, &held[&k], &held[&i], true))
                .collect::<Result<_, _>>()?;
            selection_pairs += results.len();
            // Every result is kept until the decisions are made (a tracked frame's pair is written
            // as computed): about one pair per frame, its matches and inliers, some 20 kB each.
            Ok::<_, MatchError>(
                frames
                    .iter()
                    .zip(results)
                    .map(|(&i, r)| {
                        let m = measurement_of(&ctx, k, i, &r);
                        computed.insert((k, i), r);
                        m
                    })
                    .collect(),
            )
        },
        |i| images[i].image.name.clone(),
    )?;
    drop(held);
    let selection_seconds = start.elapsed().as_secs_f64();

    // The measured pair of each decision is written as it was computed (keyframe pairs that
    // were measured are reused as well); the rest is matched now. Each pair comes after the
    // pairs its window check needs: ordered by the later image, the nearer partner first.
    let mut pairs = keyframe_pairs(&decisions, kf.overlap);
    pairs.sort_by_key(|&(a, b)| (b, std::cmp::Reverse(a)));
    let mut reused: HashMap<(usize, usize), PairResult> = HashMap::new();
    for (i, d) in decisions.iter().enumerate() {
        if let (Some(r), Some(_)) = (d.reference, d.measurement) {
            if let Some(res) = computed.remove(&(r, i)) {
                reused.insert((r, i), res);
            }
        }
    }
    drop(computed);
    let reused_pairs = pairs.iter().filter(|p| reused.contains_key(p)).count();
    let keyframes = decisions
        .iter()
        .filter(|d| d.role == Role::Keyframe)
        .count();
    tracing::info!(
        "{} images: {} keyframes in {:.1} s ({} pairs measured); {} pairs to write, {} of them from the selection",
        images.len(),
        keyframes,
        selection_seconds,
        selection_pairs,
        pairs.len(),
        reused_pairs
    );
    let (mut summary, window_pairs_cut) = write_keyframe_pairs(
        store, &ctx, &images, &decisions, &pairs, reused, kf, options, progress,
    )?;
    summary.seconds = start.elapsed().as_secs_f64();
    let frames = decisions
        .into_iter()
        .zip(&images)
        .map(|(decision, d)| FrameRow {
            name: d.image.name.clone(),
            image_id: d.image.image_id,
            reference_name: decision.reference.map(|r| images[r].image.name.clone()),
            decision,
        })
        .collect();
    Ok(KeyframeRun {
        frames,
        summary,
        selection_pairs,
        reused_pairs,
        window_pairs_cut,
        selection_seconds,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Window pairs of `n` keyframes (window `w`) fed as `match_keyframes` feeds them; `inliers`
    /// gives each pair's verified inliers. Returns the kept pairs and the count cut.
    fn chain_run(
        n: usize,
        w: usize,
        min_confirmed: f64,
        inliers: impl Fn(usize, usize) -> Option<Vec<[u32; 2]>>,
    ) -> (BTreeSet<(usize, usize)>, usize) {
        let mut pairs: Vec<(usize, usize)> = (0..n)
            .flat_map(|a| (a + 1..n.min(a + w + 1)).map(move |b| (a, b)))
            .collect();
        pairs.sort_by_key(|&(a, b)| (b, std::cmp::Reverse(a)));
        let mut chain = WindowChain::new(min_confirmed, w);
        let kept = pairs
            .into_iter()
            .filter(|&(a, b)| chain.keep(a, b, inliers(a, b).as_deref()))
            .collect();
        (kept, chain.num_cut)
    }

    /// Keyframe k sees tracks 10k..10k + 100, track t as its keypoint (7t + 3k) mod 1000; a
    /// `wrong` pair matches keypoints that share no track.
    fn tracks(wrong: &[(usize, usize)]) -> impl Fn(usize, usize) -> Option<Vec<[u32; 2]>> + '_ {
        move |a, b| {
            let kp = |t: usize, k: usize| ((7 * t + 3 * k) % 1000) as u32;
            let shared = 10 * b..10 * a + 100;
            Some(if wrong.contains(&(a, b)) {
                shared.map(|t| [kp(t, a), kp(t + 1, b)]).collect()
            } else {
                shared.map(|t| [kp(t, a), kp(t, b)]).collect()
            })
        }
    }

    #[test]
    fn window_chain_keeps_pairs_whose_inliers_compose() {
        let (kept, cut) = chain_run(8, 4, 0.2, tracks(&[]));
        assert_eq!((kept.len(), cut), (4 + 4 + 4 + 4 + 3 + 2 + 1, 0));
        // Unverified pairs pass as they are (nothing written as inliers).
        let (kept, cut) = chain_run(8, 4, 0.2, |a, b| {
            (b - a != 4).then(|| tracks(&[])(a, b)).flatten()
        });
        assert_eq!((kept.len(), cut), (22, 0));
    }

    #[test]
    fn window_chain_ends_a_window_at_its_first_wrong_pair() {
        // (0, 3) is wrong: 0's window ends there, (0, 4) goes with it although it is right.
        let (kept, cut) = chain_run(8, 4, 0.2, tracks(&[(0, 3)]));
        assert!(kept.contains(&(0, 2)) && !kept.contains(&(0, 3)) && !kept.contains(&(0, 4)));
        assert!(kept.contains(&(1, 4)) && kept.contains(&(1, 5)));
        assert_eq!(cut, 2);
        // (2, 5) wrong: (2, 5) and (2, 6) go; 1's window confirms (1, 5) through 4, 0's (0, 4)
        // through 3, 3's (3, 6) through 5.
        let (kept, cut) = chain_run(8, 4, 0.2, tracks(&[(2, 5)]));
        assert!(!kept.contains(&(2, 5)) && !kept.contains(&(2, 6)));
        assert!(kept.contains(&(1, 5)) && kept.contains(&(0, 4)) && kept.contains(&(3, 6)));
        assert_eq!(cut, 2);
        // A wrong consecutive pair is not checked itself, but it confirms nothing: (2, 3) closes
        // 1 and 0 at b = 3, and 2 at (2, 4).
        let (kept, cut) = chain_run(6, 4, 0.2, tracks(&[(2, 3)]));
        assert!(!kept.contains(&(1, 3)) && !kept.contains(&(0, 3)) && kept.contains(&(0, 2)));
        assert!(kept.contains(&(3, 4)) && !kept.contains(&(2, 4)));
        assert_eq!(cut, 3 + 2 + 2);
        // Off: every pair is kept.
        let (kept, cut) = chain_run(8, 4, 0.0, tracks(&[(0, 3), (2, 5)]));
        assert_eq!((kept.len(), cut), (22, 0));
    }

    /// Measurements from a 1-D camera path: motion is the distance travelled between the two
    /// frames, inliers fall linearly with it from `full` (none at `reach`).
    fn path_measure<'a>(
        pos: &'a [f64],
        full: f64,
        reach: f64,
        calls: &'a mut Vec<(usize, Vec<usize>)>,
    ) -> impl FnMut(usize, &[usize]) -> Result<Vec<Measurement>, ()> + 'a {
        move |k, frames| {
            calls.push((k, frames.to_vec()));
            Ok(frames
                .iter()
                .map(|&i| {
                    let motion = (pos[i] - pos[k]).abs();
                    let inliers = (full * (1.0 - motion / reach)).max(0.0) as usize;
                    Measurement {
                        matches: inliers + 100,
                        inliers,
                        verified: inliers >= 15,
                        motion: Some(motion),
                    }
                })
                .collect())
        }
    }

    fn keys(d: &[Decision]) -> Vec<usize> {
        (0..d.len())
            .filter(|&i| d[i].role == Role::Keyframe)
            .collect()
    }

    fn opts(max_motion: f64, min_inliers: usize) -> KeyframeOptions {
        KeyframeOptions {
            max_motion,
            min_inliers,
            overlap: 3,
            min_overlap: 0.0,
            min_chain_confirmed: 0.0,
        }
    }

    /// At rest for 30 frames, then 0.01 of the image per frame: no keyframe while static, then
    /// one every 5 frames (the last frame within 0.05 of the previous keyframe).
    #[test]
    fn keyframe_static_then_moving() {
        let pos: Vec<f64> = (0..60)
            .map(|i| if i < 30 { 0.0 } else { 0.01 * (i - 30) as f64 })
            .collect();
        let mut calls = Vec::new();
        let d = select_keyframes(
            &[500; 60],
            &opts(0.05 + 1e-9, 60),
            1,
            path_measure(&pos, 500.0, 1.0, &mut calls),
            |i| format!("frame {i}"),
        )
        .unwrap();
        assert_eq!(keys(&d), vec![0, 35, 40, 45, 50, 55]);
        // Every tracked frame's reference is the keyframe before it.
        for (i, x) in d.iter().enumerate() {
            if x.role == Role::Tracked {
                let prev = *keys(&d).iter().rev().find(|&&k| k < i).unwrap();
                assert_eq!(x.reference, Some(prev), "frame {i}");
            }
        }
        assert!(
            d[35].reason.contains("next frame 36: motion 0.060 > 0.050"),
            "{}",
            d[35].reason
        );
        // One measurement per frame, plus one again after each promotion.
        assert_eq!(calls.len(), 59 + 5);
    }

    /// Batching the measurements (as the database run does, in parallel) changes nothing.
    #[test]
    fn keyframe_batch_does_not_change_decisions() {
        let pos: Vec<f64> = (0..80).map(|i| 0.002 * (i as f64).powf(1.5)).collect();
        let run = |batch| {
            let mut calls = Vec::new();
            select_keyframes(
                &[500; 80],
                &opts(0.04, 60),
                batch,
                path_measure(&pos, 400.0, 0.3, &mut calls),
                |i| format!("frame {i}"),
            )
            .unwrap()
        };
        let one = run(1);
        assert!(keys(&one).len() > 5);
        for b in [2, 3, 7, 100] {
            assert_eq!(run(b), one, "batch {b}");
        }
    }

    /// Inliers below the minimum make a keyframe before the motion bound does.
    #[test]
    fn keyframe_inlier_drop() {
        // 0.01 per frame; inliers 500 (1 - m / 0.1): about 300 at motion 0.04, 250 at 0.05.
        let pos: Vec<f64> = (0..21).map(|i| 0.01 * i as f64).collect();
        let mut calls = Vec::new();
        let d = select_keyframes(
            &[500; 21],
            &opts(0.5, 280),
            4,
            path_measure(&pos, 500.0, 0.1, &mut calls),
            |i| format!("frame {i}"),
        )
        .unwrap();
        assert_eq!(keys(&d), vec![0, 4, 8, 12, 16]);
        assert!(
            d[4].reason.contains("next frame 5: inliers") && d[4].reason.ends_with("< 280"),
            "{}",
            d[4].reason
        );
    }

    /// The overlap bound: inliers fall by 10 % of the first successor's per frame while the
    /// motion stays far under its bound, so the keyframes follow the lost overlap alone.
    #[test]
    fn keyframe_overlap_drop() {
        // 0.001 per frame; inliers 1000 (1 - m / 0.01): 900 at one frame, 500 at five.
        let pos: Vec<f64> = (0..25).map(|i| 0.001 * i as f64).collect();
        let run = |min_overlap| {
            let mut calls = Vec::new();
            select_keyframes(
                &[1000; 25],
                &KeyframeOptions {
                    min_overlap,
                    ..opts(0.5, 60)
                },
                3,
                path_measure(&pos, 1000.0, 0.01, &mut calls),
                |i| format!("frame {i}"),
            )
            .unwrap()
        };
        // Without the bound the inlier minimum (60) decides: 9 frames apart.
        assert_eq!(keys(&run(0.0)), vec![0, 9, 18]);
        // With 0.6: frame k+4 keeps 600/900 = 0.67 of k+1's inliers, k+5 500/900 = 0.56.
        let d = run(0.6);
        assert_eq!(keys(&d), vec![0, 4, 8, 12, 16, 20]);
        assert!(
            d[4].reason.contains("next frame 5: overlap 0.5") && d[4].reason.contains("< 0.60"),
            "{}",
            d[4].reason
        );
    }

    /// A frame that jumps (no tracked frame in between) becomes the keyframe itself; frames with
    /// too few keypoints are unusable and do not move the keyframe; a frame that cannot be
    /// verified at all starts a new keyframe, and tracking resumes from it.
    #[test]
    fn keyframe_unusable_and_lost_frames() {
        // 0: first; 1: tracked; 2, 3: black (5 keypoints); 4: tracked by 0 again;
        // 5: unverifiable against 0 and against 4 (promoted) -> lost, keyframe;
        // 6: tracked by 5; 7: jumps by 0.2 from 5 and from 6 -> 6 promoted, 7 keyframe.
        let nk = [500, 500, 5, 5, 500, 500, 500, 500];
        let m = |inl: usize, motion: f64| Measurement {
            matches: 300,
            inliers: inl,
            verified: inl >= 15,
            motion: (inl > 0).then_some(motion),
        };
        let table: HashMap<(usize, usize), Measurement> = [
            ((0, 1), m(400, 0.01)),
            ((0, 4), m(400, 0.02)),
            ((0, 5), m(3, 0.0)),
            ((4, 5), m(0, 0.0)),
            ((5, 6), m(400, 0.01)),
            ((5, 7), m(400, 0.2)),
            ((6, 7), m(400, 0.19)),
        ]
        .into_iter()
        .collect();
        let mut asked = Vec::new();
        let d = select_keyframes(
            &nk,
            &opts(0.05, 60),
            1,
            |k, frames| {
                asked.extend(frames.iter().map(|&i| (k, i)));
                Ok::<_, ()>(frames.iter().map(|&i| table[&(k, i)]).collect())
            },
            |i| format!("frame {i}"),
        )
        .unwrap();
        let roles: Vec<Role> = d.iter().map(|x| x.role).collect();
        use Role::*;
        assert_eq!(
            roles,
            vec![Keyframe, Tracked, Unusable, Unusable, Keyframe, Keyframe, Keyframe, Keyframe]
        );
        assert_eq!(d[2].reason, "too few keypoints: 5 < 60");
        assert_eq!(d[2].reference, None);
        assert!(
            d[5].reason
                .starts_with("tracking lost: no verified geometry"),
            "{}",
            d[5].reason
        );
        assert_eq!(d[5].reference, Some(4));
        assert_eq!(d[7].reference, Some(6));
        assert_eq!(d[7].reason, "motion 0.190 > 0.050");
        // Black frames are never matched.
        assert!(asked.iter().all(|&(_, i)| i != 2 && i != 3), "{asked:?}");
        // Pairs: keyframes 0, 4, 5, 6, 7 with the next 3; tracked 1 with 0 and with 4.
        assert_eq!(
            keyframe_pairs(&d, 3),
            vec![
                (0, 1),
                (0, 4),
                (0, 5),
                (0, 6),
                (1, 4),
                (4, 5),
                (4, 6),
                (4, 7),
                (5, 6),
                (5, 7),
                (6, 7)
            ]
        );
    }

    /// No usable frame: every frame still gets a decision.
    #[test]
    fn keyframe_all_black() {
        let d = select_keyframes(
            &[0, 3, 7],
            &opts(0.05, 60),
            2,
            |_, _| Err::<Vec<Measurement>, ()>(()),
            |i| format!("frame {i}"),
        )
        .unwrap();
        assert!(d.iter().all(|x| x.role == Role::Unusable));
        assert!(keyframe_pairs(&d, 10).is_empty());
    }

    /// The motion measure removes the rotation: a pure rotation measures (about) zero, a
    /// translation its parallax.
    #[test]
    fn keyframe_motion_removes_rotation() {
        use endosfm_geometry::nalgebra::{UnitQuaternion, Vector3};
        use endosfm_geometry::{Camera, CameraModelId, Rigid3};
        let cam = DbCamera {
            camera_id: 1,
            camera: Camera::new(
                CameraModelId::Pinhole,
                400,
                300,
                vec![300.0, 300.0, 200.0, 150.0],
            )
            .unwrap(),
            has_prior_focal_length: true,
        };
        let pts: Vec<Vector3<f64>> = (0..100)
            .map(|k| {
                let (u, v) = ((k % 10) as f64 / 10.0 - 0.45, (k / 10) as f64 / 10.0 - 0.45);
                Vector3::new(u * 4.0, v * 3.0, 8.0 + (k % 7) as f64)
            })
            .collect();
        let project = |pose: &Rigid3| {
            let xy: Vec<[f32; 2]> = pts
                .iter()
                .map(|p| {
                    let q = cam.camera.project(&pose.transform_point(p)).unwrap();
                    [q.x as f32, q.y as f32]
                })
                .collect();
            Keypoints::from_xy(&xy)
        };
        let id = Rigid3::new(UnitQuaternion::identity(), Vector3::zeros());
        let rot = Rigid3::new(
            UnitQuaternion::from_euler_angles(0.0, 0.08, 0.02),
            Vector3::zeros(),
        );
        let inl: Vec<[u32; 2]> = (0..100).map(|k| [k, k]).collect();
        let (k1, k2) = (project(&id), project(&rot));
        let raw = median_motion(&cam, &k1, &cam, &k2, &inl, None).unwrap();
        let comp = median_motion(&cam, &k1, &cam, &k2, &inl, Some(&rot)).unwrap();
        assert!(raw > 0.05, "{raw}");
        assert!(comp < 1e-4, "{comp}");
        // A sideways translation of 0.5 at depths 8-14: parallax 300 * 0.5 / ~11 px.
        let tr = Rigid3::new(UnitQuaternion::identity(), Vector3::new(0.5, 0.0, 0.0));
        let k3 = project(&tr);
        let par = median_motion(&cam, &k1, &cam, &k3, &inl, Some(&tr)).unwrap();
        assert!(
            (par * 400.0 - 300.0 * 0.5 / 11.0).abs() < 3.0,
            "{}",
            par * 400.0
        );
    }
}
