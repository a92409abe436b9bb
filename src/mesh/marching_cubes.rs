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
use crate::tsdf::{inv_weight, std_voxels, Block, Volume, BLOCK, BLOCK_VOXELS};
use rayon::prelude::*;
use rustc_hash::FxHashMap;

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

/// A vertex's edge: `(storage index of the block owning the edge's lower voxel) << 11 |
/// (that voxel's linear index in the block) << 2 | axis`. Unique per voxel edge, whatever the
/// block storage order (the vertex order does not depend on it: ids are given by first use).
type EdgeKey = u64;

#[inline]
fn edge_key(block: u32, local: usize, axis: usize) -> EdgeKey {
    ((block as u64) << 11) | ((local as u64) << 2) | axis as u64
}

/// The voxel edge of a key, as (global index of its lower voxel, axis).
#[inline]
fn decode_key(blocks: &[Block], key: EdgeKey) -> Option<([i64; 3], usize)> {
    let blk = blocks.get((key >> 11) as usize)?;
    let l = ((key >> 2) & 511) as usize;
    let local = [l % BLOCK, (l / BLOCK) % BLOCK, l / (BLOCK * BLOCK)];
    let g = std::array::from_fn(|a| blk.coord[a] as i64 * BLOCK as i64 + local[a] as i64);
    Some((g, (key & 3) as usize))
}

/// No block (in a neighbour table).
const NO_BLOCK: u32 = u32::MAX;

/// Index of the offset `o ∈ {−1, 0, 1}³` in a 3×3×3 neighbour table.
#[inline]
fn nb_slot(o: [i64; 3]) -> usize {
    ((o[0] + 1) + 3 * (o[1] + 1) + 9 * (o[2] + 1)) as usize
}

/// Storage indices of the 3×3×3 blocks around every block (`NO_BLOCK` where absent), one hash
/// lookup per neighbour, done once.
fn neighbour_tables(volume: &Volume) -> Vec<[u32; 27]> {
    volume
        .blocks()
        .par_iter()
        .map(|blk| {
            let c = blk.coord;
            std::array::from_fn(|k| {
                let o = [
                    (k % 3) as i32 - 1,
                    ((k / 3) % 3) as i32 - 1,
                    (k / 9) as i32 - 1,
                ];
                match (
                    c[0].checked_add(o[0]),
                    c[1].checked_add(o[1]),
                    c[2].checked_add(o[2]),
                ) {
                    (Some(x), Some(y), Some(z)) => {
                        volume.block_index([x, y, z]).map_or(NO_BLOCK, |i| i as u32)
                    }
                    _ => NO_BLOCK,
                }
            })
        })
        .collect()
}

/// The 3×3×3 blocks around a centre block (from the neighbour tables), so that the voxels
/// near a vertex (all within one voxel of its owner block) are found without hashing.
struct Lookup<'a> {
    volume: &'a Volume,
    tables: &'a [[u32; 27]],
    centre: Option<u32>,
    /// Global index of the centre block's first voxel.
    origin: [i64; 3],
    /// `around[nb_slot(o)]`: the block at `centre + o`.
    around: [Option<&'a Block>; 27],
}

impl<'a> Lookup<'a> {
    fn new(volume: &'a Volume, tables: &'a [[u32; 27]]) -> Self {
        Lookup {
            volume,
            tables,
            centre: None,
            origin: [0; 3],
            around: [None; 27],
        }
    }

    /// Centres the cache on the block with storage index `bi`.
    fn centre_on(&mut self, bi: u32) {
        if self.centre == Some(bi) {
            return;
        }
        let blocks = self.volume.blocks();
        let (Some(blk), Some(t)) = (blocks.get(bi as usize), self.tables.get(bi as usize)) else {
            self.centre = None;
            return;
        };
        self.centre = Some(bi);
        self.origin = blk.coord.map(|x| x as i64 * BLOCK as i64);
        for (slot, &i) in self.around.iter_mut().zip(t) {
            *slot = blocks.get(i as usize);
        }
    }
}

/// Per-voxel bits of one block: voxel `i` passes the bound (observed and within it), voxel
/// `i` has `sdf < 0`.
#[derive(Clone, Copy, Default)]
struct Masks {
    pass: [u64; 8],
    neg: [u64; 8],
}

fn block_masks(blk: &Block, bound: &MeshBound, s: f64) -> Masks {
    let mut m = Masks::default();
    for i in 0..BLOCK_VOXELS {
        if bound.passes(blk.weight[i], blk.q[i], s) {
            m.pass[i / 64] |= 1 << (i % 64);
        }
        if blk.sdf[i] < 0.0 {
            m.neg[i / 64] |= 1 << (i % 64);
        }
    }
    m
}

/// Side of the extended grid of a block's cubes: the block's 8³ voxels plus one layer from
/// the +x, +y, +z neighbours, linear index `x + 9 (y + 9 z)`.
const G9: usize = BLOCK + 1;
const G9_LEN: usize = G9 * G9 * G9;
const G9_WORDS: usize = G9_LEN.div_ceil(64);

/// A bit set over the extended grid.
type Bits9 = [u64; G9_WORDS];

/// `b >> k` (bit i of the result is bit i + k of `b`).
#[inline]
fn shr(b: &Bits9, k: usize) -> Bits9 {
    let (w, r) = (k / 64, k % 64);
    std::array::from_fn(|i| {
        let lo = b.get(i + w).copied().unwrap_or(0);
        if r == 0 {
            lo
        } else {
            let hi = b.get(i + w + 1).copied().unwrap_or(0);
            (lo >> r) | (hi << (64 - r))
        }
    })
}

/// Triangles (as edge keys) of one block's cubes, in cube order (`z, y, x`), triangles in
/// table order. `nb[ox + 2 oy + 4 oz]` is the storage index of the block at `coord + o`.
fn block_triangles(masks: &[Masks], nb: &[Option<u32>; 8]) -> Vec<[EdgeKey; 3]> {
    // Pass and sign bits over the extended grid, one row of 9 (x = 0..8 from the block at
    // (0, by, bz), x = 8 from the one at (1, by, bz)) at a time.
    let mut pass: Bits9 = [0; G9_WORDS];
    let mut neg: Bits9 = [0; G9_WORDS];
    let row8 = |bits: &[u64; 8], ly: usize, lz: usize| -> u64 {
        let i = BLOCK * (ly + BLOCK * lz); // a multiple of 8: the row is inside one word
        (bits[i / 64] >> (i % 64)) & 0xFF
    };
    for z in 0..G9 {
        for y in 0..G9 {
            let (sel, ly, lz) = (2 * (y / BLOCK) + 4 * (z / BLOCK), y % BLOCK, z % BLOCK);
            let mut rp = 0u64;
            let mut rn = 0u64;
            if let Some(bi) = nb[sel] {
                let m = &masks[bi as usize];
                rp = row8(&m.pass, ly, lz);
                rn = row8(&m.neg, ly, lz);
            }
            if let Some(bi) = nb[sel + 1] {
                let m = &masks[bi as usize];
                rp |= (row8(&m.pass, ly, lz) & 1) << BLOCK;
                rn |= (row8(&m.neg, ly, lz) & 1) << BLOCK;
            }
            let p = G9 * (y + G9 * z);
            let (w, r) = (p / 64, p % 64);
            pass[w] |= rp << r;
            neg[w] |= rn << r;
            if r > 64 - G9 {
                pass[w + 1] |= rp >> (64 - r);
                neg[w + 1] |= rn >> (64 - r);
            }
        }
    }
    // Corner k of the cube at p is at p + off[k].
    const OFF: [usize; 8] = [
        0,
        1,
        G9,
        G9 + 1,
        G9 * G9,
        G9 * G9 + 1,
        G9 * G9 + G9,
        G9 * G9 + G9 + 1,
    ];
    // A cube is meshed if all 8 corners pass and the signs are mixed.
    let mut all_pass = pass;
    let mut any_neg = neg;
    let mut all_neg = neg;
    for &o in &OFF[1..] {
        let (ps, ns) = (shr(&pass, o), shr(&neg, o));
        for i in 0..G9_WORDS {
            all_pass[i] &= ps[i];
            any_neg[i] |= ns[i];
            all_neg[i] &= ns[i];
        }
    }
    let tabs = tables();
    let mut out = Vec::new();
    for wi in 0..G9_WORDS {
        let mut bits = all_pass[wi] & any_neg[wi] & !all_neg[wi];
        while bits != 0 {
            let p = wi * 64 + bits.trailing_zeros() as usize;
            bits &= bits - 1;
            let (x, y, z) = (p % G9, (p / G9) % G9, p / (G9 * G9));
            if x == BLOCK || y == BLOCK || z == BLOCK {
                continue; // a cube of a neighbour block
            }
            let mut case = 0usize;
            for (k, &o) in OFF.iter().enumerate() {
                let q = p + o;
                case |= (((neg[q / 64] >> (q % 64)) & 1) as usize) << k;
            }
            for tri in &tabs.tris[case] {
                let key = |e: u8| -> EdgeKey {
                    let o = corner_offset(EDGES[e as usize].0 as usize);
                    let (cx, cy, cz) = (x + o[0], y + o[1], z + o[2]);
                    let sel = (cx / BLOCK) + 2 * (cy / BLOCK) + 4 * (cz / BLOCK);
                    // The corner passed the bound, so its block exists.
                    let bi = nb[sel].unwrap_or(u32::MAX);
                    edge_key(
                        bi,
                        Block::index(cx % BLOCK, cy % BLOCK, cz % BLOCK),
                        edge_axis(e as usize),
                    )
                };
                out.push([key(tri[0]), key(tri[1]), key(tri[2])]);
            }
        }
    }
    out
}

/// One axis of the SDF gradient at a voxel with SDF `d0` from its two neighbours along the
/// axis (`None` = unobserved): central difference, one-sided where one neighbour is
/// unobserved, 0 when both are.
#[inline(always)]
fn grad_axis(p: Option<f32>, m: Option<f32>, d0: f32) -> f64 {
    match (p, m) {
        (Some(p), Some(m)) => (p as f64 - m as f64) * 0.5,
        (Some(p), None) => p as f64 - d0 as f64,
        (None, Some(m)) => d0 as f64 - m as f64,
        (None, None) => 0.0,
    }
}

struct VertexOut {
    position: [f32; 3],
    normal: [f32; 3],
    color: [u8; 3],
    uncertainty: f32,
}

fn vertex(lk: &mut Lookup<'_>, key: &EdgeKey, bound: &MeshBound) -> VertexOut {
    lk.centre_on((key >> 11) as u32);
    let lk = &*lk;
    let s = lk.volume.params().voxel_size;
    let degenerate = VertexOut {
        position: [0.0; 3],
        normal: [0.0; 3],
        color: [0; 3],
        uncertainty: f32::INFINITY,
    };
    let Some((g0, axis)) = decode_key(lk.volume.blocks(), *key) else {
        return degenerate; // unreachable: keys are made from existing blocks
    };
    if lk.centre.is_none() {
        return degenerate;
    }
    // Voxels near the edge, by their index relative to the owner block's first voxel (each
    // component in −1..=9, always inside the 3×3×3 neighbourhood).
    let l0 = [
        g0[0] - lk.origin[0],
        g0[1] - lk.origin[1],
        g0[2] - lk.origin[2],
    ];
    let at = |l: [i64; 3]| -> Option<(&Block, usize)> {
        let o = [l[0] >> 3, l[1] >> 3, l[2] >> 3];
        let blk = lk.around[nb_slot(o)]?;
        Some((
            blk,
            ((l[0] & 7) + 8 * (l[1] & 7) + 64 * (l[2] & 7)) as usize,
        ))
    };
    let obs = |l: [i64; 3]| -> Option<f32> {
        let (b, i) = at(l)?;
        (b.weight[i] > 0.0).then_some(b.sdf[i])
    };
    let mut l1 = l0;
    l1[axis] += 1;
    // Both endpoints belong to a meshed cube, hence are allocated and observed.
    let (Some((b0, i0)), Some((b1, i1))) = (at(l0), at(l1)) else {
        return VertexOut {
            position: g0.map(|x| (x as f64 * s) as f32),
            ..degenerate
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
    // Gradients at both endpoints (per voxel, central differences over observed neighbours).
    // Along the edge's axis the inner neighbours are the endpoints themselves.
    let step = |l: [i64; 3], a: usize, d: i64| {
        let mut l = l;
        l[a] += d;
        l
    };
    let mut n0 = [0.0f64; 3];
    let mut n1 = [0.0f64; 3];
    for a in 0..3 {
        if a == axis {
            n0[a] = grad_axis(Some(d1), obs(step(l0, a, -1)), d0);
            n1[a] = grad_axis(obs(step(l1, a, 1)), Some(d0), d1);
        } else {
            n0[a] = grad_axis(obs(step(l0, a, 1)), obs(step(l0, a, -1)), d0);
            n1[a] = grad_axis(obs(step(l1, a, 1)), obs(step(l1, a, -1)), d1);
        }
    }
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
        let (c0, c1) = (b0.color_at(i0)[k] as f64, b1.color_at(i1)[k] as f64);
        let v = c0 + t * (c1 - c0);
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
    let s = volume.params().voxel_size;
    let masks: Vec<Masks> = blocks
        .par_iter()
        .map(|b| block_masks(b, &bound, s))
        .collect();
    let tables = neighbour_tables(volume);
    let per_block: Vec<Vec<[EdgeKey; 3]>> = order
        .par_iter()
        .map(|&bi| {
            let t = &tables[bi];
            let nb: [Option<u32>; 8] = std::array::from_fn(|k| {
                let o = corner_offset(k).map(|x| x as i64);
                Some(t[nb_slot(o)]).filter(|&i| i != NO_BLOCK)
            });
            block_triangles(&masks, &nb)
        })
        .collect();
    drop(masks);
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
        .map_init(
            || Lookup::new(volume, &tables),
            |lk, k| vertex(lk, k, &bound),
        )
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
                            b.color_mut()[v] = [p[0].abs() as f32 * 100.0, 50.0, 200.0];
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

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]

        /// Any sphere that fits the grid, at any sub-voxel offset and radius: one closed,
        /// outward-oriented surface of Euler characteristic 2 whose vertices lie on it.
        #[test]
        fn any_sphere_is_one_closed_surface_on_the_sphere(
            c in proptest::array::uniform3(-0.3f64..0.3),
            r in 0.35f64..1.4,
        ) {
            let s = 0.1;
            let vol = sphere_volume(c, r, s);
            let mesh = extract_mesh(&vol, MeshBound::MaxUncertainty(f64::INFINITY));
            assert_closed_oriented(&mesh);
            let e = mesh.faces.len() * 3 / 2;
            proptest::prop_assert_eq!(mesh.len() as i64 - e as i64 + mesh.faces.len() as i64, 2);
            for p in &mesh.positions {
                let dist = ((p[0] as f64 - c[0]).powi(2)
                    + (p[1] as f64 - c[1]).powi(2)
                    + (p[2] as f64 - c[2]).powi(2))
                .sqrt();
                // Linear interpolation of the exact distance along a cube edge errs by at
                // most ≈ s²/(8r); the bound allows twice that plus f32 rounding.
                proptest::prop_assert!((dist - r).abs() < s * s / (4.0 * r) + 1e-5,
                    "vertex {p:?} off by {}", dist - r);
            }
        }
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
                color_valid: None,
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
