//! Ray-frustum sampling for the volume-rendering regularisation (docs/design.md §3).
//!
//! One ray per downsampled pixel: downsampled pixel `(i, j)` covers full-resolution
//! pixels `[j·f, (j+1)·f)`, so its centre is `u = j·f + (f−1)/2` (OpenCV convention:
//! integer coordinates are pixel centres). Samples are uniform in camera z (depth) from
//! `near` to `far` inclusive. The pixel → camera map is `(post · K)⁻¹`, `post` being the
//! optional 3×3 image-augmentation transform.

use rayon::prelude::*;

use crate::alloc::advised_vec;
use crate::error::{require_finite, KernelError, Result};
use crate::output::{assume_written, rows_mut, uninit_slots};

/// What to sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayConfig {
    /// Full-resolution image size `(height, width)` that the intrinsics refer to.
    pub image_hw: [usize; 2],
    /// Downsample factor `f` (the paper: 16).
    pub downsample: usize,
    /// Samples per ray (the paper: 112).
    pub n_samples: usize,
    pub near: f32,
    pub far: f32,
    /// `[x_lo, y_lo, z_lo, x_hi, y_hi, z_hi]` of the volume, for `valid` and `grid`.
    pub volume: Option<[f64; 6]>,
    /// Also produce normalised `grid_sample` coordinates (needs `volume`).
    pub with_grid: bool,
}

/// Output of [`ray_samples`] for `N` cameras, `Hd × Wd` rays each, `S` samples.
#[derive(Debug, Clone, PartialEq)]
pub struct RaySamples {
    pub num_cameras: usize,
    pub rays_hw: [usize; 2],
    pub n_samples: usize,
    /// `(S,)` camera-z of the samples.
    pub depths: Vec<f32>,
    /// `(N, Hd, Wd, S, 3)` sample points in the LiDAR frame.
    pub points: Vec<f32>,
    /// `(N, Hd, Wd, S)` metric distance along the ray to the next sample (the last
    /// sample repeats the previous spacing).
    pub deltas: Vec<f32>,
    /// `(N, Hd, Wd, 3)` unit ray directions in the LiDAR frame.
    pub directions: Vec<f32>,
    /// `(N, Hd, Wd)` metres along the ray per metre of camera depth.
    pub depth_to_distance: Vec<f32>,
    /// `(N, Hd, Wd, 3)` ray origins (camera centres) in the LiDAR frame.
    pub origins: Vec<f32>,
    /// `(N, Hd, Wd, S)` whether the sample lies in `[lo, hi)` of the volume.
    pub valid: Option<Vec<bool>>,
    /// `(N, Hd, Wd, S, 3)` coordinates for `grid_sample(align_corners=False)` on a
    /// `(B, C, X, Y, Z)` volume: last axis ordered `(z, y, x)`, each in `[-1, 1]`.
    pub grid: Option<Vec<f32>>,
}

fn mat3_mul(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    let mut out = [0.0; 9];
    for r in 0..3 {
        for c in 0..3 {
            out[r * 3 + c] = (0..3).map(|k| a[r * 3 + k] * b[k * 3 + c]).sum();
        }
    }
    out
}

/// Inverse by the adjugate; `None` when (numerically) singular.
fn mat3_inv(m: &[f64; 9]) -> Option<[f64; 9]> {
    let c = |r: usize, k: usize| m[r * 3 + k];
    let cof = [
        c(1, 1) * c(2, 2) - c(1, 2) * c(2, 1),
        c(0, 2) * c(2, 1) - c(0, 1) * c(2, 2),
        c(0, 1) * c(1, 2) - c(0, 2) * c(1, 1),
        c(1, 2) * c(2, 0) - c(1, 0) * c(2, 2),
        c(0, 0) * c(2, 2) - c(0, 2) * c(2, 0),
        c(0, 2) * c(1, 0) - c(0, 0) * c(1, 2),
        c(1, 0) * c(2, 1) - c(1, 1) * c(2, 0),
        c(0, 1) * c(2, 0) - c(0, 0) * c(2, 1),
        c(0, 0) * c(1, 1) - c(0, 1) * c(1, 0),
    ];
    let det = c(0, 0) * cof[0] + c(0, 1) * cof[3] + c(0, 2) * cof[6];
    let scale = m.iter().fold(0.0f64, |s, v| s.max(v.abs()));
    if !det.is_finite() || det.abs() <= 1e-12 * scale.powi(3) {
        return None;
    }
    Some(cof.map(|v| v / det))
}

fn to_f64<const N: usize>(s: &[f32]) -> [f64; N] {
    std::array::from_fn(|i| s[i] as f64)
}

/// The `S` sample depths: `near + (far − near) · s / (S − 1)`, computed in f64.
pub fn sample_depths(near: f32, far: f32, n: usize) -> Vec<f32> {
    (0..n)
        .map(|s| (near as f64 + (far as f64 - near as f64) * s as f64 / (n - 1) as f64) as f32)
        .collect()
}

/// Per-camera geometry: pixel → camera-direction map, rotation and translation.
struct Camera {
    pixel_to_cam: [f64; 9],
    rot: [f64; 9],
    trans: [f32; 3],
}

fn cameras(intrinsics: &[f32], cam_to_lidar: &[f32], post: Option<&[f32]>) -> Result<Vec<Camera>> {
    if !intrinsics.len().is_multiple_of(9) {
        return Err(KernelError::invalid(
            "intrinsics",
            "must have shape (..., 3, 3)",
        ));
    }
    let n = intrinsics.len() / 9;
    if cam_to_lidar.len() != n * 16 {
        return Err(KernelError::invalid(
            "cam_to_lidar",
            format!("must have shape (..., 4, 4) with {n} cameras like intrinsics"),
        ));
    }
    require_finite("intrinsics", intrinsics)?;
    require_finite("cam_to_lidar", cam_to_lidar)?;
    if let Some(p) = post {
        if p.len() != n * 9 {
            return Err(KernelError::invalid(
                "post_transform",
                format!("must have shape (..., 3, 3) with {n} cameras"),
            ));
        }
        require_finite("post_transform", p)?;
    }
    (0..n)
        .map(|c| {
            let k: [f64; 9] = to_f64(&intrinsics[c * 9..]);
            let m = match post {
                Some(p) => mat3_mul(&to_f64(&p[c * 9..]), &k),
                None => k,
            };
            let pixel_to_cam = mat3_inv(&m).ok_or_else(|| {
                KernelError::invalid(
                    if post.is_some() {
                        "post_transform"
                    } else {
                        "intrinsics"
                    },
                    format!("camera {c}: the pixel projection is singular"),
                )
            })?;
            let t = &cam_to_lidar[c * 16..(c + 1) * 16];
            if t[12] != 0.0 || t[13] != 0.0 || t[14] != 0.0 || t[15] != 1.0 {
                return Err(KernelError::invalid(
                    "cam_to_lidar",
                    format!(
                        "camera {c}: last row must be [0, 0, 0, 1], got {:?}",
                        &t[12..]
                    ),
                ));
            }
            let rot = [t[0], t[1], t[2], t[4], t[5], t[6], t[8], t[9], t[10]].map(|v| v as f64);
            Ok(Camera {
                pixel_to_cam,
                rot,
                trans: [t[3], t[7], t[11]],
            })
        })
        .collect()
}

fn check_config(cfg: &RayConfig) -> Result<[usize; 2]> {
    if cfg.downsample == 0 {
        return Err(KernelError::invalid("downsample", "must be >= 1"));
    }
    let [h, w] = cfg.image_hw;
    if h < cfg.downsample || w < cfg.downsample {
        return Err(KernelError::invalid(
            "image_size",
            format!(
                "({h}, {w}) is smaller than the downsample factor {}",
                cfg.downsample
            ),
        ));
    }
    if cfg.n_samples < 2 {
        return Err(KernelError::invalid(
            "n_samples",
            format!("must be >= 2, got {}", cfg.n_samples),
        ));
    }
    if !(cfg.near.is_finite() && cfg.near >= 0.0) {
        return Err(KernelError::invalid(
            "near",
            format!("must be finite and >= 0, got {}", cfg.near),
        ));
    }
    if !(cfg.far.is_finite() && cfg.far > cfg.near) {
        return Err(KernelError::invalid(
            "far",
            format!("must be finite and > near, got {}", cfg.far),
        ));
    }
    if let Some(v) = cfg.volume {
        if v.iter().any(|x| !x.is_finite()) || (0..3).any(|a| v[a + 3] <= v[a]) {
            return Err(KernelError::invalid(
                "pc_range",
                format!("must be finite with hi > lo per axis, got {v:?}"),
            ));
        }
    } else if cfg.with_grid {
        return Err(KernelError::invalid(
            "pc_range",
            "grid coordinates need the volume range",
        ));
    }
    Ok([h / cfg.downsample, w / cfg.downsample])
}

/// Samples `n_samples` points on every pixel-centre ray of every camera.
/// `intrinsics` is `(N, 3, 3)`, `cam_to_lidar` `(N, 4, 4)`, `post` `(N, 3, 3)`, row-major.
// Several output rows are indexed by the same axis; indices read clearest.
#[allow(clippy::needless_range_loop)]
pub fn ray_samples(
    intrinsics: &[f32],
    cam_to_lidar: &[f32],
    post: Option<&[f32]>,
    cfg: &RayConfig,
) -> Result<RaySamples> {
    let [hd, wd] = check_config(cfg)?;
    let cams = cameras(intrinsics, cam_to_lidar, post)?;
    let s_n = cfg.n_samples;
    let depths = sample_depths(cfg.near, cfg.far, s_n);
    let steps: Vec<f32> = (0..s_n)
        .map(|s| {
            if s + 1 < s_n {
                depths[s + 1] - depths[s]
            } else {
                depths[s] - depths[s - 1]
            }
        })
        .collect();
    let rays = cams.len() * hd * wd;
    let f = cfg.downsample;
    let half = (f as f64 - 1.0) / 2.0;

    // Outputs are written once each, straight into fresh (huge-page advised) buffers:
    // zero-filling ~100 MB first would cost as much as computing it. Every output is
    // contiguous per ray, so each ray gets its own rows.
    let mut points: Vec<f32> = advised_vec(rays * s_n * 3);
    let mut deltas: Vec<f32> = advised_vec(rays * s_n);
    let mut directions: Vec<f32> = advised_vec(rays * 3);
    let mut depth_to_distance: Vec<f32> = advised_vec(rays);
    let mut origins: Vec<f32> = advised_vec(rays * 3);
    let mut valid: Option<Vec<bool>> = cfg.volume.map(|_| advised_vec(rays * s_n));
    let mut grid: Option<Vec<f32>> = cfg.with_grid.then(|| advised_vec(rays * s_n * 3));
    let volume_f32 = cfg.volume.map(|v| {
        let lo = [v[0] as f32, v[1] as f32, v[2] as f32];
        let hi = [v[3] as f32, v[4] as f32, v[5] as f32];
        let scale = [0, 1, 2].map(|a| (2.0 / (v[a + 3] - v[a])) as f32);
        (lo, hi, scale)
    });
    let valid_rows = rows_mut(
        valid.as_mut().map(|v| uninit_slots(v, rays * s_n)),
        s_n,
        rays,
    );
    let grid_rows = rows_mut(
        grid.as_mut().map(|g| uninit_slots(g, rays * s_n * 3)),
        s_n * 3,
        rays,
    );

    uninit_slots(&mut points, rays * s_n * 3)
        .par_chunks_mut(s_n * 3)
        .zip(uninit_slots(&mut deltas, rays * s_n).par_chunks_mut(s_n))
        .zip(uninit_slots(&mut directions, rays * 3).par_chunks_mut(3))
        .zip(uninit_slots(&mut depth_to_distance, rays).par_iter_mut())
        .zip(uninit_slots(&mut origins, rays * 3).par_chunks_mut(3))
        .zip(valid_rows.into_par_iter().zip(grid_rows))
        .enumerate()
        .with_min_len(64)
        .for_each(|(ray, (((((pts, dlt), dir), scale), orig), (vld, grd)))| {
            let cam = &cams[ray / (hd * wd)];
            let (i, j) = ((ray / wd) % hd, ray % wd);
            let (u, v) = ((j * f) as f64 + half, (i * f) as f64 + half);
            let m = &cam.pixel_to_cam;
            let dc = [0, 1, 2].map(|r| m[r * 3] * u + m[r * 3 + 1] * v + m[r * 3 + 2]);
            let dc = dc.map(|x| x / dc[2]);
            let r = &cam.rot;
            let dlid =
                [0, 1, 2].map(|a| r[a * 3] * dc[0] + r[a * 3 + 1] * dc[1] + r[a * 3 + 2] * dc[2]);
            let norm = (dlid[0] * dlid[0] + dlid[1] * dlid[1] + dlid[2] * dlid[2]).sqrt();
            let d32 = dlid.map(|x| x as f32);
            let norm32 = norm as f32;
            scale.write(norm32);
            for a in 0..3 {
                dir[a].write((dlid[a] / norm) as f32);
                orig[a].write(cam.trans[a]);
            }
            let (mut vld, mut grd) = (vld, grd);
            for s in 0..s_n {
                let z = depths[s];
                let p = [0, 1, 2].map(|a| cam.trans[a] + z * d32[a]);
                for a in 0..3 {
                    pts[s * 3 + a].write(p[a]);
                }
                dlt[s].write(steps[s] * norm32);
                if let Some((lo, hi, sc)) = volume_f32 {
                    if let Some(vr) = vld.as_deref_mut() {
                        vr[s].write((0..3).all(|a| p[a] >= lo[a] && p[a] < hi[a]));
                    }
                    if let Some(gr) = grd.as_deref_mut() {
                        for a in 0..3 {
                            gr[s * 3 + (2 - a)].write((p[a] - lo[a]) * sc[a] - 1.0);
                        }
                    }
                }
            }
        });
    // SAFETY: the loop above wrote every slot of every row of every output.
    unsafe {
        assume_written(&mut points, rays * s_n * 3);
        assume_written(&mut deltas, rays * s_n);
        assume_written(&mut directions, rays * 3);
        assume_written(&mut depth_to_distance, rays);
        assume_written(&mut origins, rays * 3);
        if let Some(v) = valid.as_mut() {
            assume_written(v, rays * s_n);
        }
        if let Some(g) = grid.as_mut() {
            assume_written(g, rays * s_n * 3);
        }
    }

    Ok(RaySamples {
        num_cameras: cams.len(),
        rays_hw: [hd, wd],
        n_samples: s_n,
        depths,
        points,
        deltas,
        directions,
        depth_to_distance,
        origins,
        valid,
        grid,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn front_camera() -> (Vec<f32>, Vec<f32>) {
        let k = vec![100.0, 0.0, 32.0, 0.0, 100.0, 24.0, 0.0, 0.0, 1.0];
        // OpenCV camera looking along LiDAR +x: x_cam = -y_lidar, y_cam = -z_lidar, z_cam = x_lidar.
        let t = vec![
            0.0, 0.0, 1.0, 0.5, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.5, 0.0, 0.0, 0.0, 1.0,
        ];
        (k, t)
    }

    #[test]
    fn samples_project_back_to_their_pixel_centres() {
        let (k, t) = front_camera();
        let cfg = RayConfig {
            image_hw: [48, 64],
            downsample: 16,
            n_samples: 5,
            near: 1.0,
            far: 9.0,
            volume: Some([-10.0, -10.0, -2.0, 10.0, 10.0, 4.0]),
            with_grid: true,
        };
        let out = ray_samples(&k, &t, None, &cfg).unwrap();
        assert_eq!(out.rays_hw, [3, 4]);
        assert_eq!(out.depths, vec![1.0, 3.0, 5.0, 7.0, 9.0]);
        for i in 0..3 {
            for j in 0..4 {
                let ray = i * 4 + j;
                for s in 0..5 {
                    let p = &out.points[(ray * 5 + s) * 3..][..3];
                    // LiDAR → camera, then project with K.
                    let xc = -(p[1] as f64);
                    let yc = -(p[2] as f64 - 1.5);
                    let zc = p[0] as f64 - 0.5;
                    assert!((zc - out.depths[s] as f64).abs() < 1e-5);
                    let u = 100.0 * xc / zc + 32.0;
                    let v = 100.0 * yc / zc + 24.0;
                    assert!((u - (j * 16) as f64 - 7.5).abs() < 1e-3, "u={u}");
                    assert!((v - (i * 16) as f64 - 7.5).abs() < 1e-3, "v={v}");
                    let step = 2.0 * out.depth_to_distance[ray];
                    assert!((out.deltas[ray * 5 + s] - step).abs() < 1e-5);
                }
            }
        }
        let g = out.grid.unwrap();
        // First sample of the first ray: z axis normalised is stored first.
        let p = &out.points[..3];
        assert!((g[2] - (p[0] + 10.0) / 10.0 + 1.0).abs() < 1e-6);
        assert!((g[0] - ((p[2] + 2.0) / 3.0 - 1.0)).abs() < 1e-6);
    }

    #[test]
    fn bad_calibration_is_named() {
        let (mut k, t) = front_camera();
        let cfg = RayConfig {
            image_hw: [48, 64],
            downsample: 16,
            n_samples: 4,
            near: 1.0,
            far: 5.0,
            volume: None,
            with_grid: false,
        };
        k[0] = 0.0;
        k[4] = 0.0;
        assert_eq!(
            ray_samples(&k, &t, None, &cfg).unwrap_err().argument(),
            "intrinsics"
        );
        let (k, mut t2) = front_camera();
        t2[15] = 2.0;
        assert_eq!(
            ray_samples(&k, &t2, None, &cfg).unwrap_err().argument(),
            "cam_to_lidar"
        );
        let bad = RayConfig { far: 0.5, ..cfg };
        assert_eq!(
            ray_samples(&k, &t, None, &bad).unwrap_err().argument(),
            "far"
        );
    }
}
