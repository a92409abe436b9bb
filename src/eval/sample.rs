//! Area-uniform sampling of triangle meshes.
//!
//! Counts: with the face areas `a_k` (m²) and the density `ρ` (points/m²), let
//! `C_k = ρ · Σ_{j≤k} a_j` (sequential prefix sum, `C_{−1} = 0`) and one offset
//! `u ~ U[0, 1)` drawn from the seed. Face `k` receives
//! `n_k = ⌊C_k + u⌋ − ⌊C_{k−1} + u⌋` points (systematic sampling): each face gets
//! `⌊ρ a_k⌋` or `⌈ρ a_k⌉` points, the expectation is exactly `ρ a_k`, and the total is
//! `⌊ρ A + u⌋`.
//!
//! Positions: for two uniforms `r₁, r₂` (folded to `1 − r₁, 1 − r₂` when `r₁ + r₂ > 1`),
//! `p = a + r₁ (b − a) + r₂ (c − a)`, uniform on the triangle `(a, b, c)`.
//!
//! Randomness: `ChaCha8Rng::seed_from_u64(seed)`; stream 0 gives `u`; the faces are cut
//! into fixed chunks of [`FACE_CHUNK`] faces and chunk `c` uses stream `c + 1`, so the
//! output is identical for any number of threads.

use super::EvalError;
use crate::mesh::TriMesh;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Faces per random stream (fixed so that results do not depend on threads).
pub const FACE_CHUNK: usize = 4096;

/// Upper bound on the number of samples one call may produce. The memory they need (an
/// evaluation holds about 90 bytes per sample, [`crate::eval::memory`]) is checked against a
/// budget by the caller before sampling; this bound holds whatever the budget.
pub const MAX_SAMPLES: u64 = 200_000_000;

/// Bytes per sample that [`sample_triangles`] allocates: the point and its face index, written
/// in place (besides 8 bytes a face for the counts).
pub const SAMPLING_PEAK_BYTES: u64 =
    (std::mem::size_of::<[f64; 3]>() + std::mem::size_of::<u32>()) as u64;

/// Points sampled on a mesh, with the face each point lies on.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Samples {
    /// Sample positions, in the mesh's frame and units.
    pub points: Vec<[f64; 3]>,
    /// Index of the face each point was drawn on (into the faces passed in).
    pub faces: Vec<u32>,
}

fn sub(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn norm(a: &[f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

/// The corners of face `f`, or `None` when an index is out of range.
fn corners(positions: &[[f64; 3]], f: &[u32; 3]) -> Option<[[f64; 3]; 3]> {
    Some([
        *positions.get(f[0] as usize)?,
        *positions.get(f[1] as usize)?,
        *positions.get(f[2] as usize)?,
    ])
}

/// Area of face `f` (m² for positions in metres); 0 for out-of-range indices or
/// non-finite corners.
pub fn face_area(positions: &[[f64; 3]], f: &[u32; 3]) -> f64 {
    match corners(positions, f) {
        Some([a, b, c]) => {
            let area = 0.5 * norm(&cross(&sub(&b, &a), &sub(&c, &a)));
            if area.is_finite() {
                area
            } else {
                0.0
            }
        }
        None => 0.0,
    }
}

/// Unit normal of face `f` (right-handed, `(b − a) × (c − a)`), zero when degenerate.
pub fn face_normal(positions: &[[f64; 3]], f: &[u32; 3]) -> [f64; 3] {
    match corners(positions, f) {
        Some([a, b, c]) => {
            let n = cross(&sub(&b, &a), &sub(&c, &a));
            let l = norm(&n);
            if l > 0.0 && l.is_finite() {
                [n[0] / l, n[1] / l, n[2] / l]
            } else {
                [0.0; 3]
            }
        }
        None => [0.0; 3],
    }
}

/// Samples the triangles `faces` over `positions` (f64, any frame; the density is per
/// unit area of that frame) as described in the module documentation. Faces with
/// out-of-range indices or non-finite corners get no point.
pub fn sample_triangles(
    positions: &[[f64; 3]],
    faces: &[[u32; 3]],
    density_per_m2: f64,
    seed: u64,
) -> Result<Samples, EvalError> {
    if !(density_per_m2.is_finite() && density_per_m2 > 0.0) {
        return Err(EvalError::InvalidOption {
            name: "density",
            value: density_per_m2,
            reason: "must be a finite number of points per m² > 0",
        });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let u: f64 = rng.random();
    // Sequential prefix sum: deterministic.
    let mut counts = Vec::with_capacity(faces.len());
    let mut cum = 0.0f64;
    let mut prev = (cum + u).floor();
    for f in faces {
        cum += density_per_m2 * face_area(positions, f);
        let next = (cum + u).floor();
        counts.push((next - prev) as u64);
        prev = next;
    }
    let total = prev as u64;
    if !cum.is_finite() || total > MAX_SAMPLES {
        return Err(EvalError::TooManySamples {
            expected: cum,
            limit: MAX_SAMPLES,
        });
    }
    // Every chunk writes its samples straight into its own slice of the output (the counts
    // give each chunk's offset): no per-chunk vectors to copy, so the output is the only
    // allocation proportional to the samples. A face whose corners are out of range or not
    // finite has area 0, hence no sample.
    let total = usize::try_from(total).map_err(|_| EvalError::TooManySamples {
        expected: cum,
        limit: MAX_SAMPLES,
    })?;
    let mut out = Samples {
        points: vec![[0.0; 3]; total],
        faces: vec![0; total],
    };
    let mut jobs = Vec::with_capacity(faces.len().div_ceil(FACE_CHUNK));
    let (mut pts_rest, mut ids_rest) = (&mut out.points[..], &mut out.faces[..]);
    for (c, (fs, ns)) in faces
        .chunks(FACE_CHUNK)
        .zip(counts.chunks(FACE_CHUNK))
        .enumerate()
    {
        let n = ns.iter().sum::<u64>() as usize;
        let (pts, p_rest) = std::mem::take(&mut pts_rest).split_at_mut(n);
        let (ids, i_rest) = std::mem::take(&mut ids_rest).split_at_mut(n);
        pts_rest = p_rest;
        ids_rest = i_rest;
        jobs.push((c, fs, ns, pts, ids));
    }
    jobs.into_par_iter().for_each(|(c, fs, ns, pts, ids)| {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(c as u64 + 1);
        let mut slots = pts.iter_mut().zip(ids.iter_mut());
        for (k, (f, &nk)) in fs.iter().zip(ns).enumerate() {
            if nk == 0 {
                continue;
            }
            let Some([a, b, cc]) = corners(positions, f) else {
                continue;
            };
            let e1 = sub(&b, &a);
            let e2 = sub(&cc, &a);
            let face = (c * FACE_CHUNK + k) as u32;
            for _ in 0..nk {
                let mut r1: f64 = rng.random();
                let mut r2: f64 = rng.random();
                if r1 + r2 > 1.0 {
                    r1 = 1.0 - r1;
                    r2 = 1.0 - r2;
                }
                if let Some((p, id)) = slots.next() {
                    *p = [
                        a[0] + r1 * e1[0] + r2 * e2[0],
                        a[1] + r1 * e1[1] + r2 * e2[1],
                        a[2] + r1 * e1[2] + r2 * e2[2],
                    ];
                    *id = face;
                }
            }
        }
    });
    Ok(out)
}

/// Total area of the faces of `mesh` (its frame's units squared), as [`sample_triangles`]
/// sums it for the f64 positions, without copying them; faces with out-of-range indices or
/// non-finite corners count 0.
pub fn mesh_area(mesh: &TriMesh) -> f64 {
    let p = |v: u32| {
        mesh.positions
            .get(v as usize)
            .map(|q| [q[0] as f64, q[1] as f64, q[2] as f64])
    };
    mesh.faces
        .iter()
        .map(|f| match (p(f[0]), p(f[1]), p(f[2])) {
            (Some(a), Some(b), Some(c)) => face_area(&[a, b, c], &[0, 1, 2]),
            _ => 0.0,
        })
        .sum()
}

/// Positions of a mesh as f64.
pub fn positions_f64(mesh: &TriMesh) -> Vec<[f64; 3]> {
    mesh.positions
        .iter()
        .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
        .collect()
}

/// Samples `mesh` uniformly by area at `density_per_m2` points per unit area of the mesh's
/// frame (points/m² for a mesh in metres), with the given seed. See the module
/// documentation for the exact scheme. A mesh without faces yields no point (use
/// [`points_of`] to take a cloud as is).
pub fn sample_mesh(
    mesh: &TriMesh,
    density_per_m2: f64,
    seed: u64,
) -> Result<Vec<[f64; 3]>, EvalError> {
    Ok(sample_triangles(&positions_f64(mesh), &mesh.faces, density_per_m2, seed)?.points)
}

/// The points to evaluate: the vertices of a cloud (no faces), used as is, or area-uniform
/// samples of a mesh ([`sample_mesh`]).
pub fn points_of(
    mesh: &TriMesh,
    density_per_m2: f64,
    seed: u64,
) -> Result<Vec<[f64; 3]>, EvalError> {
    if mesh.faces.is_empty() {
        Ok(positions_f64(mesh))
    } else {
        sample_mesh(mesh, density_per_m2, seed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2 m × 1 m rectangle in z = 0 (two triangles) and a 1 m² triangle at z = 1
    /// (a right triangle with legs √2).
    fn mesh() -> TriMesh {
        let s = 2f32.sqrt();
        TriMesh {
            positions: vec![
                [0.0, 0.0, 0.0],
                [2.0, 0.0, 0.0],
                [2.0, 1.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, 0.0, 1.0],
                [s, 0.0, 1.0],
                [0.0, s, 1.0],
            ],
            faces: vec![[0, 1, 2], [0, 2, 3], [4, 5, 6]],
            ..Default::default()
        }
    }

    #[test]
    fn counts_follow_area_and_points_lie_on_faces() {
        let m = mesh();
        let pos = positions_f64(&m);
        let s = sample_triangles(&pos, &m.faces, 1000.5, 42).unwrap();
        // Total area 3 m² → ⌊3001.5 + u⌋ ∈ {3001, 3002}.
        assert!(s.points.len() == 3001 || s.points.len() == 3002);
        let per_face: Vec<usize> = (0..3)
            .map(|k| s.faces.iter().filter(|&&f| f == k).count())
            .collect();
        // Each face gets ⌊ρa⌋ or ⌈ρa⌉ with ρa = 1000.5 (faces 0, 1, 2 have 1 m² each).
        for n in per_face {
            assert!(n == 1000 || n == 1001, "{n}");
        }
        for (p, &f) in s.points.iter().zip(&s.faces) {
            if f < 2 {
                assert_eq!(p[2], 0.0);
                assert!((0.0..=2.0).contains(&p[0]) && (0.0..=1.0).contains(&p[1]));
                // Face 0 is below the diagonal y = x/2, face 1 above.
                if f == 0 {
                    assert!(p[1] <= p[0] / 2.0 + 1e-12);
                } else {
                    assert!(p[1] >= p[0] / 2.0 - 1e-12);
                }
            } else {
                assert!((p[2] - 1.0).abs() < 1e-7);
                assert!(p[0] >= 0.0 && p[1] >= 0.0 && p[0] + p[1] <= 2f64.sqrt() + 1e-7);
            }
        }
    }

    #[test]
    fn uniform_within_a_face() {
        // Quadrant counts on the unit square's two triangles: area-uniform means ≈ 1/4 each.
        let m = TriMesh::test_square(1.0);
        let pts = sample_mesh(&m, 40_000.0, 1).unwrap();
        assert_eq!(pts.len(), 40_000);
        let mut q = [0usize; 4];
        for p in &pts {
            q[(p[0] > 0.5) as usize + 2 * (p[1] > 0.5) as usize] += 1;
        }
        // Binomial σ ≈ √(40000·0.25·0.75) ≈ 87; 5σ band.
        for c in q {
            assert!((c as i64 - 10_000).abs() < 435, "{q:?}");
        }
        let mean_x = pts.iter().map(|p| p[0]).sum::<f64>() / pts.len() as f64;
        assert!((mean_x - 0.5).abs() < 0.01);
    }

    #[test]
    fn deterministic_and_seed_dependent() {
        // Many faces so that several chunks (streams) are used.
        let n = 100usize;
        let mut positions = Vec::new();
        let mut faces = Vec::new();
        for i in 0..n {
            for j in 0..n {
                let b = positions.len() as u32;
                let (x, y) = (i as f32 * 0.01, j as f32 * 0.01);
                positions.extend([[x, y, 0.0], [x + 0.01, y, 0.0], [x, y + 0.01, 0.0]]);
                faces.push([b, b + 1, b + 2]);
            }
        }
        let m = TriMesh {
            positions,
            faces,
            ..Default::default()
        };
        assert!(m.faces.len() > 2 * FACE_CHUNK);
        let run = |threads: usize, seed: u64| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool")
                .install(|| sample_mesh(&m, 1e5, seed).unwrap())
        };
        let a = run(1, 5);
        assert_eq!(a, run(4, 5));
        assert_ne!(a, run(1, 6));
        // 10⁴ faces of 5·10⁻⁵ m² (f32 corners) at 10⁵ /m²: ≈ 5 points each.
        assert!((49_990..=50_010).contains(&a.len()), "{}", a.len());
    }

    #[test]
    fn cloud_is_used_as_is_and_bad_input_is_handled() {
        let cloud = TriMesh {
            positions: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
            ..Default::default()
        };
        assert_eq!(
            points_of(&cloud, 1e4, 0).unwrap(),
            vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]
        );
        let mut m = mesh();
        m.faces.push([0, 1, 99]); // out of range: no points, no panic
        let s = sample_triangles(&positions_f64(&m), &m.faces, 100.0, 0).unwrap();
        assert!(s.faces.iter().all(|&f| f < 3));
        assert!(sample_mesh(&m, 0.0, 0).is_err());
        assert!(sample_mesh(&m, f64::NAN, 0).is_err());
        assert!(matches!(
            sample_mesh(&m, 1e12, 0),
            Err(EvalError::TooManySamples { .. })
        ));
    }
}
