"""The synthetic world's movable agents (GMO): vehicles, pedestrians and cyclists, their sizes,
colours and behaviours, placed along the road without overlapping each other or the ego."""

from __future__ import annotations

import math

import numpy as np

from .road import Road, integrate_speed, smoothstep

#: movable agent classes (all are GMO: vehicle.* / human.* in Cam4DOcc terms)
AGENT_CLASSES = ("car", "truck", "pedestrian", "cyclist")

# (length, width, height) ranges per agent class
_AGENT_SIZES = {
    "car": ((3.9, 4.9), (1.7, 2.0), (1.4, 1.7)),
    "truck": ((6.0, 10.0), (2.3, 2.6), (2.8, 3.8)),
    "pedestrian": ((0.5, 0.8), (0.5, 0.7), (1.5, 1.9)),
    "cyclist": ((1.6, 1.9), (0.6, 0.8), (1.5, 1.8)),
}
_CAR_PALETTE = np.array([
    [0.92, 0.92, 0.92], [0.08, 0.08, 0.09], [0.5, 0.52, 0.55], [0.72, 0.73, 0.75],
    [0.7, 0.1, 0.1], [0.12, 0.22, 0.55], [0.15, 0.35, 0.2], [0.85, 0.75, 0.2],
    [0.55, 0.3, 0.15], [0.9, 0.45, 0.1],
], dtype=np.float32)


def place_agents(rng, road: Road, times, s_lo, s_hi, ego_s, ego_d, ego_yaw, density, focus=None):
    """Agents drawn for road stretch [s_lo, s_hi] (Poisson counts per 100 m, ``density`` x),
    each retried up to 12 times until it keeps clear of the ego and of the agents placed before."""
    S = len(times)
    length = s_hi - s_lo
    n_veh = rng.poisson(density * length / 100.0 * (4 + 3 * road.lanes_per_direction))
    n_ped = rng.poisson(density * length / 100.0 * 7)
    n_cyc = rng.poisson(density * length / 100.0 * 1.5)
    kinds = ["vehicle"] * n_veh + ["pedestrian"] * n_ped + ["cyclist"] * n_cyc

    ex, ey, _ = road.to_world(ego_s, ego_d)
    ego_xy = np.stack([ex + 0.5 * np.cos(ego_yaw), ey + 0.5 * np.sin(ego_yaw)], axis=1)  # (S,2)
    ego_r = 0.5 * math.hypot(4.9, 2.0)

    placed_xy: list[np.ndarray] = []  # (S,2) each
    placed_r: list[float] = []
    out_boxes, out_alive, out_cls, out_col, out_beh = [], [], [], [], []
    for kind in kinds:
        lo, hi = s_lo, s_hi
        if focus is not None and rng.random() < 0.5:
            lo, hi = max(s_lo, -focus), min(s_hi, focus)  # the present ego is at s = 0
        for _attempt in range(12):
            track = _draw_agent(rng, kind, road, times, lo, hi)
            if track is None:
                break
            boxes, alive, cls, behaviour = track
            xy = boxes[:, :2]
            r = 0.5 * math.hypot(boxes[0, 3], boxes[0, 4])
            if np.any(np.linalg.norm(xy - ego_xy, axis=1) < r + ego_r + 0.6):
                continue
            if placed_xy:
                others = np.stack(placed_xy)  # (K,S,2)
                dist = np.linalg.norm(others - xy[None], axis=2)  # (K,S)
                if np.any(dist < (np.array(placed_r)[:, None] + r + 0.3)):
                    continue
            placed_xy.append(xy)
            placed_r.append(r)
            out_boxes.append(boxes)
            out_alive.append(alive)
            out_cls.append(cls)
            out_col.append(_agent_color(rng, AGENT_CLASSES[cls]))
            out_beh.append(behaviour)
            break
    if not out_boxes:
        return {"boxes": np.zeros((0, S, 7)), "alive": np.zeros((0, S), bool),
                "cls": np.zeros(0, np.int8), "color": np.zeros((0, 3), np.float32), "behaviour": []}
    return {"boxes": np.stack(out_boxes), "alive": np.stack(out_alive),
            "cls": np.array(out_cls, np.int8), "color": np.stack(out_col).astype(np.float32),
            "behaviour": out_beh}


def _agent_color(rng, cls_name: str) -> np.ndarray:
    if cls_name in ("car", "truck"):
        c = _CAR_PALETTE[rng.integers(len(_CAR_PALETTE))]
        return np.clip(c + rng.uniform(-0.04, 0.04, 3), 0, 1)
    return rng.uniform(0.1, 0.9, 3)


def _size(rng, cls_name):
    (l0, l1), (w0, w1), (h0, h1) = _AGENT_SIZES[cls_name]
    return rng.uniform(l0, l1), rng.uniform(w0, w1), rng.uniform(h0, h1)


def _draw_agent(rng, kind, road: Road, times, s_lo, s_hi):
    """One agent's (S, 7) world boxes, alive mask, class index and behaviour name."""
    S = len(times)
    alive = np.ones(S, bool)
    s0 = rng.uniform(s_lo, s_hi)
    if kind == "vehicle":
        cls_name = "truck" if rng.random() < 0.2 else "car"
        l, w, h = _size(rng, cls_name)
        u = rng.random()
        direction = 1 if rng.random() < 0.55 else -1
        lane = int(rng.integers(road.lanes_per_direction))
        d = np.full(S, road.lane_centre(lane, direction))
        if u < 0.25:
            sides = [s_ for s_ in ((-1, 1) if direction > 0 else (1, -1))
                     if road.parking[0 if s_ < 0 else 1]]
            if sides:
                side = sides[0]
                d = np.full(S, side * (road.edge(side) - road.parking_width / 2))
                boxes = _road_boxes(road, np.full(S, s0), d, h, l, w, -side, rng.normal(0, 0.03))
                return boxes, alive, AGENT_CLASSES.index(cls_name), "parked"
            u = 0.3  # no parking strip: drive instead
        if u < 0.6:
            behaviour = "cruise"
            dist, _ = integrate_speed(rng.uniform(3, 14), 0.0, times)
        elif u < 0.72:
            behaviour = "brake"
            dist, _ = integrate_speed(rng.uniform(5, 12), -rng.uniform(2, 5), times)
        elif u < 0.8:
            behaviour = "accelerate"
            dist, _ = integrate_speed(rng.uniform(0, 2), rng.uniform(1, 2.5), times)
        elif u < 0.9 and road.lanes_per_direction > 1:
            behaviour = "lane_change"
            dist, _ = integrate_speed(rng.uniform(5, 13), 0.0, times)
            target = lane + (1 if lane == 0 else -1)
            shift = road.lane_centre(target, direction) - d[0]
            t0, dur = rng.uniform(0, times[-1] * 0.7), rng.uniform(2.0, 3.5)
            d = d + shift * smoothstep((times - t0) / dur)
        else:
            behaviour = "turn"
            speed = rng.uniform(3, 7)
            omega = rng.choice([-1, 1]) * rng.uniform(0.25, 0.5)
            t_turn = rng.uniform(0, times[-1])
            x0, y0, hd = road.to_world(np.array([s0]), d[:1])
            yaw0 = hd[0] + (0 if direction > 0 else math.pi)
            return (_unicycle(x0[0], y0[0], yaw0, speed, omega, t_turn, times, h, l, w), alive,
                    AGENT_CLASSES.index(cls_name), behaviour)
        s = s0 + direction * dist
        return _road_boxes(road, s, d, h, l, w, direction, 0.0, times), alive, \
            AGENT_CLASSES.index(cls_name), behaviour
    if kind == "pedestrian":
        l, w, h = _size(rng, "pedestrian")
        side = int(rng.choice([-1, 1]))
        edge = road.edge(side)
        u = rng.random()
        if u < 0.2:
            behaviour = "cross"
            speed = rng.uniform(1.0, 1.6)
            d_start = side * (edge + 0.5)
            d = d_start - side * speed * (times - rng.uniform(-2, times[-1]))
            d = np.clip(d, -road.edge(-1) - 0.5, road.edge(1) + 0.5)
            s = np.full(S, s0)
            yaw = -side * math.pi / 2 + rng.normal(0, 0.1)
            boxes = _road_boxes(road, s, d, h, l, w, 1, yaw)
            return boxes, alive, AGENT_CLASSES.index("pedestrian"), behaviour
        d_walk = side * (edge + rng.uniform(0.9, max(1.0, road.sidewalk_width - 1.4)))
        if u < 0.45:
            behaviour = "stand"
            return (_road_boxes(road, np.full(S, s0), np.full(S, d_walk), h, l, w, 1,
                                rng.uniform(-math.pi, math.pi)), alive,
                    AGENT_CLASSES.index("pedestrian"), behaviour)
        behaviour = "walk"
        direction = int(rng.choice([-1, 1]))
        s = s0 + direction * rng.uniform(0.8, 1.8) * times
        if rng.random() < 0.2:  # goes into / comes out of a building door
            k = int(rng.integers(1, S))
            if rng.random() < 0.5:
                behaviour, alive[k:] = "walk_then_gone", False
            else:
                behaviour, alive[:k] = "appears_then_walk", False
        return (_road_boxes(road, s, np.full(S, d_walk), h, l, w, direction, 0.0, times), alive,
                AGENT_CLASSES.index("pedestrian"), behaviour)
    # cyclist
    l, w, h = _size(rng, "cyclist")
    direction = 1 if rng.random() < 0.6 else -1
    side = -direction
    d = np.full(S, side * (road.lanes_per_direction * road.lane_width - 0.8))
    dist, _ = integrate_speed(rng.uniform(3, 7), 0.0, times)
    return (_road_boxes(road, s0 + direction * dist, d, h, l, w, direction, 0.0, times), alive,
            AGENT_CLASSES.index("cyclist"), "ride")


def _road_boxes(road: Road, s, d, h, l, w, direction, yaw_offset, times=None):
    x, y, heading = road.to_world(s, d)
    yaw = heading + (0.0 if direction > 0 else math.pi) + yaw_offset
    if times is not None and len(times) > 1:
        ds = np.gradient(s, times)
        dd = np.gradient(d, times)
        moving = np.abs(ds) > 0.3
        yaw = yaw + np.where(moving, np.arctan2(dd * np.sign(ds + 1e-12), np.abs(ds) + 1e-9), 0.0)
    n = len(x)
    return np.stack([x, y, np.full(n, h / 2), np.full(n, l), np.full(n, w), np.full(n, h),
                     np.broadcast_to(yaw, (n,)).astype(np.float64)], axis=1)


def _unicycle(x0, y0, yaw0, speed, omega, t_turn, times, h, l, w):
    """Constant speed; constant yaw rate ``omega`` from ``t_turn`` on (a turn off the road)."""
    fine = np.linspace(0, times[-1], (len(times) - 1) * 16 + 1)
    yaw = yaw0 + omega * np.clip(fine - t_turn, 0, None)
    step = np.diff(fine)
    ym = 0.5 * (yaw[1:] + yaw[:-1])
    x = x0 + np.concatenate([[0], np.cumsum(speed * np.cos(ym) * step)])
    y = y0 + np.concatenate([[0], np.cumsum(speed * np.sin(ym) * step)])
    x, y, yaw = x[::16], y[::16], yaw[::16]
    n = len(x)
    return np.stack([x, y, np.full(n, h / 2), np.full(n, l), np.full(n, w), np.full(n, h), yaw], axis=1)
