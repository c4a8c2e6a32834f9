//! Bundle adjustment benchmark: endosfm's LM/Schur solver against Ceres (pycolmap's bundle
//! adjuster) on identical BAL problems, side by side in one run.
//!
//! `cargo run --release -p endosfm-bench --bin ba -- --help` lists the options.
//!
//! Each synthetic size `CxP` has C images with their own RADIAL camera (BAL), P points each seen
//! by a run of consecutive images (5–15 by default, `--track-length MIN-MAX`), 1 px noise and 10%
//! perturbation. The problem is written as a BAL file and both solvers read that file; `--bal`
//! adds existing BAL files (e.g. the BAL data sets). Both refine poses, points, focal length and
//! k1, k2 (principal point fixed at 0 as in BAL), trivial loss, no gauge fixing, sparse Schur, the
//! same tolerances.

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};
use endosfm_geometry::CameraModelId;
use endosfm_sfm::bundle_adjustment::bal::{read_bal, to_bal_form, write_bal};
use endosfm_sfm::bundle_adjustment::synthetic::{generate, SyntheticSpec};
use endosfm_sfm::bundle_adjustment::{
    global_bundle_adjustment, BaOptions, BaSummary, Gauge, LinearSolverType, LossFunction,
};

const USAGE: &str = "\
Bundle adjustment: endosfm against Ceres (pycolmap 4.2.1) on the same BAL files, side by side.

Usage: ba [OPTIONS]

Options:
  --sizes CxP,...         synthetic problems: C images, P points
                          [default: 50x5000,100x20000,250x50000,500x100000; none when --bal is
                          given without --sizes]
  --track-length MIN-MAX  each synthetic point is seen by a run of MIN..=MAX consecutive images
                          (clamped to the image count) [default: 5-15]
  --bal FILE[,FILE...]    also solve these BAL files (repeatable); both solvers read the file
  --threads N             threads for both solvers [default: available parallelism]
  --out-dir DIR           where the synthetic BAL files go [default: target/ba_bench]
  --solution-dir DIR      write endosfm's solved problem of each run there as BAL
                          (NAME.solved.bal; compare with md5sum for bit-identity checks)
  --python PATH           Python with pycolmap [default: $ENDOSFM_PYTHON or .endosfm/venv/bin/python]
  --no-ceres              endosfm only
  -h, --help              this text

Synthetic files are named synthetic-C-P.bal (tracks 5-15) or synthetic-C-P-tMIN-MAX.bal.
";

struct Args {
    sizes: Vec<(usize, usize)>,
    sizes_given: bool,
    track: (usize, usize),
    bal: Vec<PathBuf>,
    threads: usize,
    out_dir: PathBuf,
    solution_dir: Option<PathBuf>,
    python: PathBuf,
    ceres: bool,
}

fn parse_args() -> Result<Args> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let mut a = Args {
        sizes: vec![(50, 5_000), (100, 20_000), (250, 50_000), (500, 100_000)],
        sizes_given: false,
        track: (5, 15),
        bal: Vec::new(),
        threads: std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2),
        out_dir: root.join("target/ba_bench"),
        solution_dir: None,
        python: std::env::var_os("ENDOSFM_PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|| root.join(".endosfm/venv/bin/python")),
        ceres: true,
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        let mut val = || {
            it.next()
                .with_context(|| format!("{arg} needs a value\n\n{USAGE}"))
        };
        match arg.as_str() {
            "--sizes" => {
                a.sizes_given = true;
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
            "--track-length" => {
                let v = val()?;
                let (lo, hi) = v
                    .split_once('-')
                    .with_context(|| format!("track length '{v}' is not MIN-MAX"))?;
                let (lo, hi): (usize, usize) = (lo.parse()?, hi.parse()?);
                if lo < 2 || hi < lo {
                    bail!("track length '{v}': need 2 <= MIN <= MAX");
                }
                a.track = (lo, hi);
            }
            "--bal" => a.bal.extend(
                val()?
                    .split(',')
                    .filter(|s| !s.is_empty())
                    .map(PathBuf::from),
            ),
            "--threads" => a.threads = val()?.parse()?,
            "--out-dir" => a.out_dir = val()?.into(),
            "--solution-dir" => a.solution_dir = Some(val()?.into()),
            "--python" => a.python = val()?.into(),
            "--no-ceres" => a.ceres = false,
            "-h" | "--help" => {
                print!("{USAGE}");
                std::process::exit(0);
            }
            other => bail!("unknown argument {other}\n\n{USAGE}"),
        }
    }
    if !a.bal.is_empty() && !a.sizes_given {
        a.sizes.clear();
    }
    Ok(a)
}

fn main() -> Result<()> {
    let args = parse_args()?;
    rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads)
        .build_global()?;
    std::fs::create_dir_all(&args.out_dir)?;
    if let Some(d) = &args.solution_dir {
        std::fs::create_dir_all(d)?;
    }
    let problems = problems(&args)?;
    println!(
        "| problem | obs | solver | initial cost | final cost | iterations (succ.) | time/iter s | total s | termination |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    let mut breakdown = Vec::new();
    let mut exact = Vec::new();
    for (name, path) in &problems {
        let (opts, s, nobs) = solve_endosfm(&args, name, path, &mut breakdown, &mut exact)?;
        if !args.ceres {
            continue;
        }
        let j = run_ceres(&args, path, &opts)?;
        print_ceres(name, nobs, &s, &j, &mut exact);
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
    println!();
    for line in exact {
        println!("{line}");
    }
    Ok(())
}

/// (row name, BAL file) per problem: the synthetic sizes first (their files written into
/// `--out-dir`), then the given files.
fn problems(args: &Args) -> Result<Vec<(String, PathBuf)>> {
    let mut problems: Vec<(String, PathBuf)> = Vec::new();
    let (tmin, tmax) = args.track;
    let default_track = args.track == (5, 15);
    for &(ni, np) in &args.sizes {
        let spec = SyntheticSpec {
            num_images: ni,
            num_points: np,
            min_obs: tmin,
            max_obs: tmax,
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
        let (file, name) = if default_track {
            (
                format!("synthetic-{ni}-{np}.bal"),
                format!("{ni} cams / {np} pts"),
            )
        } else {
            (
                format!("synthetic-{ni}-{np}-t{tmin}-{tmax}.bal"),
                format!("{ni} cams / {np} pts / tracks {tmin}-{tmax}"),
            )
        };
        let path = args.out_dir.join(file);
        write_bal(&path, &syn)?;
        problems.push((name, path));
    }
    for path in &args.bal {
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| path.display().to_string());
        problems.push((name, path.clone()));
    }
    Ok(problems)
}

/// Solves one BAL file with endosfm: prints its row, adds its time breakdown and exact figures,
/// writes the solution when asked. Returns the options (Ceres gets the same tolerances), the
/// summary and the number of observations.
fn solve_endosfm(
    args: &Args,
    name: &str,
    path: &Path,
    breakdown: &mut Vec<String>,
    exact: &mut Vec<String>,
) -> Result<(BaOptions, BaSummary, usize)> {
    let mut problem = read_bal(path).with_context(|| format!("reading {}", path.display()))?;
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
    breakdown.push(format!(
        "| {name} | {} | {:.3} | {:.3} | {:.3} | {:.3} |",
        s.num_camera_parameters,
        s.total_time_s,
        s.time_evaluation_s,
        s.time_schur_s,
        s.time_factorization_s
    ));
    exact.push(format!(
        "{name}: final cost {:?}, {} iterations",
        s.final_cost, s.iterations
    ));
    if let Some(d) = &args.solution_dir {
        let stem = path
            .file_stem()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "problem".into());
        write_bal(&d.join(format!("{stem}.solved.bal")), &problem)?;
    }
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
    Ok((opts, s, nobs))
}

/// Ceres on the same file with the same tolerances (scripts/bench/ba_ceres.py); its JSON report.
fn run_ceres(args: &Args, path: &Path, opts: &BaOptions) -> Result<serde_json::Value> {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/bench/ba_ceres.py");
    let out = Command::new(&args.python)
        .arg(&script)
        .arg(path)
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
    serde_json::from_slice(&out.stdout).context("ceres JSON")
}

/// Ceres' row and the endosfm/Ceres ratios; Ceres' exact figures into `exact`.
fn print_ceres(
    name: &str,
    nobs: usize,
    s: &BaSummary,
    j: &serde_json::Value,
    exact: &mut Vec<String>,
) {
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
    exact.push(format!(
        "{name}: Ceres final cost {:?}, relative difference {:.2e}; Ceres minimizer {:.3} s \
         (linear solver {:.3} s, residual evaluation {:.3} s, Jacobian evaluation {:.3} s)",
        f("final_cost"),
        (s.final_cost - f("final_cost")).abs() / f("final_cost"),
        f("minimizer_time_s"),
        f("linear_solver_time_s"),
        f("residual_evaluation_time_s"),
        f("jacobian_evaluation_time_s"),
    ));
}
