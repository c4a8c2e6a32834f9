//! Bundle adjustment benchmark: endosfm's LM/Schur solver against Ceres (pycolmap's bundle
//! adjuster) on identical synthetic BAL problems, side by side in one run.
//!
//! `cargo run --release -p endosfm-bench --bin ba -- [--sizes 50x5000,100x20000] [--threads 2]
//!  [--out-dir target/ba_bench] [--python PATH] [--no-ceres]`
//!
//! Each size `CxP` has C images with their own RADIAL camera (BAL), P points seen by runs of 5–15
//! consecutive images, 1 px noise and 10% perturbation. The problem is written as a BAL file and
//! both solvers read that file; both refine poses, points, focal length and k1, k2 (principal point
//! fixed at 0 as in BAL), trivial loss, no gauge fixing, sparse Schur, the same tolerances.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};
use endosfm_geometry::CameraModelId;
use endosfm_sfm::bundle_adjustment::bal::{read_bal, to_bal_form, write_bal};
use endosfm_sfm::bundle_adjustment::synthetic::{generate, SyntheticSpec};
use endosfm_sfm::bundle_adjustment::{
    global_bundle_adjustment, BaOptions, Gauge, LinearSolverType, LossFunction,
};

struct Args {
    sizes: Vec<(usize, usize)>,
    threads: usize,
    out_dir: PathBuf,
    python: PathBuf,
    ceres: bool,
}

fn parse_args() -> Result<Args> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let mut a = Args {
        sizes: vec![(50, 5_000), (100, 20_000), (250, 50_000), (500, 100_000)],
        threads: std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2),
        out_dir: root.join("target/ba_bench"),
        python: std::env::var_os("ENDOSFM_PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|| root.join(".endosfm/venv/bin/python")),
        ceres: true,
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        let mut val = || it.next().with_context(|| format!("{arg} needs a value"));
        match arg.as_str() {
            "--sizes" => {
                a.sizes = val()?
                    .split(',')
                    .map(|s| {
                        let (c, p) = s
                            .split_once('x')
                            .with_context(|| format!("size '{s}' is not CxP"))?;
                        Ok((c.parse()?, p.parse()?))
                    })
                    .collect::<Result<_>>()?
            }
            "--threads" => a.threads = val()?.parse()?,
            "--out-dir" => a.out_dir = val()?.into(),
            "--python" => a.python = val()?.into(),
            "--no-ceres" => a.ceres = false,
            other => bail!("unknown argument {other}"),
        }
    }
    Ok(a)
}

fn main() -> Result<()> {
    let args = parse_args()?;
    rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .build_global()?;
    std::fs::create_dir_all(&args.out_dir)?;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/bench/ba_ceres.py");
    println!(
        "| problem | obs | solver | initial cost | final cost | iterations (succ.) | time/iter s | total s | termination |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut breakdown = Vec::new();
    for &(ni, np) in &args.sizes {
        let spec = SyntheticSpec {
            num_images: ni,
            num_points: np,
            min_obs: 5,
            max_obs: 15,
            noise_px: 1.0,
            perturbation: 0.1,
            model: CameraModelId::Radial,
            shared_camera: false,
            width: 1024,
            height: 768,
            seed: 42,
            ..Default::default()
        };
        let mut syn = generate(&spec).initial;
        to_bal_form(&mut syn)?;
        let path = args.out_dir.join(format!("synthetic-{ni}-{np}.bal"));
        write_bal(&path, &syn)?;
        let mut problem = read_bal(&path)?;
        let nobs = problem.observations.len();
        let mut opts = BaOptions {
            refine_focal_length: true,
            refine_principal_point: false,
            refine_extra_params: true,
            loss: LossFunction::Trivial,
            gauge: Gauge::Unfixed,
            ..Default::default()
        };
        opts.solver.linear_solver = LinearSolverType::SparseSchur;
        let s = global_bundle_adjustment(&mut problem, &opts)?;
        let name = format!("{ni} cams / {np} pts");
        breakdown.push(format!(
            "| {name} | {} | {:.3} | {:.3} | {:.3} | {:.3} |",
            s.num_camera_parameters,
            s.total_time_s,
            s.time_evaluation_s,
            s.time_schur_s,
            s.time_factorization_s
        ));
        println!(
            "| {name} | {nobs} | endosfm | {:.6e} | {:.6e} | {} ({}) | {:.4} | {:.3} | {:?} |",
            s.initial_cost,
            s.final_cost,
            s.iterations,
            s.successful_steps,
            s.time_per_iteration_s,
            s.total_time_s,
            s.termination
        );
        if !args.ceres {
            continue;
        }
        let out = Command::new(&args.python)
            .arg(&script)
            .arg(&path)
            .args(["--threads", &args.threads.to_string()])
            .args([
                "--max-iterations",
                &opts.solver.max_num_iterations.to_string(),
            ])
            .args([
                "--function-tolerance",
                &opts.solver.function_tolerance.to_string(),
            ])
            .args([
                "--gradient-tolerance",
                &opts.solver.gradient_tolerance.to_string(),
            ])
            .args([
                "--parameter-tolerance",
                &opts.solver.parameter_tolerance.to_string(),
            ])
            .output()
            .with_context(|| format!("running {}", args.python.display()))?;
        if !out.status.success() {
            bail!(
                "ceres side failed: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        let j: serde_json::Value = serde_json::from_slice(&out.stdout).context("ceres JSON")?;
        let f = |k: &str| j[k].as_f64().unwrap_or(f64::NAN);
        println!(
            "| {name} | {nobs} | Ceres {} | {:.6e} | {:.6e} | {} ({}) | {:.4} | {:.3} | {} |",
            j["linear_solver"]
                .as_str()
                .unwrap_or("?")
                .replace("LinearSolverType.", ""),
            f("initial_cost"),
            f("final_cost"),
            j["iterations"],
            j["successful_steps"],
            f("time_per_iteration_s"),
            f("wall_time_s"),
            j["termination"]
                .as_str()
                .unwrap_or("?")
                .replace("TerminationType.", "")
        );
        println!(
            "| {name} | | ratio endosfm/Ceres | | {:.5} | | {:.3} | {:.3} | |",
            s.final_cost / f("final_cost"),
            s.time_per_iteration_s / f("time_per_iteration_s"),
            s.total_time_s / f("wall_time_s")
        );
    }
    println!();
    println!("endosfm time breakdown (seconds, whole solve):");
    println!();
    println!(
        "| problem | camera params | total | evaluation | Schur + back-substitution | Cholesky |"
    );
    println!("|---|---|---|---|---|---|");
    for line in breakdown {
        println!("{line}");
    }
    Ok(())
}
