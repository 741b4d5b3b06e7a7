"""nusc-sim's sensors (docs/design.md §10): a LiDAR whose returns follow a physical model and
cameras that light the world with a sun, its shadows, a sky, exposure and noise.

LiDAR, per beam (K sub-rays spread over the beam's divergence):

- sub-ray j meeting a surface of reflectivity ρ_j at range r_j and incidence cosine
  cos θ_j = |n_j · d_j| returns the power p_j = ρ_j cos θ_j (r_ref / r_j)² / K
  (glass: ρ = 0.02, a mirror that sends the beam away);
- the sub-rays within ``echo_gap`` of the nearest hit form the first echo, of power
  P = Σ p_j; it is detected when P · exp(σ ξ) ≥ P_min (ξ standard normal: speckle) and a
  uniform draw passes ``base_dropout``; otherwise the remaining sub-rays form a second echo
  judged the same way (a beam half on a thin pole can still return the wall behind);
- the point lies on the beam's axis at the power-weighted mean range of its echo, plus
  Gaussian range noise; its class and instance are those of the echo's strongest sub-ray;
- intensity I = clip(f · ρ̄ cos θ̄ · min(1, (r_ref / r)^γ) + N(0, σ_I), 0, 1), with f the
  echo's share of the sub-rays and ρ̄ cos θ̄ their power-weighted mean.

So dark paint, glass and grazing asphalt drop out with range; a thin object fills part of
a beam at range and returns weakly or not at all. The sensor sits on the ego's roof: beams
that meet the ego's own body (``ego_boxes``, relative to the sensor) return nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coocc.ops import RayHits, raycast
from coocc.ops.raycast import FACE_NORMALS
from coocc.synth.materials import GLASS_REFLECTIVITY, Surface, surfaces
from coocc.synth.scene import SceneGrid
from coocc.synth.sensors import (
    Camera,
    CameraImage,
    Sweep,
    beam_directions,
    pixel_rays,
)
from coocc.synth.sim_scene import SimScene


@dataclass(frozen=True)
class PhysicalLidar:
    """A 32-beam spinning LiDAR (Velodyne HDL-32E-like: +10.67° to −30.67°, 70 m)."""

    beams: int = 32
    elevation_deg: tuple[float, float] = (10.67, -30.67)
    azimuth_steps: int = 1084
    max_range: float = 70.0
    divergence_mrad: float = 3.0  # full angle of the beam
    subrays: int = 5  # the axis and four rays at ± half the divergence
    reference_range: float = 10.0  # r_ref
    min_power: float = 0.001  # P_min
    power_noise: float = 0.35  # σ of the log-normal speckle on the power
    echo_gap: float = 0.5  # metres
    range_noise: float = 0.02
    intensity_falloff: float = 0.5  # γ
    intensity_noise: float = 0.02  # σ_I
    base_dropout: float = 0.01
    # The ego's roof under the sensor and its body (hood to boot), relative to the sensor.
    ego_boxes: tuple[tuple[float, float, float, float, float, float], ...] = (
        (-1.2, -0.8, -2.0, 0.8, 0.8, -0.3),
        (-1.8, -0.9, -2.0, 2.4, 0.9, -0.85),
    )

    def directions(self) -> np.ndarray:
        """(azimuth_steps × beams, 3) unit beam axes in scan order (azimuth, beam)."""
        return beam_directions(self.beams, self.elevation_deg, self.azimuth_steps)

    def subray_directions(self, axes: np.ndarray) -> np.ndarray:
        """(B, K, 3) unit sub-ray directions around (B, 3) unit beam axes: the axis, then
        ± half the divergence in azimuth and in elevation."""
        half = np.tan(0.5e-3 * self.divergence_mrad)
        horizontal = np.stack([-axes[:, 1], axes[:, 0], np.zeros(len(axes))], axis=1)
        horizontal /= np.maximum(np.linalg.norm(horizontal, axis=1, keepdims=True), 1e-12)
        vertical = np.cross(horizontal, axes)
        offsets = [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)][: self.subrays]
        out = np.stack([axes + half * (a * horizontal + b * vertical) for a, b in offsets], axis=1)
        normed: np.ndarray = out / np.linalg.norm(out, axis=2, keepdims=True)
        return normed


def received_power(
    reflectivity: np.ndarray, cos_incidence: np.ndarray, distance: np.ndarray, lidar: PhysicalLidar
) -> np.ndarray:
    """p = ρ cos θ (r_ref / r)² / K per sub-ray (0 where nothing is hit: r = inf)."""
    with np.errstate(divide="ignore"):
        scale = np.where(np.isfinite(distance), (lidar.reference_range / distance) ** 2, 0.0)
    out: np.ndarray = reflectivity * cos_incidence * scale / lidar.subrays
    return out


def intensity_of(
    coverage: np.ndarray, rho_cos: np.ndarray, distance: np.ndarray, lidar: PhysicalLidar
) -> np.ndarray:
    """The noise-free intensity f · ρ̄ cos θ̄ · min(1, (r_ref / r)^γ), clipped to [0, 1]."""
    falloff = np.minimum(1.0, (lidar.reference_range / distance) ** lidar.intensity_falloff)
    out: np.ndarray = np.clip(coverage * rho_cos * falloff, 0.0, 1.0)
    return out


def select_echoes(
    distance: np.ndarray,
    power: np.ndarray,
    lidar: PhysicalLidar,
    rng: np.random.Generator | None,
) -> np.ndarray:
    """(B, K) bool: the sub-rays of each beam's detected echo (none where the beam returns
    nothing). ``distance`` (B, K) (inf: no hit) and ``power`` (B, K) per sub-ray; the first
    echo is the sub-rays within ``echo_gap`` of the nearest hit, the second the nearest
    group of the rest; an echo is detected when its summed power, times the speckle
    exp(σ ξ), reaches ``min_power`` and the beam passes the base dropout (both drawn from
    ``rng``; none without one)."""
    beams, _ = distance.shape
    taken = np.zeros(distance.shape, bool)
    found = np.zeros(beams, bool)
    out = np.zeros(distance.shape, bool)
    for _echo in range(2):
        live = np.where(taken, np.inf, distance)
        nearest = live.min(axis=1)
        members = np.isfinite(live) & (live <= nearest[:, None] + lidar.echo_gap)
        members &= ~found[:, None]
        total = (power * members).sum(axis=1)
        speckle = 1.0 if rng is None else np.exp(lidar.power_noise * rng.standard_normal(beams))
        ok = members.any(axis=1) & (total * speckle >= lidar.min_power)
        if rng is not None:
            ok &= rng.random(beams) >= lidar.base_dropout
        out[ok] = members[ok]
        found |= ok
        taken |= members
    return out


def ego_blocked(d: np.ndarray, box: tuple[float, ...]) -> np.ndarray:
    """(R,) bool: rays from the sensor along ``d`` meeting ``box`` (x0, y0, z0, x1, y1, z1
    relative to the sensor) — the slab test."""
    lo, hi = np.asarray(box[:3]), np.asarray(box[3:])
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = lo / d, hi / d
    near = np.nanmax(np.minimum(t0, t1), axis=1)
    far = np.nanmin(np.maximum(t0, t1), axis=1)
    blocked: np.ndarray = (far >= np.maximum(near, 0.0)) & (far > 0)
    return blocked


def _cast(
    scene: SimScene, grid: SceneGrid, o: np.ndarray, d: np.ndarray, max_distance: float
) -> RayHits[np.ndarray]:
    hits: RayHits[np.ndarray] = raycast(
        scene.labels, np.ascontiguousarray(o, np.float32), np.ascontiguousarray(d, np.float32),
        voxel_size=grid.voxel_size,
        pc_range=grid.pc_range, max_distance=max_distance,
    )  # fmt: skip
    return hits


def _hit_surfaces(
    scene: SimScene, o: np.ndarray, d: np.ndarray, hits: RayHits[np.ndarray]
) -> tuple[Surface, np.ndarray]:
    """The surfaces at the hits of unit rays (o, d), and each hit's cos of incidence."""
    hit = hits.hit
    n = len(d)
    point = o[hit] + hits.distance[hit, None].astype(np.float64) * d[hit]
    face = hits.face[hit]
    surf = surfaces(scene, hits.voxel[hit], point, face)
    cos = np.zeros(n)
    cos[hit] = np.abs(np.einsum("ij,ij->i", FACE_NORMALS[np.clip(face, 0, 5)], d[hit]))
    full = Surface(
        np.zeros((n, 3), np.float32), np.zeros(n, np.float32), np.zeros(n, bool), np.zeros(n, bool)
    )
    full.albedo[hit], full.reflectivity[hit] = surf.albedo, surf.reflectivity
    full.glass[hit], full.lamp[hit] = surf.glass, surf.lamp
    return full, cos


def scan_physical(
    scene: SimScene,
    grid: SceneGrid,
    lidar: PhysicalLidar,
    rng: np.random.Generator,
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0),
    time: float = 0.0,
    noise: bool = True,
) -> Sweep:
    """One sweep from ``origin`` (current LiDAR frame) under the model in the module text;
    ``noise=False`` drops the speckle, the base dropout and the range and intensity noise."""
    axes = lidar.directions()
    k = lidar.subrays
    sub = lidar.subray_directions(axes).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(origin, np.float64), sub.shape)
    hits = _cast(scene, grid, o, sub, lidar.max_range)
    surf, cos = _hit_surfaces(scene, o, sub, hits)
    distance = np.where(hits.hit, hits.distance.astype(np.float64), np.inf)
    for box in lidar.ego_boxes:
        distance[ego_blocked(sub, box)] = np.inf
    rho = np.where(surf.glass, GLASS_REFLECTIVITY * 0.1, surf.reflectivity).astype(np.float64)
    power = received_power(rho, cos, distance, lidar).reshape(-1, k)
    dist = distance.reshape(-1, k)
    members_out = select_echoes(dist, power, lidar, rng if noise else None)
    found = members_out.any(axis=1)
    rows = np.nonzero(found)[0]
    m = members_out[rows]
    p = power[rows] * m
    weight = p / np.maximum(p.sum(axis=1, keepdims=True), 1e-30)
    r = (np.where(m, dist[rows], 0.0) * weight).sum(axis=1)
    strongest = np.argmax(p, axis=1)
    flat = rows * k + strongest
    rho_cos = (np.where(m, (rho * cos).reshape(-1, k)[rows], 0.0) * weight).sum(axis=1)
    inten = intensity_of(m.sum(axis=1) / k, rho_cos, r, lidar)
    if noise:
        r = r + rng.normal(0.0, lidar.range_noise, r.shape)
        inten = np.clip(inten + rng.normal(0.0, lidar.intensity_noise, r.shape), 0.0, 1.0)
    pts = np.asarray(origin) + r[:, None] * axes[rows]
    voxel = hits.voxel[flat]
    labels = hits.label[flat]
    instance = scene.instance[voxel[:, 0], voxel[:, 1], voxel[:, 2]]
    out = np.concatenate([pts, inten[:, None], np.full((len(pts), 1), time)], axis=1)
    beam = (rows % lidar.beams).astype(np.int16)
    return Sweep(out.astype(np.float32), labels, time, beam, instance.astype(np.uint16))


@dataclass(frozen=True)
class Exposure:
    """A camera's gain and its sensor noise (σ, in [0, 1] intensity units)."""

    gain: float
    noise: float


def draw_exposure(rng: np.random.Generator, dusk: bool) -> Exposure:
    """Per camera: auto-exposure gain (higher at dusk, so noisier) with a spread."""
    gain = (2.2 if dusk else 1.0) * float(np.exp(rng.normal(0.0, 0.15)))
    return Exposure(gain, 0.008 + 0.012 * gain)


def _sky(d: np.ndarray, dusk: bool) -> np.ndarray:
    e = np.clip(d[:, 2], -1, 1)[:, None]
    if dusk:
        horizon, zenith = np.array([0.75, 0.45, 0.3]), np.array([0.12, 0.16, 0.32])
    else:
        horizon, zenith = np.array([0.75, 0.82, 0.92]), np.array([0.35, 0.55, 0.9])
    t = np.clip(e * 2.5, 0, 1)
    out: np.ndarray = horizon * (1 - t) + zenith * t
    return out


def render_physical(
    scene: SimScene,
    grid: SceneGrid,
    camera: Camera,
    rng: np.random.Generator,
    exposure: Exposure,
    noise: bool = True,
) -> CameraImage:
    """One camera image: albedo × (ambient + sun × Lambert × not-in-shadow), glass mirroring
    the sky, lamps glowing at dusk, the sky where nothing is hit; then the camera's gain,
    vignetting and sensor noise."""
    rays = pixel_rays(camera)
    h, w = camera.image_size
    o = rays.origins.reshape(-1, 3).astype(np.float64)
    d = rays.directions.reshape(-1, 3).astype(np.float64)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hits = _cast(scene, grid, o, d, 150.0)
    hit = hits.hit
    surf, _ = _hit_surfaces(scene, o, d, hits)
    light = scene.lighting
    normal = FACE_NORMALS[np.clip(np.where(hit, hits.face, 5), 0, 5)].astype(np.float64)
    lambert = np.clip(normal @ light.sun, 0.0, 1.0)
    point = o + np.where(hit, hits.distance, 0.0)[:, None] * d
    facing = hit & (lambert > 0)
    shadow_o = point[facing] + 0.02 * normal[facing]
    shadow = np.zeros(len(d), bool)
    if facing.any():
        shadow_hits = _cast(scene, grid, shadow_o, np.broadcast_to(light.sun, shadow_o.shape), 80.0)
        shadow[facing] = shadow_hits.hit
    irradiance = light.ambient + light.sun_colour * (lambert * ~shadow)[:, None]
    colour = surf.albedo * irradiance
    reflected = d - 2 * (d * normal).sum(axis=1, keepdims=True) * normal
    colour[surf.glass] += 0.35 * _sky(reflected[surf.glass], light.dusk)
    if light.dusk:
        colour[surf.lamp] = np.array([1.0, 0.92, 0.75])
    colour = np.where(hit[:, None], colour, _sky(d, light.dusk))
    uv = np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), -1).reshape(-1, 2)
    radius2 = ((uv[:, 0] - h / 2) / h) ** 2 + ((uv[:, 1] - w / 2) / w) ** 2
    colour = colour * exposure.gain * (1 - 0.35 * radius2)[:, None]
    if noise:
        colour = colour + rng.normal(0.0, exposure.noise, colour.shape)
    image = (np.clip(colour, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(h, w, 3)
    depth = np.where(hit, hits.distance / rays.depth_to_distance.reshape(-1), 0.0)
    v = hits.voxel
    instance = np.where(hit, scene.instance[v[:, 0], v[:, 1], v[:, 2]], 0).astype(np.uint16)
    return CameraImage(
        image, depth.reshape(h, w).astype(np.float32), hits.label.reshape(h, w),
        instance.reshape(h, w),
    )  # fmt: skip
