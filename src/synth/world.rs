//! The synthetic world: a closed room with a few objects, analytic ray casting, procedural
//! textures, Lambertian shading and the surface-kind labels used by the tests.
//!
//! Frame and units: the ground-truth world W of EuRoC, in metres, z up. The room is the box
//! `[-3, 3] × [-2.5, 2.5] × [0, 2.8]`; every surface is given by an analytic shape and a
//! [`Material`]. Rays are `o + t·d` with `d` not necessarily unit length, so `t` is in units
//! of `|d|` (a camera ray `R·(x, y, 1)` gives `t` = depth along the optical axis).

use nalgebra::Vector3;

/// Surface label: textured (a learned front end matches it well).
pub const LABEL_TEXTURED: u8 = 0;
/// Surface label: textureless (uniform albedo; only smooth shading).
pub const LABEL_TEXTURELESS: u8 = 1;
/// Surface label: repeating pattern (a periodic checkerboard; ambiguous matches).
pub const LABEL_REPEATING: u8 = 2;
/// Label of a pixel that sees no surface (never happens inside the closed room).
pub const LABEL_NONE: u8 = 3;

/// How a surface's albedo is generated.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Texture {
    /// Multi-octave 3-D value noise (solid texture) with the given seed, base albedo,
    /// contrast and finest-octave... base spatial frequency in cycles per metre.
    Noise {
        /// Hash seed of the lattice.
        seed: u32,
        /// Mean albedo.
        base: f64,
        /// Peak deviation from the mean.
        contrast: f64,
        /// Frequency of the first octave, cycles per metre.
        freq: f64,
    },
    /// A constant albedo.
    Uniform(f64),
    /// A smooth checkerboard of period `period` metres along the in-plane unit directions
    /// `u` and `v` (one period = one dark and one bright square).
    Checker {
        /// First pattern direction (unit, world frame).
        u: Vector3<f64>,
        /// Second pattern direction (unit, world frame).
        v: Vector3<f64>,
        /// Period in metres.
        period: f64,
    },
}

/// The appearance of one surface.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    /// The albedo generator.
    pub texture: Texture,
}

impl Material {
    /// The surface-kind label of this material.
    pub fn label(&self) -> u8 {
        match self.texture {
            Texture::Noise { .. } => LABEL_TEXTURED,
            Texture::Uniform(_) => LABEL_TEXTURELESS,
            Texture::Checker { .. } => LABEL_REPEATING,
        }
    }

    /// Albedo in [0, 1] at world point `p` (metres).
    pub fn albedo(&self, p: &Vector3<f64>) -> f64 {
        match self.texture {
            Texture::Uniform(a) => a,
            Texture::Noise {
                seed,
                base,
                contrast,
                freq,
            } => {
                let n = fbm(p * freq, seed, 5);
                // Stretch the fbm (which concentrates around 0.5) to use the contrast.
                let s = ((n - 0.5) * 2.6).clamp(-1.0, 1.0);
                (base + contrast * s).clamp(0.03, 0.97)
            }
            Texture::Checker { u, v, period } => {
                let a = std::f64::consts::TAU * p.dot(&u) / period;
                let b = std::f64::consts::TAU * p.dot(&v) / period;
                0.5 + 0.32 * (4.0 * a.sin() * b.sin()).tanh()
            }
        }
    }
}

/// An analytic shape (all axis-aligned or vertical, which is all the room needs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Shape {
    /// A solid axis-aligned box, hit from outside.
    Box {
        /// Minimum corner.
        min: Vector3<f64>,
        /// Maximum corner.
        max: Vector3<f64>,
    },
    /// A solid sphere.
    Sphere {
        /// Centre.
        centre: Vector3<f64>,
        /// Radius, metres.
        radius: f64,
    },
    /// A solid vertical cylinder standing on `base` (its bottom centre), with a top cap.
    Cylinder {
        /// Bottom centre.
        base: Vector3<f64>,
        /// Radius, metres.
        radius: f64,
        /// Height, metres.
        height: f64,
    },
}

impl Shape {
    /// True when `p` lies strictly inside the solid (with margin `eps`, metres).
    pub fn contains(&self, p: &Vector3<f64>, eps: f64) -> bool {
        match *self {
            Shape::Box { min, max } => (0..3).all(|a| p[a] > min[a] + eps && p[a] < max[a] - eps),
            Shape::Sphere { centre, radius } => (p - centre).norm() < radius - eps,
            Shape::Cylinder {
                base,
                radius,
                height,
            } => {
                let dx = p.x - base.x;
                let dy = p.y - base.y;
                (dx * dx + dy * dy).sqrt() < radius - eps
                    && p.z > base.z + eps
                    && p.z < base.z + height - eps
            }
        }
    }

    /// First intersection with `t > t_min`: `(t, outward unit normal)`.
    fn intersect(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        t_min: f64,
    ) -> Option<(f64, Vector3<f64>)> {
        match *self {
            Shape::Box { min, max } => {
                // Slab method: t_enter = max over axes of the near plane, t_exit = min of far.
                let mut t0 = f64::NEG_INFINITY;
                let mut t1 = f64::INFINITY;
                let mut axis = 0;
                let mut sign = 1.0;
                for a in 0..3 {
                    if d[a].abs() < 1e-300 {
                        if o[a] < min[a] || o[a] > max[a] {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / d[a];
                    let (near, far, s) = if inv > 0.0 {
                        ((min[a] - o[a]) * inv, (max[a] - o[a]) * inv, -1.0)
                    } else {
                        ((max[a] - o[a]) * inv, (min[a] - o[a]) * inv, 1.0)
                    };
                    if near > t0 {
                        t0 = near;
                        axis = a;
                        sign = s;
                    }
                    t1 = t1.min(far);
                }
                if t0 > t1 || t0 <= t_min {
                    return None;
                }
                let mut n = Vector3::zeros();
                n[axis] = sign;
                Some((t0, n))
            }
            Shape::Sphere { centre, radius } => {
                // |o + t d − c|² = r²  ⇒  a t² + 2 b t + c = 0.
                let oc = o - centre;
                let a = d.dot(d);
                let b = oc.dot(d);
                let c = oc.dot(&oc) - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let t = [(-b - sq) / a, (-b + sq) / a]
                    .into_iter()
                    .find(|&t| t > t_min)?;
                let n = (o + d * t - centre) / radius;
                Some((t, n))
            }
            Shape::Cylinder {
                base,
                radius,
                height,
            } => {
                let mut best: Option<(f64, Vector3<f64>)> = None;
                // Side: (ox + t dx − bx)² + (oy + t dy − by)² = r², z within [bz, bz + h].
                let (px, py) = (o.x - base.x, o.y - base.y);
                let a = d.x * d.x + d.y * d.y;
                if a > 1e-300 {
                    let b = px * d.x + py * d.y;
                    let c = px * px + py * py - radius * radius;
                    let disc = b * b - a * c;
                    if disc >= 0.0 {
                        let sq = disc.sqrt();
                        for t in [(-b - sq) / a, (-b + sq) / a] {
                            let z = o.z + t * d.z;
                            if t > t_min && z >= base.z && z <= base.z + height {
                                let n = Vector3::new(px + t * d.x, py + t * d.y, 0.0) / radius;
                                best = Some((t, n));
                                break;
                            }
                        }
                    }
                }
                // Top cap.
                if d.z.abs() > 1e-300 {
                    let t = (base.z + height - o.z) / d.z;
                    if t > t_min && best.is_none_or(|(tb, _)| t < tb) {
                        let x = px + t * d.x;
                        let y = py + t * d.y;
                        if x * x + y * y <= radius * radius {
                            best = Some((t, Vector3::new(0.0, 0.0, 1.0)));
                        }
                    }
                }
                best
            }
        }
    }
}

/// A ray hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Ray parameter (units of the ray direction's length).
    pub t: f64,
    /// The world point (metres).
    pub point: Vector3<f64>,
    /// Unit normal facing the ray's side.
    pub normal: Vector3<f64>,
    /// Index of the surface in [`Scene::materials`].
    pub surface: usize,
}

/// The room and its objects.
#[derive(Clone, Debug)]
pub struct Scene {
    /// Room minimum corner (metres, world).
    pub room_min: Vector3<f64>,
    /// Room maximum corner.
    pub room_max: Vector3<f64>,
    /// The objects; object `k` uses material `6 + k`.
    pub objects: Vec<Shape>,
    /// Materials: 0 x−, 1 x+, 2 y−, 3 y+ walls, 4 floor, 5 ceiling, then one per object.
    /// Textured: walls x±, y−, the floor, the four solid objects and the cabinet;
    /// textureless: the y+ wall (6 m × 2.8 m, partly hidden by the cabinet) and the ceiling;
    /// repeating: the two checkerboard panels.
    pub materials: Vec<Material>,
    /// Point light position (metres, world).
    pub light: Vector3<f64>,
}

/// Number of room faces (materials 0..6).
pub const ROOM_FACES: usize = 6;

/// The inward (into the room) unit normal of each room face, in [`Scene::sample_surfaces`]'s
/// order: x = min, x = max, y = min, y = max, the floor, the ceiling.
const ROOM_FACE_INWARD: [[f64; 3]; ROOM_FACES] = [
    [1.0, 0.0, 0.0],
    [-1.0, 0.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, -1.0, 0.0],
    [0.0, 0.0, 1.0],
    [0.0, 0.0, -1.0],
];

impl Scene {
    /// The fixed scene of every preset (the seed changes only noise, not the room).
    pub fn room() -> Scene {
        let noise = |seed: u32, base: f64, freq: f64| Material {
            texture: Texture::Noise {
                seed,
                base,
                contrast: 0.45,
                freq,
            },
        };
        let checker = |u: Vector3<f64>, v: Vector3<f64>| Material {
            texture: Texture::Checker { u, v, period: 0.2 },
        };
        let materials = vec![
            noise(11, 0.5, 6.0),
            noise(13, 0.5, 7.0),
            noise(17, 0.55, 6.5),
            Material {
                texture: Texture::Uniform(0.7),
            },
            noise(19, 0.45, 8.0),
            Material {
                texture: Texture::Uniform(0.8),
            },
            noise(23, 0.5, 9.0),
            noise(29, 0.5, 10.0),
            noise(31, 0.5, 9.0),
            noise(37, 0.5, 9.0),
            checker(Vector3::y(), Vector3::z()),
            checker(Vector3::y(), Vector3::z()),
            noise(41, 0.5, 9.0),
        ];
        let objects = vec![
            Shape::Box {
                min: Vector3::new(1.9, 0.4, 0.0),
                max: Vector3::new(2.5, 1.0, 0.8),
            },
            Shape::Box {
                min: Vector3::new(-2.25, -1.6, 0.0),
                max: Vector3::new(-1.55, -1.0, 0.55),
            },
            Shape::Sphere {
                centre: Vector3::new(-1.6, 1.4, 0.5),
                radius: 0.5,
            },
            Shape::Cylinder {
                base: Vector3::new(0.7, -1.8, 0.0),
                radius: 0.28,
                height: 1.7,
            },
            // Two checkerboard panels, 2 cm proud of the x+ and x− walls (their backs are
            // sunk into the walls, so nothing hidden is sampled).
            Shape::Box {
                min: Vector3::new(2.98, 0.0, 0.9),
                max: Vector3::new(3.01, 1.9, 2.4),
            },
            Shape::Box {
                min: Vector3::new(-3.01, -0.5, 0.6),
                max: Vector3::new(-2.98, 1.0, 2.0),
            },
            // A textured cabinet against the textureless y+ wall (back sunk into the wall).
            Shape::Box {
                min: Vector3::new(-1.0, 2.15, 0.0),
                max: Vector3::new(0.5, 2.51, 1.9),
            },
        ];
        Scene {
            room_min: Vector3::new(-3.0, -2.5, 0.0),
            room_max: Vector3::new(3.0, 2.5, 2.8),
            objects,
            materials,
            light: Vector3::new(0.3, -0.2, 2.5),
        }
    }

    /// Casts the ray `o + t·d` (`o` inside the room) and returns the nearest hit with
    /// `t > t_min`.
    pub fn cast(&self, o: &Vector3<f64>, d: &Vector3<f64>, t_min: f64) -> Option<Hit> {
        // Room from inside: the exit face is the nearest far plane over the axes.
        let mut best_t = f64::INFINITY;
        let mut best_surface = usize::MAX;
        let mut best_n = Vector3::zeros();
        for a in 0..3 {
            if d[a].abs() < 1e-300 {
                continue;
            }
            let (plane, face, n) = if d[a] > 0.0 {
                (self.room_max[a], 2 * a + 1, -1.0)
            } else {
                (self.room_min[a], 2 * a, 1.0)
            };
            let t = (plane - o[a]) / d[a];
            if t > t_min && t < best_t {
                best_t = t;
                best_surface = face;
                best_n = Vector3::zeros();
                best_n[a] = n;
            }
        }
        for (k, obj) in self.objects.iter().enumerate() {
            if let Some((t, n)) = obj.intersect(o, d, t_min) {
                if t < best_t {
                    best_t = t;
                    best_surface = ROOM_FACES + k;
                    best_n = n;
                }
            }
        }
        if best_surface == usize::MAX {
            return None;
        }
        Some(Hit {
            t: best_t,
            point: o + d * best_t,
            normal: best_n,
            surface: best_surface,
        })
    }

    /// Label of a surface index.
    pub fn label(&self, surface: usize) -> u8 {
        self.materials
            .get(surface)
            .map(|m| m.label())
            .unwrap_or(LABEL_NONE)
    }

    /// Shaded intensity in [0, 1] of a hit: Lambertian under a point light with mild
    /// quadratic fall-off plus an ambient term, `I = ρ (0.3 + 0.7 max(0, n·l) / (1 + 0.06 r²))`.
    /// No shadows.
    pub fn shade(&self, hit: &Hit) -> f64 {
        let Some(mat) = self.materials.get(hit.surface) else {
            return 0.0;
        };
        let rho = mat.albedo(&hit.point);
        let l = self.light - hit.point;
        let r2 = l.norm_squared();
        let cos = (hit.normal.dot(&l) / r2.sqrt()).max(0.0);
        (rho * (0.3 + 0.7 * cos / (1.0 + 0.06 * r2))).clamp(0.0, 1.0)
    }

    /// True when the segment from `from` to the surface point `to` is unobstructed
    /// (nothing closer than `to` by more than `tol` metres).
    pub fn visible(&self, from: &Vector3<f64>, to: &Vector3<f64>, tol: f64) -> bool {
        let d = to - from;
        let len = d.norm();
        if len <= tol {
            return true;
        }
        match self.cast(from, &d, 1e-9) {
            Some(h) => h.t * len >= len - tol,
            None => true,
        }
    }

    /// The directions of the repeating pattern of `surface` and its period (metres), if it
    /// has one.
    pub fn pattern(&self, surface: usize) -> Option<(Vector3<f64>, Vector3<f64>, f64)> {
        match self.materials.get(surface)?.texture {
            Texture::Checker { u, v, period } => Some((u, v, period)),
            _ => None,
        }
    }

    /// True when `p` lies inside one of the solid objects (used to drop hidden cloud points).
    pub fn inside_object(&self, p: &Vector3<f64>, eps: f64) -> bool {
        self.objects.iter().any(|o| o.contains(p, eps))
    }

    /// Samples every visible surface uniformly: a stratified grid of `spacing`-metre cells,
    /// one point per cell jittered by a deterministic hash (so density is `1/spacing²` per
    /// m²). Points hidden inside objects (e.g. the floor under a box) are dropped. Returns
    /// `(points, albedo)` in the world frame, metres.
    pub fn sample_surfaces(&self, spacing: f64) -> (Vec<[f32; 3]>, Vec<f64>) {
        let mut pts: Vec<Vector3<f64>> = Vec::new();
        let mut surf: Vec<usize> = Vec::new();
        let mn = self.room_min;
        let mx = self.room_max;
        // A rectangle `origin + a·e1 + b·e2`, a ∈ [0, la], b ∈ [0, lb].
        let rect = |origin: Vector3<f64>,
                    e1: Vector3<f64>,
                    la: f64,
                    e2: Vector3<f64>,
                    lb: f64,
                    s: usize,
                    pts: &mut Vec<Vector3<f64>>,
                    surf: &mut Vec<usize>| {
            let na = (la / spacing).round().max(1.0) as usize;
            let nb = (lb / spacing).round().max(1.0) as usize;
            for i in 0..na {
                for j in 0..nb {
                    let h = hash3(i as i64, j as i64, s as i64, 0x5eed);
                    let ja = (h & 0xffff) as f64 / 65536.0;
                    let jb = ((h >> 16) & 0xffff) as f64 / 65536.0;
                    let a = (i as f64 + ja) * la / na as f64;
                    let b = (j as f64 + jb) * lb / nb as f64;
                    pts.push(origin + e1 * a + e2 * b);
                    surf.push(s);
                }
            }
        };
        let ex = Vector3::x();
        let ey = Vector3::y();
        let ez = Vector3::z();
        let size = mx - mn;
        rect(mn, ey, size.y, ez, size.z, 0, &mut pts, &mut surf);
        rect(
            Vector3::new(mx.x, mn.y, mn.z),
            ey,
            size.y,
            ez,
            size.z,
            1,
            &mut pts,
            &mut surf,
        );
        rect(mn, ex, size.x, ez, size.z, 2, &mut pts, &mut surf);
        rect(
            Vector3::new(mn.x, mx.y, mn.z),
            ex,
            size.x,
            ez,
            size.z,
            3,
            &mut pts,
            &mut surf,
        );
        rect(mn, ex, size.x, ey, size.y, 4, &mut pts, &mut surf);
        rect(
            Vector3::new(mn.x, mn.y, mx.z),
            ex,
            size.x,
            ey,
            size.y,
            5,
            &mut pts,
            &mut surf,
        );
        for (k, obj) in self.objects.iter().enumerate() {
            let s = ROOM_FACES + k;
            match *obj {
                Shape::Box { min, max } => {
                    let sz = max - min;
                    // Six faces; the bottom one lies on the floor and is dropped below if hidden.
                    rect(min, ey, sz.y, ez, sz.z, s, &mut pts, &mut surf);
                    rect(
                        Vector3::new(max.x, min.y, min.z),
                        ey,
                        sz.y,
                        ez,
                        sz.z,
                        s,
                        &mut pts,
                        &mut surf,
                    );
                    rect(min, ex, sz.x, ez, sz.z, s, &mut pts, &mut surf);
                    rect(
                        Vector3::new(min.x, max.y, min.z),
                        ex,
                        sz.x,
                        ez,
                        sz.z,
                        s,
                        &mut pts,
                        &mut surf,
                    );
                    rect(
                        Vector3::new(min.x, min.y, max.z),
                        ex,
                        sz.x,
                        ey,
                        sz.y,
                        s,
                        &mut pts,
                        &mut surf,
                    );
                    if min.z > mn.z + 1e-6 {
                        rect(min, ex, sz.x, ey, sz.y, s, &mut pts, &mut surf);
                    }
                }
                Shape::Sphere { centre, radius } => {
                    // Archimedes: z uniform in [−r, r] and azimuth uniform is area-uniform.
                    let area = 4.0 * std::f64::consts::PI * radius * radius;
                    let nz = ((2.0 * radius) / spacing).round().max(1.0) as usize;
                    let nphi = ((area / (spacing * spacing)) / nz as f64).round().max(1.0) as usize;
                    for i in 0..nz {
                        for j in 0..nphi {
                            let h = hash3(i as i64, j as i64, s as i64, 0x5eed);
                            let ja = (h & 0xffff) as f64 / 65536.0;
                            let jb = ((h >> 16) & 0xffff) as f64 / 65536.0;
                            let z = -radius + (i as f64 + ja) * 2.0 * radius / nz as f64;
                            let phi = (j as f64 + jb) * std::f64::consts::TAU / nphi as f64;
                            let rho = (radius * radius - z * z).max(0.0).sqrt();
                            pts.push(centre + Vector3::new(rho * phi.cos(), rho * phi.sin(), z));
                            surf.push(s);
                        }
                    }
                }
                Shape::Cylinder {
                    base,
                    radius,
                    height,
                } => {
                    let circ = std::f64::consts::TAU * radius;
                    let nphi = (circ / spacing).round().max(1.0) as usize;
                    let nz = (height / spacing).round().max(1.0) as usize;
                    for i in 0..nphi {
                        for j in 0..nz {
                            let h = hash3(i as i64, j as i64, s as i64, 0x5eed);
                            let ja = (h & 0xffff) as f64 / 65536.0;
                            let jb = ((h >> 16) & 0xffff) as f64 / 65536.0;
                            let phi = (i as f64 + ja) * std::f64::consts::TAU / nphi as f64;
                            let z = (j as f64 + jb) * height / nz as f64;
                            pts.push(
                                base + Vector3::new(radius * phi.cos(), radius * phi.sin(), z),
                            );
                            surf.push(s);
                        }
                    }
                    // Top disk: r = R √u with u uniform is area-uniform.
                    let area = std::f64::consts::PI * radius * radius;
                    let nu = (radius / spacing).round().max(1.0) as usize;
                    let nphi = ((area / (spacing * spacing)) / nu as f64).round().max(1.0) as usize;
                    for i in 0..nu {
                        for j in 0..nphi {
                            let h = hash3(i as i64, j as i64, s as i64, 0x7071);
                            let ja = (h & 0xffff) as f64 / 65536.0;
                            let jb = ((h >> 16) & 0xffff) as f64 / 65536.0;
                            let r = radius * ((i as f64 + ja) / nu as f64).sqrt();
                            let phi = (j as f64 + jb) * std::f64::consts::TAU / nphi as f64;
                            pts.push(base + Vector3::new(r * phi.cos(), r * phi.sin(), height));
                            surf.push(s);
                        }
                    }
                }
            }
        }
        let mut out = Vec::with_capacity(pts.len());
        let mut albedo = Vec::with_capacity(pts.len());
        for (p, s) in pts.iter().zip(&surf) {
            // Drop points hidden by a solid object: inside one (faces touching, the walls
            // behind the panels, which are sunk into their wall), or, on a room face, with
            // an object just in front of it (the floor under a box, the cylinder and the
            // cabinet: it lies on the object's bottom face, which the strict test misses).
            if self.inside_object(p, 1e-4) {
                continue;
            }
            if let Some(n) = ROOM_FACE_INWARD.get(*s) {
                if self.inside_object(&(p + Vector3::from(*n) * 1e-3), 1e-4) {
                    continue;
                }
            }
            if (0..3).any(|a| p[a] < mn[a] - 1e-9 || p[a] > mx[a] + 1e-9) {
                continue;
            }
            out.push([p.x as f32, p.y as f32, p.z as f32]);
            albedo.push(self.materials.get(*s).map(|m| m.albedo(p)).unwrap_or(0.0));
        }
        (out, albedo)
    }

    /// Total area (m²) of the surfaces that [`Scene::sample_surfaces`] samples, before
    /// hidden parts are removed (for density checks).
    pub fn nominal_area(&self) -> f64 {
        let s = self.room_max - self.room_min;
        let mut a = 2.0 * (s.x * s.y + s.x * s.z + s.y * s.z);
        for o in &self.objects {
            a += match *o {
                Shape::Box { min, max } => {
                    // The part inside the room (wall panels are sunk into their wall).
                    let d = max.inf(&self.room_max) - min.sup(&self.room_min);
                    2.0 * (d.x * d.y + d.x * d.z + d.y * d.z)
                }
                Shape::Sphere { radius, .. } => 4.0 * std::f64::consts::PI * radius * radius,
                Shape::Cylinder { radius, height, .. } => {
                    std::f64::consts::TAU * radius * height + std::f64::consts::PI * radius * radius
                }
            };
        }
        a
    }
}

/// A 64-bit integer hash of a lattice point and a seed (SplitMix64 finaliser over a mix).
pub fn hash3(x: i64, y: i64, z: i64, seed: u64) -> u64 {
    let mut h = seed ^ 0x9e37_79b9_7f4a_7c15;
    for v in [x as u64, y as u64, z as u64] {
        h = splitmix(h ^ v.wrapping_mul(0xbf58_476d_1ce4_e5b9));
    }
    h
}

/// SplitMix64 finaliser.
pub fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A cheap lattice hash for the value noise: one SplitMix64 finaliser over the coordinates
/// multiplied by large odd constants.
fn lattice(x: i64, y: i64, z: i64, seed: u64) -> f64 {
    let h = splitmix(
        seed.wrapping_mul(0x2545_f491_4f6c_dd1d)
            ^ (x as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
            ^ (y as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f)
            ^ (z as u64).wrapping_mul(0x1656_67b1_9e37_79f9),
    );
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// 3-D value noise in [0, 1]: lattice values from [`lattice`], smoothstep-weighted
/// trilinear interpolation.
fn value_noise(p: Vector3<f64>, seed: u32) -> f64 {
    let f = p.map(f64::floor);
    let fr = p - f;
    let w = fr.map(|t| t * t * (3.0 - 2.0 * t));
    let (ix, iy, iz) = (f.x as i64, f.y as i64, f.z as i64);
    let lat = |dx: i64, dy: i64, dz: i64| lattice(ix + dx, iy + dy, iz + dz, seed as u64);
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let wx = if dx == 1 { w.x } else { 1.0 - w.x };
                let wy = if dy == 1 { w.y } else { 1.0 - w.y };
                let wz = if dz == 1 { w.z } else { 1.0 - w.z };
                acc += wx * wy * wz * lat(dx, dy, dz);
            }
        }
    }
    acc
}

/// Fractal sum of `octaves` value-noise octaves (lacunarity 2.13, gain 0.65), in [0, 1].
fn fbm(p: Vector3<f64>, seed: u32, octaves: u32) -> f64 {
    let mut sum = 0.0;
    let mut norm = 0.0;
    let mut amp = 1.0;
    let mut q = p;
    for o in 0..octaves {
        sum += amp * value_noise(q, seed.wrapping_add(o * 7919));
        norm += amp;
        amp *= 0.65;
        q *= 2.13;
    }
    sum / norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_hit_the_analytic_surfaces() {
        let s = Scene::room();
        let o = Vector3::new(0.0, 0.0, 1.4);
        // Straight up: the ceiling at t = 1.4 (ray length 1).
        let h = s.cast(&o, &Vector3::new(0.0, 0.0, 1.0), 1e-9).unwrap();
        assert!((h.t - 1.4).abs() < 1e-12 && h.surface == 5);
        assert_eq!(s.label(h.surface), LABEL_TEXTURELESS);
        // Towards +x at z = 0.4 and y = 0.7: box A's x = 1.9 face.
        let o2 = Vector3::new(0.0, 0.7, 0.4);
        let h = s.cast(&o2, &Vector3::new(2.0, 0.0, 0.0), 1e-9).unwrap();
        assert!((h.t - 0.95).abs() < 1e-12, "{}", h.t);
        assert_eq!(h.surface, ROOM_FACES);
        assert_eq!(h.normal, Vector3::new(-1.0, 0.0, 0.0));
        // Sphere: from its centre's height, along +y towards it from y = 0.
        let o3 = Vector3::new(-1.6, 0.0, 0.5);
        let h = s.cast(&o3, &Vector3::new(0.0, 1.0, 0.0), 1e-9).unwrap();
        assert!((h.t - 0.9).abs() < 1e-12, "{}", h.t);
        // Cylinder side, from the room centre along −y at x = 0.7, z = 1.
        let o4 = Vector3::new(0.7, 0.0, 1.0);
        let h = s.cast(&o4, &Vector3::new(0.0, -1.0, 0.0), 1e-9).unwrap();
        assert!((h.t - (1.8 - 0.28)).abs() < 1e-12, "{}", h.t);
        // Cylinder top, from above.
        let o5 = Vector3::new(0.7, -1.8, 2.5);
        let h = s.cast(&o5, &Vector3::new(0.0, 0.0, -1.0), 1e-9).unwrap();
        assert!((h.t - 0.8).abs() < 1e-12 && h.normal.z == 1.0);
        // Every hit point lies on its surface: re-casting from slightly before it hits at ~0.
        assert!(s.visible(&o, &Vector3::new(0.0, 0.0, 2.8), 1e-6));
        assert!(!s.visible(&o2, &Vector3::new(3.0, 0.7, 0.4), 1e-3));
    }

    #[test]
    fn no_ground_truth_point_lies_under_an_object_standing_on_the_floor() {
        let s = Scene::room();
        let (pts, _) = s.sample_surfaces(0.01);
        let floor_z = s.room_min.z as f32;
        let on_floor: Vec<_> = pts
            .iter()
            .filter(|p| (p[2] - floor_z).abs() < 1e-6)
            .collect();
        assert!(on_floor.len() > 100_000, "{}", on_floor.len());
        let mut standing = 0;
        for o in &s.objects {
            // Footprints shrunk by 1 cm, so boundary jitter does not count.
            let under = |p: &&&[f32; 3]| -> bool {
                let (x, y) = (p[0] as f64, p[1] as f64);
                match *o {
                    Shape::Box { min, max } if min.z <= s.room_min.z => {
                        x > min.x + 0.01 && x < max.x - 0.01 && y > min.y + 0.01 && y < max.y - 0.01
                    }
                    Shape::Cylinder { base, radius, .. } if base.z <= s.room_min.z => {
                        (x - base.x).hypot(y - base.y) < radius - 0.01
                    }
                    _ => false,
                }
            };
            if matches!(*o, Shape::Box { min, .. } if min.z <= s.room_min.z)
                || matches!(*o, Shape::Cylinder { base, .. } if base.z <= s.room_min.z)
            {
                standing += 1;
            }
            let n = on_floor.iter().filter(under).count();
            assert_eq!(n, 0, "{n} floor points under {o:?}");
        }
        // Both boxes, the cylinder and the cabinet stand on the floor.
        assert_eq!(standing, 4);
    }

    #[test]
    fn surface_sampling_has_the_requested_density() {
        let s = Scene::room();
        let (pts, alb) = s.sample_surfaces(0.05);
        assert_eq!(pts.len(), alb.len());
        let density = pts.len() as f64 / s.nominal_area();
        // Hidden parts (floor under objects, box bottoms) are a few percent of the area.
        assert!(
            density > 0.85 * 400.0 && density < 1.01 * 400.0,
            "{density}"
        );
        // All points are on a surface: a ray from the room centre towards each hits it.
        let o = Vector3::new(0.0, 0.0, 1.4);
        let mut on = 0;
        for p in pts.iter().step_by(97) {
            let p = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let d = p - o;
            let h = s.cast(&o, &d, 1e-9).unwrap();
            // Either this point is what the ray hits, or it is hidden behind something nearer.
            assert!(h.t <= 1.0 + 1e-5, "point beyond the first hit");
            if (h.t - 1.0).abs() < 1e-5 {
                on += 1;
            }
        }
        assert!(on > 0);
    }

    #[test]
    fn textures_have_the_intended_character() {
        let s = Scene::room();
        // Uniform walls are constant, the checker is periodic, the noise varies.
        let p = Vector3::new(0.3, 2.5, 1.2);
        let q = Vector3::new(-1.1, 2.5, 0.4);
        assert_eq!(s.materials[3].albedo(&p), s.materials[3].albedo(&q));
        let panel = ROOM_FACES + 4;
        assert_eq!(s.label(panel), LABEL_REPEATING);
        let c = Vector3::new(2.98, 0.33, 1.17);
        let a0 = s.materials[panel].albedo(&c);
        let a1 = s.materials[panel].albedo(&(c + Vector3::new(0.0, 0.2, 0.0)));
        let a2 = s.materials[panel].albedo(&(c + Vector3::new(0.0, 0.0, 0.2)));
        assert!((a0 - a1).abs() < 1e-9 && (a0 - a2).abs() < 1e-9);
        let half = s.materials[panel].albedo(&(c + Vector3::new(0.0, 0.1, 0.0)));
        assert!((a0 - half).abs() > 0.05);
        let vals: Vec<f64> = (0..50)
            .map(|i| s.materials[4].albedo(&Vector3::new(i as f64 * 0.037, 0.1, 0.0)))
            .collect();
        let mean = vals.iter().sum::<f64>() / 50.0;
        let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 50.0;
        assert!(var.sqrt() > 0.05, "{}", var.sqrt());
    }
}
