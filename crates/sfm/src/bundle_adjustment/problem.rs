//! The plain bundle-adjustment problem (cameras, poses, points, observations), which blocks take
//! part and which are held constant, and the options of a solve.

use endosfm_geometry::{Camera, CameraModelId, Rigid3};
use nalgebra::{Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::loss::LossFunction;

/// One registered image: which camera took it and its `cam_from_world` pose.
#[derive(Debug, Clone, PartialEq)]
pub struct BaImage {
    /// Index into [`BaProblem::cameras`].
    pub camera: usize,
    /// Pose, x_cam = R x_world + t (COLMAP convention).
    pub cam_from_world: Rigid3,
}

/// A 2D measurement of a 3D point in an image, in pixels (COLMAP pixel-centre convention).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaObservation {
    /// Index into [`BaProblem::images`].
    pub image: usize,
    /// Index into [`BaProblem::points`].
    pub point: usize,
    /// Measured pixel position.
    pub uv: Vector2<f64>,
}

/// A bundle-adjustment problem; the solver refines it in place.
#[derive(Debug, Clone, Default)]
pub struct BaProblem {
    /// Intrinsics; several images may share one camera.
    pub cameras: Vec<Camera>,
    /// Images with their poses.
    pub images: Vec<BaImage>,
    /// 3D points in world coordinates.
    pub points: Vec<Vector3<f64>>,
    /// Observations (residual blocks).
    pub observations: Vec<BaObservation>,
}

/// Role of an image or point in one solve.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum BlockState {
    /// Refined.
    Variable,
    /// Its residuals take part but its parameters stay fixed.
    Constant,
    /// Left out: no residual that involves it is built.
    Excluded,
}

/// Which images, points and cameras take part in a solve and which are held constant.
#[derive(Debug, Clone, PartialEq)]
pub struct BaSelection {
    /// One entry per image.
    pub images: Vec<BlockState>,
    /// One entry per point.
    pub points: Vec<BlockState>,
    /// One entry per camera: `true` holds all its intrinsics constant.
    pub constant_cameras: Vec<bool>,
}

impl BaSelection {
    /// Global BA: every image, point and camera variable.
    pub fn global(problem: &BaProblem) -> Self {
        Self {
            images: vec![BlockState::Variable; problem.images.len()],
            points: vec![BlockState::Variable; problem.points.len()],
            constant_cameras: vec![false; problem.cameras.len()],
        }
    }

    /// Local BA as in COLMAP: `variable_images` and every point they observe are refined; other
    /// images that observe those points take part as constants; everything else is excluded.
    /// Intrinsics are refined only for cameras used by a variable image.
    pub fn local(problem: &BaProblem, variable_images: &[usize]) -> Self {
        let mut images = vec![BlockState::Excluded; problem.images.len()];
        for &i in variable_images {
            if i < images.len() {
                images[i] = BlockState::Variable;
            }
        }
        let mut points = vec![BlockState::Excluded; problem.points.len()];
        for obs in &problem.observations {
            if obs.image < images.len()
                && images[obs.image] == BlockState::Variable
                && obs.point < points.len()
            {
                points[obs.point] = BlockState::Variable;
            }
        }
        for obs in &problem.observations {
            if obs.image < images.len()
                && obs.point < points.len()
                && points[obs.point] == BlockState::Variable
                && images[obs.image] == BlockState::Excluded
            {
                images[obs.image] = BlockState::Constant;
            }
        }
        let mut constant_cameras = vec![true; problem.cameras.len()];
        for (i, img) in problem.images.iter().enumerate() {
            if images[i] == BlockState::Variable && img.camera < constant_cameras.len() {
                constant_cameras[img.camera] = false;
            }
        }
        Self {
            images,
            points,
            constant_cameras,
        }
    }
}

/// How the 7-DoF similarity gauge freedom of the problem is fixed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum Gauge {
    /// Nothing extra is fixed; the trust region keeps steps along the null space small.
    Unfixed,
    /// Like COLMAP's `TWO_CAMS_FROM_WORLD`: the first variable image's pose is held constant and
    /// the scale is fixed through the translation coordinate of a second image with the largest
    /// baseline component. Not applied when two or more images are already constant; with one
    /// constant image only the scale is fixed.
    #[default]
    TwoImages,
}

/// Linear solver for the reduced camera system.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
pub enum LinearSolverType {
    /// Dense Schur for small camera systems (≤ [`SolverOptions::max_dense_camera_params`]),
    /// sparse Schur otherwise.
    #[default]
    Auto,
    /// Reduced camera system as a dense matrix, dense Cholesky.
    DenseSchur,
    /// Reduced camera system as a sparse matrix, faer's supernodal/simplicial sparse Cholesky with
    /// the symbolic factorisation computed once per solve.
    SparseSchur,
}

/// Levenberg-Marquardt controls (names and defaults follow Ceres' `Solver::Options`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SolverOptions {
    /// Maximum number of LM iterations (successful plus unsuccessful steps).
    pub max_num_iterations: usize,
    /// Stop when |Δcost| ≤ function_tolerance · cost.
    pub function_tolerance: f64,
    /// Stop when the max-norm of the gradient ≤ gradient_tolerance.
    pub gradient_tolerance: f64,
    /// Stop when |δ| ≤ parameter_tolerance · (|x| + parameter_tolerance).
    pub parameter_tolerance: f64,
    /// Initial trust-region radius (1/λ).
    pub initial_trust_region_radius: f64,
    /// Upper bound on the radius.
    pub max_trust_region_radius: f64,
    /// Stop when the radius falls below this.
    pub min_trust_region_radius: f64,
    /// Gain ratio above which a step is accepted.
    pub min_relative_decrease: f64,
    /// Clamp of the (scaled) LM diagonal.
    pub min_lm_diagonal: f64,
    /// Clamp of the (scaled) LM diagonal.
    pub max_lm_diagonal: f64,
    /// Give up after this many consecutive steps whose linear solve or evaluation failed.
    pub max_num_consecutive_invalid_steps: usize,
    /// Jacobi column scaling 1/(1+‖J_i‖), computed once at the start, as Ceres does.
    pub jacobi_scaling: bool,
    /// Which linear solver.
    pub linear_solver: LinearSolverType,
    /// `Auto` uses the dense solver up to this many camera-side parameters.
    pub max_dense_camera_params: usize,
    /// Keep the residuals' Jacobians of the current linearisation for the step's Schur
    /// elimination and back-substitution when they fit in this many bytes (160 per observation
    /// with fixed intrinsics); larger problems re-evaluate them on the fly, bounding the memory.
    /// Same values either way: the cache only saves the re-evaluation, which pays on the
    /// mapper's many small BAs (the cache stays in the CPU caches) and not on large ones.
    #[serde(default = "default_jacobian_cache_bytes")]
    pub jacobian_cache_bytes: usize,
}

fn default_jacobian_cache_bytes() -> usize {
    64 << 20
}

impl Default for SolverOptions {
    fn default() -> Self {
        Self {
            max_num_iterations: 100,
            function_tolerance: 1e-6,
            gradient_tolerance: 1e-10,
            parameter_tolerance: 1e-8,
            initial_trust_region_radius: 1e4,
            max_trust_region_radius: 1e16,
            min_trust_region_radius: 1e-32,
            min_relative_decrease: 1e-3,
            min_lm_diagonal: 1e-6,
            max_lm_diagonal: 1e32,
            max_num_consecutive_invalid_steps: 10,
            jacobi_scaling: true,
            linear_solver: LinearSolverType::Auto,
            max_dense_camera_params: 400,
            jacobian_cache_bytes: default_jacobian_cache_bytes(),
        }
    }
}

/// What a solve refines and how (COLMAP's `BundleAdjustmentOptions` plus solver controls).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaOptions {
    /// Refine focal length(s) (COLMAP `refine_focal_length`).
    pub refine_focal_length: bool,
    /// Refine the principal point (COLMAP `refine_principal_point`).
    pub refine_principal_point: bool,
    /// Refine distortion and other extra parameters (COLMAP `refine_extra_params`).
    pub refine_extra_params: bool,
    /// Refine variable image poses (false holds every pose constant).
    pub refine_poses: bool,
    /// Refine variable points (false holds every point constant).
    pub refine_points: bool,
    /// Robust loss on each observation.
    pub loss: LossFunction,
    /// Gauge fixing.
    pub gauge: Gauge,
    /// LM controls.
    pub solver: SolverOptions,
}

impl Default for BaOptions {
    fn default() -> Self {
        Self {
            refine_focal_length: true,
            refine_principal_point: false,
            refine_extra_params: true,
            refine_poses: true,
            refine_points: true,
            loss: LossFunction::Trivial,
            gauge: Gauge::TwoImages,
            solver: SolverOptions::default(),
        }
    }
}

/// Indices of the parameters of `model` that `options` refines, in parameter order.
pub fn refined_intrinsic_indices(model: CameraModelId, options: &BaOptions) -> Vec<usize> {
    model
        .param_names()
        .iter()
        .enumerate()
        .filter(|(_, name)| match **name {
            "f" | "fx" | "fy" => options.refine_focal_length,
            "cx" | "cy" => options.refine_principal_point,
            _ => options.refine_extra_params,
        })
        .map(|(i, _)| i)
        .collect()
}

/// Why the solver stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Termination {
    /// |Δcost| ≤ function_tolerance · cost.
    FunctionTolerance,
    /// Gradient max-norm ≤ gradient_tolerance.
    GradientTolerance,
    /// Step ≤ parameter_tolerance · (|x| + parameter_tolerance).
    ParameterTolerance,
    /// Trust region shrank below its minimum.
    MinTrustRegionRadius,
    /// Iteration limit reached before convergence.
    MaxIterations,
    /// Too many consecutive failed linear solves or invalid evaluations.
    TooManyInvalidSteps,
    /// Nothing to optimise (no residual or no variable parameter).
    NothingToOptimize,
}

impl Termination {
    /// True for the tolerance-based stops (what Ceres reports as CONVERGENCE).
    pub fn is_convergence(self) -> bool {
        matches!(
            self,
            Termination::FunctionTolerance
                | Termination::GradientTolerance
                | Termination::ParameterTolerance
                | Termination::MinTrustRegionRadius
                | Termination::NothingToOptimize
        )
    }
}

/// Report of one solve.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaSummary {
    /// ½ Σ ρ(|r|²) at the start.
    pub initial_cost: f64,
    /// ½ Σ ρ(|r|²) at the end.
    pub final_cost: f64,
    /// Successful plus unsuccessful LM steps.
    pub iterations: usize,
    /// Accepted steps.
    pub successful_steps: usize,
    /// Rejected or invalid steps.
    pub unsuccessful_steps: usize,
    /// Why it stopped.
    pub termination: Termination,
    /// Wall time of the whole solve, seconds.
    pub total_time_s: f64,
    /// Wall time spent in the LM loop divided by the iterations, seconds.
    pub time_per_iteration_s: f64,
    /// Observations used as residual blocks (2 residuals each).
    pub num_observations: usize,
    /// Observations left out because their initial projection was invalid (behind the camera,
    /// outside the model's domain) or not finite.
    pub num_dropped_observations: usize,
    /// Refined scalar parameters (tangent-space dimension, gauge-fixed coordinates excluded).
    pub num_parameters: usize,
    /// Camera-side (reduced system) dimension.
    pub num_camera_parameters: usize,
    /// Variable points seen from fewer than two distinct camera centres or whose rays meet at less
    /// than 0.01°: their depth is not constrained (points at infinity, single camera).
    pub num_underconstrained_points: usize,
    /// Linear solver used.
    pub linear_solver: LinearSolverType,
    /// Seconds spent evaluating residuals, Jacobians and gradients (all iterations).
    pub time_evaluation_s: f64,
    /// Seconds spent in Schur elimination and back-substitution.
    pub time_schur_s: f64,
    /// Seconds spent factorising and solving the reduced camera system.
    pub time_factorization_s: f64,
}

impl BaSummary {
    /// Root-mean-square reprojection error (pixels) for a cost of the trivial loss.
    pub fn rms(cost: f64, num_observations: usize) -> f64 {
        if num_observations == 0 {
            0.0
        } else {
            (2.0 * cost / num_observations as f64).sqrt()
        }
    }
}

/// Invalid problem data or options.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum BaError {
    /// An observation names an image that does not exist.
    #[error("observation {index}: image index {image} out of range ({num_images} images)")]
    ObservationImage {
        /// The observation's index.
        index: usize,
        /// The image index it names.
        image: usize,
        /// Images in the problem.
        num_images: usize,
    },
    /// An observation names a point that does not exist.
    #[error("observation {index}: point index {point} out of range ({num_points} points)")]
    ObservationPoint {
        /// The observation's index.
        index: usize,
        /// The point index it names.
        point: usize,
        /// Points in the problem.
        num_points: usize,
    },
    /// An image names a camera that does not exist.
    #[error("image {index}: camera index {camera} out of range ({num_cameras} cameras)")]
    ImageCamera {
        /// The image's index.
        index: usize,
        /// The camera index it names.
        camera: usize,
        /// Cameras in the problem.
        num_cameras: usize,
    },
    /// A parameter or measurement is NaN or infinite.
    #[error("{what} {index} has a non-finite value")]
    NonFinite {
        /// `camera`, `image pose`, `point` or `observation`.
        what: &'static str,
        /// Its index.
        index: usize,
    },
    /// A camera's parameter vector does not match its model.
    #[error("camera {index}: {got} parameters, model {model} needs {expected}")]
    CameraParams {
        /// The camera's index.
        index: usize,
        /// The camera's COLMAP model name.
        model: &'static str,
        /// Parameters given.
        got: usize,
        /// Parameters the model takes.
        expected: usize,
    },
    /// A camera model without projection (e.g. equirectangular) was used.
    #[error("camera {index}: model {model} cannot be used in bundle adjustment")]
    UnsupportedModel {
        /// The camera's index.
        index: usize,
        /// The camera's COLMAP model name.
        model: &'static str,
    },
    /// Selection vectors do not match the problem sizes.
    #[error("selection has {got} {what} entries, problem has {expected}")]
    SelectionSize {
        /// Which selection vector (`images`, `points`, `cameras`).
        what: &'static str,
        /// Its length.
        got: usize,
        /// The problem's count of that kind.
        expected: usize,
    },
    /// A loss scale is not finite and positive.
    #[error("invalid robust loss {0:?}")]
    InvalidLoss(LossFunction),
    /// The symbolic factorisation could not be built (out of memory, index overflow).
    #[error("sparse symbolic factorisation failed: {0}")]
    Symbolic(String),
    /// More observations than the solver's 32-bit residual indices address.
    #[error("{0} observations: at most 4,294,967,295 per solve")]
    TooManyObservations(usize),
}

impl BaProblem {
    /// Checks indices, sizes and finiteness; the solver calls it first.
    pub fn validate(&self) -> Result<(), BaError> {
        for (index, cam) in self.cameras.iter().enumerate() {
            if cam.params.len() != cam.model.num_params() {
                return Err(BaError::CameraParams {
                    index,
                    model: cam.model.name(),
                    got: cam.params.len(),
                    expected: cam.model.num_params(),
                });
            }
            if !cam.model.supports_projection() || cam.model.num_params() > 16 {
                return Err(BaError::UnsupportedModel {
                    index,
                    model: cam.model.name(),
                });
            }
            if cam.params.iter().any(|p| !p.is_finite()) {
                return Err(BaError::NonFinite {
                    what: "camera",
                    index,
                });
            }
        }
        for (index, img) in self.images.iter().enumerate() {
            if img.camera >= self.cameras.len() {
                return Err(BaError::ImageCamera {
                    index,
                    camera: img.camera,
                    num_cameras: self.cameras.len(),
                });
            }
            let q = img.cam_from_world.rotation.quaternion();
            if !(q.coords.iter().all(|v| v.is_finite())
                && img.cam_from_world.translation.iter().all(|v| v.is_finite()))
            {
                return Err(BaError::NonFinite {
                    what: "image pose",
                    index,
                });
            }
        }
        for (index, p) in self.points.iter().enumerate() {
            if !p.iter().all(|v| v.is_finite()) {
                return Err(BaError::NonFinite {
                    what: "point",
                    index,
                });
            }
        }
        for (index, obs) in self.observations.iter().enumerate() {
            if obs.image >= self.images.len() {
                return Err(BaError::ObservationImage {
                    index,
                    image: obs.image,
                    num_images: self.images.len(),
                });
            }
            if obs.point >= self.points.len() {
                return Err(BaError::ObservationPoint {
                    index,
                    point: obs.point,
                    num_points: self.points.len(),
                });
            }
            if !obs.uv.iter().all(|v| v.is_finite()) {
                return Err(BaError::NonFinite {
                    what: "observation",
                    index,
                });
            }
        }
        Ok(())
    }

    /// ½ Σ ρ(|r|²) over the observations that project validly, and how many do.
    pub fn cost(&self, loss: LossFunction) -> (f64, usize) {
        let mut cost = 0.0;
        let mut n = 0;
        for obs in &self.observations {
            let img = &self.images[obs.image];
            let p = img.cam_from_world.transform_point(&self.points[obs.point]);
            if let Some(uv) = self.cameras[img.camera].project(&p) {
                cost += 0.5 * loss.evaluate((uv - obs.uv).norm_squared())[0];
                n += 1;
            }
        }
        (cost, n)
    }
}

impl BaSelection {
    pub(crate) fn check(&self, problem: &BaProblem) -> Result<(), BaError> {
        let checks = [
            ("image", self.images.len(), problem.images.len()),
            ("point", self.points.len(), problem.points.len()),
            ("camera", self.constant_cameras.len(), problem.cameras.len()),
        ];
        for (what, got, expected) in checks {
            if got != expected {
                return Err(BaError::SelectionSize {
                    what,
                    got,
                    expected,
                });
            }
        }
        Ok(())
    }
}
