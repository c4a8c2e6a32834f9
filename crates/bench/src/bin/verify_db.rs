//! Two-view verification on the pairs of a matched database, one pair at a time (issue #19 item 2).
//!
//! `cargo run --release -p endosfm-bench --bin verify_db -- DB [--seed S] [--runs R]
//! [--sampler uniform|progressive] [--ranking] [--counts FILE]`
//!
//! Reads the cameras, keypoints and descriptors of a database that `endosfm match` has filled,
//! and verifies the raw matches of every pair again with `verify_pair` and the default options,
//! seeded as `endosfm match --seed S` seeds it (so that with the same seed and options it
//! reproduces the stored geometries). Each match's descriptor similarity is the quality that
//! verification may rank by, as the match stage passes it. Everything runs on one thread, so the
//! figures are the CPU cost of verification per pair; it prints the cost per pair overall and by
//! the stored inlier ratio, the inliers and configurations, and how many pairs reproduce the stored
//! inliers exactly. `--counts FILE` writes each pair's E, F and H inlier counts and configuration
//! (CSV), to compare two samplers pair by pair.
//!
//! `--ranking` prints instead, for each ordering of the matches (input order, which is the
//! detector's score of image 1, and descriptor similarity), the fraction of stored inliers among
//! the first 10 %, 25 % and 50 % of each pair's matches: how much a sampler that tries the best
//! matches first can gain.

use std::collections::{BTreeMap, HashMap};

use anyhow::Context;
use endosfm_colmap::{Database, DbCamera, Keypoints, TwoViewGeometry};
use endosfm_matching::{
    match_quality, pair_seed, verify_pair, DescriptorFormat, DescriptorSet, VerifyOptions,
};

/// CPU time of this thread in seconds (the scheduler's nanoseconds, /proc/thread-self/schedstat),
/// the figure a shared machine does not inflate much.
fn thread_cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/thread-self/schedstat").unwrap_or_default();
    let ns: f64 = stat
        .split_whitespace()
        .next()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0.0);
    ns * 1e-9
}

fn flag(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .cloned()
}

/// One pair to verify: its images, raw matches, per-match quality and stored geometry.
struct Pair {
    ids: (u32, u32),
    matches: Vec<[u32; 2]>,
    quality: Vec<f32>,
    stored: TwoViewGeometry,
}

fn load(
    path: &str,
) -> anyhow::Result<(
    HashMap<u32, DbCamera>,
    HashMap<u32, (u32, Keypoints)>,
    Vec<Pair>,
)> {
    let db = Database::open_read_only(path).with_context(|| format!("opening {path}"))?;
    let cameras: HashMap<u32, DbCamera> = db
        .cameras()?
        .into_iter()
        .map(|c| (c.camera_id, c))
        .collect();
    let mut images = HashMap::new();
    let mut descriptors = HashMap::new();
    for im in db.images()? {
        let kp = db
            .keypoints(im.image_id)?
            .with_context(|| format!("image {} has no keypoints", im.image_id))?;
        let d = db
            .descriptors(im.image_id)?
            .with_context(|| format!("image {} has no descriptors", im.image_id))?;
        descriptors.insert(
            im.image_id,
            DescriptorSet::from_db(&d, DescriptorFormat::Auto, im.image_id)?,
        );
        images.insert(im.image_id, (im.camera_id, kp));
    }
    let stored: BTreeMap<(u32, u32), TwoViewGeometry> =
        db.all_two_view_geometries()?.into_iter().collect();
    let mut pairs = Vec::new();
    for (ids, matches) in db.all_matches()? {
        let Some(stored) = stored.get(&ids) else {
            continue;
        };
        let quality = match_quality(&descriptors[&ids.0], &descriptors[&ids.1], &matches);
        pairs.push(Pair {
            ids,
            matches,
            quality,
            stored: stored.clone(),
        });
    }
    Ok((cameras, images, pairs))
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args
        .get(1)
        .filter(|a| !a.starts_with("--"))
        .context("usage: verify_db DB [--seed S] [--runs R] [--ranking]")?;
    // One worker thread, and everything runs on it (F and H's `rayon::join` included), so that
    // its CPU time is all of verification's.
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    pool.install(|| run(&args, path))
}

fn run(args: &[String], path: &str) -> anyhow::Result<()> {
    let seed: u64 = flag(args, "--seed").map_or(Ok(0), |s| s.parse())?;
    let runs: usize = flag(args, "--runs").map_or(Ok(1), |s| s.parse())?;
    let (cameras, images, pairs) = load(path)?;
    println!("{path}: {} pairs with raw matches", pairs.len());
    if args.iter().any(|a| a == "--ranking") {
        ranking(&pairs);
        return Ok(());
    }
    let options = VerifyOptions {
        progressive_sampling: match flag(args, "--sampler").as_deref() {
            None | Some("uniform") => false,
            Some("progressive") => true,
            Some(other) => anyhow::bail!("--sampler {other}: expected uniform or progressive"),
        },
        ..Default::default()
    };
    let mut counts = String::from("image_id1,image_id2,matches,e,f,h,config,inliers\n");
    println!("options: {options:?}");
    for run in 0..runs {
        let mut by_ratio: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
        let (mut total, mut inliers, mut same) = (0.0, 0usize, 0usize);
        let mut configs: BTreeMap<String, usize> = BTreeMap::new();
        for p in &pairs {
            let (c1, k1) = &images[&p.ids.0];
            let (c2, k2) = &images[&p.ids.1];
            let t0 = thread_cpu_seconds();
            let v = verify_pair(
                &cameras[c1],
                k1,
                &cameras[c2],
                k2,
                &p.matches,
                Some(&p.quality),
                &options,
                pair_seed(seed, p.ids.0, p.ids.1),
            )?;
            let seconds = thread_cpu_seconds() - t0;
            total += seconds;
            let g = &v.geometry;
            counts += &format!(
                "{},{},{},{},{},{},{:?},{}\n",
                p.ids.0,
                p.ids.1,
                p.matches.len(),
                v.num_e_inliers,
                v.num_f_inliers,
                v.num_h_inliers,
                g.config,
                g.inlier_matches.len()
            );
            inliers += g.inlier_matches.len();
            same += (g.inlier_matches == p.stored.inlier_matches && g.config == p.stored.config)
                as usize;
            *configs.entry(format!("{:?}", g.config)).or_default() += 1;
            let ratio = p.stored.inlier_matches.len() as f64 / p.matches.len().max(1) as f64;
            let bin = match ratio {
                r if r >= 0.6 => "stored inlier ratio >= 0.6",
                r if r >= 0.4 => "stored inlier ratio 0.4-0.6",
                _ => "stored inlier ratio < 0.4",
            };
            let e = by_ratio.entry(bin).or_default();
            e.0 += seconds * 1e3;
            e.1 += 1;
        }
        let n = pairs.len().max(1) as f64;
        println!(
            "run {run}: {:.2} ms CPU per pair ({:.1} s for {} pairs), {:.1} inliers per pair, {same} pairs with the stored config and inliers, configs {configs:?}",
            total * 1e3 / n,
            total,
            pairs.len(),
            inliers as f64 / n
        );
        for (bin, (ms, k)) in by_ratio {
            println!("  {bin}: {k} pairs, {:.2} ms CPU per pair", ms / k as f64);
        }
        if let Some(path) = flag(args, "--counts") {
            std::fs::write(&path, &counts).with_context(|| format!("writing {path}"))?;
        }
        counts.truncate(counts.find('\n').map_or(0, |i| i + 1));
    }
    Ok(())
}

/// Fraction of stored inliers among the first 10, 25 and 50 % of each pair's matches, per
/// ordering, averaged over the pairs.
fn ranking(pairs: &[Pair]) {
    let cuts = [0.1, 0.25, 0.5, 1.0];
    for order in ["input order", "descriptor similarity"] {
        let mut sums = [0.0; 4];
        let mut used = 0usize;
        for p in pairs {
            if p.stored.inlier_matches.is_empty() {
                continue;
            }
            let inlier: std::collections::HashSet<[u32; 2]> =
                p.stored.inlier_matches.iter().copied().collect();
            let mut idx: Vec<usize> = (0..p.matches.len()).collect();
            if order == "descriptor similarity" {
                idx.sort_by(|&a, &b| p.quality[b].total_cmp(&p.quality[a]));
            }
            for (s, cut) in sums.iter_mut().zip(cuts) {
                let k = ((idx.len() as f64 * cut).ceil() as usize).max(1);
                let hits = idx[..k]
                    .iter()
                    .filter(|&&i| inlier.contains(&p.matches[i]))
                    .count();
                *s += hits as f64 / k as f64;
            }
            used += 1;
        }
        let u = used.max(1) as f64;
        println!(
            "{order}: inlier fraction in the first 10 % {:.3}, 25 % {:.3}, 50 % {:.3}, all {:.3} ({used} pairs)",
            sums[0] / u,
            sums[1] / u,
            sums[2] / u,
            sums[3] / u
        );
    }
}
