//! Matching and verification benchmark (issue 7).
//!
//! `cargo run --release -p endosfm-bench --bin matching [-- --threads N --runs R]`
//!
//! * mutual nearest neighbour of 4,096 x 4,096 unit descriptors, d = 256 and d = 64 (targets
//!   40 ms and 15 ms on 2 threads), the default path against the portable f32 path;
//! * verification of one pair with 1,000 tentative matches, 50% inliers (0.5 px noise, pinhole
//!   640x480, f = 500; target ≤ 5 ms per pair): one pair on its own (two RANSAC chains per
//!   model, the latency setting, beside the default single chain), then 20 pairs in parallel as
//!   `endosfm match` runs them (throughput), and the time of each stage of one verification.
//!
//! Prints the median and minimum over the runs.

use std::time::Instant;

use endosfm_colmap::{DbCamera, Keypoints};
use endosfm_geometry::{Camera, CameraModelId};
use endosfm_matching::{
    match_descriptors, match_descriptors_f32, verify_pair, DescriptorSet, MatchError, MatchOptions,
    VerifyOptions,
};
use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn arg(name: &str, default: usize) -> usize {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// CPU time of this process (user + system, seconds) from /proc/self/stat (Linux; 100 ticks/s),
/// to report costs independently of other load on a shared machine.
fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = stat.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|s| s.parse::<f64>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

fn stats(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0])
}

fn descriptors(rng: &mut ChaCha8Rng, n: usize, d: usize) -> (DescriptorSet, DescriptorSet) {
    let a: Vec<f32> = (0..n * d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    // Half of b are noisy copies of a (true matches), the rest random.
    let mut b = Vec::with_capacity(n * d);
    for i in 0..n {
        if i % 2 == 0 {
            b.extend(
                a[i * d..(i + 1) * d]
                    .iter()
                    .map(|x| x + rng.random_range(-0.2f32..0.2)),
            );
        } else {
            b.extend((0..d).map(|_| rng.random_range(-1.0f32..1.0)));
        }
    }
    (
        DescriptorSet::from_f32(d, a).unwrap(),
        DescriptorSet::from_f32(d, b).unwrap(),
    )
}

fn main() -> anyhow::Result<()> {
    let threads = arg("--threads", 2);
    let runs = arg("--runs", 15);
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build_global()?;
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    println!("threads: {threads}, runs: {runs}");
    for d in [256usize, 64] {
        bench_mnn(&mut rng, d, runs)?;
    }

    let cam = DbCamera {
        camera_id: 1,
        camera: Camera::new(
            CameraModelId::Pinhole,
            640,
            480,
            vec![500.0, 500.0, 320.0, 240.0],
        )?,
        has_prior_focal_length: true,
    };
    let mut latency = [(Vec::new(), Vec::new()), (Vec::new(), Vec::new())];
    let mut jobs = Vec::new();
    for run in 0..runs.max(20) {
        let (p1, p2) = synthetic_pair(&mut rng, &cam, run);
        let m: Vec<[u32; 2]> = (0..1000u32).map(|i| [i, i]).collect();
        let (k1, k2) = (Keypoints::from_xy(&p1), Keypoints::from_xy(&p2));
        if run == 0 {
            breakdown(&cam, &p1, &p2);
        }
        // One pair on its own with two RANSAC chains per model (both threads), then with the
        // default single chain (one thread but F || H).
        for (chains, (times, inliers)) in [2usize, 1].into_iter().zip(latency.iter_mut()) {
            let options = VerifyOptions {
                ransac_chains: chains,
                ..Default::default()
            };
            let t0 = Instant::now();
            let v = verify_pair(&cam, &k1, &cam, &k2, &m, None, &options, run as u64)?;
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            inliers.push(v.geometry.inlier_matches.len());
        }
        jobs.push((k1, k2, m));
    }
    for chains in [2usize, 1] {
        bench_verify_throughput(&cam, &jobs, chains);
    }
    for (label, (times, mut inliers)) in [" [ransac_chains 2]", " [ransac_chains 1]"]
        .into_iter()
        .zip(latency)
    {
        let (med, min) = stats(times);
        inliers.sort();
        println!(
            "verify 1000 matches, 50% inliers{label}: median {med:.2} ms, min {min:.2} ms per pair (median inliers {})",
            inliers[inliers.len() / 2]
        );
    }
    Ok(())
}

/// Mutual nearest neighbour of 4,096 x 4,096 descriptors of dimension `d`: the default path
/// (int8 AVX-512 VNNI with exact re-scoring where the CPU has it) and the portable f32 path side
/// by side; their matches must agree.
fn bench_mnn(rng: &mut ChaCha8Rng, d: usize, runs: usize) -> anyhow::Result<()> {
    let (a, b) = descriptors(rng, 4096, d);
    let opts = MatchOptions::default();
    type Matcher =
        fn(&DescriptorSet, &DescriptorSet, &MatchOptions) -> Result<Vec<[u32; 2]>, MatchError>;
    let mut results = Vec::new();
    for (name, f) in [
        ("default", match_descriptors as Matcher),
        ("f32", match_descriptors_f32 as Matcher),
    ] {
        let mut times = Vec::new();
        let mut found = Vec::new();
        let c0 = cpu_seconds();
        for _ in 0..runs {
            let t = Instant::now();
            found = f(&a, &b, &opts)?;
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let cpu = (cpu_seconds() - c0) * 1e3 / runs as f64;
        let (med, min) = stats(times);
        println!(
            "mnn 4096x4096 d={d} {name}: median {med:.2} ms, min {min:.2} ms wall; {cpu:.1} ms CPU per run ({} matches)",
            found.len()
        );
        results.push((med, found));
    }
    let differ = results[0]
        .1
        .iter()
        .filter(|m| !results[1].1.contains(m))
        .count()
        + results[1]
            .1
            .iter()
            .filter(|m| !results[0].1.contains(m))
            .count();
    println!(
        "  default / f32 median time ratio {:.3}; matches differing between the paths: {differ}",
        results[0].0 / results[1].0
    );
    Ok(())
}

/// Keypoints of one synthetic pair: 500 true correspondences with 0.5 px noise (a rotation that
/// varies with `run`), then 500 random matches.
fn synthetic_pair(
    rng: &mut ChaCha8Rng,
    cam: &DbCamera,
    run: usize,
) -> (Vec<[f32; 2]>, Vec<[f32; 2]>) {
    let r = UnitQuaternion::from_euler_angles(0.05, -0.1 + 0.01 * run as f64, 0.08);
    let t = Vector3::new(0.6, -0.2, 0.3).normalize();
    let outside = |p: &nalgebra::Vector2<f64>| p.x < 0.0 || p.y < 0.0 || p.x > 640.0 || p.y > 480.0;
    let (mut p1, mut p2) = (Vec::new(), Vec::new());
    while p1.len() < 500 {
        let x = Vector3::new(
            rng.random_range(-2.5..2.5),
            rng.random_range(-2.0..2.0),
            rng.random_range(2.0..8.0),
        );
        let (Some(a), Some(b)) = (cam.camera.project(&x), cam.camera.project(&(r * x + t))) else {
            continue;
        };
        if outside(&a) || outside(&b) {
            continue;
        }
        p1.push([
            (a.x + rng.random_range(-0.5..0.5)) as f32,
            (a.y + rng.random_range(-0.5..0.5)) as f32,
        ]);
        p2.push([
            (b.x + rng.random_range(-0.5..0.5)) as f32,
            (b.y + rng.random_range(-0.5..0.5)) as f32,
        ]);
    }
    for _ in 0..500 {
        p1.push([rng.random_range(1.0..639.0), rng.random_range(1.0..479.0)]);
        p2.push([rng.random_range(1.0..639.0), rng.random_range(1.0..479.0)]);
    }
    (p1, p2)
}

/// Throughput as in `endosfm match`: the pairs verified in parallel on the thread pool.
fn bench_verify_throughput(
    cam: &DbCamera,
    jobs: &[(Keypoints, Keypoints, Vec<[u32; 2]>)],
    chains: usize,
) {
    use rayon::prelude::*;
    let options = VerifyOptions {
        ransac_chains: chains,
        ..Default::default()
    };
    let t0 = Instant::now();
    let c0 = cpu_seconds();
    let reps = 3;
    for _ in 0..reps {
        let n: usize = jobs
            .par_iter()
            .enumerate()
            .map(|(i, (k1, k2, m))| {
                verify_pair(cam, k1, cam, k2, m, None, &options, i as u64)
                    .map(|v| v.geometry.inlier_matches.len())
                    .unwrap_or(0)
            })
            .sum();
        std::hint::black_box(n);
    }
    let per_pair = t0.elapsed().as_secs_f64() * 1e3 / (reps * jobs.len()) as f64;
    let cpu = (cpu_seconds() - c0) * 1e3 / (reps * jobs.len()) as f64;
    println!(
        "verify throughput ({} pairs in parallel) [ransac_chains {chains}]: {per_pair:.2} ms wall per pair, {cpu:.2} ms CPU per pair",
        jobs.len()
    );
}

/// Time of each stage of one verification, to see where the time goes.
fn breakdown(cam: &DbCamera, p1: &[[f32; 2]], p2: &[[f32; 2]]) {
    use endosfm_estimators::{
        BearingPair, EssentialEstimator, FundamentalEstimator, HomographyEstimator, LoRansac,
        RansacOptions,
    };
    let ray = |p: &[f32; 2]| {
        cam.camera
            .unproject(&nalgebra::Vector2::new(p[0] as f64, p[1] as f64))
            .unwrap()
    };
    let data: Vec<BearingPair> = p1
        .iter()
        .zip(p2)
        .map(|(a, b)| BearingPair::new(ray(a), ray(b)))
        .collect();
    let opts = RansacOptions {
        max_error: 3.0 / 500.0,
        ..Default::default()
    };
    let time = |name: &str, f: &dyn Fn() -> usize| {
        let mut t = Vec::new();
        let mut it = 0;
        for _ in 0..10 {
            let t0 = Instant::now();
            it = f();
            t.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        let (med, _) = stats(t);
        println!("  {name}: median {med:.2} ms ({it} iterations)");
    };
    time("E ransac", &|| {
        LoRansac::new(EssentialEstimator, opts.clone())
            .run(&data)
            .unwrap()
            .iterations
    });
    time("F ransac", &|| {
        LoRansac::new(FundamentalEstimator, opts.clone())
            .run(&data)
            .unwrap()
            .iterations
    });
    time("H ransac", &|| {
        LoRansac::new(HomographyEstimator, opts.clone())
            .run(&data)
            .map_or(0, |r| r.iterations)
    });
    // The stages of `verify_pair` with its own options: E, then F and H capped by E's count
    // (they only decide the model selection), then the pose and its refinement.
    let vo = VerifyOptions::default();
    let vopts = RansacOptions {
        max_error: vo.max_error_px / 500.0,
        confidence: vo.confidence,
        min_iterations: vo.min_iterations,
        max_iterations: vo.max_iterations,
        ..Default::default()
    };
    let e_rep = LoRansac::new(EssentialEstimator, vopts.clone())
        .run(&data)
        .unwrap();
    let capped = |ratio: f64, m: usize| {
        let w = (e_rep.num_inliers as f64 * ratio / data.len() as f64).min(1.0);
        RansacOptions {
            max_iterations: endosfm_estimators::required_iterations(w, m, vo.confidence)
                .clamp(vo.min_iterations, vo.max_iterations),
            ..vopts.clone()
        }
    };
    let f_opts = capped(1.0 / vo.min_e_f_inlier_ratio, 7);
    let h_opts = capped(vo.max_h_inlier_ratio, 4);
    time("E ransac, 2 chains", &|| {
        LoRansac::new(EssentialEstimator, vopts.clone())
            .run_chains(&data, 2)
            .unwrap()
            .iterations
    });
    time("F ransac, capped as in verify_pair, 2 chains", &|| {
        LoRansac::new(FundamentalEstimator, f_opts.clone())
            .run_chains(&data, 2)
            .map_or(0, |r| r.iterations)
    });
    time("F ransac, capped as in verify_pair", &|| {
        LoRansac::new(FundamentalEstimator, f_opts.clone())
            .run(&data)
            .map_or(0, |r| r.iterations)
    });
    time("H ransac, capped as in verify_pair", &|| {
        LoRansac::new(HomographyEstimator, h_opts.clone())
            .run(&data)
            .map_or(0, |r| r.iterations)
    });
    let inl: Vec<BearingPair> = data
        .iter()
        .zip(&e_rep.inliers)
        .filter(|(_, &b)| b)
        .map(|(d, _)| *d)
        .collect();
    time("relative pose from E (cheirality)", &|| {
        endosfm_estimators::relative_pose_from_essential(&e_rep.model, &inl).map_or(0, |_| 1)
    });
    let pose = endosfm_estimators::relative_pose_from_essential(&e_rep.model, &inl)
        .unwrap()
        .0;
    time("pose refinement (10 LM iterations)", &|| {
        endosfm_estimators::refine_relative_pose(&pose, &inl, 10, Some(vopts.max_error / 3.0));
        10
    });
    let x1: [nalgebra::Vector3<f64>; 5] = std::array::from_fn(|i| data[2 * i].x1);
    let x2: [nalgebra::Vector3<f64>; 5] = std::array::from_fn(|i| data[2 * i].x2);
    let t0 = Instant::now();
    for _ in 0..1000 {
        std::hint::black_box(endosfm_estimators::essential_five_point(&x1, &x2));
    }
    println!(
        "  five-point solver: {:.2} us",
        t0.elapsed().as_secs_f64() * 1e3
    );
}
