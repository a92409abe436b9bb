//! Tests of the synthetic generator against the true geometry.

use std::sync::OnceLock;

use nalgebra::Vector3;

use super::*;
use crate::geom::camera::Intrinsics;

/// The tiny preset, built once for all tests.
fn tiny() -> &'static SynthScene {
    static S: OnceLock<SynthScene> = OnceLock::new();
    S.get_or_init(|| generate_in_memory(&SynthOptions::new(Preset::Tiny, 7)).unwrap())
}

/// The tiny preset with the shared error off (independent per-edge errors only), built once.
fn tiny_unshared() -> &'static SynthScene {
    static S: OnceLock<SynthScene> = OnceLock::new();
    S.get_or_init(|| {
        let mut o = SynthOptions::new(Preset::Tiny, 7);
        o.shared_scale = 0.0;
        generate_in_memory(&o).unwrap()
    })
}

/// The contract's reprojection of coarse pixel `(u, v)` of frame i with inverse depth `d`
/// into frame j: `X_j = T_j T_i⁻¹ ((u−cx)/fx, (v−cy)/fy, 1, d)`, `π(X_j)`. Returns the
/// projection and the third homogeneous component.
fn reproject(k: &Intrinsics, ti: &Se3, tj: &Se3, u: usize, v: usize, d: f64) -> (f64, f64, f64) {
    let gij = tj.compose(&ti.inverse());
    let x = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
    // Homogeneous action: R x + t d.
    let xj = gij.rotation * x + gij.translation * d;
    (k.fx * xj.x / xj.z + k.cx, k.fy * xj.y / xj.z + k.cy, xj.z)
}

/// Iterates over (edge, pixel, residual of the true geometry, weights).
fn residuals(sc: &SynthScene, mut f: impl FnMut(usize, usize, [f64; 2], [f32; 2], f64)) {
    let ex = &sc.export;
    let tr = &sc.truth;
    let k = Intrinsics::from_array(ex.intrinsics);
    let hw = ex.h * ex.w;
    for e in 0..ex.e {
        let (i, j) = (ex.ii[e], ex.jj[e]);
        for v in 0..ex.h {
            for u in 0..ex.w {
                let p = v * ex.w + u;
                let d = tr.inv_depth[i * hw + p] as f64;
                let (x, y, z) =
                    reproject(&k, &tr.cam_from_export[i], &tr.cam_from_export[j], u, v, d);
                let o = (e * hw + p) * 2;
                let r = [ex.target[o] as f64 - x, ex.target[o + 1] as f64 - y];
                f(e, p, r, [ex.weight[o], ex.weight[o + 1]], z);
            }
        }
    }
}

#[test]
fn preset_parses_and_displays() {
    for p in [Preset::Tiny, Preset::Small, Preset::Euroc] {
        assert_eq!(p.to_string().parse::<Preset>().unwrap(), p);
    }
    assert!("huge".parse::<Preset>().is_err());
    let mut o = SynthOptions::new(Preset::Tiny, 1);
    o.image_size = Some([100, 128]);
    assert!(matches!(generate_in_memory(&o), Err(Error::Invalid(_))));
    o.image_size = Some([4096, 4096]);
    o.keyframes = Some(100);
    assert!(matches!(generate_in_memory(&o), Err(Error::Invalid(_))));
    o.image_size = None;
    o.keyframes = Some(1);
    assert!(matches!(generate_in_memory(&o), Err(Error::Invalid(_))));
    o.keyframes = None;
    o.noise_scale = f64::NAN;
    assert!(matches!(generate_in_memory(&o), Err(Error::Invalid(_))));
    o.noise_scale = 1.0;
    o.outlier_scale = -1.0;
    assert!(matches!(generate_in_memory(&o), Err(Error::Invalid(_))));
}

#[test]
fn residual_of_the_truth_has_the_stated_noise_level() {
    // σ is the independent part; the shared part is tested separately.
    let sc = tiny_unshared();
    let hw = sc.export.h * sc.export.w;
    let (mut sum, mut cnt) = ([0.0f64; 2], 0usize);
    residuals(sc, |e, p, r, w, _| {
        if sc.truth.visibility[e * hw + p] == 2
            && sc.truth.outlier[e * hw + p] == 0
            && w[0] > 0.5
            && w[1] > 0.5
        {
            let i = sc.export.ii[e];
            let sigma = sc.truth.flow_sigma[i * hw + p] as f64;
            sum[0] += (r[0] / sigma).powi(2);
            sum[1] += (r[1] / sigma).powi(2);
            cnt += 1;
        }
    });
    assert!(cnt > 2000, "{cnt} high-weight inlier pixels");
    for (c, s) in sum.iter().enumerate() {
        let rms = (s / cnt as f64).sqrt();
        assert!(
            (0.8..1.2).contains(&rms),
            "normalised RMS {rms} (component {c})"
        );
    }
}

#[test]
fn noise_follows_texture_and_scales_with_noise_scale() {
    let sc = tiny();
    let prm = &sc.settings.emulation;
    // σ is a decreasing function of the texture measure; the measure is far lower on the
    // textureless surfaces than on textured ones (medians: boundaries inflate means).
    let median = |lab: u8| {
        let mut v: Vec<f32> = sc
            .truth
            .texture
            .iter()
            .zip(&sc.truth.labels)
            .filter(|(_, l)| **l == lab)
            .map(|(t, _)| *t)
            .collect();
        assert!(v.len() > 50, "label {lab}: {} pixels", v.len());
        v.sort_by(f32::total_cmp);
        v[v.len() / 2] as f64
    };
    assert!(median(world::LABEL_TEXTURED) > 20.0 * median(world::LABEL_TEXTURELESS));
    assert!(median(world::LABEL_REPEATING) > 20.0 * median(world::LABEL_TEXTURELESS));
    assert!(prm.sigma(0.0) > 4.0 * prm.sigma(0.2));
    let mut o = SynthOptions::new(Preset::Tiny, 7);
    o.noise_scale = 2.0;
    o.keyframes = Some(4);
    let s2 = generate_in_memory(&o).unwrap();
    let p0 = s2.settings.emulation.sigma(0.03);
    assert!((p0 / prm.sigma(0.03) - 2.0).abs() < 1e-12);
}

#[test]
fn outliers_sit_on_hard_surfaces_and_are_gross() {
    let sc = tiny();
    let hw = sc.export.h * sc.export.w;
    let (mut out_hard, mut out_tex, mut n_hard, mut n_tex, mut gross, mut outs) =
        (0usize, 0usize, 0usize, 0usize, 0usize, 0usize);
    residuals(sc, |e, p, r, _, _| {
        if sc.truth.visibility[e * hw + p] != 2 {
            return;
        }
        let label = sc.truth.labels[sc.export.ii[e] * hw + p];
        let o = sc.truth.outlier[e * hw + p] == 1;
        let hard = label == world::LABEL_TEXTURELESS || label == world::LABEL_REPEATING;
        if hard {
            n_hard += 1;
            out_hard += o as usize;
        } else {
            n_tex += 1;
            out_tex += o as usize;
        }
        // One-period shifts can be under a coarse pixel on the tiny grid: count the others.
        if o && label != world::LABEL_REPEATING {
            outs += 1;
            if (r[0] * r[0] + r[1] * r[1]).sqrt() > 1.0 {
                gross += 1;
            }
        }
    });
    assert!(n_hard > 500 && n_tex > 500, "{n_hard} {n_tex}");
    let share = out_hard as f64 / (out_hard + out_tex) as f64;
    assert!(share > 0.7, "only {share} of the outliers on hard surfaces");
    let rate_hard = out_hard as f64 / n_hard as f64;
    let rate_tex = out_tex as f64 / n_tex as f64;
    assert!(rate_hard > 5.0 * rate_tex, "{rate_hard} vs {rate_tex}");
    assert!(
        gross as f64 > 0.9 * outs as f64,
        "{gross} of {outs} outliers off by > 1 px"
    );
}

#[test]
fn repeating_pattern_outliers_are_one_period_shifts() {
    // On the checker wall an outlier's target, back-projected onto the wall plane x = 3,
    // lies one period (0.2 m) from the true point along y or z.
    let sc = tiny();
    let ex = &sc.export;
    let tr = &sc.truth;
    let hw = ex.h * ex.w;
    let k = Intrinsics::from_array(ex.intrinsics);
    let scene = world::Scene::room();
    let mut checked = 0;
    for e in 0..ex.e {
        let (i, j) = (ex.ii[e], ex.jj[e]);
        let wj = tr.world_from_cam[j];
        for p in 0..hw {
            if tr.outlier[e * hw + p] != 1 || tr.labels[i * hw + p] != world::LABEL_REPEATING {
                continue;
            }
            let (u, v) = (p % ex.w, p / ex.w);
            let z = 1.0 / tr.inv_depth[i * hw + p] as f64 / tr.scale;
            let wi = tr.world_from_cam[i];
            let xw = wi.transform_point(&Vector3::new(
                (u as f64 - k.cx) / k.fx * z,
                (v as f64 - k.cy) / k.fy * z,
                z,
            ));
            if (xw.x - 2.98).abs() > 1e-3 {
                continue; // The checker panel on the x+ wall, plane x = 2.98.
            }
            let o = (e * hw + p) * 2;
            let (tx, ty) = (ex.target[o] as f64, ex.target[o + 1] as f64);
            let dir =
                wj.transform_vector(&Vector3::new((tx - k.cx) / k.fx, (ty - k.cy) / k.fy, 1.0));
            let hit = scene.cast(&wj.translation, &dir, 1e-9).unwrap();
            let t = (2.98 - wj.translation.x) / dir.x;
            let q = wj.translation + dir * t;
            let _ = hit;
            let dy = (q.y - xw.y).abs();
            let dz = (q.z - xw.z).abs();
            let shift = dy.max(dz);
            let off = dy.min(dz);
            // Flow noise (≤ ~4σ) in metres at the wall is a few centimetres at most.
            assert!((shift - 0.2).abs() < 0.08 && off < 0.08, "dy {dy} dz {dz}");
            checked += 1;
        }
    }
    assert!(checked > 20, "{checked}");
}

#[test]
fn occluded_and_out_of_view_pixels_have_near_zero_weight() {
    let sc = tiny();
    let ex = &sc.export;
    let hw = ex.h * ex.w;
    let (mut invalid, mut out_of_view_checked) = (0, 0);
    residuals(sc, |e, p, r, w, z| {
        let vis = sc.truth.visibility[e * hw + p];
        assert!(r[0].is_finite() || vis != 2);
        if vis != 2 {
            invalid += 1;
            assert!(w[0] < 0.05 && w[1] < 0.05, "weight {w:?} at invalid pixel");
        }
        // Independent check of "out of view": the true reprojection leaves the grid or its
        // homogeneous depth z_j·d_i is under the BA's 0.25 guard.
        let o = (e * hw + p) * 2;
        let x = ex.target[o] as f64 - r[0];
        let y = ex.target[o + 1] as f64 - r[1];
        let outside = z < 0.25
            || x < -1e-3
            || y < -1e-3
            || x > (ex.w - 1) as f64 + 1e-3
            || y > (ex.h - 1) as f64 + 1e-3;
        if outside {
            out_of_view_checked += 1;
            assert_ne!(
                vis, 2,
                "pixel {p} of edge {e} projects outside but is marked visible"
            );
        }
    });
    assert!(
        invalid > 100 && out_of_view_checked > 50,
        "{invalid} {out_of_view_checked}"
    );
    // Some pixels are occluded (objects in front of walls) rather than out of view.
    assert!(sc.truth.visibility.contains(&1));
    assert!(ex.target.iter().all(|t| t.is_finite()));
    assert!(ex.weight.iter().all(|w| (0.0..=1.0).contains(w)));
}

#[test]
fn weights_correlate_imperfectly_with_the_error() {
    let sc = tiny();
    let hw = sc.export.h * sc.export.w;
    let (mut w_in, mut n_in, mut w_out, mut n_out) = (0.0, 0, 0.0, 0);
    let (mut confident_out, mut timid_in) = (0, 0);
    residuals(sc, |e, p, _, w, _| {
        if sc.truth.visibility[e * hw + p] != 2 {
            return;
        }
        let m = 0.5 * (w[0] + w[1]) as f64;
        if sc.truth.outlier[e * hw + p] == 1 {
            w_out += m;
            n_out += 1;
            confident_out += (m > 0.6) as usize;
        } else {
            w_in += m;
            n_in += 1;
            timid_in += (m < 0.2) as usize;
        }
    });
    let (mi, mo) = (w_in / n_in as f64, w_out / n_out as f64);
    assert!(mi > mo + 0.2, "inlier mean weight {mi}, outlier {mo}");
    assert!(confident_out > 3, "{confident_out} confident outliers");
    assert!(timid_in > 50, "{timid_in} timid inliers");
}

#[test]
fn tiny_edges_are_droid_like() {
    let ex = &tiny().export;
    let per = ex.e as f64 / ex.n as f64;
    assert!((6.0..=16.0).contains(&per), "{per} edges per keyframe");
    let pairs: std::collections::BTreeSet<(usize, usize)> =
        ex.ii.iter().copied().zip(ex.jj.iter().copied()).collect();
    assert_eq!(pairs.len(), ex.e, "duplicate edges");
    for (&i, &j) in ex.ii.iter().zip(&ex.jj) {
        assert_ne!(i, j);
        assert!(pairs.contains(&(j, i)), "edge {i}->{j} without its reverse");
    }
    for i in 0..ex.n {
        for j in 0..ex.n {
            if i != j && i.abs_diff(j) <= 3 {
                assert!(pairs.contains(&(i, j)));
            }
        }
    }
    assert!(ex.ii.iter().zip(&ex.jj).any(|(i, j)| i.abs_diff(*j) > 3));
}

#[test]
fn euroc_edge_counts_without_rendering() {
    let st = Settings::from_options(&SynthOptions::new(Preset::Euroc, 0)).unwrap();
    let tl = st.timeline();
    let path = CameraPath::default();
    let poses: Vec<Se3> = (0..st.keyframes)
        .map(|k| path.world_from_cam(tl.tau(k)))
        .collect();
    let k = st.k_full().scaled(1.0 / 8.0);
    let edges = path::select_edges(&Scene::room(), &k, st.coarse(), &poses, &st.edge_params());
    let n = st.keyframes;
    assert_eq!(n, 300);
    assert_eq!(st.coarse(), [48, 64]);
    assert!(
        (2700..=3300).contains(&edges.len()),
        "{} edges",
        edges.len()
    );
    let mut deg = vec![0; n];
    for &(i, _) in &edges {
        deg[i] += 1;
    }
    assert!(deg.iter().all(|&d| (3..=16).contains(&d)), "{deg:?}");
    // Loop closures: the path laps the room, so some edges span more than a lap's worth.
    assert!(edges.iter().any(|&(i, j)| i.abs_diff(j) > 100));
}

#[test]
fn export_frame_scale_and_perturbation_are_droid_like() {
    let sc = tiny();
    let ex = &sc.export;
    let tr = &sc.truth;
    let mean = ex.disps.iter().map(|&d| d as f64).sum::<f64>() / ex.disps.len() as f64;
    assert!((mean - 1.0).abs() < 1e-5, "mean disparity {mean}");
    assert!(ex.disps.iter().all(|&d| d.is_finite() && d > 0.0));
    // Keyframe 0 at identity, in the estimate and in the truth.
    for p in [&ex.poses[0], &tr.cam_from_export[0]] {
        assert!(p.log().norm() < 1e-12);
    }
    // The Sim(3) maps the export frame's cameras onto the ground-truth world.
    for (k, c) in tr.cam_from_export.iter().enumerate() {
        let w = tr.world_from_export.transform_pose(&c.inverse());
        let g = tr.world_from_cam[k];
        assert!((w.translation - g.translation).norm() < 1e-9);
        assert!(w.rotation.angle_to(&g.rotation) < 1e-9);
    }
    assert!((tr.world_from_export.scale * tr.scale - 1.0).abs() < 1e-12);
    // Perturbation: small but present.
    let mut max_rot: f64 = 0.0;
    let mut max_t: f64 = 0.0;
    for (e, t) in ex.poses.iter().zip(&tr.cam_from_export).skip(1) {
        max_rot = max_rot.max(e.rotation.angle_to(&t.rotation).to_degrees());
        let ce = e.inverse().translation;
        let ct = t.inverse().translation;
        max_t = max_t.max((ce - ct).norm());
    }
    // `tiny`'s coarse pixel spans several degrees; the perturbation scales with it (×4).
    assert!(max_rot > 0.2 && max_rot < 10.0, "{max_rot}°");
    // Translation error relative to a mean depth of ~1 export unit.
    assert!(max_t > 1e-4 && max_t < 0.05, "{max_t}");
    let mut log_err = 0.0;
    for (d, t) in ex.disps.iter().zip(&tr.inv_depth) {
        log_err += ((*d as f64) / (*t as f64)).ln().abs();
    }
    let log_err = log_err / ex.disps.len() as f64;
    assert!((0.01..0.2).contains(&log_err), "{log_err}");
    // Coarse truth is the full-res truth at (8u, 8v).
    let [hh, ww] = ex.image_size;
    for k in 0..ex.n {
        for v in 0..ex.h {
            for u in 0..ex.w {
                let z = tr.depth_full[k * hh * ww + 8 * v * ww + 8 * u];
                let d = tr.inv_depth[(k * ex.h + v) * ex.w + u];
                assert!((z * d - 1.0).abs() < 1e-5);
            }
        }
    }
}

#[test]
fn damping_has_droid_magnitude() {
    let d = tiny().export.damping.as_ref().unwrap();
    let mut s: Vec<f32> = d.clone();
    s.sort_by(f32::total_cmp);
    let med = s[s.len() / 2];
    assert!(
        s[0] > 1e-4 && s[s.len() - 1] < 0.05,
        "{} {}",
        s[0],
        s[s.len() - 1]
    );
    assert!((1e-3..1e-2).contains(&med), "{med}");
}

#[test]
fn convex_upsampling_with_the_upmask_follows_depth_discontinuities() {
    let sc = tiny();
    let ex = &sc.export;
    let tr = &sc.truth;
    let Some(Upmask::Generated(g)) = &ex.upmask else {
        panic!("upmask missing")
    };
    let (h, w) = (ex.h, ex.w);
    let [hh, ww] = ex.image_size;
    let (mut err_cvx, mut err_bil, mut cnt) = (0.0, 0.0, 0);
    for k in 0..ex.n {
        let m = g(k);
        assert_eq!(m.len(), 576 * h * w);
        let d = &tr.inv_depth[k * h * w..(k + 1) * h * w];
        let at = |i: isize, j: isize| -> f64 {
            let i = i.clamp(0, h as isize - 1) as usize;
            let j = j.clamp(0, w as isize - 1) as usize;
            d[i * w + j] as f64
        };
        for y in 0..hh - 8 {
            for x in 0..ww - 8 {
                let (i, j, dy, dx) = (y / 8, x / 8, y % 8, x % 8);
                // Only pixels near a discontinuity: the 2×2 coarse cell varies > 20 %.
                let c = [
                    at(i as isize, j as isize),
                    at(i as isize, j as isize + 1),
                    at(i as isize + 1, j as isize),
                    at(i as isize + 1, j as isize + 1),
                ];
                let (lo, hi) = c
                    .iter()
                    .fold((f64::MAX, 0.0f64), |a, &v| (a.0.min(v), a.1.max(v)));
                if hi < 1.2 * lo {
                    continue;
                }
                let truth = 1.0 / tr.depth_full[k * hh * ww + y * ww + x] as f64;
                // Convex: softmax over the 9 neighbours.
                let mut logits = [0.0f64; 9];
                for (kk, l) in logits.iter_mut().enumerate() {
                    *l = m[(kk * 64 + dy * 8 + dx) * h * w + i * w + j] as f64;
                }
                let mx = logits.iter().cloned().fold(f64::MIN, f64::max);
                let (mut num, mut den) = (0.0, 0.0);
                for (kk, l) in logits.iter().enumerate() {
                    let wgt = (l - mx).exp();
                    num += wgt
                        * at(
                            i as isize + (kk / 3) as isize - 1,
                            j as isize + (kk % 3) as isize - 1,
                        );
                    den += wgt;
                }
                let cvx = num / den;
                let (fy, fx) = (dy as f64 / 8.0, dx as f64 / 8.0);
                let bil = c[0] * (1.0 - fy) * (1.0 - fx)
                    + c[1] * (1.0 - fy) * fx
                    + c[2] * fy * (1.0 - fx)
                    + c[3] * fy * fx;
                err_cvx += ((cvx - truth) / truth).powi(2);
                err_bil += ((bil - truth) / truth).powi(2);
                cnt += 1;
            }
        }
    }
    assert!(cnt > 500, "{cnt}");
    let (rc, rb) = ((err_cvx / cnt as f64).sqrt(), (err_bil / cnt as f64).sqrt());
    assert!(rc < 0.6 * rb, "convex {rc} vs bilinear {rb}");
}

#[test]
fn files_on_disk_are_euroc_like_and_deterministic() {
    let d1 = tempfile::tempdir().unwrap();
    let d2 = tempfile::tempdir().unwrap();
    let mut o = SynthOptions::new(Preset::Tiny, 3);
    o.keyframes = Some(5);
    let stages = std::sync::Mutex::new(std::collections::BTreeSet::new());
    let s1 = generate(&o, d1.path(), &|s, _, _| {
        stages.lock().unwrap().insert(s.to_string());
    })
    .unwrap();
    // The second run on one thread: identical bytes regardless of the thread count.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let s2 = pool
        .install(|| generate(&o, d2.path(), &|_, _, _| {}))
        .unwrap();
    assert_eq!(s1.bytes_written, s2.bytes_written);
    assert!(stages.lock().unwrap().len() >= 4);
    let mut files = Vec::new();
    fn walk(dir: &Path, base: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(&p, base, out);
            } else {
                out.push(p.strip_prefix(base).unwrap().to_path_buf());
            }
        }
    }
    walk(d1.path(), d1.path(), &mut files);
    files.sort();
    let mut files2 = Vec::new();
    walk(d2.path(), d2.path(), &mut files2);
    files2.sort();
    assert_eq!(files, files2);
    let mut total = 0u64;
    for f in &files {
        let a = std::fs::read(d1.path().join(f)).unwrap();
        let b = std::fs::read(d2.path().join(f)).unwrap();
        assert!(a == b, "{} differs between runs", f.display());
        total += a.len() as u64;
    }
    assert_eq!(total, s1.bytes_written);
    // PNGs: 752×480, 8-bit gray, one per keyframe, listed in data.csv.
    let csv = std::fs::read_to_string(d1.path().join("mav0/cam0/data.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows[0], "#timestamp [ns],filename");
    assert_eq!(rows.len(), 6);
    let mut cam_stamps = Vec::new();
    for r in &rows[1..] {
        let (stamp, name) = r.split_once(',').unwrap();
        assert_eq!(format!("{stamp}.png"), name);
        cam_stamps.push(stamp.parse::<u64>().unwrap());
        let img = image::open(d1.path().join("mav0/cam0/data").join(name)).unwrap();
        assert_eq!((img.width(), img.height()), (752, 480));
        assert_eq!(img.color(), image::ColorType::L8);
        let px = img.to_luma8();
        let mean = px.as_raw().iter().map(|&v| v as f64).sum::<f64>() / px.as_raw().len() as f64;
        assert!(mean > 20.0 && mean < 235.0, "{mean}");
    }
    // Ground truth: 17 columns, w-first body poses at 200 Hz that never share a camera stamp,
    // and that give the camera poses through T_BS.
    let gt = std::fs::read_to_string(d1.path().join("mav0/state_groundtruth_estimate0/data.csv"))
        .unwrap();
    let body_from_cam = path::body_from_cam();
    let sc = generate_in_memory(&o).unwrap();
    let mut gts = Vec::new();
    for line in gt.lines().skip(1) {
        let v: Vec<f64> = line.split(',').map(|s| s.parse().unwrap()).collect();
        assert_eq!(v.len(), 17);
        let stamp: u64 = line.split(',').next().unwrap().parse().unwrap();
        gts.push((stamp, v));
    }
    assert!(gts.windows(2).all(|w| w[1].0 - w[0].0 == 5_000_000));
    for (k, &cs) in cam_stamps.iter().enumerate() {
        assert!(gts.iter().all(|g| g.0 != cs));
        let (_, v) = gts.iter().min_by_key(|g| g.0.abs_diff(cs)).unwrap();
        let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            v[4], v[5], v[6], v[7],
        ));
        let wb = Se3::new(q, Vector3::new(v[1], v[2], v[3]));
        let wc = wb.compose(&body_from_cam);
        let truth = sc.truth.world_from_cam[k];
        assert!((wc.translation - truth.translation).norm() < 0.005);
        assert!(wc.rotation.angle_to(&truth.rotation) < 0.005);
    }
    // sensor.yaml: EuRoC cam0's calibration with its non-identity T_BS.
    let calib =
        crate::io::euroc::CameraCalib::read(&d1.path().join("mav0/cam0/sensor.yaml")).unwrap();
    assert_eq!(
        calib.camera,
        crate::geom::camera::PinholeRadTan::euroc_cam0()
    );
    let d = calib.body_from_cam.inverse().compose(&body_from_cam).log();
    assert!(d.norm() < 1e-9);
    assert!(calib.body_from_cam.log().norm() > 1.0);
    // The export reads back through the contract's reader and matches the in-memory one;
    // `pvfusion check` accepts the folder and matches every keyframe to an image and GT.
    let back = crate::io::frontend::read_export(d1.path().join("frontend.safetensors")).unwrap();
    assert_eq!(
        (back.n, back.e, back.h, back.w),
        (sc.export.n, sc.export.e, sc.export.h, sc.export.w)
    );
    assert_eq!(back.target, sc.export.target);
    assert_eq!(back.weight, sc.export.weight);
    assert_eq!(back.disps, sc.export.disps);
    assert_eq!(back.ii, sc.export.ii);
    assert_eq!(back.timestamps, sc.export.timestamps);
    for (a, b) in back.poses.iter().zip(&sc.export.poses) {
        assert!(a.inverse().compose(b).log().norm() < 1e-12);
    }
    assert!(matches!(back.upmask, Some(Upmask::Mapped(_))));
    let f1 = back.upmask_frame(1).unwrap().unwrap();
    let g1 = sc.export.upmask_frame(1).unwrap().unwrap();
    assert_eq!(f1.len(), g1.len());
    assert!(f1
        .iter()
        .zip(&g1)
        .all(|(a, b)| (a - b).abs() <= 0.01 * b.abs().max(1.0)));
    let report = crate::pipeline::check(d1.path(), None);
    assert!(report.is_usable(), "{:?}", report.problems);
    assert_eq!(report.keyframes_with_image, 5);
    assert_eq!(report.keyframes_with_groundtruth, 5);
    // truth.safetensors holds what the tests of other modules need.
    let tf =
        crate::io::safetensors::SafeTensorsFile::open(d1.path().join("truth/truth.safetensors"))
            .unwrap();
    let inv = tf.tensor("inv_depth").unwrap();
    assert_eq!(inv.shape(), &[5, sc.export.h, sc.export.w]);
    assert_eq!(inv.to_f32_vec(), sc.truth.inv_depth);
    assert_eq!(
        tf.tensor("outlier").unwrap().shape(),
        &[sc.export.e, sc.export.h, sc.export.w]
    );
    let sim: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d1.path().join("truth/sim3.json")).unwrap())
            .unwrap();
    let scale = sim["world_from_export"]["scale"].as_f64().unwrap();
    assert!((scale - sc.truth.world_from_export.scale).abs() < 1e-12);
    let tum =
        crate::io::trajectory::read_tum(&d1.path().join("truth/trajectory_world.txt")).unwrap();
    assert_eq!(tum.len(), 5);
    assert_eq!(tum[2].0 as u64, sc.truth.stamps[2]);
    // PLY: ~10⁴ points per m² of surface.
    let ply = std::fs::read(d1.path().join("mav0/pointcloud0/data.ply")).unwrap();
    let head = String::from_utf8_lossy(&ply[..400]);
    let n: usize = head
        .lines()
        .find_map(|l| l.strip_prefix("element vertex "))
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    assert_eq!(n, s1.gt_points);
    let area = Scene::room().nominal_area();
    assert!((n as f64 / area) > 8500.0 && (n as f64 / area) < 10100.0);
    // The observed cloud: the whole cloud's points, in order, that the mask keeps.
    let whole = crate::io::ply::read_ply(&d1.path().join("mav0/pointcloud0/data.ply")).unwrap();
    let obs = crate::io::ply::read_ply(&d1.path().join("truth/observed.ply")).unwrap();
    let k_full = Intrinsics::from_array(sc.export.intrinsics).scaled(8.0);
    let mask = observed::observed_mask(
        &Scene::room(),
        &whole.positions,
        &sc.truth.world_from_cam,
        &k_full,
        sc.export.image_size,
    );
    let kept: Vec<[f32; 3]> = whole
        .positions
        .iter()
        .zip(&mask)
        .filter(|(_, &m)| m)
        .map(|(p, _)| *p)
        .collect();
    assert_eq!(obs.positions, kept);
    assert_eq!(obs.positions.len(), s1.observed_points);
    assert!(s1.observed_points > 0 && s1.observed_points < n / 2);
}

#[test]
fn custom_size_and_zero_noise_give_exact_targets() {
    // A non-preset size and count; with zero noise and no outliers every visible target is
    // the true reprojection (up to f32 rounding), so the export is self-consistent.
    let mut o = SynthOptions::new(Preset::Small, 11);
    o.keyframes = Some(5);
    o.image_size = Some([48, 64]);
    o.noise_scale = 0.0;
    o.outlier_scale = 0.0;
    // No shared error either: it moves every inlier target off the true reprojection.
    o.shared_scale = 0.0;
    let sc = generate_in_memory(&o).unwrap();
    let ex = &sc.export;
    assert_eq!((ex.n, ex.h, ex.w, ex.image_size), (5, 6, 8, [48, 64]));
    let k = sc.settings.k_full();
    assert_eq!(
        ex.intrinsics,
        [k.fx / 8.0, k.fy / 8.0, k.cx / 8.0, k.cy / 8.0]
    );
    assert!(sc.truth.outlier.iter().all(|&v| v == 0));
    let hw = ex.h * ex.w;
    let mut visible = 0;
    residuals(&sc, |e, p, r, _, _| {
        if sc.truth.visibility[e * hw + p] == 2 {
            visible += 1;
            assert!(r[0].abs() < 1e-4 && r[1].abs() < 1e-4, "{r:?}");
        }
    });
    assert!(visible > ex.e * hw / 2, "{visible}");
}

#[test]
fn shared_field_is_smooth_unit_variance_and_seeded() {
    let prm = frontend::EmulationParams::default();
    let f = frontend::SharedField::new(&prm, 3);
    let g = frontend::SharedField::new(&prm, 3);
    let other = frontend::SharedField::new(&prm, 4);
    let (mut m1, mut m2, mut diff) = (0.0, 0.0, 0.0);
    let n = 20_000;
    for k in 0..n {
        let h = |s: u64| (world::splitmix(k as u64 * 3 + s) >> 11) as f64 / (1u64 << 53) as f64;
        let x = Vector3::new(6.0 * h(0) - 3.0, 5.0 * h(1) - 2.5, 2.8 * h(2));
        let v = f.value(&x);
        assert_eq!(v, g.value(&x), "same seed, same field");
        diff += (v - other.value(&x)).abs();
        m1 += v;
        m2 += v * v;
        // Smooth: 1 cm away the field barely changes (wavelengths ≥ 0.5 m).
        let dx = Vector3::new(0.01, 0.0, 0.0);
        assert!((f.value(&(x + dx)) - v).abs() < 0.5, "not smooth at {x:?}");
    }
    let (mean, var) = (m1 / n as f64, m2 / n as f64 - (m1 / n as f64).powi(2));
    assert!(
        mean.abs() < 0.3 && (0.5..1.6).contains(&var),
        "mean {mean} var {var}"
    );
    assert!(diff / n as f64 > 0.3, "another seed gives another field");
}

#[test]
fn shared_displacement_is_the_same_surface_for_every_keyframe() {
    // A point on the textureless wall y = +2.5 (normal towards the room) seen from two
    // camera centres: both rays meet the same displaced surface, at the same normal offset
    // a(c) g(X), and stay on their own rays.
    let prm = frontend::EmulationParams::default();
    let f = frontend::SharedField::new(&prm, 1);
    let x = Vector3::new(0.3, 2.5, 1.4);
    let nrm = Vector3::new(0.0, -1.0, 0.0);
    let t = 0.0f32; // flat patch: c = 1, a = shared_amp
    let delta = prm.shared_sigma(t) * f.value(&x);
    assert!(delta.abs() > 1e-4, "g(X) happens to vanish: {delta}");
    for c in [Vector3::new(0.0, 0.0, 1.35), Vector3::new(1.0, 0.5, 1.2)] {
        let xd = f.displaced(&prm, &c, &x, &nrm, t);
        assert!(((xd - x).dot(&nrm) - delta).abs() < 1e-12);
        let (r0, r1) = ((x - c).normalize(), (xd - c).normalize());
        assert!((r0 - r1).norm() < 1e-12, "left the pixel's ray");
    }
    // Lower texture, larger amplitude; scale 0 switches it off.
    assert!(prm.shared_sigma(0.0) > 5.0 * prm.shared_sigma(0.1));
    let off = frontend::EmulationParams {
        shared_scale: 0.0,
        ..prm.clone()
    };
    assert_eq!(off.shared_sigma(0.0), 0.0);
    assert_eq!(f.displaced(&off, &Vector3::zeros(), &x, &nrm, t), x);
}

#[test]
fn shared_error_changes_only_inlier_targets_and_visible_weights() {
    // On vs off (same seed): every random draw is the same, so only the visible inlier
    // targets and the visible pixels' weights move; outlier targets, visibility, invalid
    // pixels, damping, poses and depths are bit-identical. The shift is large on low texture and small on texture.
    let (on, off) = (tiny(), tiny_unshared());
    let (a, b) = (&on.export, &off.export);
    assert_eq!(on.truth.outlier, off.truth.outlier);
    assert_eq!(on.truth.visibility, off.truth.visibility);
    assert_eq!(a.damping, b.damping);
    assert_eq!(a.disps, b.disps);
    assert_eq!(a.poses, b.poses);
    let hw = a.h * a.w;
    let mut shift = [Vec::new(), Vec::new()];
    for e in 0..a.e {
        let i = a.ii[e];
        for p in 0..hw {
            let q = e * hw + p;
            let d = ((a.target[2 * q] - b.target[2 * q]) as f64)
                .hypot((a.target[2 * q + 1] - b.target[2 * q + 1]) as f64);
            if on.truth.visibility[q] != 2 {
                assert_eq!(d, 0.0, "edge {e} pixel {p}");
                assert_eq!(a.weight[2 * q], b.weight[2 * q]);
            } else if on.truth.outlier[q] == 1 {
                // A gross outlier's target is unchanged; its confidence, a function of the
                // pixel's expected error, covers the shared part too.
                assert_eq!(d, 0.0, "edge {e} pixel {p}");
                assert!(a.weight[2 * q] <= b.weight[2 * q] + 1e-6);
            } else {
                let lab = on.truth.labels[i * hw + p];
                if lab == world::LABEL_TEXTURED {
                    shift[0].push(d);
                } else if lab == world::LABEL_TEXTURELESS {
                    shift[1].push(d);
                }
                // The confidence covers the shared part's expected size: never higher.
                assert!(a.weight[2 * q] <= b.weight[2 * q] + 1e-6);
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (mt, ml) = (median(&mut shift[0]), median(&mut shift[1]));
    assert!(
        ml > 0.02 && ml > 4.0 * mt,
        "textureless {ml} vs textured {mt}"
    );
}

#[test]
fn shared_error_off_gives_the_previous_generator_bit_for_bit() {
    // FNV-1a 64 of the little-endian bytes of `target` then `weight` of the tiny seed-7
    // export with the shared error off. The value was computed from the files written by
    // the generator *before* the shared error existed (commit d62fd50), and
    // `pvfusion synth --shared-error 0` was checked to write byte-identical files to that
    // generator for tiny seeds 1 and 7, small seed 1 and euroc seed 1.
    let ex = &tiny_unshared().export;
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for v in ex.target.iter().chain(&ex.weight) {
        for b in v.to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    assert_eq!(
        h, 0x3bb1_c4f1_5943_b086,
        "shared-error-off export changed: {h:#x}"
    );
}
