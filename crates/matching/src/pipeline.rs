use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

use endosfm_colmap::{DbCamera, DbImage, Keypoints};
use endosfm_progress::Progress;
use rayon::prelude::*;

use crate::error::MatchError;
use crate::guided::guided_match;
use crate::matcher::{
    match_descriptors, match_quality, DescriptorFormat, DescriptorSet, MatchOptions,
};
use crate::pairs::{
    exhaustive_pairs, read_match_list, retrieval_pairs, sequential_pairs, Vocabulary,
};
use crate::predicted::{match_predicted, Frame, PredictedOptions};
use crate::store::{FeatureSource, MatchStore, PairRecord};
use crate::verify::{keypoint_ray, verify_pair, VerifyOptions};

/// How pairs are chosen.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum PairMode {
    /// Each frame with the next `overlap` frames (plus quadratic offsets when enabled).
    Sequential,
    /// Every pair.
    Exhaustive,
    /// Sequential plus the `retrieval_top_k` most similar frames beyond the sequential window.
    Retrieval,
    /// COLMAP match-list file ("NAME1 NAME2" per line).
    File(PathBuf),
    /// Keyframes chosen by measured motion ([`crate::match_keyframes`]); the pairs depend on the
    /// matches, so they are chosen by [`crate::keyframes::match_keyframes`], not here.
    Keyframes,
}

/// Pair-selection settings.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PairOptions {
    /// Strategy.
    pub mode: PairMode,
    /// Sequential window.
    pub overlap: usize,
    /// Also match at offsets 2^k (COLMAP's quadratic overlap).
    pub quadratic: bool,
    /// Retrieval neighbours per frame beyond the window.
    pub retrieval_top_k: usize,
    /// VLAD vocabulary size.
    pub vocabulary_size: usize,
}

impl Default for PairOptions {
    fn default() -> Self {
        Self {
            mode: PairMode::Sequential,
            overlap: 10,
            quadratic: false,
            retrieval_top_k: 5,
            vocabulary_size: 32,
        }
    }
}

/// Everything `endosfm match` needs.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MatchingOptions {
    /// Pair selection.
    pub pairs: PairOptions,
    /// Descriptor matching.
    pub matcher: MatchOptions,
    /// Geometric verification.
    pub verify: VerifyOptions,
    /// How descriptor bytes are read.
    pub descriptor_format: DescriptorFormat,
    /// Re-match with the epipolar constraint after verification.
    pub guided: bool,
    /// Seed of every RANSAC run (combined with the pair id).
    pub seed: u64,
    /// Pairs per write transaction.
    pub chunk_size: usize,
    /// Pairs within the sequential window (sequential and retrieval modes) are searched around
    /// positions predicted from their measured motion ([`crate::match_predicted`]); `None` matches
    /// every pair exhaustively. Retrieval, quadratic, exhaustive and match-list pairs are always
    /// matched exhaustively.
    pub predicted: Option<PredictedOptions>,
}

impl Default for MatchingOptions {
    fn default() -> Self {
        Self {
            pairs: PairOptions::default(),
            matcher: MatchOptions::default(),
            verify: VerifyOptions::default(),
            descriptor_format: DescriptorFormat::Auto,
            guided: false,
            seed: 0,
            chunk_size: 64,
            predicted: None,
        }
    }
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct MatchingSummary {
    /// Images in the database.
    pub num_images: usize,
    /// Pairs matched.
    pub num_pairs: usize,
    /// Pairs with a geometry other than DEGENERATE/UNDEFINED.
    pub num_verified_pairs: usize,
    /// Raw (mutual nearest neighbour) matches over all pairs.
    pub num_matches: usize,
    /// Verified inlier matches over all pairs.
    pub num_inliers: usize,
    /// Pairs per configuration name.
    pub configs: std::collections::BTreeMap<String, usize>,
    /// Pairs matched around predicted positions (the others exhaustively).
    pub num_predicted_pairs: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// Per-image data loaded once; descriptors are loaded per pair window ([`DescriptorCache`]).
pub(crate) struct ImageData {
    pub image: DbImage,
    pub keypoints: Keypoints,
}

/// Images sorted by name (time order for extracted video frames), with their keypoints.
fn load_images<S: FeatureSource + ?Sized>(source: &S) -> Result<Vec<ImageData>, MatchError> {
    let mut images = source.images()?;
    images.sort_by(|a, b| a.name.cmp(&b.name));
    images
        .into_iter()
        .map(|image| {
            let keypoints = source
                .keypoints(image.image_id)?
                .unwrap_or_else(|| Keypoints::from_xy(&[]));
            Ok(ImageData { image, keypoints })
        })
        .collect()
}

/// The descriptors of one image, checked against its keypoint count.
pub(crate) fn load_descriptors<S: FeatureSource + ?Sized>(
    source: &S,
    d: &ImageData,
    format: DescriptorFormat,
) -> Result<DescriptorSet, MatchError> {
    let descriptors = match source.descriptors(d.image.image_id)? {
        Some(x) => DescriptorSet::from_db(&x, format, d.image.image_id)?,
        None => DescriptorSet::from_f32(1, Vec::new())?,
    };
    if !descriptors.is_empty() && descriptors.len() != d.keypoints.len() {
        return Err(MatchError::Invalid(format!(
            "image {} ({}): {} keypoints but {} descriptors",
            d.image.image_id,
            d.image.name,
            d.keypoints.len(),
            descriptors.len()
        )));
    }
    Ok(descriptors)
}

/// Descriptors of the images that the current and later chunks of pairs still need: each image
/// is loaded before its first chunk and dropped after its last one. Sequential pairs then hold
/// about `overlap + chunk_size / overlap` images instead of every image of the video (f32
/// descriptors were 2 GB of the 2.1 GB peak at 1,933 XFeat frames); exhaustive pairs keep
/// nearly all of them, as before.
pub(crate) struct DescriptorCache {
    /// Per image position: index of the last chunk that uses it.
    last_chunk: Vec<Option<usize>>,
    loaded: HashMap<usize, DescriptorSet>,
}

impl DescriptorCache {
    pub fn new(num_images: usize, chunks: &[&[(usize, usize)]]) -> Self {
        let mut last_chunk = vec![None; num_images];
        for (c, chunk) in chunks.iter().enumerate() {
            for &(a, b) in chunk.iter() {
                last_chunk[a] = Some(c);
                last_chunk[b] = Some(c);
            }
        }
        Self {
            last_chunk,
            loaded: HashMap::new(),
        }
    }

    /// Loads (`load(image position)`) what a chunk needs and is not loaded yet.
    pub fn prepare(
        &mut self,
        chunk: &[(usize, usize)],
        mut load: impl FnMut(usize) -> Result<DescriptorSet, MatchError>,
    ) -> Result<(), MatchError> {
        for &(a, b) in chunk {
            for i in [a, b] {
                if !self.loaded.contains_key(&i) {
                    self.loaded.insert(i, load(i)?);
                }
            }
        }
        Ok(())
    }

    pub fn get(&self, i: usize) -> &DescriptorSet {
        &self.loaded[&i]
    }

    /// Drops the images whose last chunk was `c`.
    pub fn release(&mut self, c: usize) {
        let last = &self.last_chunk;
        self.loaded.retain(|&i, _| last[i] != Some(c));
    }

    pub fn len(&self) -> usize {
        self.loaded.len()
    }
}

/// Pairs of positions into the name-sorted image list.
fn select_pairs_of<S: FeatureSource + ?Sized>(
    source: &S,
    images: &[ImageData],
    options: &PairOptions,
    format: DescriptorFormat,
    seed: u64,
) -> Result<Vec<(usize, usize)>, MatchError> {
    let n = images.len();
    Ok(match &options.mode {
        PairMode::Sequential => sequential_pairs(n, options.overlap, options.quadratic),
        PairMode::Exhaustive => exhaustive_pairs(n),
        PairMode::Retrieval => {
            let mut pairs = sequential_pairs(n, options.overlap, options.quadratic);
            // The vocabulary and the global descriptors need every image's descriptors; they
            // are dropped before matching.
            let all: Vec<DescriptorSet> = images
                .iter()
                .map(|d| load_descriptors(source, d, format))
                .collect::<Result<_, _>>()?;
            let sets: Vec<&DescriptorSet> = all.iter().collect();
            if let Some(voc) = Vocabulary::train(&sets, options.vocabulary_size, 50_000, 10, seed) {
                let global: Vec<Vec<f32>> = sets.par_iter().map(|s| voc.vlad(s)).collect();
                pairs.extend(retrieval_pairs(
                    &global,
                    options.retrieval_top_k,
                    options.overlap,
                ));
                pairs.sort_unstable();
                pairs.dedup();
            }
            pairs
        }
        PairMode::File(path) => {
            let names: HashMap<String, usize> = images
                .iter()
                .enumerate()
                .map(|(i, d)| (d.image.name.clone(), i))
                .collect();
            read_match_list(path, &names)?
        }
        PairMode::Keyframes => {
            return Err(MatchError::Invalid(
                "keyframe pairs depend on the matches: they are chosen while matching \
                 (match_keyframes), not listed beforehand"
                    .into(),
            ))
        }
    })
}

/// The image-id pairs that `options` selects on `source` (for `--dry-run` style listings).
pub fn select_pairs<S: FeatureSource + ?Sized>(
    source: &S,
    options: &MatchingOptions,
) -> Result<Vec<(u32, u32)>, MatchError> {
    let images = load_images(source)?;
    Ok(select_pairs_of(
        source,
        &images,
        &options.pairs,
        options.descriptor_format,
        options.seed,
    )?
    .into_iter()
    .map(|(a, b)| (images[a].image.image_id, images[b].image.image_id))
    .collect())
}

/// The seed of pair (`a`, `b`) under the run's `seed` (its RANSAC runs): reproducible, and the same for
/// every caller that verifies the pair again.
pub fn pair_seed(seed: u64, a: u32, b: u32) -> u64 {
    let mut x = seed ^ (endosfm_colmap::pair_id(a, b) as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    // splitmix64 finaliser
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Loads the name-sorted images with their keypoints and the cameras, checking that every
/// image's camera exists.
pub(crate) fn load_images_and_cameras<S: FeatureSource + ?Sized>(
    source: &S,
) -> Result<(Vec<ImageData>, HashMap<u32, DbCamera>), MatchError> {
    let images = load_images(source)?;
    let cameras: HashMap<u32, DbCamera> = source
        .cameras()?
        .into_iter()
        .map(|c| (c.camera_id, c))
        .collect();
    for d in &images {
        if !cameras.contains_key(&d.image.camera_id) {
            return Err(MatchError::Invalid(format!(
                "image {} ({}) refers to missing camera {}",
                d.image.image_id, d.image.name, d.image.camera_id
            )));
        }
    }
    Ok((images, cameras))
}

/// One matched and verified pair, ready to be written.
#[derive(Debug, Clone)]
pub(crate) struct PairResult {
    pub ia: u32,
    pub ib: u32,
    /// Mutual nearest neighbours (what `matches` stores).
    pub raw: endosfm_colmap::Matches,
    pub verification: crate::verify::Verification,
    /// Searched around predicted positions (else exhaustively).
    pub was_predicted: bool,
}

impl PairResult {
    /// Verified: a geometry other than DEGENERATE/UNDEFINED.
    pub fn is_verified(&self) -> bool {
        !matches!(
            self.verification.geometry.config,
            endosfm_colmap::TwoViewConfig::Degenerate | endosfm_colmap::TwoViewConfig::Undefined
        )
    }
}

/// Writes one window's matched pairs (raw matches and verified geometry) as one chunk and
/// counts them in `summary`.
pub(crate) fn write_pair_results<S: MatchStore + ?Sized>(
    store: &mut S,
    results: &[PairResult],
    summary: &mut MatchingSummary,
) -> Result<(), MatchError> {
    let records: Vec<PairRecord> = results
        .iter()
        .map(|r| PairRecord {
            image_id1: r.ia,
            image_id2: r.ib,
            matches: &r.raw,
            geometry: &r.verification.geometry,
        })
        .collect();
    store.write_pairs(&records)?;
    for r in results {
        summary.add(r);
    }
    Ok(())
}

impl MatchingSummary {
    pub(crate) fn add(&mut self, r: &PairResult) {
        self.num_matches += r.raw.len();
        self.num_predicted_pairs += r.was_predicted as usize;
        let c = r.verification.geometry.config;
        *self.configs.entry(c.name()).or_default() += 1;
        if r.is_verified() {
            self.num_verified_pairs += 1;
            self.num_inliers += r.verification.geometry.inlier_matches.len();
        }
    }
}

/// What matching one pair needs besides the two descriptor sets.
pub(crate) struct PairContext<'a> {
    pub images: &'a [ImageData],
    pub cameras: &'a HashMap<u32, DbCamera>,
    options: &'a MatchingOptions,
    /// Keypoint rays per image (guided matching only).
    rays: Vec<Vec<Option<nalgebra::Vector3<f64>>>>,
}

impl<'a> PairContext<'a> {
    pub fn new(
        images: &'a [ImageData],
        cameras: &'a HashMap<u32, DbCamera>,
        options: &'a MatchingOptions,
    ) -> Self {
        let rays = if options.guided {
            images
                .par_iter()
                .map(|d| {
                    let cam = &cameras[&d.image.camera_id].camera;
                    (0..d.keypoints.len())
                        .map(|i| keypoint_ray(cam, &d.keypoints, i))
                        .collect()
                })
                .collect()
        } else {
            Vec::new()
        };
        Self {
            images,
            cameras,
            options,
            rays,
        }
    }

    /// Matches images `a` and `b` (positions in the name-sorted list; `xa`, `xb` their
    /// descriptors), verifies the matches (seeded by the pair) and re-matches guided when asked.
    /// `video_neighbours`: the pair may be searched around predicted positions when
    /// `options.predicted` is set.
    pub fn match_pair(
        &self,
        a: usize,
        b: usize,
        xa: &DescriptorSet,
        xb: &DescriptorSet,
        video_neighbours: bool,
    ) -> Result<PairResult, MatchError> {
        let options = self.options;
        let (da, db_) = (&self.images[a], &self.images[b]);
        let (ia, ib) = (da.image.image_id, db_.image.image_id);
        let (c1, c2) = (
            &self.cameras[&da.image.camera_id],
            &self.cameras[&db_.image.camera_id],
        );
        let predicted = options
            .predicted
            .filter(|_| video_neighbours)
            .and_then(|p| {
                let (pa, pb): (Vec<_>, Vec<_>) = (
                    da.keypoints.iter_xy().collect(),
                    db_.keypoints.iter_xy().collect(),
                );
                if pa.len() != xa.len() || pb.len() != xb.len() {
                    return None; // the exhaustive path reports the mismatch
                }
                let size = |c: &DbCamera| (c.camera.width as u32, c.camera.height as u32);
                let fa = Frame {
                    xy: &pa,
                    size: size(c1),
                };
                let fb = Frame {
                    xy: &pb,
                    size: size(c2),
                };
                match_predicted(xa, xb, &fa, &fb, &options.matcher, &p)
            });
        let was_predicted = predicted.is_some();
        let raw = match predicted {
            Some(m) => m,
            None => match_descriptors(xa, xb, &options.matcher)
                .map_err(|e| MatchError::Descriptors(format!("pair ({ia}, {ib}): {e}")))?,
        };
        let seed = pair_seed(options.seed, ia, ib);
        let quality = options
            .verify
            .progressive_sampling
            .then(|| match_quality(xa, xb, &raw));
        let mut v = verify_pair(
            c1,
            &da.keypoints,
            c2,
            &db_.keypoints,
            &raw,
            quality.as_deref(),
            &options.verify,
            seed,
        )?;
        if options.guided {
            if let Some(m) = v.epipolar_on_rays {
                let f = 0.5 * (c1.camera.mean_focal_length() + c2.camera.mean_focal_length());
                let t2 = (options.verify.max_error_px / f).powi(2);
                let guided = guided_match(
                    xa,
                    xb,
                    &self.rays[a],
                    &self.rays[b],
                    &m,
                    t2,
                    &options.matcher,
                );
                if guided.len() > v.geometry.inlier_matches.len() {
                    v.geometry.inlier_matches = guided;
                }
            }
        }
        Ok(PairResult {
            ia,
            ib,
            raw,
            verification: v,
            was_predicted,
        })
    }
}

/// The `endosfm match` run on `store`: select pairs, match, verify, optionally re-match guided
/// by the verified geometry, and write each pair's matches and geometry, replacing existing
/// results of the selected pairs. Pairs are verified on the keypoints `store` gives (the
/// detector's: the caller undoes an earlier refinement). `progress` counts the pairs, updated
/// after each written chunk.
///
/// Pairs are processed in chunks of `options.chunk_size`: each image's descriptors are read
/// before its first chunk and dropped after its last (`DescriptorCache`), each chunk is
/// matched and verified in parallel (rayon), then written as one [`MatchStore::write_pairs`].
pub fn match_images<S: MatchStore + ?Sized>(
    store: &mut S,
    options: &MatchingOptions,
    progress: &dyn Progress,
) -> Result<MatchingSummary, MatchError> {
    let start = Instant::now();
    let (images, cameras) = load_images_and_cameras(store)?;
    let pairs = select_pairs_of(
        store,
        &images,
        &options.pairs,
        options.descriptor_format,
        options.seed,
    )?;
    tracing::info!("{} images, {} pairs", images.len(), pairs.len());
    let mut summary = MatchingSummary {
        num_images: images.len(),
        num_pairs: pairs.len(),
        ..Default::default()
    };
    let ctx = PairContext::new(&images, &cameras, options);
    progress.set_total(pairs.len() as u64);
    let mut done = 0;
    let chunks: Vec<&[(usize, usize)]> = pairs.chunks(options.chunk_size.max(1)).collect();
    let mut cache = DescriptorCache::new(images.len(), &chunks);
    let mut max_loaded = 0;
    for (c, chunk) in chunks.iter().enumerate() {
        cache.prepare(chunk, |i| {
            load_descriptors(store, &images[i], options.descriptor_format)
        })?;
        max_loaded = max_loaded.max(cache.len());
        let results: Vec<_> = chunk
            .par_iter()
            .map(|&(a, b)| {
                let within_window = matches!(
                    options.pairs.mode,
                    PairMode::Sequential | PairMode::Retrieval
                ) && a.abs_diff(b) <= options.pairs.overlap;
                ctx.match_pair(a, b, cache.get(a), cache.get(b), within_window)
            })
            .collect();
        let results: Vec<_> = results.into_iter().collect::<Result<_, _>>()?;
        write_pair_results(store, &results, &mut summary)?;
        cache.release(c);
        done += chunk.len();
        progress.set_done(done as u64);
    }
    tracing::debug!("at most {max_loaded} images' descriptors were loaded at once");
    summary.seconds = start.elapsed().as_secs_f64();
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use endosfm_colmap::{DescriptorType, Descriptors, TwoViewGeometry};
    use endosfm_geometry::{Camera, CameraModelId};
    use std::cell::RefCell;

    /// What a store saw, in order: a descriptor read (image id) or a chunk write (its pairs).
    #[derive(Debug, Clone, PartialEq)]
    enum Event {
        Read(u32),
        Write(Vec<(u32, u32)>),
    }

    /// An in-memory store of `n` images of 40 random keypoints and descriptors each.
    struct MemoryStore {
        n: u32,
        events: RefCell<Vec<Event>>,
        written: Vec<((u32, u32), usize, TwoViewGeometry)>,
    }

    impl MemoryStore {
        fn value(image_id: u32, k: usize, salt: u32) -> f32 {
            let x = (image_id as u64 * 7919 + k as u64 * 104_729 + salt as u64 * 15_485_863)
                .wrapping_mul(0x9E37_79B9_7F4A_7C15);
            (x >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    impl FeatureSource for MemoryStore {
        fn cameras(&self) -> Result<Vec<DbCamera>, MatchError> {
            let params = vec![150.0, 150.0, 100.0, 50.0];
            let camera = Camera::new(CameraModelId::Pinhole, 200, 100, params).unwrap();
            Ok(vec![DbCamera {
                camera_id: 1,
                camera,
                has_prior_focal_length: true,
            }])
        }

        fn images(&self) -> Result<Vec<DbImage>, MatchError> {
            // Reverse id order: the stage sorts by name.
            Ok((1..=self.n)
                .rev()
                .map(|id| DbImage {
                    image_id: id,
                    name: format!("frame_{id:04}.png"),
                    camera_id: 1,
                })
                .collect())
        }

        fn keypoints(&self, image_id: u32) -> Result<Option<Keypoints>, MatchError> {
            let xy: Vec<[f32; 2]> = (0..40)
                .map(|k| {
                    [
                        200.0 * Self::value(image_id, k, 1),
                        100.0 * Self::value(image_id, k, 2),
                    ]
                })
                .collect();
            Ok(Some(Keypoints::from_xy(&xy)))
        }

        fn descriptors(&self, image_id: u32) -> Result<Option<Descriptors>, MatchError> {
            self.events.borrow_mut().push(Event::Read(image_id));
            let data: Vec<f32> = (0..40 * 8)
                .map(|k| Self::value(image_id, k, 3) - 0.5)
                .collect();
            Ok(Some(
                Descriptors::from_f32(DescriptorType::Undefined, 8, &data).unwrap(),
            ))
        }
    }

    impl MatchStore for MemoryStore {
        fn write_pairs(&mut self, pairs: &[PairRecord<'_>]) -> Result<(), MatchError> {
            self.events.borrow_mut().push(Event::Write(
                pairs.iter().map(|p| (p.image_id1, p.image_id2)).collect(),
            ));
            for p in pairs {
                self.written.push((
                    (p.image_id1, p.image_id2),
                    p.matches.len(),
                    p.geometry.clone(),
                ));
            }
            Ok(())
        }
    }

    /// Through the store: each image's descriptors are read once, just before the first chunk
    /// that needs them (never all up front), and each chunk of pairs is one write, in pair order.
    #[test]
    fn match_images_reads_per_window_and_writes_per_chunk() {
        let mut store = MemoryStore {
            n: 30,
            events: RefCell::new(Vec::new()),
            written: Vec::new(),
        };
        let options = MatchingOptions {
            pairs: PairOptions {
                overlap: 3,
                ..Default::default()
            },
            descriptor_format: DescriptorFormat::Float32,
            chunk_size: 8,
            ..Default::default()
        };
        let summary = match_images(&mut store, &options, &endosfm_progress::NoProgress).unwrap();
        let expected: Vec<(u32, u32)> = sequential_pairs(30, 3, false)
            .into_iter()
            .map(|(a, b)| (a as u32 + 1, b as u32 + 1))
            .collect();
        assert_eq!(summary.num_pairs, expected.len());
        let events = store.events.borrow().clone();
        let mut read = vec![0; 31];
        let mut writes = Vec::new();
        for e in &events {
            match e {
                Event::Read(id) => {
                    read[*id as usize] += 1;
                    // Only images of the chunk being prepared are read.
                    let chunk =
                        &expected[writes.len() * 8..(writes.len() * 8 + 8).min(expected.len())];
                    assert!(
                        chunk.iter().any(|&(a, b)| a == *id || b == *id),
                        "image {id} read before chunk {}",
                        writes.len()
                    );
                }
                Event::Write(pairs) => writes.push(pairs.clone()),
            }
        }
        assert!(read[1..].iter().all(|&k| k == 1), "{read:?}");
        let chunks: Vec<Vec<(u32, u32)>> = expected.chunks(8).map(|c| c.to_vec()).collect();
        assert_eq!(writes, chunks);
        assert_eq!(store.written.len(), expected.len());
        let matches: usize = store.written.iter().map(|w| w.1).sum();
        assert_eq!(summary.num_matches, matches);
        // Deterministic: the same store and options give the same geometries.
        let mut again = MemoryStore {
            n: 30,
            events: RefCell::new(Vec::new()),
            written: Vec::new(),
        };
        match_images(&mut again, &options, &endosfm_progress::NoProgress).unwrap();
        assert_eq!(again.written, store.written);
    }

    /// Sequential pairs hold a window of images, never all; every pair finds both images loaded,
    /// and each image is loaded exactly once.
    #[test]
    fn descriptor_window_of_sequential_pairs() {
        let n = 300;
        let pairs = sequential_pairs(n, 10, false);
        let chunks: Vec<&[(usize, usize)]> = pairs.chunks(64).collect();
        let mut cache = DescriptorCache::new(n, &chunks);
        let mut loads = vec![0usize; n];
        let mut most = 0;
        for (c, chunk) in chunks.iter().enumerate() {
            cache
                .prepare(chunk, |i| {
                    loads[i] += 1;
                    DescriptorSet::from_f32(1, vec![i as f32 + 1.0])
                })
                .unwrap();
            most = most.max(cache.len());
            for &(a, b) in chunk.iter() {
                assert_eq!(cache.get(a).len(), 1);
                assert_eq!(cache.get(b).len(), 1);
            }
            cache.release(c);
        }
        assert_eq!(cache.len(), 0);
        assert!(loads.iter().all(|&k| k == 1), "{loads:?}");
        // 64 pairs span about 7 first images, plus the 10 after the last one.
        assert!(most <= 20, "{most} images loaded at once");
    }
}
