"""Procedural driving scenes: a road, static structure and moving agents as oriented 3-D boxes.

World frame: x, y on the ground plane (z = 0 is the ground), z up, metres.  The road is an arc of
constant curvature (straight when the curvature is 0) that starts at the origin heading +x; a point
on it is addressed by road coordinates (s along the centre line, d to the left of it).  Traffic is
right-handed: the ego's own direction uses the lanes at d < 0.

Every box is ``(x, y, z, length, width, height, yaw)`` with (x, y, z) the box centre, length along
the box's heading ``yaw`` (radians, about +z).  The ego pose of frame k is a 4x4 ego -> world
transform whose origin is the ego/LiDAR origin, ``LIDAR_HEIGHT`` above the ground (rig.py).

Everything is drawn from one ``numpy.random.Generator`` (see :func:`scene_rng`), so a scene is a
pure function of (seed, split, index) and of the grid extent it is generated for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..rig import LIDAR_HEIGHT
from .agents import place_agents
from .road import Road, integrate_speed, smoothstep

#: static structure classes (GSO in the 3-class tasks)
STATIC_CLASSES = ("building", "wall", "pole", "barrier", "vegetation")
SPLIT_IDS = {"train": 0, "val": 1, "test": 2}

def scene_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The one generator a scene is drawn from: a ``SeedSequence`` of (seed, split id, index).

    Different splits give disjoint, independent streams; no global RNG is touched.
    """
    if split not in SPLIT_IDS:
        raise ValueError(f"unknown split {split!r}; allowed: {', '.join(SPLIT_IDS)}")
    if index < 0:
        raise ValueError(f"sequence index must be >= 0, got {index}")
    return np.random.default_rng(np.random.SeedSequence([int(seed), SPLIT_IDS[split], int(index),
                                                         0x5EED]))


# -------------------------------------------------------------------------------------- scene

@dataclass
class Scene:
    """One procedural sequence: ego poses and every box at every frame, in world coordinates."""

    name: str
    dt: float
    road: Road
    ego_poses: np.ndarray  # (S, 4, 4) float64 ego -> world
    ego_speed: np.ndarray  # (S,) m/s
    static_boxes: np.ndarray  # (M, 7) float64
    static_class: np.ndarray  # (M,) int8 index into STATIC_CLASSES
    static_color: np.ndarray  # (M, 3) float32 albedo
    agent_boxes: np.ndarray  # (K, S, 7) float64
    agent_alive: np.ndarray  # (K, S) bool: exists (is annotated) at that frame
    agent_class: np.ndarray  # (K,) int8 index into AGENT_CLASSES
    agent_color: np.ndarray  # (K, 3) float32
    agent_behaviour: list[str] = field(default_factory=list)
    light_dir: np.ndarray = field(default_factory=lambda: np.array([0.3, 0.2, 0.93], np.float32))
    ambient: float = 0.4
    sky_horizon: np.ndarray = field(default_factory=lambda: np.array([0.8, 0.85, 0.9], np.float32))
    sky_zenith: np.ndarray = field(default_factory=lambda: np.array([0.35, 0.55, 0.85], np.float32))
    asphalt: np.ndarray = field(default_factory=lambda: np.array([0.3, 0.3, 0.32], np.float32))
    sidewalk: np.ndarray = field(default_factory=lambda: np.array([0.62, 0.6, 0.57], np.float32))
    terrain: np.ndarray = field(default_factory=lambda: np.array([0.35, 0.45, 0.25], np.float32))
    fog_distance: float = 150.0
    noise_sigma: float = 0.02
    noise_seed: int = 0

    @property
    def num_frames(self) -> int:
        return self.ego_poses.shape[0]

    @property
    def num_agents(self) -> int:
        return self.agent_boxes.shape[0]


def yaw_of(pose: np.ndarray) -> float:
    return math.atan2(pose[1, 0], pose[0, 0])


def pose_matrix(x: float, y: float, z: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = (x, y, z)
    return m


def generate_scene(rng: np.random.Generator, num_frames: int, dt: float, extent: float,
                   name: str = "synthetic", present: int = 2, density: float = 1.0,
                   focus: float | None = None) -> Scene:
    """Draw one scene.

    ``extent`` is the half-size (metres) of the region around the ego path that must be furnished
    (the label grid's half extent plus a margin for what the cameras see beyond it).
    ``present`` is the present frame index; with ``focus`` (metres, e.g. the grid half extent)
    half of the agents start within ``focus`` of the ego's present position along the road, the
    rest anywhere in the furnished region (so small grids still see traffic).
    """
    times = np.arange(num_frames) * dt

    # ---- road
    curvature = 0.0 if rng.random() < 0.5 else float(rng.choice([-1, 1]) * rng.uniform(1 / 250, 1 / 70))
    road = Road(
        curvature=curvature,
        lane_width=float(rng.uniform(3.2, 3.8)),
        lanes_per_direction=int(rng.choice([1, 2, 2, 3])),
        parking=(bool(rng.random() < 0.6), bool(rng.random() < 0.6)),
        sidewalk_width=float(rng.uniform(2.5, 4.5)),
        dashed_period=float(rng.uniform(7.0, 12.0)),
        dash_length=float(rng.uniform(2.0, 4.0)),
    )

    # ---- ego: speed profile along its lane, occasional lane change
    if rng.random() < 0.1:
        v0, accel = 0.0, float(rng.choice([0.0, rng.uniform(0.5, 2.0)]))
    else:
        v0, accel = float(rng.uniform(1.0, 12.0)), float(np.clip(rng.normal(0.0, 1.2), -3.0, 2.0))
    ego_s, ego_v = integrate_speed(v0, accel, times, vmax=13.0)
    lane = int(rng.integers(road.lanes_per_direction))
    ego_d = np.full(num_frames, road.lane_centre(lane, +1))
    if road.lanes_per_direction > 1 and v0 > 4.0 and rng.random() < 0.2:
        target = lane + (1 if lane == 0 else -1)
        shift = road.lane_centre(target, +1) - ego_d[0]
        t0, length = rng.uniform(0, times[-1] * 0.6), rng.uniform(2.0, 3.5)
        ego_d = ego_d + shift * smoothstep((times - t0) / length)
    ego_s = ego_s - ego_s[present]  # present ego at s = 0
    ex, ey, eh = road.to_world(ego_s, ego_d)
    # heading follows the path: centre-line heading + lateral slip angle
    dd = np.gradient(ego_d, times) if num_frames > 1 else np.zeros(1)
    slip = np.arctan2(dd, np.maximum(ego_v, 0.5)) * (ego_v > 0.3)
    ego_yaw = eh + slip
    ego_poses = np.stack([pose_matrix(ex[k], ey[k], LIDAR_HEIGHT, ego_yaw[k]) for k in range(num_frames)])

    s_lo = float(min(ego_s.min(), 0.0) - extent)
    s_hi = float(max(ego_s.max(), 0.0) + extent)

    static, static_cls, static_col = _static_structure(rng, road, s_lo, s_hi, density)
    agents = place_agents(rng, road, times, s_lo, s_hi, ego_s, ego_d, ego_yaw, density, focus)

    # ---- appearance
    az = rng.uniform(0, 2 * math.pi)
    el = rng.uniform(math.radians(20), math.radians(70))
    light = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)],
                     dtype=np.float32)
    tint = rng.uniform(-0.06, 0.06, 3).astype(np.float32)
    scene = Scene(
        name=name, dt=dt, road=road, ego_poses=ego_poses, ego_speed=ego_v,
        static_boxes=static, static_class=static_cls, static_color=static_col,
        agent_boxes=agents["boxes"], agent_alive=agents["alive"], agent_class=agents["cls"],
        agent_color=agents["color"], agent_behaviour=agents["behaviour"],
        light_dir=light, ambient=float(rng.uniform(0.3, 0.5)),
        sky_horizon=np.clip(np.array([0.82, 0.86, 0.9], np.float32) + tint, 0, 1),
        sky_zenith=np.clip(np.float32([0.3, 0.5, 0.85]) + rng.uniform(-0.1, 0.1, 3), 0, 1).astype(np.float32),
        asphalt=np.full(3, rng.uniform(0.22, 0.36), np.float32) + np.float32([0, 0, 0.01]),
        sidewalk=np.clip(np.float32([0.62, 0.6, 0.57]) + tint, 0, 1),
        terrain=np.clip(np.float32([0.33, 0.45, 0.22]) + rng.uniform(-0.05, 0.05, 3), 0, 1).astype(np.float32),
        fog_distance=float(rng.uniform(90, 250)),
        noise_sigma=float(rng.uniform(0.005, 0.03)),
        noise_seed=int(rng.integers(2**31)),
    )
    return scene


# ------------------------------------------------------------------------------ static world

def _static_structure(rng, road: Road, s_lo: float, s_hi: float, density: float):
    boxes: list[tuple] = []  # (s, d, z, l, w, h, yaw_offset, cls, color)

    def add(s, d, z, l, w, h, cls, color, yaw_off=0.0):
        boxes.append((s, d, z, l, w, h, yaw_off, STATIC_CLASSES.index(cls), color))

    for side in (-1, 1):
        edge = road.edge(side)
        walk_out = edge + road.sidewalk_width
        # buildings (and walls / hedges in the gaps)
        s = s_lo - rng.uniform(0, 10)
        open_side = rng.random() < 0.15  # an open field on this side: few buildings
        while s < s_hi:
            length = rng.uniform(8, 25)
            if not open_side or rng.random() < 0.2:
                depth = rng.uniform(6, 15)
                height = rng.uniform(4, 20)
                setback = rng.uniform(0.0, 5.0)
                base = rng.uniform(0.45, 0.8)
                color = np.clip(base + rng.uniform(-0.12, 0.12, 3) * [1, 0.8, 0.6], 0, 1)
                add(s + length / 2, side * (walk_out + setback + depth / 2), height / 2,
                    length, depth, height, "building", color, rng.normal(0, 0.03))
            s += length
            gap = rng.uniform(0, 9)
            if gap > 2:
                kind = rng.random()
                if kind < 0.45:
                    h = rng.uniform(1.0, 2.5)
                    add(s + gap / 2, side * (walk_out + 0.3), h / 2, gap, 0.3, h, "wall",
                        np.clip(rng.uniform(0.4, 0.7) + rng.uniform(-0.05, 0.05, 3), 0, 1))
                elif kind < 0.75:
                    h = rng.uniform(0.8, 2.0)
                    w = rng.uniform(0.8, 2.0)
                    add(s + gap / 2, side * (walk_out + w / 2 + 0.2), h / 2, gap * 0.9, w, h,
                        "vegetation", np.clip([0.2, 0.42, 0.15] + rng.uniform(-0.06, 0.06, 3), 0, 1))
            s += gap
        # lamp poles at the kerb
        s = s_lo + rng.uniform(0, 15)
        period = rng.uniform(14, 30)
        pole_col = np.clip(rng.uniform(0.35, 0.6) + np.zeros(3), 0, 1)
        while s < s_hi:
            h = rng.uniform(5, 8)
            add(s, side * (edge + 0.4), h / 2, 0.25, 0.25, h, "pole", pole_col)
            s += period * rng.uniform(0.8, 1.2)
        # trees on the sidewalk: trunk + canopy
        if rng.random() < 0.6 * min(1.0, density + 0.2):
            s = s_lo + rng.uniform(0, 10)
            while s < s_hi:
                d = side * (walk_out - 0.8)
                trunk = rng.uniform(2.0, 3.0)
                add(s, d, trunk / 2, 0.35, 0.35, trunk, "vegetation", np.float64([0.35, 0.25, 0.15]))
                size, ch = rng.uniform(2.5, 4.0), rng.uniform(2.0, 3.5)
                add(s, d, trunk + ch / 2, size, size * rng.uniform(0.8, 1.0), ch, "vegetation",
                    np.clip([0.18, 0.4, 0.12] + rng.uniform(-0.06, 0.06, 3), 0, 1), rng.uniform(0, 1.5))
                s += rng.uniform(9, 25)
    # a construction zone: barriers and cones at the kerb of one side
    if rng.random() < 0.35:
        side = int(rng.choice([-1, 1]))
        s0 = rng.uniform(s_lo * 0.5, s_hi * 0.5)
        n = int(rng.integers(3, 8))
        orange = np.array([0.95, 0.45, 0.08]) if rng.random() < 0.6 else np.array([0.85, 0.85, 0.82])
        for i in range(n):
            add(s0 + i * 2.3, side * (road.edge(side) + 0.9), 0.5, 2.0, 0.5, 1.0, "barrier", orange)
        for i in range(int(rng.integers(0, 5))):
            add(s0 - 2.0 - i * 2.0, side * (road.edge(side) + 0.25), 0.35, 0.4, 0.4, 0.7, "barrier",
                np.array([0.95, 0.4, 0.05]))

    if not boxes:
        return np.zeros((0, 7)), np.zeros(0, np.int8), np.zeros((0, 3), np.float32)
    arr = np.array([b[:7] for b in boxes], dtype=np.float64)
    x, y, heading = road.to_world(arr[:, 0], arr[:, 1])
    out = np.stack([x, y, arr[:, 2], arr[:, 3], arr[:, 4], arr[:, 5], heading + arr[:, 6]], axis=1)
    cls = np.array([b[7] for b in boxes], dtype=np.int8)
    col = np.array([b[8] for b in boxes], dtype=np.float32)
    return out, cls, col


# ------------------------------------------------------------------------------------ agents

def make_scene(boxes: np.ndarray, ego_poses: np.ndarray, dt: float = 0.5,
               agent_class: np.ndarray | None = None, alive: np.ndarray | None = None,
               static_boxes: np.ndarray | None = None, static_class: np.ndarray | None = None,
               name: str = "constructed") -> Scene:
    """A hand-built scene (for tests and examples): agent boxes (K, S, 7) and ego poses (S, 4, 4)."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, ego_poses.shape[0], 7)
    k = boxes.shape[0]
    static_boxes = np.zeros((0, 7)) if static_boxes is None else np.asarray(static_boxes, np.float64)
    m = static_boxes.shape[0]
    return Scene(
        name=name, dt=dt, road=Road(), ego_poses=np.asarray(ego_poses, np.float64),
        ego_speed=np.zeros(ego_poses.shape[0]),
        static_boxes=static_boxes,
        static_class=np.zeros(m, np.int8) if static_class is None else np.asarray(static_class, np.int8),
        static_color=np.full((m, 3), 0.6, np.float32),
        agent_boxes=boxes,
        agent_alive=np.ones(boxes.shape[:2], bool) if alive is None else np.asarray(alive, bool),
        agent_class=np.zeros(k, np.int8) if agent_class is None else np.asarray(agent_class, np.int8),
        agent_color=np.full((k, 3), 0.8, np.float32), agent_behaviour=["constructed"] * k,
        noise_sigma=0.0)
