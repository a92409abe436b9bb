//! Rigid point-to-plane ICP (Chen & Medioni), Gauss-Newton on SE(3).
//!
//! Each iteration, with the current `target_from_source = T` and `p_i = T x_i`:
//! 1. correspondence: the nearest target point `q_i` within `max_correspondence_distance`
//!    (points without one are ignored), with the target normal `n_i`;
//! 2. residual `r_i = n_iᵀ (p_i − q_i)`; for the left perturbation
//!    `T ← Exp(ξ) T`, `ξ = [v, ω]` (translation, rotation; the crate's tangent order),
//!    `p_i ≈ p_i + ω × p_i + v`, so `∂r_i/∂ξ = [n_iᵀ, (p_i × n_i)ᵀ]`;
//! 3. solve `(Σ J_iᵀ J_i) ξ = −Σ J_iᵀ r_i` (Cholesky) and update `T ← Exp(ξ) T`;
//! 4. stop when `‖v‖ < convergence` (m) and `‖ω‖ < convergence` (rad).
//!
//! Target normals are taken from the ground-truth mesh when available, else estimated by
//! PCA of the `k` nearest neighbours ([`estimate_normals`]): the eigenvector of the smallest
//! eigenvalue of the neighbourhood covariance (sign irrelevant for point-to-plane).
//!
//! Sums are accumulated in fixed chunks collected in order, so results do not depend on the
//! number of threads.

use super::knn::{nearest_indices_in, KdTree};
use super::EvalError;
use crate::geom::Se3;
use nalgebra::{Matrix3, Matrix6, SymmetricEigen, Vector3, Vector6};
use rayon::prelude::*;

/// Points per partial sum (fixed for determinism).
const CHUNK: usize = 4096;

/// Minimum number of correspondences for a 6-DoF update.
pub const MIN_CORRESPONDENCES: usize = 6;

/// ICP parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IcpOptions {
    /// Maximum source-to-target distance of a correspondence (m, target frame).
    pub max_correspondence_distance: f64,
    /// Maximum number of Gauss-Newton updates.
    pub max_iterations: usize,
    /// Convergence threshold on the update: translation (m) and rotation angle (rad).
    pub convergence: f64,
    /// Neighbours used for PCA normals when the target has none.
    pub normal_neighbours: usize,
}

impl Default for IcpOptions {
    fn default() -> Self {
        IcpOptions {
            max_correspondence_distance: 0.1,
            max_iterations: 50,
            convergence: 1e-7,
            normal_neighbours: 10,
        }
    }
}

/// Outcome of [`icp_point_to_plane`].
#[derive(Clone, Debug, PartialEq)]
pub struct IcpResult {
    /// The refined rigid transform mapping source points into the target frame.
    pub target_from_source: Se3,
    /// Gauss-Newton updates performed.
    pub iterations: usize,
    /// Whether the update fell below the convergence threshold.
    pub converged: bool,
    /// RMSE of the point-to-point distances of the final correspondences (m).
    pub inlier_rmse: f64,
    /// Final correspondences / source points.
    pub fitness: f64,
    /// Final number of correspondences.
    pub inliers: usize,
}

fn v3(p: &[f64; 3]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

/// Unit normals by PCA of the `k` nearest neighbours (the point included) of each point,
/// in parallel. A point whose neighbourhood is degenerate gets the zero vector (it then
/// contributes no residual).
pub fn estimate_normals(tree: &KdTree, points: &[[f64; 3]], k: usize) -> Vec<[f64; 3]> {
    points
        .par_iter()
        .with_min_len(1024)
        .map(|p| {
            let nn = tree.k_nearest(p, k.max(3));
            let mut mean = Vector3::zeros();
            let mut pts = Vec::with_capacity(nn.len());
            for &(i, _) in &nn {
                if let Some(q) = points.get(i) {
                    pts.push(v3(q));
                    mean += v3(q);
                }
            }
            if pts.len() < 3 {
                return [0.0; 3];
            }
            mean /= pts.len() as f64;
            let mut c = Matrix3::zeros();
            for q in &pts {
                let d = q - mean;
                c += d * d.transpose();
            }
            let eig = SymmetricEigen::new(c);
            let mut best = 0;
            for j in 1..3 {
                if eig.eigenvalues[j] < eig.eigenvalues[best] {
                    best = j;
                }
            }
            let n = eig.eigenvectors.column(best).into_owned();
            let l = n.norm();
            if l > 0.0 && l.is_finite() {
                [n[0] / l, n[1] / l, n[2] / l]
            } else {
                [0.0; 3]
            }
        })
        .collect()
}

/// Point-to-plane ICP of `source` onto the points of `tree` (see the module documentation).
///
/// `target_normals[i]` is the unit normal of the target point of original index `i` in the
/// tree (the caller estimates them with [`estimate_normals`] or takes them from a mesh).
/// `init` is the starting `target_from_source`.
pub fn icp_point_to_plane(
    source: &[[f64; 3]],
    tree: &KdTree,
    target_normals: &[[f64; 3]],
    init: &Se3,
    opts: &IcpOptions,
) -> Result<IcpResult, EvalError> {
    let dmax = opts.max_correspondence_distance;
    if !(dmax.is_finite() && dmax > 0.0) {
        return Err(EvalError::InvalidOption {
            name: "ICP max correspondence distance",
            value: dmax,
            reason: "must be finite and > 0 (m)",
        });
    }
    if !(opts.convergence.is_finite() && opts.convergence >= 0.0) {
        return Err(EvalError::InvalidOption {
            name: "ICP convergence",
            value: opts.convergence,
            reason: "must be finite and ≥ 0",
        });
    }
    if target_normals.len() != tree.len() {
        return Err(EvalError::Mismatch {
            what: "ICP target normals vs target points",
            left: target_normals.len(),
            right: tree.len(),
        });
    }
    let mut t = *init;
    let mut iterations = 0;
    let mut converged = false;
    while iterations < opts.max_iterations {
        let moved = transform_all(&t, source);
        let hits = nearest_indices_in(tree, &moved, dmax);
        let partial: Vec<(Matrix6<f64>, Vector6<f64>, usize)> = moved
            .par_chunks(CHUNK)
            .zip(hits.par_chunks(CHUNK))
            .map(|(ps, hs)| {
                let mut h = Matrix6::zeros();
                let mut g = Vector6::zeros();
                let mut used = 0;
                for (p, hit) in ps.iter().zip(hs) {
                    let Some((j, _)) = hit else { continue };
                    let (Some(q), Some(n)) = (tree_point(tree, *j), target_normals.get(*j)) else {
                        continue;
                    };
                    let n = v3(n);
                    if n.norm_squared() == 0.0 {
                        continue;
                    }
                    let p = v3(p);
                    let r = n.dot(&(p - q));
                    let pn = p.cross(&n);
                    let jac = Vector6::new(n[0], n[1], n[2], pn[0], pn[1], pn[2]);
                    h += jac * jac.transpose();
                    g += jac * r;
                    used += 1;
                }
                (h, g, used)
            })
            .collect();
        let mut h = Matrix6::zeros();
        let mut g = Vector6::zeros();
        let mut used = 0;
        for (ph, pg, pu) in partial {
            h += ph;
            g += pg;
            used += pu;
        }
        if used < MIN_CORRESPONDENCES {
            return Err(EvalError::IcpDegenerate {
                iteration: iterations,
                reason: format!(
                    "{used} correspondences within {dmax} m (need {MIN_CORRESPONDENCES})"
                ),
            });
        }
        let xi = h
            .cholesky()
            .map(|c| -c.solve(&g))
            .ok_or_else(|| EvalError::IcpDegenerate {
                iteration: iterations,
                reason: "the point-to-plane normal equations are singular (the scene does \
                         not constrain all six degrees of freedom)"
                    .into(),
            })?;
        if !xi.iter().all(|x| x.is_finite()) {
            return Err(EvalError::IcpDegenerate {
                iteration: iterations,
                reason: "non-finite update".into(),
            });
        }
        t = Se3::exp(&xi).compose(&t);
        iterations += 1;
        let dv = Vector3::new(xi[0], xi[1], xi[2]).norm();
        let dw = Vector3::new(xi[3], xi[4], xi[5]).norm();
        if dv < opts.convergence && dw < opts.convergence {
            converged = true;
            break;
        }
    }
    // Final statistics at the returned transform.
    let moved = transform_all(&t, source);
    let hits = nearest_indices_in(tree, &moved, dmax);
    let mut sum = 0.0;
    let mut inliers = 0usize;
    for (_, d) in hits.iter().flatten() {
        sum += d * d;
        inliers += 1;
    }
    Ok(IcpResult {
        target_from_source: t,
        iterations,
        converged,
        inlier_rmse: if inliers > 0 {
            (sum / inliers as f64).sqrt()
        } else {
            f64::NAN
        },
        fitness: if source.is_empty() {
            0.0
        } else {
            inliers as f64 / source.len() as f64
        },
        inliers,
    })
}

fn tree_point(tree: &KdTree, index: usize) -> Option<Vector3<f64>> {
    tree.point(index).map(|p| v3(&p))
}

/// `T p` for every point, in parallel.
pub fn transform_all(t: &Se3, points: &[[f64; 3]]) -> Vec<[f64; 3]> {
    let r = t.rotation_matrix();
    let tr = t.translation;
    points
        .par_iter()
        .with_min_len(4096)
        .map(|p| {
            let q = r * v3(p) + tr;
            [q[0], q[1], q[2]]
        })
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::eval::sample::{face_normal, sample_triangles};
    use nalgebra::UnitQuaternion;

    /// A room corner: floor z = 0 (4 × 4 m), walls x = 0 and y = 0 (4 m × 3 m), and a
    /// 0.6 m box standing on the floor at (1.5..2.1, 1.0..1.6). Returned as f64 positions
    /// and faces.
    pub(crate) fn room() -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let mut pos = Vec::new();
        let mut faces = Vec::new();
        let mut quad = |a: [f64; 3], b: [f64; 3], c: [f64; 3], d: [f64; 3]| {
            let i = pos.len() as u32;
            pos.extend([a, b, c, d]);
            faces.push([i, i + 1, i + 2]);
            faces.push([i, i + 2, i + 3]);
        };
        quad(
            [0.0, 0.0, 0.0],
            [4.0, 0.0, 0.0],
            [4.0, 4.0, 0.0],
            [0.0, 4.0, 0.0],
        );
        quad(
            [0.0, 0.0, 0.0],
            [0.0, 4.0, 0.0],
            [0.0, 4.0, 3.0],
            [0.0, 0.0, 3.0],
        );
        quad(
            [0.0, 0.0, 0.0],
            [0.0, 0.0, 3.0],
            [4.0, 0.0, 3.0],
            [4.0, 0.0, 0.0],
        );
        let (x0, x1, y0, y1, h) = (1.5, 2.1, 1.0, 1.6, 0.6);
        quad([x0, y0, h], [x1, y0, h], [x1, y1, h], [x0, y1, h]);
        quad([x0, y0, 0.0], [x1, y0, 0.0], [x1, y0, h], [x0, y0, h]);
        quad([x1, y0, 0.0], [x1, y1, 0.0], [x1, y1, h], [x1, y0, h]);
        quad([x1, y1, 0.0], [x0, y1, 0.0], [x0, y1, h], [x1, y1, h]);
        quad([x0, y1, 0.0], [x0, y0, 0.0], [x0, y0, h], [x0, y1, h]);
        (pos, faces)
    }

    fn offset() -> Se3 {
        // 5 cm translation, 3° rotation about a tilted axis.
        let axis = Vector3::new(0.3, -0.5, 0.8).normalize();
        Se3::new(
            UnitQuaternion::from_scaled_axis(axis * 3f64.to_radians()),
            Vector3::new(0.03, -0.03, 0.0283),
        )
    }

    fn run(mesh_normals: bool) -> (IcpResult, Se3) {
        let (pos, faces) = room();
        let target = sample_triangles(&pos, &faces, 2000.0, 1).unwrap();
        let source = sample_triangles(&pos, &faces, 1000.0, 2).unwrap();
        let tree = KdTree::new(&target.points);
        let normals: Vec<[f64; 3]> = if mesh_normals {
            target
                .faces
                .iter()
                .map(|&f| face_normal(&pos, &faces[f as usize]))
                .collect()
        } else {
            estimate_normals(&tree, &target.points, 10)
        };
        // Source in a frame displaced by the offset: x_src = offset⁻¹ x_true.
        let off = offset();
        let src = transform_all(&off.inverse(), &source.points);
        let r = icp_point_to_plane(
            &src,
            &tree,
            &normals,
            &Se3::identity(),
            &IcpOptions::default(),
        )
        .unwrap();
        (r, off)
    }

    fn check(r: &IcpResult, off: &Se3) {
        let err = r.target_from_source.compose(&off.inverse()).inverse();
        let dt = err.translation.norm();
        let da = err.rotation.angle().to_degrees();
        // The recovered transform should be `off`: error within 1 mm / 0.05°.
        assert!(dt < 1e-3, "translation error {dt} m");
        assert!(da < 0.05, "rotation error {da}°");
        assert!(r.converged, "{r:?}");
        assert!(r.iterations >= 2 && r.iterations < 50);
        assert!(r.fitness > 0.99, "{r:?}");
        // Sample spacing at 2000/m² is ~2.2 cm; NN distances are a fraction of it.
        assert!(r.inlier_rmse < 0.02, "{r:?}");
    }

    #[test]
    fn recovers_offset_with_mesh_normals() {
        let (r, off) = run(true);
        check(&r, &off);
    }

    #[test]
    fn recovers_offset_with_pca_normals() {
        let (r, off) = run(false);
        check(&r, &off);
    }

    #[test]
    fn pca_normals_of_a_plane() {
        let (pos, faces) = room();
        let s = sample_triangles(&pos, &faces[..2], 500.0, 3).unwrap();
        let tree = KdTree::new(&s.points);
        let n = estimate_normals(&tree, &s.points, 8);
        assert!(n.iter().all(|n| (n[2].abs() - 1.0).abs() < 1e-9));
    }

    #[test]
    fn single_plane_is_degenerate() {
        let (pos, faces) = room();
        let s = sample_triangles(&pos, &faces[..2], 500.0, 3).unwrap();
        let tree = KdTree::new(&s.points);
        let normals = vec![[0.0, 0.0, 1.0]; s.points.len()];
        let r = icp_point_to_plane(
            &s.points,
            &tree,
            &normals,
            &Se3::identity(),
            &IcpOptions::default(),
        );
        assert!(matches!(r, Err(EvalError::IcpDegenerate { .. })), "{r:?}");
        let far = transform_all(
            &Se3::new(UnitQuaternion::identity(), Vector3::new(0.0, 0.0, 5.0)),
            &s.points,
        );
        assert!(matches!(
            icp_point_to_plane(
                &far,
                &tree,
                &normals,
                &Se3::identity(),
                &IcpOptions::default()
            ),
            Err(EvalError::IcpDegenerate { iteration: 0, .. })
        ));
    }
}
