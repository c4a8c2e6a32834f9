use super::*;
use crate::bundle_adjustment::problem::{BlockState, Gauge};
use crate::bundle_adjustment::synthetic::{generate, SyntheticSpec};
use endosfm_geometry::CameraModelId;

/// Raw residuals (trivial loss) of every residual block at `st`.
fn residuals(s: &Setup, obs: &[BaObservation], st: &State) -> Vec<f64> {
    let mut out = Vec::new();
    for r in (0..s.num_res()).map(|k| s.res(obs, k)) {
        let img = &st.poses[r.image as usize];
        let p = img.transform_point(&st.points[r.point as usize]);
        let uv = st.cameras[r.camera as usize].project(&p).unwrap();
        out.push(uv.x - r.uv.x);
        out.push(uv.y - r.uv.y);
    }
    out
}

fn state_of(p: &BaProblem) -> State {
    State {
        poses: p.images.iter().map(|i| i.cam_from_world).collect(),
        points: p.points.clone(),
        cameras: p.cameras.clone(),
    }
}

/// Dense Jacobian (rows: residuals; columns: camera side then point slots) and the
/// (robust-corrected) residual vector at `st`, from the solver's per-point evaluation.
fn dense_jacobian(solver: &Solver, s: &Setup, st: &State) -> (Vec<Vec<f64>>, Vec<f64>) {
    let n = s.nc + 3 * s.n_var_pts;
    let mut rows = vec![vec![0.0; n]; 2 * s.num_res()];
    let mut resid = vec![0.0; 2 * s.num_res()];
    let (mut jac, mut jint) = (Vec::new(), Vec::new());
    for (j, w) in s.pt_ptr.windows(2).enumerate() {
        solver.eval_point(st, j, &mut jac, &mut jint, None).unwrap();
        for k in w[0]..w[1] {
            let r = &s.res(solver.obs, k);
            let jk = &jac[k - w[0]];
            resid[2 * k] = jk.r[0];
            resid[2 * k + 1] = jk.r[1];
            for d in 0..2 {
                let row = &mut rows[2 * k + d];
                if r.pose_block != NONE {
                    let o = s.blocks[r.pose_block as usize].offset;
                    for c in 0..6 {
                        row[o + c] = jk.jpose[c][d];
                    }
                }
                if r.int_block != NONE {
                    let bl = s.blocks[r.int_block as usize];
                    let ji = &jint[(k - w[0]) * 2 * s.nint..];
                    for c in 0..bl.size {
                        row[bl.offset + c] = ji[2 * c + d];
                    }
                }
                if s.pt_var[j] != NONE {
                    let o = s.nc + 3 * s.pt_var[j] as usize;
                    for c in 0..3 {
                        row[o + c] = jk.jpt[c][d];
                    }
                }
            }
        }
    }
    (rows, resid)
}

#[test]
fn jacobian_matches_finite_differences_for_every_model() {
    let models = [
        CameraModelId::SimplePinhole,
        CameraModelId::Pinhole,
        CameraModelId::SimpleRadial,
        CameraModelId::Radial,
        CameraModelId::OpenCv,
        CameraModelId::OpenCvFisheye,
        CameraModelId::FullOpenCv,
    ];
    for model in models {
        let spec = SyntheticSpec {
            num_images: 4,
            num_points: 12,
            min_obs: 2,
            max_obs: 4,
            model,
            shared_camera: false,
            seed: 3,
            ..Default::default()
        };
        let problem = generate(&spec).initial;
        let options = BaOptions {
            refine_principal_point: true,
            gauge: Gauge::Unfixed,
            ..Default::default()
        };
        let sel = BaSelection::global(&problem);
        let setup = Setup::new(&problem, &sel, &options).unwrap();
        let st = state_of(&problem);
        let mut solver = Solver::new(&setup, &problem.observations, LossFunction::Trivial, 0);
        solver.linearize(&st).unwrap();
        let (jac, _) = dense_jacobian(&solver, &setup, &st);
        let n = setup.nc + 3 * setup.n_var_pts;
        assert_eq!(n, 4 * (6 + model.num_params()) + 36);
        let mut worst = 0.0f64;
        for col in 0..n {
            let mut d = vec![0.0; n];
            let h = 1e-6;
            d[col] = h;
            let rp = residuals(&setup, &problem.observations, &setup.apply(&st, &d));
            d[col] = -h;
            let rm = residuals(&setup, &problem.observations, &setup.apply(&st, &d));
            for row in 0..rp.len() {
                let fd = (rp[row] - rm[row]) / (2.0 * h);
                let an = jac[row][col];
                let err = (fd - an).abs() / (1.0 + fd.abs().max(an.abs()));
                worst = worst.max(err);
                assert!(
                    err < 1e-5,
                    "{model}: column {col} row {row}: analytic {an} vs numeric {fd}"
                );
            }
        }
        assert!(worst < 1e-5);
    }
}

#[test]
fn robust_gradient_matches_finite_difference_of_cost() {
    let spec = SyntheticSpec {
        num_images: 5,
        num_points: 30,
        min_obs: 2,
        max_obs: 5,
        outlier_fraction: 0.2,
        perturbation: 0.3,
        seed: 5,
        ..Default::default()
    };
    let problem = generate(&spec).initial;
    for loss in [
        LossFunction::Huber { scale: 2.0 },
        LossFunction::SoftL1 { scale: 1.5 },
        LossFunction::Cauchy { scale: 3.0 },
    ] {
        let options = BaOptions {
            gauge: Gauge::TwoImages,
            loss,
            ..Default::default()
        };
        let sel = BaSelection::global(&problem);
        let setup = Setup::new(&problem, &sel, &options).unwrap();
        assert_eq!(setup.masked.len(), 1, "scale coordinate fixed");
        let st = state_of(&problem);
        let mut solver = Solver::new(&setup, &problem.observations, loss, 0);
        let cost = solver.linearize(&st).unwrap();
        assert!((cost - problem.cost(loss).0).abs() < 1e-9 * cost);
        let mut grad = solver.gc.clone();
        for (j, p) in solver.pdata.iter().enumerate() {
            if setup.pt_var[j] != NONE {
                grad.extend_from_slice(&p.gp);
            }
        }
        let n = grad.len();
        for col in 0..n {
            let mut d = vec![0.0; n];
            let h = 1e-6;
            d[col] = h;
            let cp = solver.cost(&setup.apply(&st, &d)).unwrap();
            d[col] = -h;
            let cm = solver.cost(&setup.apply(&st, &d)).unwrap();
            let fd = (cp - cm) / (2.0 * h);
            let expected = if setup.masked.contains(&col) { 0.0 } else { fd };
            assert!(
                (grad[col] - expected).abs() < 1e-4 * (1.0 + fd.abs()),
                "{loss:?} column {col}: analytic {} vs numeric {fd}",
                grad[col]
            );
        }
    }
}

/// The passes that evaluate Jacobians on the fly (linearisation: gradient, JᵀJ diagonal, V;
/// Schur elimination and back-substitution: the LM step and its model decrease) agree with
/// the dense damped normal equations built from the same per-residual Jacobians, on a
/// problem with a robust loss, shared refined intrinsics, constant images, a gauge-masked
/// coordinate and constant points; and they give bit-identical results when repeated.
#[test]
fn on_the_fly_jacobians_match_dense_normal_equations() {
    let spec = SyntheticSpec {
        num_images: 6,
        num_points: 40,
        min_obs: 2,
        max_obs: 5,
        outlier_fraction: 0.1,
        perturbation: 0.3,
        model: CameraModelId::SimpleRadial,
        shared_camera: true,
        seed: 11,
        ..Default::default()
    };
    let problem = generate(&spec).initial;
    let loss = LossFunction::Cauchy { scale: 2.0 };
    let options = BaOptions {
        loss,
        gauge: Gauge::TwoImages,
        ..Default::default()
    };
    let mut sel = BaSelection::global(&problem);
    sel.images[5] = BlockState::Constant;
    sel.points[3] = BlockState::Constant;
    sel.points[7] = BlockState::Constant;
    let setup = Setup::new(&problem, &sel, &options).unwrap();
    assert!(setup.nint > 0 && !setup.masked.is_empty());
    let st = state_of(&problem);
    // Both ways of getting the step's Jacobians: re-evaluated per pass, and cached.
    let mut steps = Vec::new();
    for cache_bytes in [0, usize::MAX] {
        let mut solver = Solver::new(&setup, &problem.observations, loss, cache_bytes);
        assert_eq!(solver.jac_cache.is_some(), cache_bytes > 0);
        let cost = solver.linearize(&st).unwrap();
        assert!((cost - problem.cost(loss).0).abs() < 1e-9 * cost);
        solver.set_jacobi_scaling(true);
        let (jac, r) = dense_jacobian(&solver, &setup, &st);
        let n = setup.nc + 3 * setup.n_var_pts;
        // H = JᵀJ, g = Jᵀr.
        let mut h = nalgebra::DMatrix::<f64>::zeros(n, n);
        let mut g = nalgebra::DVector::<f64>::zeros(n);
        for (row, &ri) in jac.iter().zip(&r) {
            for a in 0..n {
                if row[a] == 0.0 {
                    continue;
                }
                g[a] += row[a] * ri;
                for b in 0..n {
                    h[(a, b)] += row[a] * row[b];
                }
            }
        }
        let tol = |x: f64| 1e-9 * (1.0 + x.abs());
        for i in 0..setup.nc {
            assert!((solver.gc[i] - g[i]).abs() < tol(g[i]), "gradient {i}");
            assert!(
                (solver.diag_c[i] - h[(i, i)]).abs() < tol(h[(i, i)]),
                "diag {i}"
            );
        }
        for (j, p) in solver.pdata.iter().enumerate() {
            if setup.pt_var[j] == NONE {
                continue;
            }
            let o = setup.nc + 3 * setup.pt_var[j] as usize;
            for a in 0..3 {
                assert!((p.gp[a] - g[o + a]).abs() < tol(g[o + a]));
                for b in 0..3 {
                    assert!((p.v[a][b] - h[(o + a, o + b)]).abs() < tol(h[(o + a, o + b)]));
                }
            }
        }
        // (H + D) δ = −g with the solver's damping; gauge-fixed coordinates held at 0.
        let opts = crate::bundle_adjustment::SolverOptions::default();
        let radius = 1e3;
        let mut m = h.clone();
        let mut rhs = -g.clone();
        for i in 0..setup.nc {
            m[(i, i)] += Solver::damping(
                solver.diag_c[i],
                solver.scale_c[i],
                radius,
                opts.min_lm_diagonal,
                opts.max_lm_diagonal,
            );
        }
        for (j, p) in solver.pdata.iter().enumerate() {
            if setup.pt_var[j] == NONE {
                continue;
            }
            let o = setup.nc + 3 * setup.pt_var[j] as usize;
            for a in 0..3 {
                m[(o + a, o + a)] += Solver::damping(
                    p.v[a][a],
                    solver.scale_p[j][a],
                    radius,
                    opts.min_lm_diagonal,
                    opts.max_lm_diagonal,
                );
            }
        }
        for &k in &setup.masked {
            for x in 0..n {
                m[(k, x)] = 0.0;
                m[(x, k)] = 0.0;
            }
            m[(k, k)] = 1.0;
            rhs[k] = 0.0;
        }
        let expected = m.cholesky().expect("positive definite").solve(&rhs);
        let (delta, model) = solver.solve_step(&st, radius, &opts).unwrap();
        assert_eq!(delta.len(), n);
        let scale = expected.amax();
        for i in 0..n {
            assert!(
                (delta[i] - expected[i]).abs() < 1e-7 * scale,
                "step {i}: {} vs {}",
                delta[i],
                expected[i]
            );
        }
        // Model decrease −(Jδ)·r − ½|Jδ|².
        let mut expected_model = 0.0;
        for (row, &ri) in jac.iter().zip(&r) {
            let jd: f64 = row.iter().zip(&expected).map(|(a, b)| a * b).sum();
            expected_model -= jd * ri + 0.5 * jd * jd;
        }
        assert!((model - expected_model).abs() < 1e-7 * expected_model.abs());
        // Repeated passes see the same Jacobians: bit-identical results.
        let (delta2, model2) = solver.solve_step(&st, radius, &opts).unwrap();
        assert_eq!(delta, delta2);
        assert_eq!(model.to_bits(), model2.to_bits());
        let gc = solver.gc.clone();
        assert_eq!(solver.linearize(&st).unwrap().to_bits(), cost.to_bits());
        assert_eq!(gc, solver.gc);
        steps.push((delta, model.to_bits()));
    }
    assert_eq!(steps[0], steps[1], "the cache changes no value");
}

#[test]
fn a_solve_gives_the_same_bits_with_and_without_the_jacobian_cache() {
    let spec = SyntheticSpec {
        num_images: 12,
        num_points: 300,
        min_obs: 2,
        max_obs: 8,
        outlier_fraction: 0.05,
        perturbation: 0.5,
        model: CameraModelId::SimpleRadial,
        shared_camera: true,
        seed: 5,
        ..Default::default()
    };
    let start = generate(&spec).initial;
    let sel = BaSelection::global(&start);
    let mut results = Vec::new();
    for cache_bytes in [0, usize::MAX] {
        let mut problem = start.clone();
        let mut options = BaOptions {
            loss: LossFunction::SoftL1 { scale: 1.0 },
            ..Default::default()
        };
        options.solver.jacobian_cache_bytes = cache_bytes;
        let summary = solve(&mut problem, &sel, &options).unwrap();
        assert!(summary.successful_steps > 2, "{summary:?}");
        assert!(
            summary.final_cost < 0.2 * summary.initial_cost,
            "{summary:?}"
        );
        let bits: Vec<u64> = problem
            .points
            .iter()
            .flat_map(|p| p.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
            .chain(
                problem
                    .cameras
                    .iter()
                    .flat_map(|c| c.params.iter().map(|x| x.to_bits())),
            )
            .collect();
        results.push((bits, summary.iterations, summary.final_cost.to_bits()));
    }
    assert_eq!(results[0], results[1]);
}
