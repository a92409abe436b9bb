//! Evaluation of a reconstruction against a ground-truth cloud or mesh: area-uniform
//! sampling, Sim(3) alignment, optional point-to-plane ICP, accuracy / completeness /
//! F-score, error clouds and sweep plots. Definitions: `docs/evaluation.md`.
//!
//! Frames: the estimate lives in its own world frame (`est`, arbitrary scale for a
//! monocular system); the ground truth in `gt` (metres). `gt_from_est` (Sim(3)) maps the
//! first into the second; every distance is in ground-truth metres.

pub mod by_uncertainty;
pub mod error_cloud;
pub mod icp;
pub mod knn;
pub mod memory;
pub mod metrics;
pub mod observed;
pub mod plot;
pub mod sample;
pub mod umeyama;

pub use by_uncertainty::{accuracy_by_uncertainty, AccuracyByUncertainty, UncertaintyBin};
pub use error_cloud::{error_cloud, ErrorCloudOptions};
pub use icp::{icp_point_to_plane, IcpOptions, IcpResult};
pub use knn::{nearest_distances, KdTree};
pub use metrics::{Cap, DistanceStats, MetricOptions, Metrics};
pub use plot::{sweep_plots, write_sweep_csv, SweepRow};
pub use sample::{points_of, sample_mesh};
pub use umeyama::{align_trajectories, umeyama, AlignKind, Alignment};

use crate::geom::{Se3, Sim3};
use crate::mesh::TriMesh;
use nalgebra::Vector3;

/// Errors of the evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A user parameter is out of range.
    #[error("invalid {name} {value}: {reason}")]
    InvalidOption {
        /// Parameter name.
        name: &'static str,
        /// Its value.
        value: f64,
        /// What is required.
        reason: &'static str,
    },
    /// An input has no point.
    #[error("{what} is empty")]
    Empty {
        /// Which input.
        what: &'static str,
    },
    /// The estimated mesh has faces but too little area for one sample at the density.
    #[error(
        "the mesh has {faces} faces but too little area ({area_m2:.3e} m² at {density} points/m²) for one sample"
    )]
    NoSamples {
        /// Number of faces.
        faces: usize,
        /// Total area in the ground-truth frame (m²).
        area_m2: f64,
        /// Sampling density (points per m²).
        density: f64,
    },
    /// A vertex coordinate is NaN or infinite.
    #[error("{what}: vertex {index} has a non-finite coordinate")]
    NonFinite {
        /// Which input.
        what: &'static str,
        /// Vertex index.
        index: usize,
    },
    /// A face refers to a vertex that does not exist.
    #[error("{what}: face {face} refers to vertex {vertex}, but there are {vertices} vertices")]
    BadFace {
        /// Which input.
        what: &'static str,
        /// Face index.
        face: usize,
        /// The offending vertex index.
        vertex: u32,
        /// Number of vertices.
        vertices: usize,
    },
    /// Two inputs that must have the same length do not.
    #[error("{what}: lengths differ ({left} vs {right})")]
    Mismatch {
        /// What is compared.
        what: &'static str,
        /// First length.
        left: usize,
        /// Second length.
        right: usize,
    },
    /// Sampling would produce too many points.
    #[error("sampling would produce {expected:.0} points (limit {limit}); lower the density")]
    TooManySamples {
        /// Expected number of samples (area × density).
        expected: f64,
        /// The limit.
        limit: u64,
    },
    /// Too few poses could be matched by timestamp.
    #[error(
        "only {matched} of {est} estimated poses matched a ground-truth pose ({gt} poses) \
         within {tolerance_ns} ns; need at least 3"
    )]
    TooFewMatches {
        /// Matched pairs.
        matched: usize,
        /// Estimated poses.
        est: usize,
        /// Ground-truth poses.
        gt: usize,
        /// Matching tolerance (ns).
        tolerance_ns: i64,
    },
    /// The alignment problem is degenerate.
    #[error("degenerate alignment: {0}")]
    Degenerate(String),
    /// ICP could not proceed.
    #[error("ICP failed at iteration {iteration}: {reason}")]
    IcpDegenerate {
        /// Iteration (0-based) at which it failed.
        iteration: usize,
        /// Why.
        reason: String,
    },
}

/// A transform in a serialisable form: `p_b = scale · R p_a + translation`.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TransformReport {
    /// Scale `s` (1 for a rigid transform).
    pub scale: f64,
    /// Rotation as a unit quaternion `[qx, qy, qz, qw]`.
    pub rotation_xyzw: [f64; 4],
    /// Translation (m, target frame).
    pub translation: [f64; 3],
    /// Row-major 4×4 matrix `[[sR, t], [0, 1]]`.
    pub matrix: [[f64; 4]; 4],
}

impl From<&Sim3> for TransformReport {
    fn from(s: &Sim3) -> Self {
        let m = s.to_matrix();
        let q = s.rotation.as_ref();
        TransformReport {
            scale: s.scale,
            rotation_xyzw: [q.i, q.j, q.k, q.w],
            translation: [s.translation[0], s.translation[1], s.translation[2]],
            matrix: std::array::from_fn(|r| std::array::from_fn(|c| m[(r, c)])),
        }
    }
}

/// Sim(3) of a rigid transform.
pub fn sim3_of(t: &Se3) -> Sim3 {
    Sim3 {
        scale: 1.0,
        rotation: t.rotation,
        translation: t.translation,
    }
}

/// Trajectory-alignment summary for the report (filled by the caller that aligned).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrajectoryReport {
    /// Matched pose pairs.
    pub matched: usize,
    /// ATE RMSE before alignment (m).
    pub rmse_before: f64,
    /// ATE RMSE after alignment (m).
    pub rmse_after: f64,
    /// The fitted `gt_from_est`.
    pub gt_from_est: TransformReport,
    /// [`Alignment::conditioning`]: second / largest singular value of the camera centres'
    /// cross-covariance (`None` in reports written before it was recorded).
    #[serde(default)]
    pub conditioning: Option<f64>,
}

impl TrajectoryReport {
    /// [`Alignment::warnings`] of the fit this report describes.
    pub fn warnings(&self) -> Vec<String> {
        umeyama::alignment_warnings(self.matched, self.conditioning)
    }
}

impl From<&Alignment> for TrajectoryReport {
    fn from(a: &Alignment) -> Self {
        TrajectoryReport {
            matched: a.matched,
            rmse_before: a.rmse_before,
            rmse_after: a.rmse_after,
            gt_from_est: (&a.gt_from_est).into(),
            conditioning: Some(a.conditioning),
        }
    }
}

/// ICP summary for the report.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IcpReport {
    /// Options used.
    pub options: IcpOptions,
    /// Where the target normals came from: `"mesh"`, `"cloud"` (the cloud's own normals)
    /// or `"pca"`.
    pub normals: String,
    /// Gauss-Newton updates.
    pub iterations: usize,
    /// Converged below the threshold.
    pub converged: bool,
    /// Final inlier point-to-point RMSE (m).
    pub inlier_rmse: f64,
    /// Final fraction of estimated points with a correspondence.
    pub fitness: f64,
    /// Final number of correspondences.
    pub inliers: usize,
    /// The ICP correction (rigid, ground-truth frame), applied after `initial_gt_from_est`.
    pub correction: TransformReport,
}

/// The evaluation result (serialised as the `--json` output; schema in
/// `docs/evaluation.md`).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EvalReport {
    /// Schema identifier, `"pvfusion-eval/1"`.
    pub schema: String,
    /// Number of estimated points evaluated.
    pub est_points: usize,
    /// Number of ground-truth points.
    pub gt_points: usize,
    /// Whether the caller pruned the ground truth to the region some keyframe observed
    /// (`evaluate --observed-only`) before scoring; both directions then use the pruned cloud.
    #[serde(default)]
    pub gt_pruned_to_observed: bool,
    /// Whether the estimate was a mesh (sampled) or a cloud (used as is).
    pub est_sampled: bool,
    /// Whether the ground truth was a mesh (sampled) or a cloud.
    pub gt_sampled: bool,
    /// Sampling density (points/m² in the ground-truth frame).
    pub density_per_m2: f64,
    /// Sampling seed (the ground truth uses `seed + 1`).
    pub seed: u64,
    /// Metric parameters.
    pub metrics_options: MetricOptions,
    /// Estimated → ground truth.
    pub accuracy: DistanceStats,
    /// Ground truth → estimated.
    pub completeness: DistanceStats,
    /// Fraction of estimated points within `tau` (strictly below).
    pub precision: f64,
    /// Fraction of ground-truth points within `tau` (strictly below).
    pub recall: f64,
    /// `2PR / (P + R)`.
    pub fscore: f64,
    /// Trajectory alignment, when the caller computed one (`None` from [`evaluate`]).
    pub trajectory: Option<TrajectoryReport>,
    /// The transform given in the options (before ICP).
    pub initial_gt_from_est: TransformReport,
    /// ICP summary when ICP ran.
    pub icp: Option<IcpReport>,
    /// The final transform applied to the estimate: `correction · initial`.
    pub gt_from_est: TransformReport,
    /// The accuracy split by the estimate's per-point uncertainty, when it has one
    /// ([`by_uncertainty`]; `None` without an uncertainty or with `uncertainty_bins = 0`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub accuracy_by_uncertainty: Option<AccuracyByUncertainty>,
    /// Why the result may be wrong although the evaluation ran (e.g. a poorly determined
    /// trajectory alignment, [`TrajectoryReport::warnings`]); empty when there is nothing to
    /// say (and in reports written before warnings were recorded).
    #[serde(default)]
    pub warnings: Vec<String>,
}

/// Evaluation parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalOptions {
    /// Sampling density for meshes, points per m² of the **ground-truth** frame
    /// (default 10⁴, as the paper).
    pub density_per_m2: f64,
    /// Sampling seed (estimate: `seed`, ground truth: `seed + 1`).
    pub seed: u64,
    /// The alignment of the estimate into the ground-truth frame (identity for
    /// `--align none`; from [`align_trajectories`] otherwise).
    pub gt_from_est: Sim3,
    /// Point-to-plane ICP refinement after the alignment.
    pub icp: Option<IcpOptions>,
    /// Metric parameters.
    pub metrics: MetricOptions,
    /// Bins of equal count for [`EvalReport::accuracy_by_uncertainty`] (default 4,
    /// quartiles; 0 = off).
    pub uncertainty_bins: usize,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            density_per_m2: 1e4,
            seed: 0,
            gt_from_est: Sim3::identity(),
            icp: None,
            metrics: MetricOptions::default(),
            uncertainty_bins: 4,
        }
    }
}

/// The report plus the per-point data needed for an error cloud.
#[derive(Clone, Debug)]
pub struct Evaluation {
    /// The report.
    pub report: EvalReport,
    /// Estimated points in the ground-truth frame (m), after alignment and ICP.
    pub est_points: Vec<[f64; 3]>,
    /// Their accuracy distances (m); `+∞` when farther than
    /// `max(max_distance, tau)` from every ground-truth point.
    pub accuracy_distances: Vec<f64>,
    /// The completeness distances (m) of the ground-truth points, in the order of
    /// [`PreparedGroundTruth::points`]; `+∞` likewise.
    pub completeness_distances: Vec<f64>,
}

fn validate(mesh: &TriMesh, what: &'static str) -> Result<(), EvalError> {
    if mesh.positions.is_empty() {
        return Err(EvalError::Empty { what });
    }
    if let Some(index) = mesh
        .positions
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(EvalError::NonFinite { what, index });
    }
    let n = mesh.positions.len();
    for (face, f) in mesh.faces.iter().enumerate() {
        if let Some(&vertex) = f.iter().find(|&&v| v as usize >= n) {
            return Err(EvalError::BadFace {
                what,
                face,
                vertex,
                vertices: n,
            });
        }
    }
    Ok(())
}

fn check_positive(name: &'static str, value: f64) -> Result<(), EvalError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(EvalError::InvalidOption {
            name,
            value,
            reason: "must be finite and > 0",
        })
    }
}

/// Evaluates `est` against `gt` (see [`evaluate_detailed`]) and returns the report.
pub fn evaluate(est: &TriMesh, gt: &TriMesh, opts: &EvalOptions) -> Result<EvalReport, EvalError> {
    evaluate_detailed(est, gt, opts).map(|e| e.report)
}

/// Full evaluation:
/// 1. the estimate's vertices are mapped by `opts.gt_from_est`, then a mesh is sampled at
///    `density_per_m2` in the ground-truth frame (seed `seed`); a cloud is used as is;
/// 2. the ground truth likewise (seed `seed + 1`; no transform), see [`PreparedGroundTruth`];
/// 3. optional point-to-plane ICP of the estimate onto the ground truth, with the normals of
///    the ground-truth mesh faces, else the cloud's normals, else PCA normals;
/// 4. nearest-neighbour distances both ways (searched within `max(max_distance, tau)`) and
///    the metrics.
pub fn evaluate_detailed(
    est: &TriMesh,
    gt: &TriMesh,
    opts: &EvalOptions,
) -> Result<Evaluation, EvalError> {
    let prepared = PreparedGroundTruth::new(gt, opts)?;
    evaluate_against(est, &prepared, opts)
}

/// The ground truth sampled and indexed once, so that several estimates can be scored
/// against it ([`evaluate_against`]) without re-sampling it or rebuilding its kd-tree.
/// Depends on `opts.density_per_m2` and `opts.seed` only.
pub struct PreparedGroundTruth {
    points: Vec<[f64; 3]>,
    normals: Option<Vec<[f64; 3]>>,
    normal_source: &'static str,
    sampled: bool,
    tree: KdTree,
    density_per_m2: f64,
    seed: u64,
    /// PCA normals of a cloud without normals, estimated by the first ICP that needs them
    /// and reused by the next (a sweep runs one ICP per bound), with their neighbour count.
    pca_normals: std::sync::OnceLock<(usize, Vec<[f64; 3]>)>,
}

impl PreparedGroundTruth {
    /// The PCA normals of the ground-truth points with `k` neighbours: estimated once and
    /// kept (a later call with another `k` estimates them again without keeping them).
    fn pca_normals(&self, k: usize) -> std::borrow::Cow<'_, [[f64; 3]]> {
        let (kept_k, n) = self
            .pca_normals
            .get_or_init(|| (k, icp::estimate_normals(&self.tree, &self.points, k)));
        if *kept_k == k {
            std::borrow::Cow::Borrowed(n)
        } else {
            std::borrow::Cow::Owned(icp::estimate_normals(&self.tree, &self.points, k))
        }
    }

    /// Samples (a mesh) or takes (a cloud) the ground-truth points and builds their kd-tree.
    pub fn new(gt: &TriMesh, opts: &EvalOptions) -> Result<Self, EvalError> {
        validate(gt, "ground-truth mesh")?;
        check_positive("density", opts.density_per_m2)?;
        let gt_vertices = sample::positions_f64(gt);
        let (gt_points, gt_normals, normal_source) = if gt.faces.is_empty() {
            let normals = gt
                .normals
                .as_ref()
                .filter(|n| n.len() == gt.len())
                .map(|n| {
                    n.iter()
                        .map(|v| [v[0] as f64, v[1] as f64, v[2] as f64])
                        .collect::<Vec<_>>()
                });
            (gt_vertices, normals, "cloud")
        } else {
            let s = sample::sample_triangles(
                &gt_vertices,
                &gt.faces,
                opts.density_per_m2,
                opts.seed.wrapping_add(1),
            )?;
            let normals = s
                .faces
                .iter()
                .map(|&f| {
                    gt.faces
                        .get(f as usize)
                        .map_or([0.0; 3], |face| sample::face_normal(&gt_vertices, face))
                })
                .collect();
            (s.points, Some(normals), "mesh")
        };
        if gt_points.is_empty() {
            return Err(EvalError::Empty {
                what: "ground-truth mesh samples (total area × density < 1)",
            });
        }
        let tree = KdTree::new(&gt_points);
        Ok(PreparedGroundTruth {
            points: gt_points,
            normals: gt_normals,
            normal_source,
            sampled: !gt.faces.is_empty(),
            tree,
            density_per_m2: opts.density_per_m2,
            seed: opts.seed,
            pca_normals: std::sync::OnceLock::new(),
        })
    }

    /// The ground-truth points (m): the cloud's, or the mesh's samples.
    pub fn points(&self) -> &[[f64; 3]] {
        &self.points
    }

    /// Number of ground-truth points.
    pub fn len(&self) -> usize {
        self.points.len()
    }

    /// Whether there is no point (never true for a successfully prepared ground truth).
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

/// Steps 1, 3 and 4 of [`evaluate_detailed`] against a prepared ground truth, which must have
/// been prepared with the same density and seed as `opts`.
pub fn evaluate_against(
    est: &TriMesh,
    gt: &PreparedGroundTruth,
    opts: &EvalOptions,
) -> Result<Evaluation, EvalError> {
    if gt.density_per_m2 != opts.density_per_m2 || gt.seed != opts.seed {
        return Err(EvalError::InvalidOption {
            name: "density",
            value: opts.density_per_m2,
            reason: "the ground truth was prepared with another density or seed",
        });
    }
    validate(est, "estimated mesh")?;
    // The density equals the prepared ground truth's, which was checked positive.
    check_positive("max distance", opts.metrics.max_distance)?;
    check_positive("tau", opts.metrics.tau)?;
    let g = &opts.gt_from_est;
    if !(g.scale.is_finite() && g.scale > 0.0 && g.translation.iter().all(|c| c.is_finite())) {
        return Err(EvalError::InvalidOption {
            name: "gt_from_est scale",
            value: g.scale,
            reason: "the alignment must have a finite scale > 0 and a finite translation",
        });
    }

    // 1. Estimate in the ground-truth frame.
    let est_vertices: Vec<[f64; 3]> = sample::positions_f64(est)
        .iter()
        .map(|p| {
            let q = g.transform_point(&Vector3::new(p[0], p[1], p[2]));
            [q[0], q[1], q[2]]
        })
        .collect();
    // Each point's uncertainty: a cloud's own, a mesh sample's face mean.
    let vertex_u = est
        .uncertainty
        .as_deref()
        .filter(|u| opts.uncertainty_bins > 0 && u.len() == est.positions.len());
    let mut point_u: Option<Vec<f64>> = None;
    let mut est_points = if est.faces.is_empty() {
        point_u = vertex_u.map(|u| u.iter().map(|&x| x as f64).collect());
        est_vertices
    } else {
        let s =
            sample::sample_triangles(&est_vertices, &est.faces, opts.density_per_m2, opts.seed)?;
        if let Some(u) = vertex_u {
            let face_u: Vec<f64> = est
                .faces
                .iter()
                .map(|f| f.iter().map(|&v| u[v as usize] as f64).sum::<f64>() / 3.0)
                .collect();
            point_u = Some(s.faces.iter().map(|&f| face_u[f as usize]).collect());
        }
        let points = s.points;
        if points.is_empty() {
            let area_m2 = est
                .faces
                .iter()
                .map(|f| sample::face_area(&est_vertices, f))
                .sum::<f64>();
            return Err(EvalError::NoSamples {
                faces: est.faces.len(),
                area_m2,
                density: opts.density_per_m2,
            });
        }
        points
    };

    // 3. ICP.
    let mut final_t = *g;
    let icp_report = match &opts.icp {
        None => None,
        Some(io) => {
            let (normals, source) = match &gt.normals {
                Some(n) => (std::borrow::Cow::Borrowed(n.as_slice()), gt.normal_source),
                None => (gt.pca_normals(io.normal_neighbours), "pca"),
            };
            let r = icp_point_to_plane(&est_points, &gt.tree, &normals, &Se3::identity(), io)?;
            est_points = icp::transform_all(&r.target_from_source, &est_points);
            let corr = sim3_of(&r.target_from_source);
            final_t = corr.compose(g);
            Some(IcpReport {
                options: *io,
                normals: source.to_string(),
                iterations: r.iterations,
                converged: r.converged,
                inlier_rmse: r.inlier_rmse,
                fitness: r.fitness,
                inliers: r.inliers,
                correction: (&corr).into(),
            })
        }
    };

    // 4. Distances and metrics.
    let radius = opts.metrics.max_distance.max(opts.metrics.tau);
    let accuracy_distances = knn::nearest_distances_bounded_in(&gt.tree, &est_points, radius);
    let est_tree = KdTree::new(&est_points);
    let completeness_distances = knn::nearest_distances_bounded_in(&est_tree, &gt.points, radius);
    drop(est_tree);
    let m = metrics::compute_metrics(&accuracy_distances, &completeness_distances, &opts.metrics);
    let by_u = point_u.as_deref().and_then(|u| {
        accuracy_by_uncertainty(u, &accuracy_distances, opts.uncertainty_bins, &opts.metrics)
    });
    let report = EvalReport {
        schema: "pvfusion-eval/1".into(),
        est_points: est_points.len(),
        gt_points: gt.points.len(),
        gt_pruned_to_observed: false,
        est_sampled: !est.faces.is_empty(),
        gt_sampled: gt.sampled,
        density_per_m2: opts.density_per_m2,
        seed: opts.seed,
        metrics_options: opts.metrics,
        accuracy: m.accuracy,
        completeness: m.completeness,
        precision: m.precision,
        recall: m.recall,
        fscore: m.fscore,
        trajectory: None,
        initial_gt_from_est: g.into(),
        icp: icp_report,
        gt_from_est: (&final_t).into(),
        accuracy_by_uncertainty: by_u,
        warnings: Vec::new(),
    };
    Ok(Evaluation {
        report,
        est_points,
        accuracy_distances,
        completeness_distances,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    /// A square plane `[0, a]²` at height `z`, two triangles.
    fn plane(a: f32, z: f32) -> TriMesh {
        TriMesh {
            positions: vec![[0.0, 0.0, z], [a, 0.0, z], [a, a, z], [0.0, a, z]],
            faces: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        }
    }

    #[test]
    fn plane_offset_by_delta_scores_delta_both_ways() {
        // Two 1 m planes 1 cm apart, densely sampled (different seeds): every NN distance
        // is between δ and sqrt(δ² + ℓ²), ℓ the lateral gap to the nearest sample of the
        // other plane (~1 mm at 2.5·10⁵/m²).
        let delta = 0.01f32;
        let est = plane(1.0, delta);
        let gt = plane(1.0, 0.0);
        let opts = EvalOptions {
            density_per_m2: 2.5e5,
            ..Default::default()
        };
        let r = evaluate(&est, &gt, &opts).unwrap();
        let d = delta as f64;
        for s in [&r.accuracy, &r.completeness] {
            for v in [s.rmse, s.mean, s.median] {
                let v = v.unwrap();
                assert!(v >= d - 1e-9 && v < d * 1.03, "{v} vs {d}");
            }
            assert_eq!(s.beyond, 0);
        }
        assert_eq!(r.precision, 1.0);
        assert_eq!(r.recall, 1.0);
        assert!((r.est_points as f64 - 2.5e5).abs() <= 1.0);
        let json = serde_json::to_string(&r).unwrap();
        let back: EvalReport = serde_json::from_str(&json).unwrap();
        // serde_json parses floats to within one ulp (no `float_roundtrip` feature).
        assert_eq!(back.accuracy.points, r.accuracy.points);
        assert_eq!(back.metrics_options, r.metrics_options);
        let (a, b) = (back.accuracy.rmse.unwrap(), r.accuracy.rmse.unwrap());
        assert!((a - b).abs() <= 1e-15 * b);
    }

    #[test]
    fn a_mesh_sample_takes_its_faces_mean_vertex_uncertainty() {
        // Two triangles of a unit square sharing the diagonal 0–2, vertex values 1, 2, 6, 11:
        // every sample of face (0, 1, 2) gets 3 and of face (2, 3, 0) 6, the face means. A
        // barycentric or nearest-vertex assignment would spread over 1 … 11.
        let est = TriMesh {
            positions: vec![
                [0.0, 0.0, 0.0],
                [1.0, 0.0, 0.0],
                [1.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
            ],
            faces: vec![[0, 1, 2], [2, 3, 0]],
            uncertainty: Some(vec![1.0, 2.0, 6.0, 11.0]),
            ..Default::default()
        };
        let opts = EvalOptions {
            density_per_m2: 1e4,
            uncertainty_bins: 1,
            ..Default::default()
        };
        let r = evaluate(&est, &est, &opts).unwrap();
        let b = r.accuracy_by_uncertainty.unwrap();
        assert_eq!(b.bins.len(), 1);
        assert_eq!(b.points, r.est_points);
        // Face means: (1 + 2 + 6)/3 = 3 and (6 + 11 + 1)/3 = 6.
        assert_eq!(b.bins[0].uncertainty, [3.0, 6.0]);
        let two = EvalOptions {
            uncertainty_bins: 2,
            ..opts
        };
        let b = evaluate(&est, &est, &two)
            .unwrap()
            .accuracy_by_uncertainty
            .unwrap();
        assert_eq!(b.bins[0].uncertainty[0], 3.0);
        assert_eq!(b.bins[1].uncertainty[1], 6.0);
    }

    #[test]
    fn accuracy_by_uncertainty_separates_a_certain_and_an_uncertain_part() {
        // Ground truth: the plane z = 0 over [0, 2] × [0, 1]. Estimate: its left half 1 cm
        // off with vertex uncertainty 1, its right half 5 cm off with uncertainty 10.
        let gt = TriMesh {
            positions: vec![
                [0.0, 0.0, 0.0],
                [2.0, 0.0, 0.0],
                [2.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
            ],
            faces: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        };
        let mut est = plane(1.0, 0.01);
        let right = plane(1.0, 0.05);
        est.positions
            .extend(right.positions.iter().map(|p| [p[0] + 1.0, p[1], p[2]]));
        est.faces.extend([[4, 5, 6], [4, 6, 7]]);
        est.uncertainty = Some(vec![1.0, 1.0, 1.0, 1.0, 10.0, 10.0, 10.0, 10.0]);
        let opts = EvalOptions {
            density_per_m2: 1e5,
            uncertainty_bins: 2,
            ..Default::default()
        };
        let r = evaluate(&est, &gt, &opts).unwrap();
        let b = r.accuracy_by_uncertainty.as_ref().unwrap();
        assert_eq!(b.points, r.est_points);
        assert_eq!(b.excluded, 0);
        assert_eq!(b.bins.len(), 2);
        assert_eq!(b.bins[0].uncertainty, [1.0, 1.0]);
        assert_eq!(b.bins[1].uncertainty, [10.0, 10.0]);
        let (lo, hi) = (
            b.bins[0].accuracy.rmse.unwrap(),
            b.bins[1].accuracy.rmse.unwrap(),
        );
        assert!(
            (lo - 0.01).abs() < 1e-3 && (hi - 0.05).abs() < 1e-3,
            "{lo} {hi}"
        );
        assert!(b.spearman.unwrap() > 0.8, "{:?}", b.spearman);
        // The bins partition the whole estimate's accuracy.
        let n: usize = b.bins.iter().map(|x| x.accuracy.points).sum();
        assert_eq!(n, r.accuracy.points);
        // A cloud uses its points' own values; off, absent or mismatched → None.
        let cloud = TriMesh {
            faces: Vec::new(),
            ..est.clone()
        };
        let c = evaluate(&cloud, &gt, &opts).unwrap();
        let cb = c.accuracy_by_uncertainty.unwrap();
        assert_eq!(cb.points, 8);
        assert_eq!(cb.bins[0].accuracy.points, 4);
        let off = EvalOptions {
            uncertainty_bins: 0,
            ..opts.clone()
        };
        assert!(evaluate(&est, &gt, &off)
            .unwrap()
            .accuracy_by_uncertainty
            .is_none());
        let mut bad = est.clone();
        bad.uncertainty = Some(vec![1.0; 3]);
        assert!(evaluate(&bad, &gt, &opts)
            .unwrap()
            .accuracy_by_uncertainty
            .is_none());
        bad.uncertainty = None;
        assert!(evaluate(&bad, &gt, &opts)
            .unwrap()
            .accuracy_by_uncertainty
            .is_none());
        // The JSON carries it and reads back; a report without it reads as None.
        let json = serde_json::to_value(&r).unwrap();
        assert_eq!(
            json["accuracy_by_uncertainty"]["bins"]
                .as_array()
                .unwrap()
                .len(),
            2
        );
        let mut old = json.clone();
        old.as_object_mut()
            .unwrap()
            .remove("accuracy_by_uncertainty");
        let back: EvalReport = serde_json::from_value(old).unwrap();
        assert!(back.accuracy_by_uncertainty.is_none());
    }

    #[test]
    fn alignment_is_applied_and_density_is_in_gt_units() {
        // The estimate is the GT plane expressed in a frame scaled by 1/2 and rotated.
        let t = Sim3 {
            scale: 2.0,
            rotation: UnitQuaternion::from_scaled_axis(Vector3::new(0.2, 0.1, -0.4)),
            translation: Vector3::new(0.3, -0.2, 0.1),
        };
        let gt = plane(2.0, 0.0);
        let inv = t.inverse();
        let est = TriMesh {
            positions: gt
                .positions
                .iter()
                .map(|p| {
                    let q =
                        inv.transform_point(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                    [q[0] as f32, q[1] as f32, q[2] as f32]
                })
                .collect(),
            faces: gt.faces.clone(),
            ..Default::default()
        };
        let opts = EvalOptions {
            density_per_m2: 1e4,
            gt_from_est: t,
            ..Default::default()
        };
        let r = evaluate(&est, &gt, &opts).unwrap();
        // 4 m² in the GT frame at 10⁴/m² (1 m² in the estimate's own units).
        assert!((r.est_points as f64 - 4e4).abs() <= 1.0, "{}", r.est_points);
        assert!(r.accuracy.rmse.unwrap() < 0.01);
        assert_eq!(r.gt_from_est, (&t).into());
        // Without the alignment the scores are bad.
        let raw = evaluate(&est, &gt, &EvalOptions::default()).unwrap();
        assert!(raw.accuracy.rmse.unwrap() > 0.05 || raw.accuracy.beyond > 0);
    }

    /// The ICP tests' box room as an f32 mesh.
    fn room_mesh() -> TriMesh {
        let (pos, faces) = icp::tests::room();
        TriMesh {
            positions: pos
                .iter()
                .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
                .collect(),
            faces,
            ..Default::default()
        }
    }

    #[test]
    fn icp_refines_inside_evaluate() {
        let mesh = room_mesh();
        let off = Sim3 {
            scale: 1.0,
            rotation: UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 2f64.to_radians())),
            translation: Vector3::new(0.04, 0.0, -0.02),
        };
        let opts = EvalOptions {
            density_per_m2: 1000.0,
            gt_from_est: off,
            icp: Some(IcpOptions::default()),
            ..Default::default()
        };
        let r = evaluate(&mesh, &mesh, &opts).unwrap();
        let icp = r.icp.as_ref().unwrap();
        assert!(icp.converged);
        assert_eq!(icp.normals, "mesh");
        // Final transform ≈ identity.
        let m = r.gt_from_est.matrix;
        for (i, row) in m.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let e = if i == j { 1.0 } else { 0.0 };
                assert!((v - e).abs() < 1e-3, "{m:?}");
            }
        }
        let no_icp = evaluate(&mesh, &mesh, &EvalOptions { icp: None, ..opts }).unwrap();
        assert!(r.accuracy.rmse.unwrap() < no_icp.accuracy.rmse.unwrap());
    }

    /// A ground-truth cloud without normals: its PCA normals are estimated by the first ICP
    /// and reused by the next (a sweep's bounds), with results identical to estimating them
    /// each time; another neighbour count is estimated afresh.
    #[test]
    fn pca_normals_of_a_cloud_are_estimated_once() {
        let mesh = room_mesh();
        let opts = EvalOptions {
            density_per_m2: 2000.0,
            gt_from_est: Sim3 {
                scale: 1.0,
                rotation: UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.02)),
                translation: Vector3::new(0.03, 0.0, -0.01),
            },
            icp: Some(IcpOptions::default()),
            ..Default::default()
        };
        // The cloud: the room's samples, without normals.
        let cloud = TriMesh {
            positions: sample::sample_triangles(
                &sample::positions_f64(&mesh),
                &mesh.faces,
                2000.0,
                9,
            )
            .unwrap()
            .points
            .iter()
            .map(|p| [p[0] as f32, p[1] as f32, p[2] as f32])
            .collect(),
            ..Default::default()
        };
        let gt = PreparedGroundTruth::new(&cloud, &opts).unwrap();
        assert!(gt.pca_normals.get().is_none());
        let a = evaluate_against(&mesh, &gt, &opts).unwrap();
        let k = IcpOptions::default().normal_neighbours;
        assert_eq!(
            gt.pca_normals.get().map(|(kk, n)| (*kk, n.len())),
            Some((k, gt.len()))
        );
        let b = evaluate_against(&mesh, &gt, &opts).unwrap();
        let fresh = evaluate_against(
            &mesh,
            &PreparedGroundTruth::new(&cloud, &opts).unwrap(),
            &opts,
        )
        .unwrap();
        assert_eq!(a.report.icp.as_ref().unwrap().normals, "pca");
        for e in [&b, &fresh] {
            assert_eq!(e.report.gt_from_est.matrix, a.report.gt_from_est.matrix);
            assert_eq!(e.accuracy_distances, a.accuracy_distances);
        }
        let other = EvalOptions {
            icp: Some(IcpOptions {
                normal_neighbours: k + 5,
                ..IcpOptions::default()
            }),
            ..opts
        };
        let c = evaluate_against(&mesh, &gt, &other).unwrap();
        assert!(c.report.icp.as_ref().unwrap().converged);
        assert_eq!(
            gt.pca_normals.get().unwrap().0,
            k,
            "the first count stays kept"
        );
    }

    #[test]
    fn report_is_independent_of_thread_count() {
        let gt = room_mesh();
        // Estimate: the box lifted by 2 cm, so distances vary.
        let mut est = gt.clone();
        for p in est.positions.iter_mut().skip(12) {
            p[2] += 0.02;
        }
        let opts = EvalOptions {
            density_per_m2: 500.0,
            seed: 3,
            icp: Some(IcpOptions {
                max_iterations: 3,
                ..Default::default()
            }),
            ..Default::default()
        };
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool")
                .install(|| evaluate_detailed(&est, &gt, &opts).unwrap())
        };
        let (a, b) = (run(1), run(3));
        assert_eq!(a.report, b.report);
        assert_eq!(a.accuracy_distances, b.accuracy_distances);
        assert_eq!(a.completeness_distances, b.completeness_distances);
        let row = plot::SweepRow::from_report(0.1, &a.report);
        assert_eq!(row.acc_rmse, a.report.accuracy.rmse.unwrap());
        assert_eq!(row.points, a.est_points.len());
        // The error cloud has one coloured point per estimated point within the cap.
        let cloud = error_cloud(
            &a.est_points,
            &a.accuracy_distances,
            &ErrorCloudOptions::default(),
        )
        .unwrap();
        assert_eq!(cloud.len(), a.est_points.len() - a.report.accuracy.beyond);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let gt = plane(1.0, 0.0);
        let mut bad = plane(1.0, 0.0);
        bad.faces.push([0, 1, 7]);
        assert!(matches!(
            evaluate(&bad, &gt, &EvalOptions::default()),
            Err(EvalError::BadFace {
                face: 2,
                vertex: 7,
                ..
            })
        ));
        let mut nan = plane(1.0, 0.0);
        nan.positions[1][2] = f32::NAN;
        assert!(matches!(
            evaluate(&gt, &nan, &EvalOptions::default()),
            Err(EvalError::NonFinite { index: 1, .. })
        ));
        assert!(matches!(
            evaluate(&TriMesh::default(), &gt, &EvalOptions::default()),
            Err(EvalError::Empty { .. })
        ));
        let mut o = EvalOptions::default();
        o.metrics.tau = 0.0;
        assert!(evaluate(&gt, &gt, &o).is_err());
        let e = evaluate(&bad, &gt, &EvalOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("estimated mesh") && e.contains("face 2"), "{e}");
    }
}
