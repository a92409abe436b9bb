//! Triangle meshes and point clouds as the library passes them around.

pub mod color;
pub mod marching_cubes;
mod tables;

/// A triangle mesh or (with no faces) a point cloud, in the frame and units of its producer
/// (the export's world frame for reconstructions, the ground-truth world in metres for
/// EuRoC clouds).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub positions: Vec<[f32; 3]>,
    /// Optional unit normals, one per vertex.
    pub normals: Option<Vec<[f32; 3]>>,
    /// Optional RGB colours, one per vertex.
    pub colors: Option<Vec<[u8; 3]>>,
    /// Optional per-vertex uncertainty (the fused SDF's standard deviation or 1/W).
    pub uncertainty: Option<Vec<f32>>,
    /// Triangles as vertex indices, counter-clockwise seen from outside (the normal side).
    pub faces: Vec<[u32; 3]>,
}

#[cfg(test)]
impl TriMesh {
    /// Test fixture: the square `[0, side]²` in z = 0 as the two counter-clockwise
    /// triangles (0, 1, 2) and (0, 2, 3), positions only.
    pub(crate) fn test_square(side: f32) -> TriMesh {
        let a = side;
        TriMesh {
            positions: vec![[0.0, 0.0, 0.0], [a, 0.0, 0.0], [a, a, 0.0], [0.0, a, 0.0]],
            faces: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        }
    }
}

impl TriMesh {
    /// The point cloud of the vertices with `keep[i]` (positions and, when present,
    /// normals, colours and uncertainties, in order); faces are dropped.
    pub fn select_points(&self, keep: &[bool]) -> TriMesh {
        fn pick<T: Copy>(v: &[T], keep: &[bool]) -> Vec<T> {
            v.iter()
                .zip(keep)
                .filter(|(_, &k)| k)
                .map(|(x, _)| *x)
                .collect()
        }
        TriMesh {
            positions: pick(&self.positions, keep),
            normals: self.normals.as_deref().map(|n| pick(n, keep)),
            colors: self.colors.as_deref().map(|c| pick(c, keep)),
            uncertainty: self.uncertainty.as_deref().map(|u| pick(u, keep)),
            ..TriMesh::default()
        }
    }

    /// Number of vertices.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// True when there are no vertices.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Checks the mesh is consistent enough to write: every per-vertex array as long as
    /// `positions`, finite positions, face indices in range. The message says what is wrong.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.positions.len();
        for (what, len) in [
            ("normals", self.normals.as_ref().map(Vec::len)),
            ("colours", self.colors.as_ref().map(Vec::len)),
            ("uncertainties", self.uncertainty.as_ref().map(Vec::len)),
        ] {
            match len {
                Some(l) if l != n => return Err(format!("mesh has {n} positions but {l} {what}")),
                _ => {}
            }
        }
        if let Some(i) = self
            .positions
            .iter()
            .position(|p| !p.iter().all(|c| c.is_finite()))
        {
            return Err(format!(
                "vertex {i} has a non-finite position {:?}",
                self.positions[i]
            ));
        }
        if let Some((fi, f)) = self
            .faces
            .iter()
            .enumerate()
            .find(|(_, f)| f.iter().any(|&v| v as usize >= n))
        {
            return Err(format!(
                "face {fi} {f:?} references a vertex out of range (mesh has {n} vertices)"
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::TriMesh;

    #[test]
    fn select_points_keeps_the_chosen_vertices_and_their_attributes_in_order() {
        let m = TriMesh {
            positions: vec![[0.0; 3], [1.0; 3], [2.0; 3]],
            colors: Some(vec![[0; 3], [1; 3], [2; 3]]),
            uncertainty: Some(vec![0.0, 0.1, 0.2]),
            faces: vec![[0, 1, 2]],
            ..TriMesh::default()
        };
        let s = m.select_points(&[true, false, true]);
        assert_eq!(s.positions, vec![[0.0; 3], [2.0; 3]]);
        assert_eq!(s.colors, Some(vec![[0; 3], [2; 3]]));
        assert_eq!(s.uncertainty, Some(vec![0.0, 0.2]));
        assert!(s.normals.is_none() && s.faces.is_empty());
    }
}
