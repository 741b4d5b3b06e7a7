//! Ray casting through a label volume (Amanatides–Woo DDA), for synthetic sensors.
//!
//! The volume is `(X, Y, Z)` uint8 labels in C order (z fastest) over a regular grid;
//! label 0 is empty space and every other label is a solid voxel. Each ray returns the
//! first solid voxel it enters within `max_distance`: the metric distance along the
//! (normalised) direction at which it enters that voxel, the label, the voxel index and
//! the face it came through. All geometry is f64; ties between axes (a ray through an
//! edge or corner) step the lowest axis first, so results are deterministic.

use std::sync::atomic::{AtomicU8, Ordering};

use rayon::prelude::*;

use crate::alloc::filled;
use crate::error::{require_finite, require_rows, KernelError, Result};

/// A regular label volume. `labels[(x * Y + y) * Z + z]`.
#[derive(Debug, Clone, Copy)]
pub struct LabelVolume<'a> {
    pub labels: &'a [u8],
    pub dims: [usize; 3],
    pub lo: [f64; 3],
    pub voxel_size: [f64; 3],
}

impl<'a> LabelVolume<'a> {
    pub fn new(
        labels: &'a [u8],
        dims: [usize; 3],
        lo: [f64; 3],
        voxel_size: [f64; 3],
    ) -> Result<Self> {
        if dims.iter().product::<usize>() != labels.len() || dims.contains(&0) {
            return Err(KernelError::invalid(
                "labels",
                format!(
                    "{} labels do not fill a non-empty grid of {dims:?}",
                    labels.len()
                ),
            ));
        }
        if voxel_size.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
            return Err(KernelError::invalid(
                "voxel_size",
                format!("must be finite and > 0, got {voxel_size:?}"),
            ));
        }
        if lo.iter().any(|v| !v.is_finite()) {
            return Err(KernelError::invalid(
                "pc_range",
                format!("must be finite, got {lo:?}"),
            ));
        }
        Ok(Self {
            labels,
            dims,
            lo,
            voxel_size,
        })
    }

    #[inline]
    fn label(&self, i: [i64; 3]) -> u8 {
        self.labels[((i[0] as usize * self.dims[1]) + i[1] as usize) * self.dims[2] + i[2] as usize]
    }
}

/// Per-ray results for `R` rays.
#[derive(Debug, Clone, PartialEq)]
pub struct RayHits {
    /// `(R,)` distance to the entry point of the hit voxel; +inf on a miss (0 when the
    /// origin is inside a solid voxel).
    pub distance: Vec<f32>,
    /// `(R,)` label of the hit voxel; 0 on a miss.
    pub label: Vec<u8>,
    /// `(R, 3)` hit voxel index; −1 on a miss.
    pub voxel: Vec<i32>,
    /// `(R,)` face entered: 0 −x, 1 +x, 2 −y, 3 +y, 4 −z, 5 +z (the side of the voxel the
    /// ray came through, i.e. the outward normal of the visible surface); −1 on a miss
    /// or when the origin is inside a solid voxel.
    pub face: Vec<i8>,
}

/// One ray's hit: (distance, label, voxel, face).
pub type Hit = (f64, u8, [i64; 3], i8);

/// Casts one ray. Distances (`t`, `max_distance`) are in units of `|dir|`, so they are
/// metric for a unit `dir`. `None` on a miss.
pub fn cast(vol: &LabelVolume, origin: [f64; 3], dir: [f64; 3], max_distance: f64) -> Option<Hit> {
    walk(vol, origin, dir, max_distance, |i| vol.label(i) != 0)
        .map(|(t, i, f)| (t, vol.label(i), i, f))
}

/// Walks the voxels a ray passes through, in order, from where it enters the volume,
/// calling `stop` on each: returns (entry distance, voxel, face entered) of the first
/// voxel `stop` accepts, `None` when the ray leaves the volume or passes `max_distance`
/// first. Distances are in units of `|dir|`.
#[inline]
fn walk(
    vol: &LabelVolume,
    origin: [f64; 3],
    dir: [f64; 3],
    max_distance: f64,
    mut stop: impl FnMut([i64; 3]) -> bool,
) -> Option<(f64, [i64; 3], i8)> {
    // Slab test against the whole volume box.
    let mut t_enter = 0.0f64;
    let mut t_exit = max_distance;
    let mut enter_face: i8 = -1;
    for a in 0..3 {
        let lo = vol.lo[a];
        let hi = lo + vol.dims[a] as f64 * vol.voxel_size[a];
        if dir[a] == 0.0 {
            if origin[a] < lo || origin[a] >= hi {
                return None;
            }
            continue;
        }
        let (t0, t1) = ((lo - origin[a]) / dir[a], (hi - origin[a]) / dir[a]);
        let (near, far) = if t0 < t1 { (t0, t1) } else { (t1, t0) };
        if near > t_enter {
            t_enter = near;
            enter_face = (2 * a + usize::from(dir[a] < 0.0)) as i8;
        }
        t_exit = t_exit.min(far);
    }
    if t_enter > t_exit {
        return None;
    }
    // The voxel at the entry point (clamped: the point lies on the box surface).
    let mut idx = [0i64; 3];
    let mut step = [0i64; 3];
    let mut t_max = [f64::INFINITY; 3];
    let mut t_delta = [f64::INFINITY; 3];
    for a in 0..3 {
        let p = origin[a] + t_enter * dir[a];
        let f = ((p - vol.lo[a]) / vol.voxel_size[a]).floor();
        idx[a] = (f as i64).clamp(0, vol.dims[a] as i64 - 1);
        if dir[a] != 0.0 {
            step[a] = if dir[a] > 0.0 { 1 } else { -1 };
            let boundary =
                vol.lo[a] + (idx[a] + i64::from(dir[a] > 0.0)) as f64 * vol.voxel_size[a];
            t_max[a] = (boundary - origin[a]) / dir[a];
            t_delta[a] = vol.voxel_size[a] / dir[a].abs();
        }
    }
    let mut t = t_enter;
    let mut face = enter_face;
    loop {
        if stop(idx) {
            return Some((t, idx, face));
        }
        // Step across the nearest boundary; ties go to the lowest axis.
        let mut a = 0;
        if t_max[1] < t_max[a] {
            a = 1;
        }
        if t_max[2] < t_max[a] {
            a = 2;
        }
        t = t_max[a];
        if t > t_exit {
            return None;
        }
        idx[a] += step[a];
        if idx[a] < 0 || idx[a] >= vol.dims[a] as i64 {
            return None;
        }
        t_max[a] += t_delta[a];
        face = (2 * a + usize::from(step[a] < 0)) as i8;
    }
}

/// Checks `R` rays' `(R, 3)` origins and directions and `max_distance`; returns `R`.
fn check_rays(origins: &[f32], directions: &[f32], max_distance: f32) -> Result<usize> {
    let n = require_rows("origins", origins.len(), 3)?;
    let m = require_rows("directions", directions.len(), 3)?;
    if n != m {
        return Err(KernelError::invalid(
            "directions",
            format!("{m} directions for {n} origins"),
        ));
    }
    require_finite("origins", origins)?;
    require_finite("directions", directions)?;
    if max_distance.is_nan() || max_distance <= 0.0 {
        return Err(KernelError::invalid(
            "max_distance",
            format!("must be > 0, got {max_distance}"),
        ));
    }
    if let Some(i) = directions
        .par_chunks(3)
        .position_any(|d| d.iter().all(|v| *v == 0.0))
    {
        return Err(KernelError::invalid(
            "directions",
            format!("ray {i} has a zero direction"),
        ));
    }
    Ok(n)
}

/// Which voxels `R` rays observe: every voxel each ray passes through from its origin
/// up to and including the first solid one, within `max_distance` (metric). Returns one
/// flag (0/1) per voxel in the volume's order — Occ3D's ray-traversal visibility.
pub fn traversed(
    vol: &LabelVolume,
    origins: &[f32],
    directions: &[f32],
    max_distance: f32,
) -> Result<Vec<u8>> {
    let n = check_rays(origins, directions, max_distance)?;
    let seen: Vec<AtomicU8> = (0..vol.labels.len()).map(|_| AtomicU8::new(0)).collect();
    let [_, ny, nz] = vol.dims;
    (0..n).into_par_iter().with_min_len(256).for_each(|r| {
        let o: [f64; 3] = std::array::from_fn(|a| origins[r * 3 + a] as f64);
        let d: [f64; 3] = std::array::from_fn(|a| directions[r * 3 + a] as f64);
        let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        walk(vol, o, d, max_distance as f64 / norm, |i| {
            let flat = (i[0] as usize * ny + i[1] as usize) * nz + i[2] as usize;
            seen[flat].store(1, Ordering::Relaxed);
            vol.labels[flat] != 0
        });
    });
    Ok(seen.into_iter().map(AtomicU8::into_inner).collect())
}

/// Casts `R` rays: `origins` and `directions` are `(R, 3)` row-major (directions need not
/// be unit length, but must be non-zero).
pub fn raycast(
    vol: &LabelVolume,
    origins: &[f32],
    directions: &[f32],
    max_distance: f32,
) -> Result<RayHits> {
    let n = check_rays(origins, directions, max_distance)?;
    let mut distance = filled(n, f32::INFINITY);
    let mut label = filled(n, 0u8);
    let mut voxel = filled(n * 3, -1i32);
    let mut face = filled(n, -1i8);
    distance
        .par_iter_mut()
        .zip(label.par_iter_mut())
        .zip(voxel.par_chunks_mut(3))
        .zip(face.par_iter_mut())
        .enumerate()
        .with_min_len(256)
        .for_each(|(r, (((dist, lab), vox), fc))| {
            let o: [f64; 3] = std::array::from_fn(|a| origins[r * 3 + a] as f64);
            let d: [f64; 3] = std::array::from_fn(|a| directions[r * 3 + a] as f64);
            // Traverse with the direction as given (exactly reproducible: no root), in
            // units of its length; only the reported distance needs the norm.
            let norm = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if let Some((t, l, i, f)) = cast(vol, o, d, max_distance as f64 / norm) {
                *dist = (t * norm) as f32;
                *lab = l;
                for a in 0..3 {
                    vox[a] = i[a] as i32;
                }
                *fc = f;
            }
        });
    Ok(RayHits {
        distance,
        label,
        voxel,
        face,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The parameter interval [t0, t1] (within [0, max_distance]) over which the ray lies
    /// in voxel `i`'s box; t0 > t1 when it misses the box.
    fn box_interval(
        vol: &LabelVolume,
        i: [i64; 3],
        o: [f64; 3],
        d: [f64; 3],
        max_distance: f64,
    ) -> (f64, f64) {
        let (mut t0, mut t1) = (0.0f64, max_distance);
        for a in 0..3 {
            let lo = vol.lo[a] + i[a] as f64 * vol.voxel_size[a];
            let hi = lo + vol.voxel_size[a];
            if d[a] == 0.0 {
                if o[a] < lo || o[a] >= hi {
                    t0 = f64::INFINITY;
                }
                continue;
            }
            let (u, v) = ((lo - o[a]) / d[a], (hi - o[a]) / d[a]);
            t0 = t0.max(u.min(v));
            t1 = t1.min(u.max(v));
        }
        (t0, t1)
    }

    /// Exact naive reference: the smallest entry distance over every solid voxel's box.
    fn brute(
        vol: &LabelVolume,
        o: [f64; 3],
        d: [f64; 3],
        max_distance: f64,
    ) -> Option<(f64, [i64; 3])> {
        let mut best: Option<(f64, [i64; 3])> = None;
        for x in 0..vol.dims[0] as i64 {
            for y in 0..vol.dims[1] as i64 {
                for z in 0..vol.dims[2] as i64 {
                    let i = [x, y, z];
                    if vol.label(i) == 0 {
                        continue;
                    }
                    let (t0, t1) = box_interval(vol, i, o, d, max_distance);
                    if t0 <= t1 && best.is_none_or(|b| t0 < b.0) {
                        best = Some((t0, i));
                    }
                }
            }
        }
        best
    }

    /// A seeded xorshift stream of uniforms in [0, 1).
    fn uniforms(seed: u64) -> impl FnMut() -> f64 {
        let mut s = seed;
        move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// A random unit direction.
    fn unit(rnd: &mut impl FnMut() -> f64) -> [f64; 3] {
        let d = [rnd() - 0.5, rnd() - 0.5, rnd() - 0.5];
        let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        d.map(|v| v / n)
    }

    #[test]
    fn dda_equals_brute_force_on_random_rays() {
        let dims = [12usize, 9, 7];
        let mut rnd = uniforms(99);
        let labels: Vec<u8> = (0..dims.iter().product::<usize>())
            .map(|_| {
                if rnd() < 0.08 {
                    1 + (rnd() * 5.0) as u8
                } else {
                    0
                }
            })
            .collect();
        let vol = LabelVolume::new(&labels, dims, [-3.0, -2.0, -1.0], [0.5, 0.5, 0.25]).unwrap();
        let mut compared = 0;
        for _ in 0..3000 {
            let o = [rnd() * 10.0 - 5.0, rnd() * 8.0 - 4.0, rnd() * 3.0 - 1.5];
            let d = unit(&mut rnd);
            let got = cast(&vol, o, d, 20.0);
            let want = brute(&vol, o, d, 20.0);
            match (got, want) {
                (None, None) => {}
                (Some((t, _, i, _)), Some((tw, iw))) => {
                    assert!((t - tw).abs() < 1e-9, "t {t} vs {tw}");
                    // Distinct voxels only on exact ties of entry distance (edges).
                    if i != iw {
                        assert!((t - tw).abs() < 1e-12);
                    }
                    compared += 1;
                }
                other => panic!("mismatch {other:?} for o={o:?} d={d:?}"),
            }
        }
        assert!(compared > 300, "only {compared} hits compared");
    }

    #[test]
    fn axis_aligned_ray_hits_the_face_it_enters() {
        let mut labels = vec![0u8; 4 * 4 * 4];
        labels[(2 * 4 + 1) * 4 + 1] = 7; // voxel (2, 1, 1)
        let vol = LabelVolume::new(&labels, [4, 4, 4], [0.0; 3], [1.0; 3]).unwrap();
        let hit = cast(&vol, [-1.0, 1.5, 1.5], [1.0, 0.0, 0.0], 10.0).unwrap();
        assert_eq!(hit, (3.0, 7, [2, 1, 1], 0));
        let back = cast(&vol, [9.0, 1.5, 1.5], [-1.0, 0.0, 0.0], 10.0).unwrap();
        assert_eq!(back, (6.0, 7, [2, 1, 1], 1));
        assert_eq!(cast(&vol, [-1.0, 1.5, 1.5], [1.0, 0.0, 0.0], 2.9), None);
        assert_eq!(
            cast(&vol, [2.5, 1.5, 1.5], [0.0, 0.0, 1.0], 10.0),
            Some((0.0, 7, [2, 1, 1], -1))
        );
    }

    #[test]
    fn bad_rays_are_named() {
        let labels = vec![0u8; 8];
        let vol = LabelVolume::new(&labels, [2, 2, 2], [0.0; 3], [1.0; 3]).unwrap();
        assert_eq!(
            raycast(&vol, &[0.0; 3], &[0.0; 3], 1.0)
                .unwrap_err()
                .argument(),
            "directions"
        );
        assert_eq!(
            raycast(&vol, &[f32::NAN, 0.0, 0.0], &[1.0, 0.0, 0.0], 1.0)
                .unwrap_err()
                .argument(),
            "origins"
        );
        assert_eq!(
            raycast(&vol, &[0.0; 3], &[1.0, 0.0, 0.0], -1.0)
                .unwrap_err()
                .argument(),
            "max_distance"
        );
        assert_eq!(
            LabelVolume::new(&labels, [2, 2, 3], [0.0; 3], [1.0; 3])
                .unwrap_err()
                .argument(),
            "labels"
        );
    }

    #[test]
    fn traversed_marks_exactly_the_voxels_before_and_at_the_first_hit() {
        let dims = [10usize, 8, 6];
        let mut rnd = uniforms(7);
        let labels: Vec<u8> = (0..dims.iter().product::<usize>())
            .map(|_| u8::from(rnd() < 0.05))
            .collect();
        let vs = [0.5, 0.5, 0.25];
        let lo = [-2.5, -2.0, -0.75];
        let vol = LabelVolume::new(&labels, dims, lo, vs).unwrap();
        for _ in 0..400 {
            let o = [rnd() * 5.0 - 2.5, rnd() * 4.0 - 2.0, rnd() * 1.5 - 0.75];
            let d = unit(&mut rnd);
            let of = [o[0] as f32, o[1] as f32, o[2] as f32];
            let df = [d[0] as f32, d[1] as f32, d[2] as f32];
            let (o, d) = (of.map(f64::from), df.map(f64::from));
            let max = 4.0;
            let seen = traversed(&vol, &of, &df, max as f32).unwrap();
            let stop = brute(&vol, o, d, max).map_or(max, |(t, _)| t);
            for x in 0..dims[0] {
                for y in 0..dims[1] {
                    for z in 0..dims[2] {
                        let i = [x, y, z];
                        let (t0, t1) = box_interval(&vol, i.map(|v| v as i64), o, d, max);
                        let flat = (x * dims[1] + y) * dims[2] + z;
                        // Voxels the ray only grazes (an edge or corner) may go either way.
                        if (t1 - t0).abs() < 1e-9 || (t0 - stop).abs() < 1e-9 {
                            continue;
                        }
                        let want = t0 < t1 && t0 < stop;
                        assert_eq!(seen[flat] == 1, want, "voxel {i:?} o={o:?} d={d:?}");
                    }
                }
            }
        }
    }
}
