//! The estimated points coloured by their accuracy distance (the paper's Fig. 7 style).
//!
//! Colour of a point at distance `d` (m):
//! * `d ≤ color_max` (default 0.05 m): a blue → cyan → green → yellow → red ramp over
//!   `x = d / color_max ∈ [0, 1]` (piecewise linear through those five colours at
//!   `x = 0, ¼, ½, ¾, 1`);
//! * `color_max < d ≤ max_distance`: grey `(128, 128, 128)`;
//! * `d > max_distance` (or no neighbour): omitted with [`Cap::Drop`], dark grey
//!   `(64, 64, 64)` with [`Cap::Clamp`].
//!
//! The output is a [`TriMesh`] without faces: `positions` (f32, the evaluation frame, i.e.
//! the ground-truth world in metres), `colors`, and `uncertainty` holding the distance in
//! metres (clamped to `max_distance` under [`Cap::Clamp`]).

use super::metrics::Cap;
use super::EvalError;
/// The colour ramp (kept here for existing users; it lives in [`crate::mesh::color`]).
pub use crate::mesh::color::ramp;
use crate::mesh::TriMesh;

/// Colour-scale parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ErrorCloudOptions {
    /// Distance (m) at the red end of the ramp.
    pub color_max: f64,
    /// Cap (m): beyond it points are dropped or dark grey.
    pub max_distance: f64,
    /// What to do beyond the cap.
    pub cap: Cap,
}

impl Default for ErrorCloudOptions {
    fn default() -> Self {
        ErrorCloudOptions {
            color_max: 0.05,
            max_distance: 0.5,
            cap: Cap::Drop,
        }
    }
}

/// Grey for `color_max < d ≤ max_distance`.
pub const GREY: [u8; 3] = [128, 128, 128];
/// Dark grey for clamped points beyond the cap.
pub const DARK_GREY: [u8; 3] = [64, 64, 64];

/// Builds the coloured cloud from points (evaluation frame, m) and their accuracy
/// distances (m, `+∞` when no neighbour was found within the search radius).
pub fn error_cloud(
    points: &[[f64; 3]],
    distances: &[f64],
    opts: &ErrorCloudOptions,
) -> Result<TriMesh, EvalError> {
    if points.len() != distances.len() {
        return Err(EvalError::Mismatch {
            what: "error cloud points vs distances",
            left: points.len(),
            right: distances.len(),
        });
    }
    if !(opts.color_max > 0.0 && opts.color_max.is_finite()) {
        return Err(EvalError::InvalidOption {
            name: "error cloud colour scale maximum",
            value: opts.color_max,
            reason: "must be finite and > 0 (m)",
        });
    }
    let mut positions = Vec::with_capacity(points.len());
    let mut colors = Vec::with_capacity(points.len());
    let mut dist = Vec::with_capacity(points.len());
    for (p, &d) in points.iter().zip(distances) {
        let (c, stored) = if d <= opts.color_max {
            (ramp(d / opts.color_max), d)
        } else if d <= opts.max_distance {
            (GREY, d)
        } else {
            match opts.cap {
                Cap::Drop => continue,
                Cap::Clamp => (DARK_GREY, opts.max_distance),
            }
        };
        positions.push([p[0] as f32, p[1] as f32, p[2] as f32]);
        colors.push(c);
        dist.push(stored as f32);
    }
    Ok(TriMesh {
        positions,
        normals: None,
        colors: Some(colors),
        uncertainty: Some(dist),
        faces: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colours_grey_and_cap() {
        let pts = [[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]];
        let d = [0.025, 0.05, 0.2, f64::INFINITY];
        let drop = error_cloud(&pts, &d, &ErrorCloudOptions::default()).unwrap();
        assert_eq!(drop.positions.len(), 3);
        assert_eq!(
            drop.colors.as_deref(),
            Some(&[[0, 255, 0], [255, 0, 0], GREY][..])
        );
        assert_eq!(
            drop.uncertainty.as_deref(),
            Some(&[0.025f32, 0.05, 0.2][..])
        );
        assert!(drop.faces.is_empty());
        let clamp = error_cloud(
            &pts,
            &d,
            &ErrorCloudOptions {
                cap: Cap::Clamp,
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!(clamp.positions.len(), 4);
        assert_eq!(clamp.colors.as_ref().map(|c| c[3]), Some(DARK_GREY));
        assert_eq!(clamp.uncertainty.as_ref().map(|u| u[3]), Some(0.5));
        assert!(error_cloud(&pts, &d[..2], &ErrorCloudOptions::default()).is_err());
    }
}
