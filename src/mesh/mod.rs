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
}
