//! The merge of a chunked `reconstruct`: OUT/chunks/NNN/ (each a finished reconstruct of a frame
//! range) into OUT/database.db, OUT/sparse/N/ and OUT/summary.json, the layout of an unchunked
//! run.
//!
//! The merged database is the union of the chunks' images by name (ids renumbered in frame
//! order), each image's keypoints and descriptors from its owner (the chunk that holds it
//! farther from its ends, where its refinement saw matches on both sides), and every chunk's
//! matches and two-view geometries (a pair two chunks both verified from its owner). A shared
//! frame must have the same descriptors in both chunks: extraction is deterministic, so a
//! difference means the chunks were not extracted alike and the merge stops. Models of
//! neighbouring chunks are aligned with a robust Sim3 on their shared frames
//! (`endosfm_sfm::merge`), each connected chain becomes one model, globally adjusted; chains that
//! share no registered frames stay separate segments, named by their frame span.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};
use endosfm_colmap::{Database, DbCamera, Reconstruction};
use endosfm_geometry::nalgebra::Vector2;
use endosfm_geometry::Sim3;
use endosfm_sfm::merge::{
    align, merge_models, refine, seam_images, Alignment, GroupMember, MergeOptions, MergedImage,
    RefineReport,
};

/// One finished chunk.
#[derive(Debug, Clone)]
pub struct Chunk {
    /// Its position in the video (0, 1, ...).
    pub index: usize,
    /// Its reconstruct folder.
    pub dir: PathBuf,
    /// Decoded frames [start, end).
    pub frames: (u64, u64),
}

/// A segment of the merged output.
#[derive(Debug, serde::Serialize)]
struct SegmentReport {
    index: usize,
    num_images: usize,
    first_image: String,
    last_image: String,
    /// "frame_000120.png..frame_000410.png": the time span that names the segment.
    span: String,
    num_points: usize,
    num_observations: usize,
    mean_track_length: f64,
    mean_reprojection_error: f64,
    /// The chunk models it was merged from, as "chunk/segment".
    merged_from: Vec<String>,
    refinement: Option<RefineReport>,
}

#[derive(Debug, serde::Serialize)]
struct AlignmentReport {
    target: String,
    source: String,
    #[serde(flatten)]
    alignment: Option<Alignment>,
}

/// What the merge did, for summary.json.
#[derive(Debug)]
pub struct MergeReport {
    pub num_registered_images: usize,
    pub num_segments: usize,
    pub seconds: f64,
}

/// Name order of frames: natural, so frame_2 < frame_10 for folders of unpadded names.
fn name_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    endosfm_video::natural_cmp(a, b)
}

/// Merges `chunks` into `out` (database.db, sparse/, summary.json). Writes the database and the
/// models through temporary names, so an interrupted merge leaves no half output.
pub fn merge_chunks(
    out: &Path,
    chunks: &[Chunk],
    options: &MergeOptions,
) -> anyhow::Result<MergeReport> {
    let t0 = Instant::now();
    if chunks.is_empty() {
        bail!("no chunks to merge");
    }
    let dbs = open_chunk_databases(chunks)?;
    let camera = common_camera(chunks, &dbs)?;
    let index = ImageIndex::build(&dbs)?;

    // The merged database, beside the final name until complete.
    let db_path = out.join("database.db");
    let tmp_path = out.join(format!("database.db.merge-{}", std::process::id()));
    let _ = std::fs::remove_file(&tmp_path);
    let merged_images = merged_images(chunks, &dbs, &index)?;
    let nodes = read_chunk_models(chunks)?;
    let label = |n: usize| format!("{:03}/{}", chunks[nodes[n].0].index, nodes[n].1);
    // The database is written on a thread of its own while the models are aligned and adjusted:
    // the writer waits on SQLite and the disk, the adjustment on the CPU.
    let (num_verified_pairs, mut models, alignments) = std::thread::scope(|scope| {
        let (index, camera, tmp_path) = (&index, &camera, &tmp_path);
        let writer = scope.spawn(move || -> anyhow::Result<usize> {
            let mut db = Database::create(tmp_path)
                .with_context(|| format!("creating {}", tmp_path.display()))?;
            db.write(|w| w.write_camera(camera))?;
            write_images(&mut db, &dbs, index, camera)?;
            write_pairs(&mut db, &dbs, index)
        });
        let merged = (|| -> anyhow::Result<_> {
            let (edges, alignments) = align_neighbours(&nodes, &label, options)?;
            let (group_of, groups) = connected_groups(nodes.len(), &edges);
            let mut models = Vec::new();
            for members in &groups {
                let (rec, refinement) = merge_group(
                    members,
                    &nodes,
                    &group_of,
                    &merged_images,
                    camera,
                    &label,
                    options,
                )?;
                let merged_from: Vec<String> = members.iter().map(|&n| label(n)).collect();
                models.push((rec, merged_from, refinement));
            }
            Ok((models, alignments))
        })();
        let written = writer
            .join()
            .map_err(|_| anyhow::anyhow!("the thread writing the merged database panicked"))?;
        let (models, alignments) = merged?;
        anyhow::Ok((written?, models, alignments))
    })?;
    models.sort_by_key(|m| std::cmp::Reverse(m.0.num_registered_images()));
    models.retain(|m| m.0.num_registered_images() > 0);

    // Models beside sparse/ first, then everything swapped in.
    let staging = out.join(format!("sparse.merge-{}", std::process::id()));
    let segments = write_models(&staging, models)?;
    swap_in(out, &tmp_path, &db_path, &staging)?;

    let seconds = t0.elapsed().as_secs_f64();
    let registered: usize = segments.iter().map(|s| s.num_images).sum();
    let json = serde_json::json!({
        "database": db_path.display().to_string(),
        "num_images": index.names.len(),
        "num_verified_pairs": num_verified_pairs,
        "num_registered_images": registered,
        "segments": segments,
        "empty_reason": if segments.is_empty() { Some("no chunk produced a model") } else { None },
        "chunks": chunk_reports(chunks),
        "alignments": alignments,
        "time_merge_s": seconds,
        // The device of the chunks' extraction (the same options for all).
        "extract": crate::commands::extract::device_record(&chunks[0].dir.join("database.db")),
    });
    crate::commands::write_atomically(
        &out.join("summary.json"),
        (serde_json::to_string_pretty(&json)? + "\n").as_bytes(),
    )?;
    Ok(MergeReport {
        num_registered_images: registered,
        num_segments: segments.len(),
        seconds,
    })
}

/// Every chunk's database, read only.
fn open_chunk_databases(chunks: &[Chunk]) -> anyhow::Result<Vec<Database>> {
    chunks
        .iter()
        .map(|c| {
            let p = c.dir.join("database.db");
            Database::open_read_only(&p).with_context(|| format!("opening {}", p.display()))
        })
        .collect()
}

/// The one camera, the same in every chunk (same source, same options).
fn common_camera(chunks: &[Chunk], dbs: &[Database]) -> anyhow::Result<DbCamera> {
    let mut camera: Option<DbCamera> = None;
    for (c, db) in chunks.iter().zip(dbs) {
        let cams = db.cameras()?;
        let [cam] = cams.as_slice() else {
            bail!(
                "{}: {} cameras; a chunk of one video has one",
                c.dir.display(),
                cams.len()
            );
        };
        match &camera {
            None => camera = Some(cam.clone()),
            Some(first) if first.camera == cam.camera => {}
            Some(first) => bail!(
                "chunk {} has camera {:?}, chunk {} {:?}: the chunks were not extracted alike",
                chunks[0].index,
                first.camera,
                c.index,
                cam.camera
            ),
        }
    }
    Ok(camera.expect("at least one chunk"))
}

/// The chunks' images by name: where each is, its owner and its id in the merged database.
struct ImageIndex {
    /// Per name, the chunks that hold it with its id there.
    per_name: BTreeMap<String, Vec<(usize, u32)>>,
    /// All names, in frame order.
    names: Vec<String>,
    /// Per name, the chunk that holds it farthest from its ends.
    owners: BTreeMap<String, usize>,
    /// Per name, its id in the merged database (1, 2, ... in frame order).
    new_id: BTreeMap<String, u32>,
    /// Per chunk, its image ids' names.
    id_name: Vec<BTreeMap<u32, String>>,
}

impl ImageIndex {
    fn build(dbs: &[Database]) -> anyhow::Result<Self> {
        let mut per_name: BTreeMap<String, Vec<(usize, u32)>> = BTreeMap::new();
        let mut chunk_names: Vec<Vec<String>> = Vec::new();
        let mut id_name = Vec::new();
        for (k, db) in dbs.iter().enumerate() {
            let mut names = Vec::new();
            let mut ids = BTreeMap::new();
            for img in db.images()? {
                per_name
                    .entry(img.name.clone())
                    .or_default()
                    .push((k, img.image_id));
                ids.insert(img.image_id, img.name.clone());
                names.push(img.name);
            }
            names.sort_by(|a, b| name_cmp(a, b));
            chunk_names.push(names);
            id_name.push(ids);
        }
        let mut names: Vec<String> = per_name.keys().cloned().collect();
        names.sort_by(|a, b| name_cmp(a, b));
        let rank_in: Vec<BTreeMap<&str, usize>> = chunk_names
            .iter()
            .map(|v| v.iter().enumerate().map(|(i, n)| (n.as_str(), i)).collect())
            .collect();
        let owners = per_name
            .iter()
            .map(|(name, places)| {
                let owner = places
                    .iter()
                    .map(|&(k, _)| {
                        let r = rank_in[k][name.as_str()];
                        (r.min(chunk_names[k].len() - 1 - r), std::cmp::Reverse(k))
                    })
                    .max()
                    .map(|(_, std::cmp::Reverse(k))| k)
                    .expect("a name is in some chunk");
                (name.clone(), owner)
            })
            .collect();
        let new_id = names
            .iter()
            .enumerate()
            .map(|(i, n)| (n.clone(), i as u32 + 1))
            .collect();
        Ok(Self {
            per_name,
            names,
            owners,
            new_id,
            id_name,
        })
    }
}

/// The images as the model merge takes them (merged id, the owner's keypoints), after checking
/// that every chunk holding an image extracted it alike.
fn merged_images(
    chunks: &[Chunk],
    dbs: &[Database],
    index: &ImageIndex,
) -> anyhow::Result<BTreeMap<String, MergedImage>> {
    let mut merged_images = BTreeMap::new();
    for name in &index.names {
        let places = &index.per_name[name];
        let own = index.owners[name];
        let own_id = places
            .iter()
            .find(|p| p.0 == own)
            .expect("owner holds it")
            .1;
        let keypoints = dbs[own].keypoints(own_id)?;
        if places.len() > 1 {
            let descriptors = dbs[own].descriptors(own_id)?;
            for &(k, id) in places.iter().filter(|p| p.0 != own) {
                let (kp, ds) = (dbs[k].keypoints(id)?, dbs[k].descriptors(id)?);
                let same_count =
                    kp.as_ref().map(|x| x.len()) == keypoints.as_ref().map(|x| x.len());
                if !same_count || ds != descriptors {
                    bail!(
                        "frame {name}: chunks {} and {} extracted it differently ({} vs {} \
                         keypoints{}); extraction must be deterministic for a merge — were the \
                         chunks made with different options or endosfm versions?",
                        chunks[own].index,
                        chunks[k].index,
                        keypoints.as_ref().map_or(0, |x| x.len()),
                        kp.as_ref().map_or(0, |x| x.len()),
                        if ds != descriptors {
                            ", other descriptors"
                        } else {
                            ""
                        }
                    );
                }
            }
        }
        merged_images.insert(
            name.clone(),
            MergedImage {
                image_id: index.new_id[name],
                keypoints: keypoints
                    .as_ref()
                    .map(|k| {
                        k.iter_xy()
                            .map(|[x, y]| Vector2::new(x as f64, y as f64))
                            .collect()
                    })
                    .unwrap_or_default(),
                owner: own,
            },
        );
    }
    Ok(merged_images)
}

/// Writes every image with its owner's keypoints and descriptors (checked alike by
/// [`merged_images`]), one transaction per image: the WAL stays small.
fn write_images(
    db: &mut Database,
    dbs: &[Database],
    index: &ImageIndex,
    camera: &DbCamera,
) -> anyhow::Result<()> {
    for name in &index.names {
        let own = index.owners[name];
        let own_id = index.per_name[name]
            .iter()
            .find(|p| p.0 == own)
            .expect("owner holds it")
            .1;
        let (keypoints, descriptors) = (dbs[own].keypoints(own_id)?, dbs[own].descriptors(own_id)?);
        let id = index.new_id[name];
        db.write(|w| {
            w.add_image_with_id(id, name, camera.camera_id)?;
            if let Some(k) = &keypoints {
                w.write_keypoints(id, k)?;
            }
            if let Some(d) = &descriptors {
                w.write_descriptors(id, d)?;
            }
            Ok(())
        })?;
    }
    Ok(())
}

/// Writes every chunk's matches and two-view geometries under the merged ids: a pair from the
/// chunk that owns one of its two frames when it has the pair, else from the first chunk that has
/// it. Returns the number of verified pairs.
fn write_pairs(db: &mut Database, dbs: &[Database], index: &ImageIndex) -> anyhow::Result<usize> {
    let mut matches = BTreeMap::new();
    let mut geometries = BTreeMap::new();
    for (k, chunk_db) in dbs.iter().enumerate() {
        let key = |(a, b): (u32, u32)| -> (u32, u32, bool) {
            let (na, nb) = (&index.id_name[k][&a], &index.id_name[k][&b]);
            let owned = index.owners[na] == k || index.owners[nb] == k;
            (index.new_id[na], index.new_id[nb], owned)
        };
        for (pair, m) in chunk_db.all_matches()? {
            let (a, b, owned) = key(pair);
            let k = (a.min(b), a.max(b));
            if owned || !matches.contains_key(&k) {
                matches.insert(k, (a, b, m));
            }
        }
        for (pair, g) in chunk_db.all_two_view_geometries()? {
            let (a, b, owned) = key(pair);
            let k = (a.min(b), a.max(b));
            if owned || !geometries.contains_key(&k) {
                geometries.insert(k, (a, b, g));
            }
        }
    }
    db.write(|w| {
        for (a, b, m) in matches.values() {
            w.write_matches(*a, *b, m)?;
        }
        for (a, b, g) in geometries.values() {
            w.write_two_view_geometry(*a, *b, g)?;
        }
        Ok(())
    })?;
    Ok(geometries.len())
}

/// The chunk models: (chunk position, segment, model), chunk by chunk.
fn read_chunk_models(chunks: &[Chunk]) -> anyhow::Result<Vec<(usize, usize, Reconstruction)>> {
    let mut nodes = Vec::new();
    for (k, c) in chunks.iter().enumerate() {
        for seg in 0.. {
            let dir = c.dir.join("sparse").join(seg.to_string());
            if !dir.is_dir() {
                break;
            }
            let rec =
                Reconstruction::read(&dir).with_context(|| format!("reading {}", dir.display()))?;
            nodes.push((k, seg, rec));
        }
    }
    Ok(nodes)
}

/// An alignment between two chunk models: (target, source, target_from_source).
type Edge = (usize, usize, Sim3);

/// Aligns every model to the models of the previous chunk it shares registered frames with.
fn align_neighbours(
    nodes: &[(usize, usize, Reconstruction)],
    label: &dyn Fn(usize) -> String,
    options: &MergeOptions,
) -> anyhow::Result<(Vec<Edge>, Vec<AlignmentReport>)> {
    let mut edges = Vec::new();
    let mut alignments = Vec::new();
    for t in 0..nodes.len() {
        for s in 0..nodes.len() {
            if nodes[s].0 != nodes[t].0 + 1 {
                continue;
            }
            let shared = nodes[t]
                .2
                .images()
                .values()
                .filter(|i| i.is_registered())
                .filter(|i| {
                    nodes[s]
                        .2
                        .images()
                        .values()
                        .any(|j| j.is_registered() && j.name == i.name)
                })
                .count();
            if shared == 0 {
                continue;
            }
            let a = align(&nodes[t].2, &nodes[s].2, options)
                .with_context(|| format!("aligning chunk model {} to {}", label(s), label(t)))?;
            match &a {
                Some(a) => {
                    tracing::info!(
                        "chunk model {} aligned to {}: {} shared frames, {}/{} point inliers, scale {:.4}, camera centres within {:.2} % of the depth",
                        label(s),
                        label(t),
                        a.shared_images,
                        a.inliers,
                        a.correspondences,
                        a.scale,
                        100.0 * a.center_rms_relative
                    );
                    edges.push((t, s, a.target_from_source));
                }
                None => tracing::warn!(
                    "chunk models {} and {} share {shared} registered frames but do not align; they stay separate segments",
                    label(t),
                    label(s)
                ),
            }
            alignments.push(AlignmentReport {
                target: label(t),
                source: label(s),
                alignment: a,
            });
        }
    }
    Ok((edges, alignments))
}

/// A model's group and its group_from_model.
type GroupPlace = (usize, Sim3);

/// The connected components of the alignment graph, each in the frame of its first model
/// (breadth first): per node its group and group_from_model, and per group its sorted nodes.
fn connected_groups(
    num_nodes: usize,
    edges: &[Edge],
) -> (Vec<Option<GroupPlace>>, Vec<Vec<usize>>) {
    let mut group_of: Vec<Option<GroupPlace>> = vec![None; num_nodes];
    let mut groups: Vec<Vec<usize>> = Vec::new();
    for root in 0..num_nodes {
        if group_of[root].is_some() {
            continue;
        }
        let g = groups.len();
        group_of[root] = Some((g, Sim3::identity()));
        let mut members = vec![root];
        let mut queue = std::collections::VecDeque::from([root]);
        while let Some(n) = queue.pop_front() {
            let to_group = group_of[n].expect("visited").1;
            for &(t, s, sim) in edges {
                // sim maps s into t.
                let (next, next_to_group) = if t == n {
                    (s, to_group.compose(&sim))
                } else if s == n {
                    (t, to_group.compose(&sim.inverse()))
                } else {
                    continue;
                };
                if group_of[next].is_none() {
                    group_of[next] = Some((g, next_to_group));
                    members.push(next);
                    queue.push_back(next);
                }
            }
        }
        members.sort_unstable();
        groups.push(members);
    }
    (group_of, groups)
}

/// One group's models fused into one model and globally adjusted (when it has two images and
/// points).
fn merge_group(
    members: &[usize],
    nodes: &[(usize, usize, Reconstruction)],
    group_of: &[Option<GroupPlace>],
    merged_images: &BTreeMap<String, MergedImage>,
    camera: &DbCamera,
    label: &dyn Fn(usize) -> String,
    options: &MergeOptions,
) -> anyhow::Result<(Reconstruction, Option<RefineReport>)> {
    let group: Vec<GroupMember> = members
        .iter()
        .map(|&n| GroupMember {
            model: &nodes[n].2,
            group_from_model: group_of[n].expect("grouped").1,
        })
        .collect();
    // Owners as member indices: the member of the owner chunk that registered the frame.
    let mut images = BTreeMap::new();
    for (m, &n) in members.iter().enumerate() {
        for img in nodes[n].2.images().values().filter(|i| i.is_registered()) {
            let Some(mi) = merged_images.get(&img.name) else {
                bail!("{}: image {} is not in its database", label(n), img.name);
            };
            let entry = images.entry(img.name.clone()).or_insert(MergedImage {
                owner: m,
                ..mi.clone()
            });
            if mi.owner == nodes[n].0 && nodes[members[entry.owner]].0 != mi.owner {
                entry.owner = m;
            }
        }
    }
    let mut rec = merge_models(&group, &images, (camera.camera_id, camera.camera.clone()))?;
    let refinement = if rec.num_registered_images() >= 2 && !rec.points3d().is_empty() {
        let seams = seam_images(&rec, &images);
        Some(refine(&mut rec, options, Some(&seams))?)
    } else {
        None
    };
    Ok((rec, refinement))
}

/// Writes each model (binary files and points.ply) into `staging`/i/ and describes it.
fn write_models(
    staging: &Path,
    models: Vec<(Reconstruction, Vec<String>, Option<RefineReport>)>,
) -> anyhow::Result<Vec<SegmentReport>> {
    if staging.exists() {
        std::fs::remove_dir_all(staging)?;
    }
    std::fs::create_dir_all(staging)?;
    let mut segments = Vec::new();
    for (i, (rec, merged_from, refinement)) in models.into_iter().enumerate() {
        let dir = staging.join(i.to_string());
        rec.write_binary(&dir)
            .with_context(|| format!("writing {}", dir.display()))?;
        let cloud = endosfm_colmap::ply::PointCloud::from_reconstruction(&rec);
        endosfm_colmap::ply::write_ply(dir.join("points.ply"), &cloud, Default::default())
            .with_context(|| format!("writing {}", dir.join("points.ply").display()))?;
        let mut reg: Vec<&String> = rec
            .images()
            .values()
            .filter(|i| i.is_registered())
            .map(|i| &i.name)
            .collect();
        reg.sort_by(|a, b| name_cmp(a, b));
        let (first, last) = (reg[0].clone(), reg[reg.len() - 1].clone());
        segments.push(SegmentReport {
            index: i,
            num_images: reg.len(),
            span: format!("{first}..{last}"),
            first_image: first,
            last_image: last,
            num_points: rec.points3d().len(),
            num_observations: rec.num_observations(),
            mean_track_length: rec.mean_track_length(),
            mean_reprojection_error: rec.mean_reprojection_error(),
            merged_from,
            refinement,
        });
    }
    Ok(segments)
}

/// Moves the merged database and the staged models to their final names.
fn swap_in(out: &Path, tmp_path: &Path, db_path: &Path, staging: &Path) -> anyhow::Result<()> {
    std::fs::rename(tmp_path, db_path)
        .with_context(|| format!("moving the merged database to {}", db_path.display()))?;
    let sparse = out.join("sparse");
    let old = out.join("sparse.old");
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    if sparse.exists() {
        std::fs::rename(&sparse, &old)?;
    }
    std::fs::rename(staging, &sparse)?;
    if old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    Ok(())
}

/// Each chunk as summary.json lists it, with figures from its own summary.json.
fn chunk_reports(chunks: &[Chunk]) -> Vec<serde_json::Value> {
    chunks
        .iter()
        .map(|c| {
            let summary: serde_json::Value = std::fs::read_to_string(c.dir.join("summary.json"))
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok())
                .unwrap_or(serde_json::Value::Null);
            serde_json::json!({
                "index": c.index,
                "dir": c.dir.display().to_string(),
                "start_frame": c.frames.0,
                "end_frame": c.frames.1,
                "num_registered_images": summary.get("num_registered_images"),
                "segments": summary.get("segments").map(|s| s.as_array().map_or(0, Vec::len)),
                "stages": summary.get("stages"),
            })
        })
        .collect()
}
