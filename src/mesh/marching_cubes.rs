//! Marching cubes over a sparse [`Volume`], with vertices owned by voxel edges.
//!
//! **Cubes.** Every voxel `g` of every block is the lower corner of the cube with corners
//! `g + {0,1}³` (corners in the +x/+y/+z neighbour blocks are looked up in the hash map). A cube
//! is meshed only if all 8 corners are allocated, observed (`W > 0`) and pass the
//! [`MeshBound`]. The case index has bit `i` set when corner `i` has `sdf < 0`; the triangles
//! come from `mesh::tables` (private; see `docs/fusion.md`).
//!
//! **Vertices.** A vertex lies on a voxel edge and is keyed by (global voxel index of the
//! edge's lower endpoint, axis), so cubes in different blocks share it: the mesh is welded,
//! without duplicates or cracks. On the edge from `g₀` (SDF `D₀`) to `g₁ = g₀ + e_a` (`D₁`),
//! `t = D₀ / (D₀ − D₁)` and:
//!
//! ```text
//! position    = (g₀ + t e_a) · s                          (world frame, export units)
//! normal      = normalise(lerp(∇D(g₀), ∇D(g₁), t))        (∇ by central differences over
//!               observed neighbours, one-sided at the observed region's border)
//! colour      = lerp(C₀, C₁, t), rounded to u8
//! uncertainty = lerp(q₀, q₁, t), q = the bound's quantity: 1/W for MaxUncertainty,
//!               √Q / W / s (voxel units) for MaxStd
//! ```
//!
//! Normals point towards positive SDF (free space, in front of the surface) and triangles are
//! counter-clockwise seen from that side.
//!
//! **Order.** Blocks are visited sorted by coordinate, cubes in `z, y, x` order inside a block,
//! triangles in table order; a vertex gets its index at its first use. The output is
//! therefore deterministic, independent of the thread count and of the block storage order
//! (so a volume re-loaded from `volume.safetensors` gives the same mesh).

// `!(x > 0.0)` is used on purpose: it also rejects NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use super::tables::{corner_offset, edge_axis, tables, EDGES};
use super::TriMesh;
use crate::tsdf::{inv_weight, std_voxels, Block, Volume, BLOCK};
use rayon::prelude::*;
use rustc_hash::FxHashMap;
use std::cell::Cell;

/// Which voxels may be meshed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum MeshBound {
    /// The paper's bound: every corner has `1/W ≤ B` (`f64::INFINITY` meshes everything
    /// observed). Not scale-free: `W` is in the export's units of `1/σ_z` (or whatever the
    /// weighting makes it) and grows with the number of views.
    MaxUncertainty(f64),
    /// Every corner's fused-SDF standard deviation `√Q / W`, in voxel units, is `≤ K`.
    MaxStd(f64),
}

impl MeshBound {
    /// The bounded quantity of a voxel (`+∞` when unobserved).
    #[inline]
    pub fn quantity(&self, weight: f32, q: f32, voxel_size: f64) -> f64 {
        match self {
            MeshBound::MaxUncertainty(_) => inv_weight(weight),
            MeshBound::MaxStd(_) => std_voxels(q, weight, voxel_size),
        }
    }

    /// Whether a voxel is observed and within the bound.
    #[inline]
    pub fn passes(&self, weight: f32, q: f32, voxel_size: f64) -> bool {
        if !(weight > 0.0) {
            return false;
        }
        let limit = match self {
            MeshBound::MaxUncertainty(b) | MeshBound::MaxStd(b) => *b,
        };
        self.quantity(weight, q, voxel_size) <= limit
    }
}

type EdgeKey = ([i64; 3], u8);

/// Voxel lookup with a one-block cache (consecutive lookups are mostly in the same block).
/// Results never depend on the cache.
struct Lookup<'a> {
    volume: &'a Volume,
    last: Cell<Option<([i32; 3], Option<&'a Block>)>>,
}

impl<'a> Lookup<'a> {
    fn new(volume: &'a Volume) -> Self {
        Lookup {
            volume,
            last: Cell::new(None),
        }
    }

    /// Finds the voxel with global index `g`.
    #[inline]
    fn voxel(&self, g: [i64; 3]) -> Option<(&'a Block, usize)> {
        let b = BLOCK as i64;
        let bc = [g[0].div_euclid(b), g[1].div_euclid(b), g[2].div_euclid(b)];
        let coord = [
            i32::try_from(bc[0]).ok()?,
            i32::try_from(bc[1]).ok()?,
            i32::try_from(bc[2]).ok()?,
        ];
        let blk = match self.last.get() {
            Some((c, blk)) if c == coord => blk,
            _ => {
                let blk = self.volume.block(coord);
                self.last.set(Some((coord, blk)));
                blk
            }
        }?;
        let l = [g[0] - bc[0] * b, g[1] - bc[1] * b, g[2] - bc[2] * b];
        Some((
            blk,
            Block::index(l[0] as usize, l[1] as usize, l[2] as usize),
        ))
    }

    /// SDF of voxel `g` if it is observed.
    #[inline]
    fn observed_sdf(&self, g: [i64; 3]) -> Option<f32> {
        let (b, i) = self.voxel(g)?;
        (b.weight[i] > 0.0).then_some(b.sdf[i])
    }
}

/// Triangles (as edge keys) of one block's cubes, in cube order.
fn block_triangles(volume: &Volume, blk: &Block, bound: &MeshBound) -> Vec<[EdgeKey; 3]> {
    let s = volume.params().voxel_size;
    let c = blk.coord;
    // nb[ox + 2 oy + 4 oz]: the block at coord + (ox, oy, oz).
    let mut nb: [Option<&Block>; 8] = [None; 8];
    for (k, slot) in nb.iter_mut().enumerate() {
        let o = corner_offset(k);
        *slot = if k == 0 {
            Some(blk)
        } else {
            volume.block([
                c[0].saturating_add(o[0] as i32),
                c[1].saturating_add(o[1] as i32),
                c[2].saturating_add(o[2] as i32),
            ])
        };
    }
    let tabs = tables();
    let base = [
        c[0] as i64 * BLOCK as i64,
        c[1] as i64 * BLOCK as i64,
        c[2] as i64 * BLOCK as i64,
    ];
    let mut out = Vec::new();
    // Case index of the cube at local (lx, ly, lz); None if a corner is missing or fails.
    let case_of = |lx: usize, ly: usize, lz: usize| -> Option<usize> {
        let mut case = 0usize;
        for corner in 0..8 {
            let o = corner_offset(corner);
            let p = [lx + o[0], ly + o[1], lz + o[2]];
            let bi = (p[0] / BLOCK) + 2 * (p[1] / BLOCK) + 4 * (p[2] / BLOCK);
            let b = nb[bi]?;
            let i = Block::index(p[0] % BLOCK, p[1] % BLOCK, p[2] % BLOCK);
            if !bound.passes(b.weight[i], b.q[i], s) {
                return None;
            }
            if b.sdf[i] < 0.0 {
                case |= 1 << corner;
            }
        }
        Some(case)
    };
    for lz in 0..BLOCK {
        for ly in 0..BLOCK {
            for lx in 0..BLOCK {
                let Some(case) = case_of(lx, ly, lz) else {
                    continue;
                };
                if case == 0 || case == 255 {
                    continue;
                }
                let g = [
                    base[0] + lx as i64,
                    base[1] + ly as i64,
                    base[2] + lz as i64,
                ];
                for tri in &tabs.tris[case] {
                    let key = |e: u8| -> EdgeKey {
                        let o = corner_offset(EDGES[e as usize].0 as usize);
                        (
                            [g[0] + o[0] as i64, g[1] + o[1] as i64, g[2] + o[2] as i64],
                            edge_axis(e as usize) as u8,
                        )
                    };
                    out.push([key(tri[0]), key(tri[1]), key(tri[2])]);
                }
            }
        }
    }
    out
}

/// SDF gradient at voxel `g` (per voxel, central differences; one-sided where a neighbour is
/// unobserved; 0 along an axis with no observed neighbour).
fn gradient(lk: &Lookup<'_>, g: [i64; 3], d0: f32) -> [f64; 3] {
    let mut out = [0.0; 3];
    for (a, o) in out.iter_mut().enumerate() {
        let mut gp = g;
        gp[a] += 1;
        let mut gm = g;
        gm[a] -= 1;
        *o = match (lk.observed_sdf(gp), lk.observed_sdf(gm)) {
            (Some(p), Some(m)) => (p as f64 - m as f64) * 0.5,
            (Some(p), None) => p as f64 - d0 as f64,
            (None, Some(m)) => d0 as f64 - m as f64,
            (None, None) => 0.0,
        };
    }
    out
}

struct VertexOut {
    position: [f32; 3],
    normal: [f32; 3],
    color: [u8; 3],
    uncertainty: f32,
}

fn vertex(lk: &Lookup<'_>, key: &EdgeKey, bound: &MeshBound) -> VertexOut {
    let s = lk.volume.params().voxel_size;
    let (g0, axis) = (key.0, key.1 as usize);
    let mut g1 = g0;
    g1[axis] += 1;
    // Both endpoints belong to a meshed cube, hence are allocated and observed.
    let v0 = lk.voxel(g0);
    let v1 = lk.voxel(g1);
    let (Some((b0, i0)), Some((b1, i1))) = (v0, v1) else {
        // Unreachable by construction; a degenerate vertex rather than a panic.
        return VertexOut {
            position: g0.map(|x| (x as f64 * s) as f32),
            normal: [0.0; 3],
            color: [0; 3],
            uncertainty: f32::INFINITY,
        };
    };
    let (d0, d1) = (b0.sdf[i0], b1.sdf[i1]);
    let denom = d0 as f64 - d1 as f64;
    let t = if denom != 0.0 {
        (d0 as f64 / denom).clamp(0.0, 1.0)
    } else {
        0.5
    };
    let mut pos = [g0[0] as f64, g0[1] as f64, g0[2] as f64];
    pos[axis] += t;
    let n0 = gradient(lk, g0, d0);
    let n1 = gradient(lk, g1, d1);
    let mut n = [0.0; 3];
    for k in 0..3 {
        n[k] = n0[k] + t * (n1[k] - n0[k]);
    }
    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
    let normal = if len > 0.0 && len.is_finite() {
        n.map(|x| (x / len) as f32)
    } else {
        let mut e = [0f32; 3];
        e[axis] = if d1 >= d0 { 1.0 } else { -1.0 };
        e
    };
    let mut color = [0u8; 3];
    for (k, c) in color.iter_mut().enumerate() {
        let v = b0.color[i0][k] as f64 + t * (b1.color[i1][k] as f64 - b0.color[i0][k] as f64);
        *c = v.round().clamp(0.0, 255.0) as u8;
    }
    let q0 = bound.quantity(b0.weight[i0], b0.q[i0], s);
    let q1 = bound.quantity(b1.weight[i1], b1.q[i1], s);
    VertexOut {
        position: pos.map(|x| (x * s) as f32),
        normal,
        color,
        uncertainty: (q0 + t * (q1 - q0)) as f32,
    }
}

/// Extracts the iso-surface `D = 0` of `volume` where every cube corner passes `bound`.
///
/// Output in the volume's world frame and units, with normals, per-vertex uncertainty (see the
/// module docs) and colours when the volume has colour.
pub fn extract_mesh(volume: &Volume, bound: MeshBound) -> TriMesh {
    let order = volume.sorted_block_indices();
    let blocks = volume.blocks();
    let per_block: Vec<Vec<[EdgeKey; 3]>> = order
        .par_iter()
        .map(|&bi| block_triangles(volume, &blocks[bi], &bound))
        .collect();
    let n_tris: usize = per_block.iter().map(Vec::len).sum();
    // A closed triangulated surface has about half as many vertices as triangles; reserving
    // that avoids rehashing the weld map while it grows.
    let mut ids: FxHashMap<EdgeKey, u32> =
        FxHashMap::with_capacity_and_hasher(n_tris / 2 + 16, Default::default());
    let mut keys: Vec<EdgeKey> = Vec::with_capacity(n_tris / 2 + 16);
    let mut faces: Vec<[u32; 3]> = Vec::with_capacity(n_tris);
    for tris in &per_block {
        for tri in tris {
            let mut f = [0u32; 3];
            for (k, key) in tri.iter().enumerate() {
                f[k] = *ids.entry(*key).or_insert_with(|| {
                    keys.push(*key);
                    (keys.len() - 1) as u32
                });
            }
            faces.push(f);
        }
    }
    let verts: Vec<VertexOut> = keys
        .par_iter()
        .map_init(|| Lookup::new(volume), |lk, k| vertex(lk, k, &bound))
        .collect();
    let mut mesh = TriMesh {
        positions: verts.iter().map(|v| v.position).collect(),
        normals: Some(verts.iter().map(|v| v.normal).collect()),
        colors: None,
        uncertainty: Some(verts.iter().map(|v| v.uncertainty).collect()),
        faces,
    };
    if volume.has_color() {
        mesh.colors = Some(verts.iter().map(|v| v.color).collect());
    }
    mesh
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geom::Se3;
    use crate::tsdf::tests::look_at;
    use crate::tsdf::{DepthFrame, VolumeParams, BLOCK_VOXELS};
    use nalgebra::Vector3;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::{BTreeMap, BTreeSet};

    /// Fills blocks `lo..=hi` with `f(world position) -> Option<(sdf, weight, q)>`.
    fn filled(
        s: f64,
        lo: [i32; 3],
        hi: [i32; 3],
        f: impl Fn([f64; 3]) -> Option<(f32, f32, f32)>,
    ) -> Volume {
        let mut vol = Volume::new(VolumeParams::new(s, 4.0 * s)).unwrap();
        // Insert in reverse order to check that meshing does not depend on storage order.
        for bz in (lo[2]..=hi[2]).rev() {
            for by in (lo[1]..=hi[1]).rev() {
                for bx in (lo[0]..=hi[0]).rev() {
                    let i = vol.insert_block([bx, by, bz]);
                    let b = vol.block_mut(i).unwrap();
                    for v in 0..BLOCK_VOXELS {
                        let l = [v % 8, (v / 8) % 8, v / 64];
                        let g = [
                            bx * 8 + l[0] as i32,
                            by * 8 + l[1] as i32,
                            bz * 8 + l[2] as i32,
                        ];
                        let p = g.map(|x| x as f64 * s);
                        if let Some((d, w, q)) = f(p) {
                            b.sdf[v] = d;
                            b.weight[v] = w;
                            b.q[v] = q;
                            b.color[v] = [p[0].abs() as f32 * 100.0, 50.0, 200.0];
                        }
                    }
                }
            }
        }
        vol
    }

    /// Every undirected edge is shared by exactly two triangles, in opposite directions.
    fn assert_closed_oriented(mesh: &TriMesh) {
        let mut dir: BTreeMap<(u32, u32), u32> = BTreeMap::new();
        for f in &mesh.faces {
            assert!(f[0] != f[1] && f[1] != f[2] && f[0] != f[2]);
            for k in 0..3 {
                *dir.entry((f[k], f[(k + 1) % 3])).or_default() += 1;
            }
        }
        for (&(a, b), &n) in &dir {
            assert_eq!(n, 1, "directed edge {a}->{b} used {n} times");
            assert_eq!(dir.get(&(b, a)), Some(&1), "edge {a}-{b} not closed");
        }
    }

    fn sphere_volume(center: [f64; 3], r: f64, s: f64) -> Volume {
        let tau = 4.0 * s;
        filled(s, [-3, -3, -3], [2, 2, 2], |p| {
            let d = ((p[0] - center[0]).powi(2)
                + (p[1] - center[1]).powi(2)
                + (p[2] - center[2]).powi(2))
            .sqrt()
                - r;
            Some((d.clamp(-tau, tau) as f32, 1.0, 0.01))
        })
    }

    #[test]
    fn sphere_is_watertight_accurate_and_outward() {
        let s = 0.1;
        let c = [0.013, -0.021, 0.007];
        let r = 1.23;
        let vol = sphere_volume(c, r, s);
        let mesh = extract_mesh(&vol, MeshBound::MaxUncertainty(f64::INFINITY));
        assert!(mesh.faces.len() > 1000);
        assert_closed_oriented(&mesh);
        // Euler characteristic of a sphere: V − E + F = 2.
        let e = mesh.faces.len() * 3 / 2;
        assert_eq!(mesh.len() as i64 - e as i64 + mesh.faces.len() as i64, 2);
        let normals = mesh.normals.as_ref().unwrap();
        for (p, n) in mesh.positions.iter().zip(normals) {
            let v = [p[0] as f64 - c[0], p[1] as f64 - c[1], p[2] as f64 - c[2]];
            let dist = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
            assert!(
                (dist - r).abs() < 0.05 * s,
                "vertex {p:?} off by {}",
                dist - r
            );
            let dot = (v[0] * n[0] as f64 + v[1] * n[1] as f64 + v[2] * n[2] as f64) / dist;
            assert!(dot > 0.99, "normal {n:?} at {p:?}");
        }
        for f in &mesh.faces {
            let [a, b, cc] = f.map(|i| mesh.positions[i as usize].map(|x| x as f64));
            let u = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let v = [cc[0] - a[0], cc[1] - a[1], cc[2] - a[2]];
            let n = [
                u[1] * v[2] - u[2] * v[1],
                u[2] * v[0] - u[0] * v[2],
                u[0] * v[1] - u[1] * v[0],
            ];
            let m = [a[0] - c[0], a[1] - c[1], a[2] - c[2]];
            assert!(
                n[0] * m[0] + n[1] * m[1] + n[2] * m[2] > 0.0,
                "inward triangle"
            );
        }
        // No duplicate vertices (the sphere spans 6³ blocks).
        let uniq: BTreeSet<[u32; 3]> = mesh.positions.iter().map(|p| p.map(f32::to_bits)).collect();
        assert_eq!(uniq.len(), mesh.len());
        assert!(mesh.colors.is_none());
    }

    #[test]
    fn tilted_plane_is_exact() {
        let s = 0.05;
        let n = Vector3::new(0.3, -0.5, 0.8).normalize();
        let d0 = 0.037;
        let vol = filled(s, [-2, -2, -2], [1, 1, 1], |p| {
            let d = n.dot(&Vector3::from(p)) - d0;
            Some((d.clamp(-4.0 * s, 4.0 * s) as f32, 2.0, 0.5))
        });
        let mesh = extract_mesh(&vol, MeshBound::MaxStd(f64::INFINITY));
        assert!(mesh.faces.len() > 500);
        let normals = mesh.normals.as_ref().unwrap();
        for (p, vn) in mesh.positions.iter().zip(normals) {
            let p = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            assert!((n.dot(&p) - d0).abs() < 1e-3 * s);
            let vn = Vector3::new(vn[0] as f64, vn[1] as f64, vn[2] as f64);
            assert!(vn.dot(&n) > 0.9999);
        }
        for f in &mesh.faces {
            let [a, b, c] = f.map(|i| Vector3::from(mesh.positions[i as usize].map(|x| x as f64)));
            let fn_ = (b - a).cross(&(c - a));
            if fn_.norm() > 1e-12 {
                assert!(fn_.normalize().dot(&n) > 0.999);
            }
        }
        // Uncertainty = √Q/W/s = √0.5/2/0.05 everywhere.
        let expect = 0.5f64.sqrt() / 2.0 / s;
        for &u in mesh.uncertainty.as_ref().unwrap() {
            assert!((u as f64 - expect).abs() < 1e-4);
        }
        let colors = mesh.colors.as_ref();
        assert!(colors.is_none());
        // Bound below every voxel's quantity: nothing meshed.
        assert!(extract_mesh(&vol, MeshBound::MaxUncertainty(0.4))
            .faces
            .is_empty());
        assert!(!extract_mesh(&vol, MeshBound::MaxUncertainty(0.5))
            .faces
            .is_empty());
    }

    #[test]
    fn random_fields_give_closed_oriented_surfaces() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..6 {
            let vals: Vec<f32> = (0..24 * 24 * 24)
                .map(|_| rng.random_range(-1.0f32..1.0))
                .collect();
            let vol = filled(1.0, [0, 0, 0], [2, 2, 2], |p| {
                let g = p.map(|x| x as usize);
                // Positive outer layer so the surface closes inside the grid.
                let border = g.iter().any(|&x| x == 0 || x == 23);
                let v = if border {
                    0.5
                } else {
                    vals[g[0] + 24 * (g[1] + 24 * g[2])]
                };
                Some((v, 1.0, 1.0))
            });
            let mesh = extract_mesh(&vol, MeshBound::MaxUncertainty(f64::INFINITY));
            assert!(mesh.faces.len() > 1000);
            assert_closed_oriented(&mesh);
        }
    }

    #[test]
    fn raising_the_bound_never_removes_a_triangle() {
        let s = 0.1;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let ws: Vec<f32> = (0..6 * 6 * 6 * 512)
            .map(|_| rng.random_range(0.0f32..4.0))
            .collect();
        let qs: Vec<f32> = (0..6 * 6 * 6 * 512)
            .map(|_| rng.random_range(0.0f32..0.2))
            .collect();
        let idx = |p: [f64; 3]| {
            let g = p.map(|x| ((x / s).round() as i64 + 24) as usize);
            g[0] + 48 * (g[1] + 48 * g[2])
        };
        let vol = filled(s, [-3, -3, -3], [2, 2, 2], |p| {
            let d =
                (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() - 1.3 + 0.3 * (3.0 * p[0]).sin();
            let k = idx(p);
            let w = if ws[k] < 0.3 { 0.0 } else { ws[k] };
            Some((d.clamp(-0.4, 0.4) as f32, w, qs[k]))
        });
        let tri_set = |m: &TriMesh| -> BTreeSet<[[u32; 3]; 3]> {
            m.faces
                .iter()
                .map(|f| {
                    let mut t = f.map(|i| m.positions[i as usize].map(f32::to_bits));
                    // Canonical rotation (keeps orientation).
                    let k = (0..3).min_by_key(|&k| t[k]).unwrap_or(0);
                    t.rotate_left(k);
                    t
                })
                .collect()
        };
        for make in [
            MeshBound::MaxUncertainty as fn(f64) -> MeshBound,
            MeshBound::MaxStd as fn(f64) -> MeshBound,
        ] {
            // Bounds at percentiles of the bounded quantity over the observed voxels.
            let st = vol.stats(&[10.0, 50.0, 80.0, 95.0, 99.0]);
            let q = match make(0.0) {
                MeshBound::MaxUncertainty(_) => st.inv_weight,
                MeshBound::MaxStd(_) => st.std_voxels,
            };
            let bounds = [q[0], q[1], q[2], q[3], q[4], f64::INFINITY];
            let sets: Vec<_> = bounds
                .iter()
                .map(|&b| tri_set(&extract_mesh(&vol, make(b))))
                .collect();
            for k in 1..sets.len() {
                assert!(sets[k - 1].is_subset(&sets[k]), "bound {}", bounds[k]);
            }
            assert!(sets[0].len() < sets[sets.len() - 1].len());
            assert!(!sets[1].is_empty());
        }
    }

    /// A convex room: the inside of a sphere of radius `radius` around the origin, cut by the
    /// floor plane `y = floor_y` (y points down, as the cameras'). Convex, so no surface
    /// occludes another (no silhouettes, where a projective SDF is not a distance).
    struct Scene {
        radius: f64,
        floor_y: f64,
    }

    impl Scene {
        fn distance(&self, p: &Vector3<f64>) -> f64 {
            let ds = (p.norm() - self.radius).abs();
            let dp = (p.y - self.floor_y).abs();
            ds.min(dp)
        }

        /// Depth along the optical axis, by ray casting.
        fn render(&self, pose: &Se3, k: [f64; 4], w: usize, h: usize) -> Vec<f32> {
            let wfc = pose.inverse();
            let o = wfc.translation;
            let mut out = vec![0f32; w * h];
            for y in 0..h {
                for x in 0..w {
                    let rc = Vector3::new((x as f64 - k[2]) / k[0], (y as f64 - k[3]) / k[1], 1.0);
                    let rw = wfc.transform_vector(&rc);
                    // Sphere from inside: the positive root of |o + t rw|² = r².
                    let (a, b, c) = (
                        rw.dot(&rw),
                        2.0 * rw.dot(&o),
                        o.dot(&o) - self.radius.powi(2),
                    );
                    let disc = b * b - 4.0 * a * c;
                    let mut best = (-b + disc.max(0.0).sqrt()) / (2.0 * a);
                    if rw.y > 1e-12 {
                        let t = (self.floor_y - o.y) / rw.y;
                        if t > 0.0 && t < best {
                            best = t;
                        }
                    }
                    // rc has z = 1, so the ray parameter is the camera z.
                    out[y * w + x] = best as f32;
                }
            }
            out
        }
    }

    fn fuse_scene(s: f64, alloc_stride: usize) -> (Volume, Scene) {
        let scene = Scene {
            radius: 2.0,
            floor_y: 1.1,
        };
        let (w, h) = (200, 150);
        let k = [150.0, 150.0, 99.5, 74.5];
        let mut params = VolumeParams::new(s, 4.0 * s);
        params.alloc_stride = alloc_stride;
        let mut vol = Volume::new(params).unwrap();
        let views = [
            (Vector3::new(-0.3, -0.2, 0.1), Vector3::new(0.0, 0.3, 2.0)),
            (Vector3::new(0.3, -0.1, -0.2), Vector3::new(2.0, 0.5, 0.3)),
            (Vector3::new(0.1, 0.0, 0.3), Vector3::new(-0.5, 0.8, -2.0)),
            (Vector3::new(-0.2, 0.1, 0.0), Vector3::new(-2.0, 0.9, 0.4)),
            (Vector3::new(0.0, -0.3, 0.0), Vector3::new(0.6, 1.1, 0.5)),
        ];
        for (eye, target) in views {
            let pose = look_at(eye, target);
            let depth = scene.render(&pose, k, w, h);
            let sigma: Vec<f32> = depth.iter().map(|z| 0.01 * z * z + 1e-3).collect();
            let frame = DepthFrame {
                width: w,
                height: h,
                depth: &depth,
                depth_sigma: &sigma,
                color: None,
                intrinsics: k,
                cam_from_world: pose,
            };
            vol.integrate(&frame).unwrap();
        }
        (vol, scene)
    }

    #[test]
    fn fused_exact_depth_maps_put_vertices_on_the_surface() {
        let s = 0.04;
        for stride in [1, 2] {
            let (vol, scene) = fuse_scene(s, stride);
            let mesh = extract_mesh(&vol, MeshBound::MaxUncertainty(f64::INFINITY));
            assert!(mesh.faces.len() > 5000, "{} faces", mesh.faces.len());
            let mut worst = 0f64;
            for p in &mesh.positions {
                let d = scene.distance(&Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64));
                worst = worst.max(d);
            }
            assert!(worst < 0.5 * s, "worst vertex {worst} (voxel {s})");
            // Both surfaces are present.
            let on_floor = mesh
                .positions
                .iter()
                .filter(|p| (p[1] as f64 - scene.floor_y).abs() < 0.5 * s)
                .count();
            assert!(on_floor > 200 && on_floor + 200 < mesh.len(), "{on_floor}");
        }
    }

    #[test]
    fn fusion_and_meshing_are_bit_identical_across_thread_counts() {
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let (vol, _) = fuse_scene(0.05, 2);
                let mesh = extract_mesh(&vol, MeshBound::MaxStd(f64::INFINITY));
                let mut blocks: Vec<Block> = vol.blocks().to_vec();
                blocks.sort_by_key(|b| b.coord);
                (mesh, blocks)
            })
        };
        let (m1, b1) = run(1);
        let (m2, b2) = run(2);
        assert!(!m1.faces.is_empty());
        assert_eq!(b1.len(), b2.len());
        for (x, y) in b1.iter().zip(&b2) {
            assert_eq!(x.coord, y.coord);
            assert!(x
                .sdf
                .iter()
                .zip(y.sdf.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits()));
            assert!(x
                .weight
                .iter()
                .zip(y.weight.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits()));
            assert!(x
                .q
                .iter()
                .zip(y.q.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits()));
        }
        assert_eq!(m1, m2);
    }
}
