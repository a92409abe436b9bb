//! Triangle meshes and point clouds as the library passes them around.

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

impl TriMesh {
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
