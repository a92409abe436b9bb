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

    /// Projects a camera-frame point to pixels when it is in front of the camera
    /// (`z > 0`) and inside an `[H, W]` image, i.e. in some pixel's nearest-neighbour
    /// footprint: `−½ ≤ u < W − ½`, `−½ ≤ v < H − ½`.
    pub fn project_in_image(
        &self,
        p: &Vector3<f64>,
        image_size: [usize; 2],
    ) -> Option<Vector2<f64>> {
        if p.z <= 0.0 || p.z.is_nan() {
            return None;
        }
        let uv = self.project(p);
        let (wf, hf) = (image_size[1] as f64 - 0.5, image_size[0] as f64 - 0.5);
        (uv.x >= -0.5 && uv.y >= -0.5 && uv.x < wf && uv.y < hf).then_some(uv)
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

/// A precomputed undistort-and-resample map from a raw distorted image to an ideal pinhole
/// image (no distortion) of size `[H, W]` with intrinsics `out_intrinsics`.
///
/// For every output pixel `(x, y)` (column, row; pixel centres at integer coordinates):
/// ```text
/// n   = K_out⁻¹ (x, y)            normalised, undistorted (camera z = 1 plane)
/// raw = K_raw · distort(n)        raw (distorted) pixel
/// ```
/// Output value = bilinear sample of the raw image at `raw`. This single map reproduces a
/// front end's undistort + resize (+ bottom/right crop) step: for a DROID-style export,
/// `out_intrinsics` are the full-resolution intrinsics, i.e. 8 × the export's coarse
/// intrinsics, and `out_size` is the export's `image_size` (see [`UndistortMap::for_export`]).
/// A crop that keeps the top-left corner needs nothing more than the smaller `out_size`.
///
/// Differences from an OpenCV `undistort` + `resize` pipeline: sampling is a single bilinear
/// tap per output pixel (no area averaging when shrinking), and the geometry follows the
/// intrinsics exactly as given.
///
/// **Out-of-bounds rule:** an output pixel whose source lies outside
/// `[0, W_raw − 1] × [0, H_raw − 1]` (the raw resolution) gets value 0 in every channel;
/// [`UndistortMap::is_valid`] / [`UndistortMap::valid_mask`] report these pixels.
#[derive(Clone, Debug)]
pub struct UndistortMap {
    /// Output `[H, W]`.
    out_size: [usize; 2],
    /// Raw `[W, H]` (as [`PinholeRadTan::resolution`]).
    raw_size: [usize; 2],
    /// Source raw pixel `(u, v)` of each output pixel, row-major; NaN when the source is
    /// outside the raw image.
    src: Vec<[f64; 2]>,
}

impl UndistortMap {
    /// Largest accepted output size `H · W` (pixels), bounding the map's memory (16 B per
    /// pixel).
    pub const MAX_PIXELS: usize = 1 << 26;

    /// Builds the map for raw camera `raw`, output size `[H, W]` and output intrinsics
    /// (pixels of the output image).
    ///
    /// # Panics
    /// If `H · W` exceeds [`UndistortMap::MAX_PIXELS`]; use [`UndistortMap::try_new`] for
    /// sizes read from untrusted files.
    pub fn new(raw: &PinholeRadTan, out_size: [usize; 2], out_intrinsics: Intrinsics) -> Self {
        match Self::try_new(raw, out_size, out_intrinsics) {
            Some(m) => m,
            None => panic!(
                "UndistortMap: output size {out_size:?} exceeds {} pixels",
                Self::MAX_PIXELS
            ),
        }
    }

    /// As [`UndistortMap::new`], but `None` when `H · W` overflows or exceeds
    /// [`UndistortMap::MAX_PIXELS`].
    pub fn try_new(
        raw: &PinholeRadTan,
        out_size: [usize; 2],
        out_intrinsics: Intrinsics,
    ) -> Option<Self> {
        use rayon::prelude::*;
        let [h, w] = out_size;
        if h.checked_mul(w)? > Self::MAX_PIXELS {
            return None;
        }
        let [rw, rh] = raw.resolution;
        let (umax, vmax) = (rw as f64 - 1.0, rh as f64 - 1.0);
        let mut src = vec![[f64::NAN; 2]; h * w];
        if w > 0 {
            src.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
                for (x, s) in row.iter_mut().enumerate() {
                    let n = out_intrinsics.normalize(x as f64, y as f64);
                    let d = raw.intrinsics.denormalize(&raw.distortion.distort(&n));
                    if d.x >= 0.0 && d.x <= umax && d.y >= 0.0 && d.y <= vmax {
                        *s = [d.x, d.y];
                    }
                }
            });
        }
        Some(UndistortMap {
            out_size,
            raw_size: raw.resolution,
            src,
        })
    }

    /// The map for a DROID-style export: output intrinsics `8 × coarse_intrinsics`
    /// (full-resolution pixels) and `image_size = [H, W]` as stored in the export.
    pub fn for_export(
        raw: &PinholeRadTan,
        image_size: [usize; 2],
        coarse_intrinsics: Intrinsics,
    ) -> Self {
        UndistortMap::new(raw, image_size, coarse_intrinsics.scaled(8.0))
    }

    /// Output size `[H, W]`.
    pub fn out_size(&self) -> [usize; 2] {
        self.out_size
    }

    /// Raw image size `[W, H]` the map expects.
    pub fn raw_size(&self) -> [usize; 2] {
        self.raw_size
    }

    /// Raw pixel `(u, v)` sampled for output pixel (`row`, `col`); `None` when it lies
    /// outside the raw image or (`row`, `col`) is outside the output.
    pub fn source(&self, row: usize, col: usize) -> Option<[f64; 2]> {
        let [h, w] = self.out_size;
        if row >= h || col >= w {
            return None;
        }
        let s = self.src[row * w + col];
        (!s[0].is_nan()).then_some(s)
    }

    /// Whether output pixel (`row`, `col`) has its source inside the raw image.
    pub fn is_valid(&self, row: usize, col: usize) -> bool {
        self.source(row, col).is_some()
    }

    /// Validity of every output pixel, row-major `[H · W]`.
    pub fn valid_mask(&self) -> Vec<bool> {
        self.src.iter().map(|s| !s[0].is_nan()).collect()
    }

    /// Remaps a gray image (expected at the raw resolution; sampling is bounds-checked
    /// against the image actually given, out-of-bounds sources give 0).
    pub fn remap_gray(&self, img: &image::GrayImage) -> image::GrayImage {
        let buf = self.remap_channels::<1>(img.width(), img.height(), img.as_raw());
        let [h, w] = self.out_size;
        image::GrayImage::from_raw(w as u32, h as u32, buf).unwrap_or_default()
    }

    /// Remaps an RGB image, channel by channel (same rules as [`UndistortMap::remap_gray`]).
    pub fn remap_rgb(&self, img: &image::RgbImage) -> image::RgbImage {
        let buf = self.remap_channels::<3>(img.width(), img.height(), img.as_raw());
        let [h, w] = self.out_size;
        image::RgbImage::from_raw(w as u32, h as u32, buf).unwrap_or_default()
    }

    /// Bilinear sampling of an interleaved `C`-channel u8 image; rounding to nearest.
    fn remap_channels<const C: usize>(&self, iw: u32, ih: u32, data: &[u8]) -> Vec<u8> {
        use rayon::prelude::*;
        let [h, w] = self.out_size;
        let (iw, ih) = (iw as usize, ih as usize);
        let mut out = vec![0u8; h * w * C];
        if w == 0 || iw == 0 || ih == 0 || data.len() < iw * ih * C {
            return out;
        }
        out.par_chunks_mut(w * C)
            .zip(self.src.par_chunks(w))
            .for_each(|(orow, srow)| {
                for (x, s) in srow.iter().enumerate() {
                    let [u, v] = *s;
                    if u.is_nan() || u > (iw - 1) as f64 || v > (ih - 1) as f64 {
                        continue;
                    }
                    // u, v ≥ 0 here; floor and clamp the right/bottom neighbour at the edge.
                    let (u0, v0) = (u.floor() as usize, v.floor() as usize);
                    let (fu, fv) = (u - u0 as f64, v - v0 as f64);
                    let u1 = (u0 + 1).min(iw - 1);
                    let v1 = (v0 + 1).min(ih - 1);
                    for c in 0..C {
                        let p = |uu: usize, vv: usize| f64::from(data[(vv * iw + uu) * C + c]);
                        let top = p(u0, v0) * (1.0 - fu) + p(u1, v0) * fu;
                        let bot = p(u0, v1) * (1.0 - fu) + p(u1, v1) * fu;
                        let val = top * (1.0 - fv) + bot * fv;
                        orow[x * C + c] = val.round().clamp(0.0, 255.0) as u8;
                    }
                }
            });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_in_image_keeps_the_pixel_footprints() {
        // fx = fy = 1, principal point 0: (u, v) = (x/z, y/z); a 2 × 3 image spans
        // u ∈ [−½, 2.5), v ∈ [−½, 1.5).
        let k = Intrinsics::from_array([1.0, 1.0, 0.0, 0.0]);
        let at =
            |u: f64, v: f64, z: f64| k.project_in_image(&Vector3::new(u * z, v * z, z), [2, 3]);
        assert_eq!(at(-0.5, -0.5, 2.0), Some(Vector2::new(-0.5, -0.5)));
        assert!(at(2.49, 1.49, 1.0).is_some());
        assert!(at(2.5, 0.0, 1.0).is_none() && at(0.0, 1.5, 1.0).is_none());
        assert!(at(-0.51, 0.0, 1.0).is_none());
        assert!(k
            .project_in_image(&Vector3::new(0.0, 0.0, -1.0), [2, 3])
            .is_none());
        assert!(k
            .project_in_image(&Vector3::new(0.0, 0.0, f64::NAN), [2, 3])
            .is_none());
    }

    fn cam() -> PinholeRadTan {
        PinholeRadTan::euroc_cam0()
    }

    #[test]
    fn distort_undistort_round_trip_across_euroc_image() {
        let c = cam();
        let [w, h] = c.resolution;
        let mut worst = 0.0f64;
        for v in (0..=h).step_by(8) {
            for u in (0..=w).step_by(8) {
                let (u, v) = (u.min(w - 1) as f64, v.min(h - 1) as f64);
                let ray = c
                    .pixel_to_ray(u, v)
                    .expect("undistort converges in the image");
                let back = c.project(&(ray * 2.5)).unwrap();
                worst = worst.max((back - Vector2::new(u, v)).norm());
            }
        }
        assert!(worst < 1e-6, "round-trip error {worst} px");
        // And the other way: undistorted normalised points → distort → undistort.
        for i in 0..50 {
            let n = Vector2::new(-0.75 + 0.03 * i as f64, 0.5 - 0.02 * i as f64);
            let d = c.distortion.distort(&n);
            let n2 = c.distortion.undistort(&d).unwrap();
            let px = (c.intrinsics.denormalize(&n2) - c.intrinsics.denormalize(&n)).norm();
            assert!(px < 1e-6, "{px}");
        }
    }

    #[test]
    fn distort_jacobian_matches_finite_differences() {
        // Larger coefficients than EuRoC's so that every term matters.
        let rt = RadTan::from_array([-0.3, 0.09, 0.004, -0.003]);
        let h = 1e-6;
        for &(x, y) in &[
            (0.0, 0.0),
            (0.3, -0.2),
            (-0.7, 0.45),
            (0.55, 0.6),
            (-0.1, -0.8),
        ] {
            let n = Vector2::new(x, y);
            let j = rt.distort_jacobian(&n);
            for k in 0..2 {
                let mut e = Vector2::zeros();
                e[k] = h;
                let fd = (rt.distort(&(n + e)) - rt.distort(&(n - e))) / (2.0 * h);
                for r in 0..2 {
                    assert!(
                        (j[(r, k)] - fd[r]).abs() < 1e-8,
                        "J[{r},{k}] {} vs {}",
                        j[(r, k)],
                        fd[r]
                    );
                }
            }
        }
    }

    /// Analytic pattern as a function of undistorted normalised coordinates.
    fn pattern(n: &Vector2<f64>, phase: f64) -> f64 {
        127.5 + 90.0 * (6.0 * n.x + phase).sin() * (5.0 * n.y - phase).cos()
    }

    fn render_raw(c: &PinholeRadTan, phase: f64) -> image::GrayImage {
        let [w, h] = c.resolution;
        image::GrayImage::from_fn(w as u32, h as u32, |u, v| {
            let ray = c.pixel_to_ray(u as f64, v as f64).unwrap();
            let val = pattern(&Vector2::new(ray.x, ray.y), phase);
            image::Luma([val.round().clamp(0.0, 255.0) as u8])
        })
    }

    #[test]
    fn remap_undistorts_analytic_pattern() {
        let c = cam();
        let raw = render_raw(&c, 0.0);
        // DROID-like output: 0.7 × resolution, intrinsics scaled accordingly.
        let out_k = Intrinsics::from_array([321.0, 320.1, 257.0, 173.8]);
        let map = UndistortMap::new(&c, [336, 526], out_k);
        let out = map.remap_gray(&raw);
        assert_eq!(out.dimensions(), (526, 336));
        let mut worst = 0.0f64;
        let mut checked = 0;
        for y in 10..326 {
            for x in 10..516 {
                if !map.is_valid(y, x) {
                    continue;
                }
                let want = pattern(&out_k.normalize(x as f64, y as f64), 0.0);
                let got = f64::from(out.get_pixel(x as u32, y as u32).0[0]);
                worst = worst.max((got - want).abs());
                checked += 1;
            }
        }
        assert!(checked > 150_000, "{checked}");
        // Quantisation (±0.5 twice) plus bilinear error of a smooth pattern.
        assert!(worst < 2.5, "worst error {worst}");
        // A wrong model (no distortion) must fail the same check: the test has teeth.
        let naive = PinholeRadTan {
            distortion: RadTan::default(),
            ..c
        };
        let bad = UndistortMap::new(&naive, [336, 526], out_k).remap_gray(&raw);
        let x = 40;
        let y = 40;
        let want = pattern(&out_k.normalize(x as f64, y as f64), 0.0);
        assert!((f64::from(bad.get_pixel(x, y).0[0]) - want).abs() > 5.0);
    }

    #[test]
    fn remap_rgb_per_channel_and_identity_is_exact() {
        let c = cam();
        let g: Vec<_> = [0.0, 1.0, 2.0]
            .iter()
            .map(|&ph| render_raw(&c, ph))
            .collect();
        let [w, h] = c.resolution;
        let rgb = image::RgbImage::from_fn(w as u32, h as u32, |u, v| {
            image::Rgb([
                g[0].get_pixel(u, v).0[0],
                g[1].get_pixel(u, v).0[0],
                g[2].get_pixel(u, v).0[0],
            ])
        });
        let k = Intrinsics::from_array([300.0, 300.0, 250.0, 170.0]);
        let map = UndistortMap::new(&c, [340, 500], k);
        let out = map.remap_rgb(&rgb);
        for (ch, gi) in g.iter().enumerate() {
            let one = map.remap_gray(gi);
            assert!(out
                .pixels()
                .zip(one.pixels())
                .all(|(a, b)| a.0[ch] == b.0[0]));
        }
        // No distortion + same intrinsics and size: every source is an integer pixel.
        let ideal = PinholeRadTan {
            distortion: RadTan::default(),
            ..c
        };
        let id = UndistortMap::new(&ideal, [h, w], c.intrinsics);
        assert!(id.valid_mask().iter().all(|&v| v));
        assert_eq!(id.remap_gray(&g[1]), g[1]);
        // Half-pixel shift of the principal point: exact average of neighbours.
        let img = image::GrayImage::from_fn(8, 4, |u, _| image::Luma([(u * 20) as u8]));
        let small = PinholeRadTan {
            intrinsics: Intrinsics::from_array([10.0, 10.0, 3.5, 1.0]),
            distortion: RadTan::default(),
            resolution: [8, 4],
        };
        let m = UndistortMap::new(
            &small,
            [4, 7],
            Intrinsics::from_array([10.0, 10.0, 3.0, 1.0]),
        );
        let o = m.remap_gray(&img);
        for x in 0..7u32 {
            assert_eq!(o.get_pixel(x, 2).0[0], (x * 20 + 10) as u8);
        }
    }

    #[test]
    fn out_of_bounds_sources_are_zero_and_masked() {
        let c = cam();
        let raw = image::GrayImage::from_pixel(752, 480, image::Luma([200]));
        // Wide output field of view: corners fall outside the raw image.
        let k = Intrinsics::from_array([200.0, 200.0, 300.0, 200.0]);
        let map = UndistortMap::new(&c, [400, 600], k);
        let out = map.remap_gray(&raw);
        let mask = map.valid_mask();
        let (mut inside, mut outside) = (0, 0);
        for y in 0..400 {
            for x in 0..600 {
                // Independent oracle: project the ray through the raw camera.
                let n = k.normalize(x as f64, y as f64);
                let p = c.project(&Vector3::new(n.x, n.y, 1.0)).unwrap();
                let in_raw = p.x >= 0.0 && p.x <= 751.0 && p.y >= 0.0 && p.y <= 479.0;
                assert_eq!(mask[y * 600 + x], in_raw);
                assert_eq!(map.is_valid(y, x), in_raw);
                let v = out.get_pixel(x as u32, y as u32).0[0];
                if in_raw {
                    inside += 1;
                    assert_eq!(v, 200);
                } else {
                    outside += 1;
                    assert_eq!(v, 0);
                }
            }
        }
        assert!(inside > 1000 && outside > 1000, "{inside} {outside}");
        assert!(map.source(400, 0).is_none());
        assert!(UndistortMap::try_new(&c, [usize::MAX, 2], k).is_none());
        assert!(UndistortMap::try_new(&c, [1 << 14, 1 << 13], k).is_none());
        // A smaller image than the map expects never panics; sources beyond it give 0.
        let tiny = image::GrayImage::from_pixel(10, 10, image::Luma([9]));
        let o = map.remap_gray(&tiny);
        assert_eq!(o.dimensions(), (600, 400));
        assert_eq!(o.get_pixel(300, 200).0[0], 0);
    }

    #[test]
    fn for_export_scales_coarse_intrinsics_by_eight() {
        let c = cam();
        let coarse = Intrinsics::from_array([42.2, 42.15, 33.8, 22.9]);
        let a = UndistortMap::for_export(&c, [352, 552], coarse);
        let b = UndistortMap::new(&c, [352, 552], coarse.scaled(8.0));
        assert_eq!(a.out_size(), [352, 552]);
        assert_eq!(a.source(100, 200), b.source(100, 200));
        let n = coarse.scaled(8.0).normalize(200.0, 100.0);
        let want = c.project(&Vector3::new(n.x, n.y, 1.0)).unwrap();
        let got = a.source(100, 200).unwrap();
        assert!((got[0] - want.x).abs() < 1e-12 && (got[1] - want.y).abs() < 1e-12);
    }
}
