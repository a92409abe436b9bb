//! Rigid and similarity transforms with the tangent conventions of lietorch / DROID-SLAM.
//!
//! * Storage layout of an [`Se3`] in the export: `[tx, ty, tz, qx, qy, qz, qw]`
//!   (Hamilton quaternion, scalar **last**).
//! * Tangent vectors are ordered `ξ = [τ (translation, 3), φ (rotation, 3)]`.
//! * Perturbations are applied on the **left**: `T ← Exp(ξ) · T`.
//! * The exponential is `Exp([τ, φ]) = (R = exp([φ]×), t = V(φ) τ)` with
//!   `V(φ) = I + (1 − cos θ)/θ² [φ]× + (θ − sin θ)/θ³ [φ]×²`, θ = |φ|.
//! * The adjoint in this order is `Adj(T) = [[R, [t]× R], [0, R]]`, so that
//!   `T · Exp(ξ) · T⁻¹ = Exp(Adj(T) ξ)`.
//!
//! Transforms are named `a_from_b`: `cam_from_world.transform_point(p_world)`
//! gives the point in camera coordinates. All quantities are `f64`.

use nalgebra::{Matrix3, Matrix4, Matrix6, UnitQuaternion, Vector3, Vector6};

/// Skew-symmetric matrix `[v]×` such that `[v]× w = v × w`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// SO(3) exponential of a rotation vector (radians).
pub fn so3_exp(phi: &Vector3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_scaled_axis(*phi)
}

/// SO(3) logarithm: the rotation vector (radians, |φ| ≤ π). nalgebra takes the angle as
/// `2 atan2(|v|, |w|)`, which keeps full relative precision for small rotations.
pub fn so3_log(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    q.scaled_axis()
}

/// The left Jacobian `V(φ)` of SO(3), which maps τ to the translation of `Exp([τ, φ])`.
///
/// `V = I + a [φ]× + b [φ]×²` with `a = (1 − cos θ)/θ² = 2 sin²(θ/2)/θ²` (the half-angle form
/// has no cancellation) and `b = (θ − sin θ)/θ³`, which cancels for small θ and is taken from
/// its series `1/6 − θ²/120 + θ⁴/5040` below θ = 10⁻² (next term θ⁶/362880 < 3·10⁻¹⁸).
pub fn so3_left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let k = skew(phi);
    let theta = theta2.sqrt();
    let a = if theta2 < 1e-16 {
        0.5 - theta2 / 24.0
    } else {
        let s = (0.5 * theta).sin();
        2.0 * s * s / theta2
    };
    let b = if theta < 1e-2 {
        1.0 / 6.0 - theta2 / 120.0 + theta2 * theta2 / 5040.0
    } else {
        (theta - theta.sin()) / (theta2 * theta)
    };
    Matrix3::identity() + a * k + b * k * k
}

/// Inverse of [`so3_left_jacobian`]: `V⁻¹ = I − ½ [φ]× + c [φ]×²` with
/// `c = (1 − (θ/2) / tan(θ/2)) / θ²`, which cancels for small θ and is taken from its series
/// `1/12 + θ²/720 + θ⁴/30240` below θ = 10⁻² (next term θ⁶/1209600 < 10⁻¹⁸).
pub fn so3_left_jacobian_inv(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let k = skew(phi);
    let theta = theta2.sqrt();
    let c = if theta < 1e-2 {
        1.0 / 12.0 + theta2 / 720.0 + theta2 * theta2 / 30240.0
    } else {
        let half = 0.5 * theta;
        (1.0 - half / half.tan()) / theta2
    };
    Matrix3::identity() - 0.5 * k + c * k * k
}

/// A rigid transform `b_from_a`: `p_b = R p_a + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Se3 {
    /// Rotation `R` (unit quaternion).
    pub rotation: UnitQuaternion<f64>,
    /// Translation `t`, in the units of the target frame.
    pub translation: Vector3<f64>,
}

impl Default for Se3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Se3 {
    /// The identity transform.
    pub fn identity() -> Self {
        Se3 {
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// Builds a transform from a rotation and a translation.
    pub fn new(rotation: UnitQuaternion<f64>, translation: Vector3<f64>) -> Self {
        Se3 {
            rotation,
            translation,
        }
    }

    /// From the export layout `[tx, ty, tz, qx, qy, qz, qw]`; the quaternion is renormalised.
    pub fn from_txyz_qxyzw(v: &[f64; 7]) -> Self {
        let q = nalgebra::Quaternion::new(v[6], v[3], v[4], v[5]);
        Se3 {
            rotation: UnitQuaternion::from_quaternion(q),
            translation: Vector3::new(v[0], v[1], v[2]),
        }
    }

    /// To the export layout `[tx, ty, tz, qx, qy, qz, qw]` (with qw ≥ 0).
    pub fn to_txyz_qxyzw(&self) -> [f64; 7] {
        let mut q = *self.rotation.quaternion();
        if q.w < 0.0 {
            q = -q;
        }
        let t = self.translation;
        [t.x, t.y, t.z, q.i, q.j, q.k, q.w]
    }

    /// From a 4×4 homogeneous matrix (the rotation block is re-orthonormalised).
    pub fn from_matrix(m: &Matrix4<f64>) -> Self {
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let rot =
            nalgebra::Rotation3::from_matrix_eps(&r, 1e-12, 100, nalgebra::Rotation3::identity());
        Se3 {
            rotation: UnitQuaternion::from_rotation_matrix(&rot),
            translation: Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        }
    }

    /// The 4×4 homogeneous matrix.
    pub fn to_matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0)
            .copy_from(&self.rotation_matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// The rotation as a 3×3 matrix.
    pub fn rotation_matrix(&self) -> Matrix3<f64> {
        self.rotation.to_rotation_matrix().into_inner()
    }

    /// The inverse transform `a_from_b`.
    pub fn inverse(&self) -> Self {
        let r_inv = self.rotation.inverse();
        Se3 {
            rotation: r_inv,
            translation: -(r_inv * self.translation),
        }
    }

    /// Composition `self · other` (apply `other` first).
    pub fn compose(&self, other: &Se3) -> Se3 {
        Se3 {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    /// Applies only the rotation to a vector.
    pub fn transform_vector(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * v
    }

    /// Group exponential of `ξ = [τ, φ]`.
    pub fn exp(xi: &Vector6<f64>) -> Se3 {
        let tau = Vector3::new(xi[0], xi[1], xi[2]);
        let phi = Vector3::new(xi[3], xi[4], xi[5]);
        Se3 {
            rotation: so3_exp(&phi),
            translation: so3_left_jacobian(&phi) * tau,
        }
    }

    /// Group logarithm, `[τ, φ]`.
    pub fn log(&self) -> Vector6<f64> {
        let phi = so3_log(&self.rotation);
        let tau = so3_left_jacobian_inv(&phi) * self.translation;
        Vector6::new(tau.x, tau.y, tau.z, phi.x, phi.y, phi.z)
    }

    /// Left retraction `Exp(ξ) · self`, the update used by the bundle adjustment.
    pub fn retract_left(&self, xi: &Vector6<f64>) -> Se3 {
        Se3::exp(xi).compose(self)
    }

    /// Adjoint `[[R, [t]× R], [0, R]]` for tangent order `[τ, φ]`.
    pub fn adjoint(&self) -> Matrix6<f64> {
        let r = self.rotation_matrix();
        let mut a = Matrix6::zeros();
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        a.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
        a.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(skew(&self.translation) * r));
        a
    }

    /// Linear interpolation of translation and slerp of rotation, `s ∈ [0, 1]`.
    pub fn interpolate(&self, other: &Se3, s: f64) -> Se3 {
        Se3 {
            rotation: self.rotation.slerp(&other.rotation, s),
            translation: self.translation * (1.0 - s) + other.translation * s,
        }
    }
}

/// A similarity transform `b_from_a`: `p_b = s R p_a + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sim3 {
    /// Scale `s > 0`.
    pub scale: f64,
    /// Rotation `R`.
    pub rotation: UnitQuaternion<f64>,
    /// Translation `t`, in the units of the target frame.
    pub translation: Vector3<f64>,
}

impl Default for Sim3 {
    fn default() -> Self {
        Self::identity()
    }
}

impl Sim3 {
    /// The identity.
    pub fn identity() -> Self {
        Sim3 {
            scale: 1.0,
            rotation: UnitQuaternion::identity(),
            translation: Vector3::zeros(),
        }
    }

    /// Applies the transform to a point.
    pub fn transform_point(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * p) + self.translation
    }

    /// The inverse transform.
    pub fn inverse(&self) -> Sim3 {
        let r_inv = self.rotation.inverse();
        let s_inv = 1.0 / self.scale;
        Sim3 {
            scale: s_inv,
            rotation: r_inv,
            translation: -(s_inv * (r_inv * self.translation)),
        }
    }

    /// Composition `self · other`.
    pub fn compose(&self, other: &Sim3) -> Sim3 {
        Sim3 {
            scale: self.scale * other.scale,
            rotation: self.rotation * other.rotation,
            translation: self.scale * (self.rotation * other.translation) + self.translation,
        }
    }

    /// Maps a rigid pose `world_from_cam` expressed in frame `a` into frame `b`
    /// (`b_from_a · world_from_cam`, with the scale applied to the translation only).
    pub fn transform_pose(&self, a_from_cam: &Se3) -> Se3 {
        Se3 {
            rotation: self.rotation * a_from_cam.rotation,
            translation: self.transform_point(&a_from_cam.translation),
        }
    }

    /// The 4×4 matrix `[[sR, t], [0, 1]]`.
    pub fn to_matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        let r = self.rotation.to_rotation_matrix().into_inner() * self.scale;
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    fn se3_from(v: [f64; 6]) -> Se3 {
        Se3::exp(&Vector6::from_row_slice(&v))
    }

    fn tangent() -> impl Strategy<Value = [f64; 6]> {
        (
            prop::array::uniform3(-3.0f64..3.0),
            prop::array::uniform3(-1.5f64..1.5),
        )
            .prop_map(|(t, r)| [t[0], t[1], t[2], r[0], r[1], r[2]])
    }

    /// Group-law tests for a transform type, generated per type (factrs / sophus style).
    macro_rules! group_laws {
        ($name:ident, $make:expr, $id:expr, $inv:expr, $mul:expr, $act:expr) => {
            mod $name {
                use super::*;
                proptest! {
                    #[test]
                    fn identity_is_neutral(a in tangent(), p in prop::array::uniform3(-5.0f64..5.0)) {
                        let x = $make(a);
                        let p = Vector3::from(p);
                        let lhs = $act(&$mul(&x, &$id), &p);
                        let rhs = $act(&x, &p);
                        prop_assert!((lhs - rhs).norm() < 1e-9);
                    }
                    #[test]
                    fn inverse_cancels(a in tangent(), p in prop::array::uniform3(-5.0f64..5.0)) {
                        let x = $make(a);
                        let p = Vector3::from(p);
                        let q = $act(&$mul(&x, &$inv(&x)), &p);
                        prop_assert!((q - p).norm() < 1e-9);
                    }
                    #[test]
                    fn composition_is_associative_on_points(a in tangent(), b in tangent(), c in tangent(),
                                                          p in prop::array::uniform3(-5.0f64..5.0)) {
                        let (x, y, z) = ($make(a), $make(b), $make(c));
                        let p = Vector3::from(p);
                        let lhs = $act(&$mul(&$mul(&x, &y), &z), &p);
                        let rhs = $act(&x, &$act(&y, &$act(&z, &p)));
                        prop_assert!((lhs - rhs).norm() < 1e-8);
                    }
                }
            }
        };
    }

    group_laws!(
        se3_laws,
        se3_from,
        Se3::identity(),
        Se3::inverse,
        Se3::compose,
        Se3::transform_point
    );
    group_laws!(
        sim3_laws,
        |a: [f64; 6]| {
            let t = se3_from(a);
            Sim3 {
                scale: 0.5 + a[0].abs(),
                rotation: t.rotation,
                translation: t.translation,
            }
        },
        Sim3::identity(),
        Sim3::inverse,
        Sim3::compose,
        Sim3::transform_point
    );

    proptest! {
        #[test]
        fn exp_log_round_trip(a in tangent()) {
            let xi = Vector6::from_row_slice(&a);
            let back = Se3::exp(&xi).log();
            prop_assert!((back - xi).norm() < 1e-9, "{back:?} vs {xi:?}");
        }

        #[test]
        fn adjoint_conjugates_exp(a in tangent(), b in tangent()) {
            let t = se3_from(a);
            let xi = Vector6::from_row_slice(&b) * 0.3;
            let lhs = t.compose(&Se3::exp(&xi)).compose(&t.inverse());
            let rhs = Se3::exp(&(t.adjoint() * xi));
            let p = Vector3::new(0.3, -1.0, 2.0);
            prop_assert!((lhs.transform_point(&p) - rhs.transform_point(&p)).norm() < 1e-8);
        }

        #[test]
        fn storage_round_trip(a in tangent()) {
            let t = se3_from(a);
            let back = Se3::from_txyz_qxyzw(&t.to_txyz_qxyzw());
            let p = Vector3::new(1.0, 2.0, 3.0);
            prop_assert!((back.transform_point(&p) - t.transform_point(&p)).norm() < 1e-12);
            let m = Se3::from_matrix(&t.to_matrix());
            prop_assert!((m.transform_point(&p) - t.transform_point(&p)).norm() < 1e-9);
        }
    }

    #[test]
    fn small_angle_exp_matches_first_order() {
        let xi = Vector6::new(1e-7, -2e-7, 3e-7, 1e-8, 2e-8, -1e-8);
        let t = Se3::exp(&xi);
        assert_relative_eq!(
            t.translation,
            Vector3::new(1e-7, -2e-7, 3e-7),
            epsilon = 1e-14
        );
    }

    /// `Log(Exp(ξ)) = ξ` to full precision across the small-angle range where the closed
    /// forms of `V` and `V⁻¹` cancel (θ − sin θ, 1 − (θ/2)/tan(θ/2)), and `V V⁻¹ = I`. The
    /// previous closed form of `V⁻¹` lost 8·10⁻⁸ of the translation at θ = 10⁻⁵.
    #[test]
    fn small_rotations_keep_relative_precision() {
        for &theta in &[
            0.0, 1e-12, 1e-9, 1e-7, 1e-5, 1e-4, 1e-3, 5e-3, 1e-2, 2e-2, 0.3, 3.0,
        ] {
            let axis = Vector3::new(0.36, -0.48, 0.8);
            let phi = axis * theta;
            let xi = Vector6::new(0.7, -1.3, 0.4, phi.x, phi.y, phi.z);
            let back = Se3::exp(&xi).log();
            let rot_err = (Vector3::new(back[3], back[4], back[5]) - phi).norm();
            assert!(
                rot_err <= 4.0 * f64::EPSILON * theta.max(f64::MIN_POSITIVE),
                "θ = {theta}: rotation error {rot_err:e}"
            );
            let trans_err =
                (Vector3::new(back[0], back[1], back[2]) - Vector3::new(0.7, -1.3, 0.4)).norm();
            assert!(
                trans_err < 1e-14,
                "θ = {theta}: translation error {trans_err:e}"
            );
            let prod = so3_left_jacobian(&phi) * so3_left_jacobian_inv(&phi);
            let id_err = (prod - Matrix3::identity()).norm();
            assert!(id_err < 1e-15, "θ = {theta}: V V⁻¹ − I = {id_err:e}");
        }
    }

    /// Both branches of the series / closed-form switches agree at the switch (θ = 10⁻²).
    #[test]
    fn series_and_closed_forms_agree_at_the_switch() {
        let theta: f64 = 1e-2;
        let b_closed = (theta - theta.sin()) / theta.powi(3);
        let b_series = 1.0 / 6.0 - theta * theta / 120.0 + theta.powi(4) / 5040.0;
        assert!(
            (b_closed - b_series).abs() < 1e-10,
            "{b_closed} vs {b_series}"
        );
        let half = 0.5 * theta;
        let c_closed = (1.0 - half / half.tan()) / (theta * theta);
        let c_series = 1.0 / 12.0 + theta * theta / 720.0 + theta.powi(4) / 30240.0;
        assert!(
            (c_closed - c_series).abs() < 1e-10,
            "{c_closed} vs {c_series}"
        );
    }

    #[test]
    fn quaternion_layout_is_scalar_last() {
        // 90° about z: q = (x, y, z, w) = (0, 0, sin 45°, cos 45°).
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let t = Se3::from_txyz_qxyzw(&[0.0, 0.0, 0.0, 0.0, 0.0, s, s]);
        let p = t.transform_point(&Vector3::new(1.0, 0.0, 0.0));
        assert_relative_eq!(p, Vector3::new(0.0, 1.0, 0.0), epsilon = 1e-12);
    }
}
