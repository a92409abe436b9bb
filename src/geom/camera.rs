//! Pinhole camera with radial-tangential (Brown-Conrady / OpenCV `k1 k2 p1 p2`) distortion.
//!
//! Frames and units: camera coordinates are right-handed with z forward, x right, y down,
//! in the units of the scene (metres for EuRoC). Pixel coordinates have (0, 0) at the centre
//! of the top-left pixel (OpenCV convention).
//!
//! Distortion of normalised coordinates `(x, y)`, r² = x² + y²:
//! ```text
//! x_d = x (1 + k1 r² + k2 r⁴) + 2 p1 x y + p2 (r² + 2 x²)
//! y_d = y (1 + k1 r² + k2 r⁴) + p1 (r² + 2 y²) + 2 p2 x y
//! ```
//! and pixel `u = fx x_d + cx`, `v = fy y_d + cy`.

use nalgebra::{Matrix2, Vector2, Vector3};

/// Pinhole intrinsics `[fx, fy, cx, cy]`, in pixels of the image they describe.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

impl Intrinsics {
    /// From `[fx, fy, cx, cy]`.
    pub fn from_array(a: [f64; 4]) -> Self {
        Intrinsics {
            fx: a[0],
            fy: a[1],
            cx: a[2],
            cy: a[3],
        }
    }

    /// As `[fx, fy, cx, cy]`.
    pub fn to_array(&self) -> [f64; 4] {
        [self.fx, self.fy, self.cx, self.cy]
    }

    /// All four values multiplied by `s` (e.g. 8 for coarse → full resolution in DROID's
    /// convention, where coarse pixel `u` sits at full-resolution `8u`).
    pub fn scaled(&self, s: f64) -> Self {
        Intrinsics {
            fx: self.fx * s,
            fy: self.fy * s,
            cx: self.cx * s,
            cy: self.cy * s,
        }
    }

    /// Projects a camera-frame point (z > 0 required by the caller) to pixels, no distortion.
    pub fn project(&self, p: &Vector3<f64>) -> Vector2<f64> {
        Vector2::new(self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy)
    }

    /// Pixel to normalised coordinates `((u − cx)/fx, (v − cy)/fy)`.
    pub fn normalize(&self, u: f64, v: f64) -> Vector2<f64> {
        Vector2::new((u - self.cx) / self.fx, (v - self.cy) / self.fy)
    }

    /// Normalised coordinates to pixels.
    pub fn denormalize(&self, n: &Vector2<f64>) -> Vector2<f64> {
        Vector2::new(self.fx * n.x + self.cx, self.fy * n.y + self.cy)
    }
}

/// Radial-tangential distortion coefficients `[k1, k2, p1, p2]` (OpenCV order).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct RadTan {
    /// Radial coefficient of r².
    pub k1: f64,
    /// Radial coefficient of r⁴.
    pub k2: f64,
    /// First tangential coefficient.
    pub p1: f64,
    /// Second tangential coefficient.
    pub p2: f64,
}

impl RadTan {
    /// From `[k1, k2, p1, p2]`.
    pub fn from_array(a: [f64; 4]) -> Self {
        RadTan {
            k1: a[0],
            k2: a[1],
            p1: a[2],
            p2: a[3],
        }
    }

    /// Distorts normalised coordinates.
    pub fn distort(&self, n: &Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Jacobian of [`RadTan::distort`] with respect to `(x, y)`.
    pub fn distort_jacobian(&self, n: &Vector2<f64>) -> Matrix2<f64> {
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        let dradial = 2.0 * self.k1 + 4.0 * self.k2 * r2; // d radial / d r² times 2
        let dxdx = radial + x * dradial * x + 2.0 * self.p1 * y + 6.0 * self.p2 * x;
        let dxdy = x * dradial * y + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
        let dydx = y * dradial * x + 2.0 * self.p1 * x + 2.0 * self.p2 * y;
        let dydy = radial + y * dradial * y + 6.0 * self.p1 * y + 2.0 * self.p2 * x;
        Matrix2::new(dxdx, dxdy, dydx, dydy)
    }

    /// Inverts [`RadTan::distort`] by Gauss-Newton from the distorted point; converges to
    /// machine precision inside the valid field of view. Returns `None` if it does not
    /// converge (far outside the calibrated region).
    pub fn undistort(&self, d: &Vector2<f64>) -> Option<Vector2<f64>> {
        let mut n = *d;
        for _ in 0..50 {
            let err = self.distort(&n) - d;
            if err.norm() < 1e-14 {
                return Some(n);
            }
            let j = self.distort_jacobian(&n);
            let step = j.try_inverse()? * err;
            n -= step;
            if !n.x.is_finite() || !n.y.is_finite() {
                return None;
            }
        }
        let err = self.distort(&n) - d;
        (err.norm() < 1e-10).then_some(n)
    }
}

/// A pinhole camera with radial-tangential distortion (EuRoC `cam0`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PinholeRadTan {
    /// Intrinsics of the raw (distorted) image.
    pub intrinsics: Intrinsics,
    /// Distortion coefficients.
    pub distortion: RadTan,
    /// Raw image size `[width, height]` in pixels.
    pub resolution: [usize; 2],
}

impl PinholeRadTan {
    /// EuRoC `cam0`'s calibration (`mav0/cam0/sensor.yaml`, identical in every sequence).
    pub fn euroc_cam0() -> Self {
        PinholeRadTan {
            intrinsics: Intrinsics {
                fx: 458.654,
                fy: 457.296,
                cx: 367.215,
                cy: 248.375,
            },
            distortion: RadTan {
                k1: -0.28340811,
                k2: 0.07395907,
                p1: 0.00019359,
                p2: 1.76187114e-05,
            },
            resolution: [752, 480],
        }
    }

    /// Projects a camera-frame point to raw (distorted) pixels; `None` behind the camera.
    pub fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p.z <= 0.0 {
            return None;
        }
        let n = Vector2::new(p.x / p.z, p.y / p.z);
        Some(self.intrinsics.denormalize(&self.distortion.distort(&n)))
    }

    /// The unit-z ray `(x, y, 1)` through raw pixel `(u, v)`; `None` if undistortion fails.
    pub fn pixel_to_ray(&self, u: f64, v: f64) -> Option<Vector3<f64>> {
        let n = self
            .distortion
            .undistort(&self.intrinsics.normalize(u, v))?;
        Some(Vector3::new(n.x, n.y, 1.0))
    }
}
