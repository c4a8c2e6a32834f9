//! Correspondence graph: which keypoint of which image was matched (and verified) to which keypoint
//! of which other image, plus the image graph (petgraph) and feature tracks (union-find).
//!
//! The graph is independent of where the matches came from: it is filled from the verified
//! `two_view_geometries` of any COLMAP database (ours or one written by COLMAP/pycolmap with SIFT).

use std::collections::BTreeMap;
use std::sync::OnceLock;

use petgraph::graph::{NodeIndex, UnGraph};
use petgraph::unionfind::UnionFind;

/// One observation: (image id, keypoint index in that image).
pub type Observation = (u32, u32);

/// Errors while building the graph: these name the pair and the offending match.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CorrespondenceError {
    /// A pair refers to an image that was not added.
    #[error("image pair ({0}, {1}): image {2} has no keypoints record")]
    UnknownImage(u32, u32, u32),
    /// A match refers to a keypoint index beyond the image's keypoint count.
    #[error("image pair ({image1}, {image2}): match #{match_index} refers to keypoint {point2d} of image {image}, which has only {num_points} keypoints")]
    PointOutOfRange {
        /// The pair's first image.
        image1: u32,
        /// The pair's second image.
        image2: u32,
        /// 0-based index of the match in the pair's inliers.
        match_index: usize,
        /// The image whose keypoint index is out of range (`image1` or `image2`).
        image: u32,
        /// The keypoint index the match gives.
        point2d: u32,
        /// Keypoints the image has.
        num_points: u32,
    },
    /// An image matched to itself.
    #[error("image pair ({0}, {0}): an image cannot be matched to itself")]
    SelfPair(u32),
}

#[derive(Debug, Clone)]
struct ImageEntry {
    node: NodeIndex,
    num_points: u32,
    num_correspondences: usize,
}

/// Per-keypoint correspondences of every image in one flat array (CSR), built from `pairs` on
/// the first query after the last change. One `Vec` per keypoint cost 24 bytes of header plus
/// growth slack for each of 4,096 keypoints per frame; this costs 4 bytes per keypoint.
#[derive(Debug, Clone, Default)]
struct Index {
    /// Per image: (first keypoint slot in `starts`, first entry in `entries`).
    bases: BTreeMap<u32, (usize, usize)>,
    /// The same as `bases` plus the keypoint count, indexed by image id when the ids are dense
    /// enough (database ids are 1..=N): track completion asks for the correspondences of every
    /// observation of every refined point, and a map lookup there cost more than the scan.
    by_id: Vec<Option<(usize, usize, u32)>>,
    /// Per keypoint of every image (image order, then keypoint order), plus one end slot per
    /// image: the offset of its first entry relative to the image's first entry.
    starts: Vec<u32>,
    entries: Vec<Observation>,
}

impl Index {
    fn build(
        images: &BTreeMap<u32, ImageEntry>,
        pairs: &BTreeMap<(u32, u32), Vec<(u32, u32)>>,
    ) -> Self {
        let mut bases = BTreeMap::new();
        let mut slot = 0usize;
        for (&id, e) in images {
            bases.insert(id, (slot, 0usize));
            slot += e.num_points as usize + 1;
        }
        // Counts per keypoint, then prefix sums per image, then the entries in pair order (the
        // order in which `add_pair` appended them before).
        let mut counts = vec![0u32; slot];
        for (&(i1, i2), m) in pairs {
            let (b1, b2) = (bases[&i1].0, bases[&i2].0);
            for &(a, b) in m {
                counts[b1 + a as usize] += 1;
                counts[b2 + b as usize] += 1;
            }
        }
        let mut starts = vec![0u32; slot];
        let mut entry_base = 0usize;
        for (&id, e) in images {
            let kb = bases[&id].0;
            bases.get_mut(&id).expect("inserted").1 = entry_base;
            let mut acc = 0u32;
            for k in 0..=e.num_points as usize {
                starts[kb + k] = acc;
                if k < e.num_points as usize {
                    acc += counts[kb + k];
                }
            }
            entry_base += acc as usize;
        }
        let mut fill = counts;
        fill.iter_mut().for_each(|c| *c = 0);
        let mut entries = vec![(0u32, 0u32); entry_base];
        for (&(i1, i2), m) in pairs {
            let ((k1, e1), (k2, e2)) = (bases[&i1], bases[&i2]);
            for &(a, b) in m {
                let (s1, s2) = (k1 + a as usize, k2 + b as usize);
                entries[e1 + (starts[s1] + fill[s1]) as usize] = (i2, b);
                fill[s1] += 1;
                entries[e2 + (starts[s2] + fill[s2]) as usize] = (i1, a);
                fill[s2] += 1;
            }
        }
        let max_id = images.keys().next_back().map_or(0, |&id| id as usize);
        let mut by_id = Vec::new();
        if max_id <= 2 * images.len() + 1024 {
            by_id = vec![None; max_id + 1];
            for (&id, e) in images {
                let (kb, eb) = bases[&id];
                by_id[id as usize] = Some((kb, eb, e.num_points));
            }
        }
        Index {
            bases,
            by_id,
            starts,
            entries,
        }
    }

    /// (first keypoint slot, first entry, keypoint count) of an image in the index.
    fn locate(
        &self,
        image_id: u32,
        images: &BTreeMap<u32, ImageEntry>,
    ) -> Option<(usize, usize, u32)> {
        if self.by_id.is_empty() {
            let &(kb, eb) = self.bases.get(&image_id)?;
            return Some((kb, eb, images[&image_id].num_points));
        }
        self.by_id.get(image_id as usize).copied().flatten()
    }

    /// The entries of a keypoint (`point2d` below the image's keypoint count).
    fn get(&self, kb: usize, eb: usize, point2d: u32) -> &[Observation] {
        let k = kb + point2d as usize;
        let (s, e) = (self.starts[k] as usize, self.starts[k + 1] as usize);
        &self.entries[eb + s..eb + e]
    }
}

/// Verified correspondences between the keypoints of all images.
#[derive(Debug, Clone, Default)]
pub struct CorrespondenceGraph {
    images: BTreeMap<u32, ImageEntry>,
    /// (min id, max id) -> matches stored in that order.
    pairs: BTreeMap<(u32, u32), Vec<(u32, u32)>>,
    graph: UnGraph<u32, usize>,
    index: OnceLock<Index>,
}

impl CorrespondenceGraph {
    /// An empty graph.
    pub fn new() -> Self {
        Self::default()
    }

    fn index(&self) -> &Index {
        self.index
            .get_or_init(|| Index::build(&self.images, &self.pairs))
    }

    /// Adds an image with `num_points` keypoints. Adding it again keeps the first entry.
    pub fn add_image(&mut self, image_id: u32, num_points: u32) {
        if self.images.contains_key(&image_id) {
            return;
        }
        let node = self.graph.add_node(image_id);
        self.images.insert(
            image_id,
            ImageEntry {
                node,
                num_points,
                num_correspondences: 0,
            },
        );
        self.index = OnceLock::new();
    }

    /// Adds the verified matches `(idx in image1, idx in image2)` of a pair. Duplicate matches of a
    /// keypoint are kept once; a pair added twice adds its new matches only.
    pub fn add_pair(
        &mut self,
        image1: u32,
        image2: u32,
        matches: &[(u32, u32)],
    ) -> Result<(), CorrespondenceError> {
        if image1 == image2 {
            return Err(CorrespondenceError::SelfPair(image1));
        }
        for id in [image1, image2] {
            if !self.images.contains_key(&id) {
                return Err(CorrespondenceError::UnknownImage(image1, image2, id));
            }
        }
        let n1 = self.images[&image1].num_points;
        let n2 = self.images[&image2].num_points;
        for (k, &(a, b)) in matches.iter().enumerate() {
            for (image, p, n) in [(image1, a, n1), (image2, b, n2)] {
                if p >= n {
                    return Err(CorrespondenceError::PointOutOfRange {
                        image1,
                        image2,
                        match_index: k,
                        image,
                        point2d: p,
                        num_points: n,
                    });
                }
            }
        }
        let key = (image1.min(image2), image1.max(image2));
        let entry = self.pairs.entry(key).or_default();
        let mut seen: std::collections::HashSet<(u32, u32)> = entry.iter().copied().collect();
        let before = entry.len();
        for &(a, b) in matches {
            let m = if image1 < image2 { (a, b) } else { (b, a) };
            if seen.insert(m) {
                entry.push(m);
            }
        }
        let added = entry.len() - before;
        let count = entry.len();
        if added == 0 {
            if count == 0 {
                self.pairs.remove(&key);
            }
            return Ok(());
        }
        for id in [key.0, key.1] {
            self.images.get_mut(&id).unwrap().num_correspondences += added;
        }
        let (na, nb) = (self.images[&key.0].node, self.images[&key.1].node);
        match self.graph.find_edge(na, nb) {
            Some(e) => self.graph[e] = count,
            None => {
                self.graph.add_edge(na, nb, count);
            }
        }
        self.index = OnceLock::new();
        Ok(())
    }

    /// Whether the image was added.
    pub fn contains_image(&self, image_id: u32) -> bool {
        self.images.contains_key(&image_id)
    }

    /// All image ids, ascending.
    pub fn image_ids(&self) -> impl Iterator<Item = u32> + '_ {
        self.images.keys().copied()
    }

    /// Number of keypoints of an image (0 when unknown).
    pub fn num_points(&self, image_id: u32) -> usize {
        self.images
            .get(&image_id)
            .map_or(0, |e| e.num_points as usize)
    }

    /// Number of correspondences of an image, summed over its pairs.
    pub fn num_correspondences(&self, image_id: u32) -> usize {
        self.images
            .get(&image_id)
            .map_or(0, |e| e.num_correspondences)
    }

    /// Number of keypoints of an image that have at least one correspondence.
    pub fn num_observations(&self, image_id: u32) -> usize {
        let Some(&(kb, _)) = self.index().bases.get(&image_id) else {
            return 0;
        };
        let n = self.images[&image_id].num_points as usize;
        self.index().starts[kb..=kb + n]
            .windows(2)
            .filter(|w| w[1] > w[0])
            .count()
    }

    /// The correspondences of one keypoint.
    pub fn correspondences(&self, image_id: u32, point2d: u32) -> &[Observation] {
        let index = self.index();
        match index.locate(image_id, &self.images) {
            Some((kb, eb, n)) if point2d < n => index.get(kb, eb, point2d),
            _ => &[],
        }
    }

    /// Verified matches between two images, as (idx in `image1`, idx in `image2`).
    pub fn matches_between(&self, image1: u32, image2: u32) -> Vec<(u32, u32)> {
        let key = (image1.min(image2), image1.max(image2));
        match self.pairs.get(&key) {
            None => Vec::new(),
            Some(m) if image1 < image2 => m.clone(),
            Some(m) => m.iter().map(|&(a, b)| (b, a)).collect(),
        }
    }

    /// The stored matches of a pair `image1 < image2` (empty otherwise), without a copy.
    pub fn pair_matches(&self, image1: u32, image2: u32) -> &[(u32, u32)] {
        self.pairs
            .get(&(image1, image2))
            .map_or(&[], |m| m.as_slice())
    }

    /// Number of verified matches between two images.
    pub fn num_matches_between(&self, image1: u32, image2: u32) -> usize {
        let key = (image1.min(image2), image1.max(image2));
        self.pairs.get(&key).map_or(0, |m| m.len())
    }

    /// All pairs with at least one match as (id1 < id2, number of matches), ascending ids.
    pub fn pairs(&self) -> impl Iterator<Item = ((u32, u32), usize)> + '_ {
        self.pairs.iter().map(|(&k, m)| (k, m.len()))
    }

    /// Images that share matches with `image_id`, with their match counts, ascending ids.
    pub fn neighbors(&self, image_id: u32) -> Vec<(u32, usize)> {
        let Some(e) = self.images.get(&image_id) else {
            return Vec::new();
        };
        let mut out: Vec<(u32, usize)> = self
            .graph
            .edges(e.node)
            .map(|edge| {
                let other = if petgraph::visit::EdgeRef::source(&edge) == e.node {
                    petgraph::visit::EdgeRef::target(&edge)
                } else {
                    petgraph::visit::EdgeRef::source(&edge)
                };
                (self.graph[other], *edge.weight())
            })
            .collect();
        out.sort_unstable();
        out
    }

    /// Connected components of the image graph (images without matches are singletons), each
    /// sorted, largest first (ties: smallest first id).
    pub fn connected_components(&self) -> Vec<Vec<u32>> {
        let mut uf = UnionFind::<usize>::new(self.graph.node_count());
        for e in self.graph.edge_indices() {
            let (a, b) = self.graph.edge_endpoints(e).expect("edge exists");
            uf.union(a.index(), b.index());
        }
        let mut groups: BTreeMap<usize, Vec<u32>> = BTreeMap::new();
        for (id, entry) in &self.images {
            groups
                .entry(uf.find_mut(entry.node.index()))
                .or_default()
                .push(*id);
        }
        let mut out: Vec<Vec<u32>> = groups.into_values().collect();
        out.sort_by(|a, b| b.len().cmp(&a.len()).then(a[0].cmp(&b[0])));
        out
    }

    /// Feature tracks: connected sets of observations (union-find over all correspondences).
    /// A set that contains two keypoints of the same image is inconsistent (a wrong match somewhere);
    /// it is kept with the first such keypoint (lowest index) per image only. Tracks shorter than two
    /// observations are left out. Sorted by their first observation.
    pub fn tracks(&self) -> Vec<Vec<Observation>> {
        let mut offsets = BTreeMap::new();
        let mut total = 0usize;
        for (id, e) in &self.images {
            offsets.insert(*id, total);
            total += e.num_points as usize;
        }
        let mut uf = UnionFind::<usize>::new(total);
        for (&(i1, i2), matches) in &self.pairs {
            let (o1, o2) = (offsets[&i1], offsets[&i2]);
            for &(a, b) in matches {
                uf.union(o1 + a as usize, o2 + b as usize);
            }
        }
        let mut groups: BTreeMap<usize, Vec<Observation>> = BTreeMap::new();
        for (id, e) in &self.images {
            let o = offsets[id];
            for p in 0..e.num_points {
                if !self.correspondences(*id, p).is_empty() {
                    groups
                        .entry(uf.find_mut(o + p as usize))
                        .or_default()
                        .push((*id, p));
                }
            }
        }
        let mut tracks: Vec<Vec<Observation>> = groups
            .into_values()
            .map(|mut t| {
                t.sort_unstable();
                t.dedup_by_key(|o| o.0);
                t
            })
            .filter(|t| t.len() >= 2)
            .collect();
        tracks.sort_unstable();
        tracks
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn graph() -> CorrespondenceGraph {
        let mut g = CorrespondenceGraph::new();
        g.add_image(1, 5);
        g.add_image(2, 5);
        g.add_image(3, 5);
        g.add_image(7, 2);
        g.add_pair(1, 2, &[(0, 1), (1, 2), (2, 3)]).unwrap();
        g.add_pair(3, 2, &[(0, 1), (4, 4)]).unwrap();
        g
    }

    #[test]
    fn correspondences_are_symmetric() {
        let g = graph();
        assert_eq!(g.correspondences(1, 0), &[(2, 1)]);
        let mut c = g.correspondences(2, 1).to_vec();
        c.sort();
        assert_eq!(c, vec![(1, 0), (3, 0)]);
        assert_eq!(g.matches_between(2, 3), vec![(1, 0), (4, 4)]);
        assert_eq!(g.matches_between(3, 2), vec![(0, 1), (4, 4)]);
        assert_eq!(g.num_correspondences(2), 5);
        assert_eq!(g.num_observations(2), 4);
        assert_eq!(g.neighbors(2), vec![(1, 3), (3, 2)]);
    }

    #[test]
    fn sparse_image_ids_give_the_same_correspondences() {
        // Ids far apart take the map instead of the dense table; the answers are the same.
        let mut g = CorrespondenceGraph::new();
        g.add_image(1, 5);
        g.add_image(4_000_000_000, 5);
        g.add_pair(1, 4_000_000_000, &[(0, 1), (4, 4)]).unwrap();
        assert!(g.index().by_id.is_empty());
        assert_eq!(g.correspondences(1, 0), &[(4_000_000_000, 1)]);
        assert_eq!(g.correspondences(4_000_000_000, 4), &[(1, 4)]);
        assert!(g.correspondences(4_000_000_000, 5).is_empty());
        assert!(g.correspondences(2, 0).is_empty());
        let dense = graph();
        assert!(!dense.index().by_id.is_empty());
        assert!(dense.correspondences(7, 2).is_empty());
        assert!(dense.correspondences(6, 0).is_empty());
        assert!(dense.correspondences(100, 0).is_empty());
    }

    #[test]
    fn tracks_from_union_find() {
        let g = graph();
        assert_eq!(
            g.tracks(),
            vec![
                vec![(1, 0), (2, 1), (3, 0)],
                vec![(1, 1), (2, 2)],
                vec![(1, 2), (2, 3)],
                vec![(2, 4), (3, 4)],
            ]
        );
        assert_eq!(g.connected_components(), vec![vec![1, 2, 3], vec![7]]);
    }

    #[test]
    fn inconsistent_track_keeps_one_point_per_image() {
        let mut g = CorrespondenceGraph::new();
        for i in 0..3 {
            g.add_image(i, 3);
        }
        g.add_pair(0, 1, &[(0, 0)]).unwrap();
        g.add_pair(1, 2, &[(0, 0)]).unwrap();
        g.add_pair(2, 0, &[(0, 1)]).unwrap(); // closes the loop on another keypoint of image 0
        assert_eq!(g.tracks(), vec![vec![(0, 0), (1, 0), (2, 0)]]);
    }

    #[test]
    fn bad_pairs_are_typed_errors() {
        let mut g = graph();
        assert_eq!(
            g.add_pair(1, 9, &[]),
            Err(CorrespondenceError::UnknownImage(1, 9, 9))
        );
        assert_eq!(g.add_pair(1, 1, &[]), Err(CorrespondenceError::SelfPair(1)));
        let e = g.add_pair(1, 7, &[(0, 0), (1, 2)]).unwrap_err();
        assert!(matches!(
            e,
            CorrespondenceError::PointOutOfRange {
                match_index: 1,
                image: 7,
                point2d: 2,
                ..
            }
        ));
        // Nothing of the failed pair was added.
        assert_eq!(g.num_matches_between(1, 7), 0);
        // Duplicates are ignored.
        g.add_pair(2, 1, &[(1, 0)]).unwrap();
        assert_eq!(g.num_matches_between(1, 2), 3);
    }
}
