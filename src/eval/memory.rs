//! The memory an evaluation needs, estimated from the point counts before anything is
//! sampled, so that a mesh whose area × density asks for more than the machine holds is
//! refused up front instead of being sampled until memory runs out.
//!
//! The sizes come from the data structures of [`super::evaluate_against`] and
//! [`super::PreparedGroundTruth::new`], stage by stage; what lives through a stage is added,
//! and the estimate is the largest stage. `n_g`, `n_e`: ground-truth and estimated points (a
//! mesh's samples, `⌊ρ·A⌋ + 1` at most, or a cloud's vertices); `V`: vertices, `F`: faces;
//! `T(n)`: a kd-tree over `n` points ([`KdTree::bytes_for`], about 41 bytes a point).
//!
//! * **inputs**: the two meshes as read (positions, attributes, faces);
//! * **ground truth**, kept throughout: its points (24 B) and, for a mesh or a cloud with
//!   normals, their normals (24 B) and `T(n_g)`; PCA normals (24 B) when ICP needs them. While
//!   it is prepared, a mesh's vertices as f64 (24 B · V) and the sampler's output (28 B a
//!   sample: the point and its face, written in place; 8 B a face for the counts);
//! * **estimate**, on top of the ground truth: its vertices as f64 (a mesh), then the largest
//!   of: sampling (28 B a sample, and its faces' mean uncertainty); ICP (points, moved points and their correspondences: 72 B);
//!   the distances (points, accuracy distances and `T(n_e)`: 73 B, plus the completeness
//!   distances, 8 B · n_g); the statistics (a copy of one direction's distances, or with the
//!   accuracy by uncertainty 48 B a point for its order, pairs and ranks); the error cloud
//!   (19 B a point). A per-sample uncertainty adds 8 B a point throughout.
//!
//! A mesh estimate scored against a cloud thus needs about 73 bytes a sample (88 with an
//! uncertainty), a mesh ground truth about 89 bytes a sample kept. The measured peak resident
//! memory is compared with the estimate in `docs/evaluation.md`.

use std::mem::size_of;

use super::knn::KdTree;
use super::sample::SAMPLING_PEAK_BYTES;
use crate::mesh::TriMesh;

const POINT: u64 = size_of::<[f64; 3]>() as u64;
const DIST: u64 = size_of::<f64>() as u64;
const FACE_ID: u64 = size_of::<u32>() as u64;
/// The sampler's count per face.
const COUNT: u64 = size_of::<u64>() as u64;
/// One ICP correspondence (`nearest_indices_in`).
const HIT: u64 = size_of::<Option<(usize, f64)>>() as u64;
/// Accuracy by uncertainty: the order (usize), the (uncertainty, distance) pairs, both rank
/// vectors and one sort index of `ranks`.
const BY_UNCERTAINTY: u64 =
    (2 * size_of::<usize>() + 2 * size_of::<f64>() + 2 * size_of::<f64>()) as u64;
/// One point of the error cloud: f32 position, RGB colour, f32 distance.
const ERROR_CLOUD: u64 = (size_of::<[f32; 3]>() + size_of::<[u8; 3]>() + size_of::<f32>()) as u64;

/// What the estimate needs to know of one input.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct InputSize {
    /// Vertices.
    pub vertices: u64,
    /// Triangles (0 for a cloud).
    pub faces: u64,
    /// Points evaluated: a mesh's samples (at most `⌊ρ·A⌋ + 1`), a cloud's vertices.
    pub points: u64,
    /// Heap bytes of the mesh as read ([`mesh_bytes`]).
    pub mesh_bytes: u64,
    /// A normal is kept per point (ground truth: a mesh, or a cloud with normals).
    pub normals: bool,
    /// An uncertainty is carried per point (estimate: `--uncertainty-bins` > 0 and a
    /// per-vertex `uncertainty`).
    pub uncertainty: bool,
}

impl InputSize {
    /// The sizes of `mesh` whose points are `points` (see [`sample_count`]).
    pub fn of(mesh: &TriMesh, points: u64) -> InputSize {
        InputSize {
            vertices: mesh.positions.len() as u64,
            faces: mesh.faces.len() as u64,
            points,
            mesh_bytes: mesh_bytes(mesh),
            normals: !mesh.faces.is_empty()
                || mesh
                    .normals
                    .as_ref()
                    .is_some_and(|n| n.len() == mesh.positions.len()),
            uncertainty: false,
        }
    }

    fn sampled(&self) -> bool {
        self.faces > 0
    }
}

/// Heap bytes of a mesh: its positions, normals, colours, uncertainties and faces.
pub fn mesh_bytes(m: &TriMesh) -> u64 {
    let n = |len: usize, size: usize| (len as u64).saturating_mul(size as u64);
    n(m.positions.len(), size_of::<[f32; 3]>())
        .saturating_add(
            m.normals
                .as_ref()
                .map_or(0, |v| n(v.len(), size_of::<[f32; 3]>())),
        )
        .saturating_add(
            m.colors
                .as_ref()
                .map_or(0, |v| n(v.len(), size_of::<[u8; 3]>())),
        )
        .saturating_add(
            m.uncertainty
                .as_ref()
                .map_or(0, |v| n(v.len(), size_of::<f32>())),
        )
        .saturating_add(n(m.faces.len(), size_of::<[u32; 3]>()))
}

/// The number of points `mesh` gives at `density` per unit area of a frame in which its
/// areas are multiplied by `area_scale` (`s²` of the alignment): `⌊ρ·A⌋ + 1`, an upper bound
/// of the sampler's `⌊ρ·A + u⌋` (saturating; `u64::MAX` for a non-finite area); a cloud's
/// vertex count.
pub fn sample_count(mesh: &TriMesh, area_scale: f64, density: f64) -> u64 {
    if mesh.faces.is_empty() {
        return mesh.positions.len() as u64;
    }
    let expected = density * area_scale * super::sample::mesh_area(mesh);
    if expected.is_finite() && expected >= 0.0 {
        // `as` saturates at u64::MAX.
        (expected.floor() as u64).saturating_add(1)
    } else {
        u64::MAX
    }
}

/// An itemised estimate, in bytes (module documentation).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct EvalMemory {
    /// The two meshes as read.
    pub inputs: u64,
    /// The prepared ground truth, kept throughout (points, normals, kd-tree).
    pub ground_truth: u64,
    /// The estimate's largest stage, on top of the ground truth.
    pub estimate: u64,
    /// The peak: `inputs + max(ground-truth preparation, ground_truth + estimate)`.
    pub total: u64,
}

/// Saturating `a · b` for byte counts.
fn mul(a: u64, b: u64) -> u64 {
    a.saturating_mul(b)
}

/// Saturating sum.
fn sum(v: &[u64]) -> u64 {
    v.iter().fold(0u64, |a, &b| a.saturating_add(b))
}

/// The memory that scoring `est` against `gt` needs (module documentation); `icp`: ICP runs.
pub fn estimate(est: &InputSize, gt: &InputSize, icp: bool) -> EvalMemory {
    let (ng, ne) = (gt.points, est.points);
    // Ground truth.
    let gt_normals = if gt.normals { mul(POINT, ng) } else { 0 };
    let pca = if icp && !gt.normals {
        mul(POINT, ng)
    } else {
        0
    };
    let gt_kept = sum(&[mul(POINT, ng), gt_normals, KdTree::bytes_for(ng), pca]);
    let gt_peak = if gt.sampled() {
        let vertices = mul(POINT, gt.vertices);
        let sampling = mul(SAMPLING_PEAK_BYTES, ng).saturating_add(mul(COUNT, gt.faces));
        let tree = sum(&[mul(POINT, ng), gt_normals, KdTree::bytes_for(ng)]);
        vertices.saturating_add(sampling.max(tree))
    } else {
        gt_kept
    };
    // Estimate.
    let u = if est.uncertainty { DIST } else { 0 };
    let vertices = if est.sampled() {
        mul(POINT, est.vertices)
    } else {
        0
    };
    let sampling = if est.sampled() {
        let during = sum(&[mul(SAMPLING_PEAK_BYTES, ne), mul(COUNT, est.faces)]);
        let after = sum(&[
            mul(POINT + FACE_ID + u, ne),
            mul(u, est.faces), // each face's mean uncertainty
        ]);
        during.max(after)
    } else {
        0
    };
    let base = mul(POINT + u, ne);
    let icp_stage = if icp {
        base.saturating_add(mul(POINT + HIT.max(POINT), ne))
    } else {
        0
    };
    let distances = sum(&[base, mul(DIST, ne), KdTree::bytes_for(ne), mul(DIST, ng)]);
    let by_u = if est.uncertainty {
        mul(BY_UNCERTAINTY, ne)
    } else {
        0
    };
    let statistics = sum(&[
        base,
        mul(DIST, ne),
        mul(DIST, ng),
        mul(DIST, ne.max(ng)).max(by_u),
    ]);
    let output = sum(&[mul(POINT + DIST + ERROR_CLOUD, ne), mul(DIST, ng)]);
    let est_peak = vertices.saturating_add(
        [sampling, icp_stage, distances, statistics, output]
            .into_iter()
            .max()
            .unwrap_or(0),
    );
    let inputs = est.mesh_bytes.saturating_add(gt.mesh_bytes);
    EvalMemory {
        inputs,
        ground_truth: gt_kept,
        estimate: est_peak,
        total: inputs.saturating_add(gt_peak.max(gt_kept.saturating_add(est_peak))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::mesh::TriMesh;

    #[test]
    fn sample_counts_bound_the_sampler_and_follow_the_scale() {
        let m = TriMesh::test_square(2.0);
        // 4 m² at 1000 /m²: the sampler gives ⌊4000 + u⌋ = 4000 points, the bound 4001.
        assert_eq!(sample_count(&m, 1.0, 1000.0), 4001);
        let pts = super::super::sample::sample_mesh(&m, 1000.0, 3).unwrap();
        assert!(pts.len() as u64 <= sample_count(&m, 1.0, 1000.0));
        // An alignment of scale 0.5 quarters the area.
        assert_eq!(sample_count(&m, 0.25, 1000.0), 1001);
        let cloud = TriMesh {
            positions: vec![[0.0; 3]; 7],
            ..Default::default()
        };
        assert_eq!(sample_count(&cloud, 1.0, 1e9), 7);
        assert_eq!(
            sample_count(&TriMesh::test_square(f32::MAX), 1.0, 1e30),
            u64::MAX
        );
    }

    #[test]
    fn per_sample_bytes_match_the_structures() {
        // The constants are the sizes of the vectors' elements on this target.
        assert_eq!((POINT, DIST, FACE_ID, HIT), (24, 8, 4, 24));
        assert_eq!(SAMPLING_PEAK_BYTES, 28);
        let n = 1_000_000u64;
        let tree = KdTree::bytes_for(n);
        assert!((40 * n..42 * n).contains(&tree), "{tree}");
        // A mesh estimate of n samples against a small cloud: the distance stage dominates
        // (points 24 + distances 8 + tree ≈ 40.6 bytes a sample).
        let est = InputSize::of(&TriMesh::test_square(1.0), n);
        let gt = InputSize::of(
            &TriMesh {
                positions: vec![[0.0; 3]; 1000],
                ..Default::default()
            },
            1000,
        );
        let m = estimate(&est, &gt, false);
        let per = (m.total - m.inputs - m.ground_truth) as f64 / n as f64;
        assert!((72.0..74.0).contains(&per), "{per}");
        // An uncertainty per sample: its 8 bytes, and the statistics' 48 become the peak.
        let with_u = InputSize {
            uncertainty: true,
            ..est
        };
        let mu = estimate(&with_u, &gt, false);
        let per_u = (mu.total - mu.inputs - mu.ground_truth) as f64 / n as f64;
        assert!((87.0..90.0).contains(&per_u), "{per_u}");
        // A mesh ground truth keeps points, normals and its tree: ≈ 89 bytes a sample.
        let gt_mesh = InputSize::of(&TriMesh::test_square(1.0), n);
        let tiny = InputSize::of(&TriMesh::test_square(1.0), 1);
        let g = estimate(&tiny, &gt_mesh, false);
        let per_g = g.ground_truth as f64 / n as f64;
        assert!((88.0..90.0).contains(&per_g), "{per_g}");
        // Saturates instead of overflowing.
        let huge = InputSize::of(&TriMesh::test_square(1.0), u64::MAX);
        assert_eq!(estimate(&huge, &gt, true).total, u64::MAX);
    }
}
