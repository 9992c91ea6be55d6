"""Shading of the synthetic renderer: materials (ground, box albedo), sky tables, pixel noise.

Split from :mod:`.render` (the ray casting); everything here is per-pixel numpy on the hits the
caster found.  float32 wherever the result is a colour, float64 only where :mod:`.render` keeps
the box-local hit geometry in float64.
"""

from __future__ import annotations

import numpy as np

from .agents import AGENT_CLASSES
from .scene import STATIC_CLASSES, Scene

_B_BUILDING, _B_POLE = STATIC_CLASSES.index("building"), STATIC_CLASSES.index("pole")
_A_CAR, _A_TRUCK = AGENT_CLASSES.index("car"), AGENT_CLASSES.index("truck")
_A_PED, _A_CYC = AGENT_CLASSES.index("pedestrian"), AGENT_CLASSES.index("cyclist")

_SKY_CACHE: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}


def sky_tables(xtab: np.ndarray, ytab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per camera pixel: ray length for unit depth (N, P) and sky gradient weight (N, P)."""
    key = xtab.tobytes() + ytab.tobytes()
    hit = _SKY_CACHE.get(key)
    if hit is None:
        n, w = xtab.shape
        h = ytab.shape[1]
        xg = np.broadcast_to(xtab[:, None, :], (n, h, w))
        yg = np.broadcast_to(ytab[:, :, None], (n, h, w))
        norm = np.sqrt(xg * xg + yg * yg + 1.0).astype(np.float32).reshape(n, h * w)
        mix = np.clip(-yg.reshape(n, h * w) / norm * 2.5, 0, 1).astype(np.float32)
        if len(_SKY_CACHE) > 8:
            _SKY_CACHE.clear()
        hit = _SKY_CACHE[key] = (norm, mix)
    return hit


_NOISE_BANK: dict[str, np.ndarray] = {}
_BANK_SIZE = 1 << 21


def add_noise(flat: np.ndarray, seed: int, sigma: np.float32) -> None:
    """Add N(0, sigma^2) pixel noise in place: windows of a fixed bank at offsets drawn from ``seed``."""
    bank = _NOISE_BANK.get("bank")
    if bank is None:
        bank = np.random.default_rng(12345).standard_normal(2 * _BANK_SIZE, dtype=np.float32)
        _NOISE_BANK["bank"] = bank
    rng = np.random.default_rng(seed)
    for start in range(0, flat.size, _BANK_SIZE):
        n = min(_BANK_SIZE, flat.size - start)
        o = int(rng.integers(0, _BANK_SIZE))
        flat[start:start + n] += bank[o:o + n] * sigma


def _fmod(v: np.ndarray, p: float) -> np.ndarray:
    """v mod p in [0, p) (float32; faster than np.mod)."""
    p = np.float32(p)
    return v - np.floor(v * (np.float32(1.0) / p)) * p


def _atan2_fast(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """float32 atan2 with ~1e-6 rad error (polynomial after octant reduction)."""
    ax, ay = np.abs(x), np.abs(y)
    a = np.minimum(ax, ay) / (np.maximum(ax, ay) + np.float32(1e-30))
    s = a * a
    r = np.float32(-0.01172120)
    for c in (0.05265332, -0.11643287, 0.19354346, -0.33262347, 0.99997726):
        r = r * s + np.float32(c)
    r = r * a
    r = np.where(ay > ax, np.float32(np.pi / 2) - r, r)
    r = np.where(x < 0, np.float32(np.pi) - r, r)
    return np.where(y < 0, -r, r)


def _to_road_fast(road, x: np.ndarray, y: np.ndarray):
    """float32 :meth:`Road.to_road` for textures."""
    k = road.curvature
    if abs(k) < 1e-9:
        return x, y
    r = np.float32(1.0 / k)
    sgn = np.float32(1.0 if r > 0 else -1.0)
    qy = y - r
    s = r * _atan2_fast(x * sgn, -qy * sgn)
    d = r - sgn * np.sqrt(x * x + qy * qy)
    return s, d


def ground_albedo(scene: Scene, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Ground colour at world (x, y): terrain, sidewalk slabs, kerb, asphalt, lane markings."""
    road = scene.road
    x = x.astype(np.float32, copy=False)
    y = y.astype(np.float32, copy=False)
    s, d = _to_road_fast(road, x, y)
    ad = np.abs(d)
    edge = np.where(d < 0, np.float32(road.edge(-1)), np.float32(road.edge(1)))
    off = ad - edge  # < 0 on the road
    lanes_w = np.float32(road.lanes_per_direction * road.lane_width)
    # material ids: 0 terrain, 1 sidewalk, 2 slab joint, 3 asphalt, 4 white, 5 yellow, 6 kerb
    mat = np.where(off < road.sidewalk_width, 1, 0).astype(np.uint8)
    joint = (_fmod(s, 2.0) < 0.06) | (_fmod(off, 1.5) < 0.05)
    mat[(mat == 1) & joint] = 2
    mat[off < 0] = 3
    lane = _fmod(ad, road.lane_width)
    divider = (np.minimum(lane, road.lane_width - lane) < 0.08) & (ad > 1.0) & (ad < lanes_w - 1.0) & \
        (_fmod(s, road.dashed_period) < road.dash_length)
    mat[divider | (np.abs(ad - lanes_w) < 0.1)] = 4
    mat[np.abs(ad - 0.14) < 0.08] = 5
    mat[np.abs(off) < 0.15] = 6
    palette = np.stack([scene.terrain, scene.sidewalk, scene.sidewalk * 0.85, scene.asphalt,
                        np.float32([0.92, 0.92, 0.9]), np.float32([0.9, 0.75, 0.15]),
                        np.float32([0.75, 0.74, 0.72])]).astype(np.float32)
    tex = np.float32(1.0) + np.float32(0.04) * np.sin(np.float32(0.9) * x + np.float32(0.3) * y,
                                                     dtype=np.float32)
    return np.take(palette, mat, axis=0) * tex[:, None]


def box_albedo(scene: Scene, code, m_static, local, half, axis, centre_z) -> np.ndarray:
    """Albedo (n, 3) float32 of box hits: ``code`` hit codes, ``local`` (x, y, z) box-local hit
    points, ``half`` (x, y, z) half extents, ``axis`` the hit face's axis, ``centre_z`` box centres."""
    px, py, pz = local
    hx, hz = half[0], half[2]
    palette = np.concatenate([scene.static_color, scene.agent_color]).astype(np.float32, copy=False)
    out = np.take(palette, code, axis=0)  # codes are static m < M, then M + agent k: one gather for both
    is_static = code < m_static
    st = np.nonzero(is_static)[0]
    ag = np.nonzero(~is_static)[0]
    if len(st):
        cls = scene.static_class[code[st]]
        bld = st[cls == _B_BUILDING]
        if len(bld):
            # windows on the walls: face coordinate along the wall, height above the ground
            axis_b = axis[bld]
            side = axis_b != 2
            along = np.mod(np.where(axis_b == 0, py[bld], px[bld]), 3.0)
            zg = pz[bld] + centre_z[bld]
            mz = np.mod(zg, 3.2)
            win = side & (along > 0.9) & (along < 2.2) & \
                (mz > 1.1) & (mz < 2.5) & (zg > 1.0) & (zg < 2 * hz[bld] - 0.6)
            out[bld[win]] = np.float32([0.16, 0.2, 0.28])
            out[bld[~side]] *= 0.7  # roofs
    if len(ag):
        k = code[ag] - m_static
        cls = scene.agent_class[k]
        zr = (pz[ag] + hz[ag]) / (2 * hz[ag])  # 0 bottom .. 1 top
        xr = px[ag] / hx[ag]
        vehicle = (cls == _A_CAR) | (cls == _A_TRUCK)
        side = axis[ag] != 2
        glass = vehicle & side & (zr > 0.58) & (zr < 0.92) & (np.abs(xr) < 0.8)
        glass |= (cls == _A_TRUCK) & side & (zr > 0.55) & (xr > 0.72)
        wheel = vehicle & side & (zr < 0.25) & (np.abs(np.abs(xr) - 0.62) < 0.18)
        out[ag[glass]] = np.float32([0.1, 0.12, 0.16])
        out[ag[wheel]] = np.float32([0.05, 0.05, 0.05])
        person = (cls == _A_PED) | (cls == _A_CYC)
        out[ag[person & (zr < 0.48)]] *= 0.45  # trousers / bicycle
        out[ag[person & (zr > 0.86)]] = np.float32([0.8, 0.62, 0.5])  # head
    return out
