//! Colour maps shared by every coloured output: uncertainty-coloured meshes
//! ([`uncertainty_colors`]), evaluation error clouds (`eval::error_cloud`) and the depth
//! previews of `reconstruct --save-depths`.

/// The ramp's five stops: blue, cyan, green, yellow, red at `x = 0, ¼, ½, ¾, 1`.
const RAMP: [[f64; 3]; 5] = [
    [0.0, 0.0, 255.0],
    [0.0, 255.0, 255.0],
    [0.0, 255.0, 0.0],
    [255.0, 255.0, 0.0],
    [255.0, 0.0, 0.0],
];

/// The blue → cyan → green → yellow → red ramp at `x ∈ [0, 1]`, piecewise linear between
/// its five stops; `x` is clamped to `[0, 1]` and NaN maps to red (the "worst" end).
pub fn ramp(x: f64) -> [u8; 3] {
    let x = if x.is_nan() { 1.0 } else { x.clamp(0.0, 1.0) };
    let s = x * 4.0;
    let k = (s.floor() as usize).min(3);
    let f = s - k as f64;
    let mut c = [0u8; 3];
    for (i, ci) in c.iter_mut().enumerate() {
        *ci = (RAMP[k][i] + f * (RAMP[k + 1][i] - RAMP[k][i])).round() as u8;
    }
    c
}

/// Colours for per-vertex uncertainties on a log scale, relative to a reference.
///
/// A vertex with uncertainty `u` (the mesh's per-vertex quantity: the interpolated `1/W`, or
/// the fused-SDF std in voxels, in the volume's units) gets [`ramp`]`(x)` with
///
/// ```text
/// x = (log₁₀(u / reference) − log₁₀ lo) / (log₁₀ hi − log₁₀ lo)
/// ```
///
/// so `u ≤ lo · reference` is blue, `u ≥ hi · reference` red, and equal ratios are equal
/// steps of colour. A non-finite or non-positive `u` is red (unknown is shown as the worst).
/// `reference` must be finite and positive and `0 < lo < hi < ∞` (checked by the callers,
/// which name the option).
pub fn uncertainty_colors(uncertainty: &[f32], reference: f64, [lo, hi]: [f64; 2]) -> Vec<[u8; 3]> {
    let (l0, span) = (lo.log10(), hi.log10() - lo.log10());
    uncertainty
        .iter()
        .map(|&u| {
            let r = u as f64 / reference;
            if r > 0.0 && r.is_finite() {
                ramp((r.log10() - l0) / span)
            } else {
                ramp(1.0)
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_end_points_and_middle() {
        assert_eq!(ramp(0.0), [0, 0, 255]);
        assert_eq!(ramp(0.25), [0, 255, 255]);
        assert_eq!(ramp(0.5), [0, 255, 0]);
        assert_eq!(ramp(0.625), [128, 255, 0]);
        assert_eq!(ramp(1.0), [255, 0, 0]);
        assert_eq!(ramp(7.0), [255, 0, 0]);
        assert_eq!(ramp(-1.0), [0, 0, 255]);
        assert_eq!(ramp(f64::NAN), [255, 0, 0]);
    }

    #[test]
    fn uncertainty_colours_are_log_scaled_relative_to_the_reference() {
        // reference 2, range [0.01, 1]: u = 0.02 → blue, 0.2 → x = ½ (green), 2 → red,
        // 0.002 and 20 clamp; 0, NaN and ∞ are red.
        let u = [0.02f32, 0.2, 2.0, 0.002, 20.0, 0.0, f32::NAN, f32::INFINITY];
        let c = uncertainty_colors(&u, 2.0, [0.01, 1.0]);
        assert_eq!(c[0], [0, 0, 255]);
        assert_eq!(c[1], [0, 255, 0]);
        assert_eq!(c[2], [255, 0, 0]);
        assert_eq!(c[3], [0, 0, 255]);
        assert_eq!(c[4], [255, 0, 0]);
        assert!(c[5..].iter().all(|x| *x == [255, 0, 0]));
        // x = ¼ at 10^(-1.5) × reference: cyan.
        let q = (10f64.powf(-1.5) * 2.0) as f32;
        assert_eq!(uncertainty_colors(&[q], 2.0, [0.01, 1.0])[0], [0, 255, 255]);
    }

    #[test]
    fn uncertainty_colours_order_follows_the_uncertainty() {
        // Along the ramp the "warmth" red − blue never decreases with u.
        let u: Vec<f32> = (0..200).map(|i| 1e-3 * 1.05f32.powi(i)).collect();
        let c = uncertainty_colors(&u, 0.1, [0.02, 1.0]);
        let warmth: Vec<i32> = c.iter().map(|x| x[0] as i32 - x[2] as i32).collect();
        assert!(warmth.windows(2).all(|w| w[0] <= w[1]), "{warmth:?}");
        assert_eq!(warmth[0], -255);
        assert_eq!(*warmth.last().unwrap(), 255);
    }
}
