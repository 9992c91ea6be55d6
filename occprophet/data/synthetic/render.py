"""Vectorised numpy ray casting of a :class:`~.scene.Scene` into the surround cameras.

For every (frame, camera, pixel) a ray leaves the camera centre through the pixel centre
(``u + 0.5, v + 0.5``, OpenCV pinhole, ray direction scaled so that its camera-z component is 1:
the ray parameter *is* the depth along the camera z axis).  It is intersected with the ground
plane (world z = 0) and with every oriented box whose projected rectangle (its 8 corners and 12
edges clipped to the near plane) contains the pixel: the candidate (ray, box) pairs of all views
are generated at once, the slab test runs on all of them in one pass (in chunks bounded in
memory), and the nearest hit per ray wins through ``np.minimum.at`` on a packed
(depth in mm, box id) int64 key.  Shading: Lambert from the scene's light direction plus an
ambient term, per-object albedo with simple class patterns (windows, wheels, clothes), a lane
texture on the ground, a sky gradient, distance haze, and Gaussian pixel noise.
"""

from __future__ import annotations

import numpy as np

from .scene import AGENT_CLASSES, STATIC_CLASSES, Scene

NEAR = 0.05  # metres (camera z) below which geometry is clipped
SKY, GROUND = -1, -2  # hit codes; boxes are 0..M-1 (static) and M + k (agent k)
_KEY_BITS = 20
_NO_HIT = np.iinfo(np.int64).max
_EDGES = np.array([[0, 1], [1, 3], [3, 2], [2, 0], [4, 5], [5, 7], [7, 6], [6, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]])
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
_B_BUILDING, _B_POLE = STATIC_CLASSES.index("building"), STATIC_CLASSES.index("pole")
_A_CAR, _A_TRUCK = AGENT_CLASSES.index("car"), AGENT_CLASSES.index("truck")
_A_PED, _A_CYC = AGENT_CLASSES.index("pedestrian"), AGENT_CLASSES.index("cyclist")


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(..., 7) boxes -> (..., 8, 3) corners; corner i has signs ``_SIGNS[i]`` (x, y, z)."""
    boxes = np.asarray(boxes, dtype=np.float64)
    half = boxes[..., None, 3:6] / 2 * _SIGNS  # (..., 8, 3)
    c, s = np.cos(boxes[..., 6])[..., None], np.sin(boxes[..., 6])[..., None]
    x = c * half[..., 0] - s * half[..., 1] + boxes[..., None, 0]
    y = s * half[..., 0] + c * half[..., 1] + boxes[..., None, 1]
    z = half[..., 2] + boxes[..., None, 2]
    return np.stack([x, y, z], axis=-1)


def pixel_rays(intrinsics: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(N,3,3) intrinsics -> (N, H*W, 3) camera-frame ray directions with z = 1, row-major."""
    h, w = image_size
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    u, v = u.ravel(), v.ravel()
    k = np.asarray(intrinsics, np.float64)
    x = (u[None] - k[:, 0, 2, None]) / k[:, 0, 0, None]
    y = (v[None] - k[:, 1, 2, None]) / k[:, 1, 1, None]
    return np.stack([x, y, np.ones_like(x)], axis=-1).astype(np.float32)


def frame_boxes(scene: Scene, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Boxes present at ``frame`` (M static then alive agents) and their hit codes."""
    m = scene.static_boxes.shape[0]
    alive = np.nonzero(scene.agent_alive[:, frame])[0]
    boxes = np.concatenate([scene.static_boxes, scene.agent_boxes[alive, frame]], axis=0)
    codes = np.concatenate([np.arange(m), m + alive]).astype(np.int64)
    return boxes.reshape(-1, 7), codes


def _rects(corners_cam: np.ndarray, k: np.ndarray, image_size) -> np.ndarray:
    """Pixel rectangles [u0, u1) x [v0, v1) of boxes: corners_cam (N, B, 8, 3) -> (N, B, 4) int."""
    h, w = image_size
    a = corners_cam[..., _EDGES[:, 0], :]
    b = corners_cam[..., _EDGES[:, 1], :]
    za, zb = a[..., 2], b[..., 2]
    cross = (za - NEAR) * (zb - NEAR) < 0
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.where(cross, (NEAR - za) / (zb - za), 0.0)[..., None]
    edge_pts = a + lam * (b - a)
    pts = np.concatenate([corners_cam, edge_pts], axis=-2)  # (N,B,20,3)
    valid = np.concatenate([corners_cam[..., 2] >= NEAR, cross], axis=-1)
    z = np.maximum(pts[..., 2], NEAR)
    fx, fy = k[:, 0, 0, None, None], k[:, 1, 1, None, None]
    cx, cy = k[:, 0, 2, None, None], k[:, 1, 2, None, None]
    u = fx * pts[..., 0] / z + cx
    v = fy * pts[..., 1] / z + cy
    big = 1e9
    u0 = np.where(valid, u, big).min(-1)
    u1 = np.where(valid, u, -big).max(-1)
    v0 = np.where(valid, v, big).min(-1)
    v1 = np.where(valid, v, -big).max(-1)
    # pixel p is a candidate if its centre p + 0.5 may lie in [min, max] (one pixel of slack)
    r = np.stack([np.floor(u0 - 0.5), np.ceil(u1 - 0.5) + 1, np.floor(v0 - 0.5), np.ceil(v1 - 0.5) + 1], -1)
    r[..., 0:2] = np.clip(r[..., 0:2], 0, w)
    r[..., 2:4] = np.clip(r[..., 2:4], 0, h)
    r[~valid.any(-1)] = 0
    return r.astype(np.int64)


def _slab(o, d, c, e, cs, sn):
    """Ray/oriented-box slab test. Returns (t_enter, t_exit, local origin, local dir)."""
    dx = o - c
    ox = cs * dx[:, 0] + sn * dx[:, 1]
    oy = -sn * dx[:, 0] + cs * dx[:, 1]
    oz = dx[:, 2]
    lx = cs * d[:, 0] + sn * d[:, 1]
    ly = -sn * d[:, 0] + cs * d[:, 1]
    lz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        ix, iy, iz = 1.0 / lx, 1.0 / ly, 1.0 / lz
        ax, bx = (-e[:, 0] - ox) * ix, (e[:, 0] - ox) * ix
        ay, by = (-e[:, 1] - oy) * iy, (e[:, 1] - oy) * iy
        az, bz = (-e[:, 2] - oz) * iz, (e[:, 2] - oz) * iz
        t_in = np.maximum(np.maximum(np.minimum(ax, bx), np.minimum(ay, by)), np.minimum(az, bz))
        t_out = np.minimum(np.minimum(np.maximum(ax, bx), np.maximum(ay, by)), np.maximum(az, bz))
    return t_in, t_out, (ox, oy, oz), (lx, ly, lz)


def render(scene: Scene, intrinsics: np.ndarray, cam_to_ego: np.ndarray, image_size: tuple[int, int],
           frames, far: float = 200.0, pair_budget: int = 1_500_000, noise: bool = True) -> dict:
    """Render ``frames`` of ``scene`` in the N cameras.

    Returns ``images`` (F, N, H, W, 3) float32 in [0, 1], ``depth`` (F, N, H, W) float32 metres
    along the camera z axis (0 where the ray sees sky), ``hit`` (F, N, H, W) int32 hit codes
    (``SKY``, ``GROUND``, static box m, or M + agent k), and ``agent_visible`` /
    ``agent_projected`` (F, K) int64 pixel counts per agent: pixels where the agent is the nearest
    hit / pixels whose ray hits the agent's box at all (so visible / projected is the fraction of
    the agent seen across all cameras, the nuScenes notion of visibility).
    """
    frames = list(frames)
    h, w = image_size
    n_cam = intrinsics.shape[0]
    n_pix = h * w
    n_view = len(frames) * n_cam
    m_static = scene.static_boxes.shape[0]
    n_agents = scene.num_agents
    k64 = np.asarray(intrinsics, np.float64)
    rays_cam = pixel_rays(k64, image_size)  # (N,P,3)

    # ---- views: camera -> world per (frame, camera)
    cam_world = np.einsum("fij,njk->fnik", scene.ego_poses[frames], cam_to_ego)  # (F,N,4,4)
    cam_world = cam_world.reshape(n_view, 4, 4)
    rot = cam_world[:, :3, :3].astype(np.float32)
    origins = cam_world[:, :3, 3].astype(np.float32)  # (V,3)
    dirs = np.einsum("vij,vpj->vpi", rot, np.tile(rays_cam, (len(frames), 1, 1)))  # (V,P,3)
    dirs = dirs.reshape(-1, 3)

    # ---- all boxes of all frames, culled to per-view pixel rectangles
    all_boxes, all_codes, rect_list = [], [], []
    gid0 = 0
    for fi, f in enumerate(frames):
        boxes, codes = frame_boxes(scene, f)
        corners = box_corners(boxes)  # (B,8,3)
        views = fi * n_cam + np.arange(n_cam)
        cw = cam_world[views]  # (N,4,4)
        rel = corners[None] - cw[:, None, None, :3, 3]  # (N,B,8,3)
        cam = np.einsum("nji,nbcj->nbci", cw[:, :3, :3], rel)  # world -> camera: R^T (p - o)
        r = _rects(cam, k64, image_size)  # (N,B,4)
        dist = np.linalg.norm(boxes[None, :, :2] - cw[:, None, :2, 3], axis=-1) - \
            0.5 * np.linalg.norm(boxes[:, 3:5], axis=-1)[None]
        r[dist > far] = 0
        nv, nb = np.nonzero((r[..., 1] > r[..., 0]) & (r[..., 3] > r[..., 2]))
        rect_list.append(np.column_stack([views[nv], gid0 + nb, r[nv, nb]]))
        all_boxes.append(boxes)
        all_codes.append(codes)
        gid0 += len(boxes)
    boxes = np.concatenate(all_boxes) if all_boxes else np.zeros((0, 7))
    codes = np.concatenate(all_codes) if all_codes else np.zeros(0, np.int64)
    gid_frame = np.concatenate([np.full(len(b), i) for i, b in enumerate(all_boxes)]).astype(np.int64)
    rects = np.concatenate(rect_list) if rect_list else np.zeros((0, 6), np.int64)
    centre = boxes[:, :3].astype(np.float32)
    half = (boxes[:, 3:6] / 2).astype(np.float32)
    cs = np.cos(boxes[:, 6]).astype(np.float32)
    sn = np.sin(boxes[:, 6]).astype(np.float32)

    best = np.full(n_view * n_pix, _NO_HIT, np.int64)
    projected = np.zeros(len(boxes), np.int64)
    counts = (rects[:, 3] - rects[:, 2]) * (rects[:, 5] - rects[:, 4])
    csum = np.cumsum(counts)
    start = 0
    while start < len(rects):
        base = csum[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(csum, base + pair_budget, side="right")))
        chunk = rects[start:stop]
        n = counts[start:stop]
        total = int(n.sum())
        rid = np.repeat(np.arange(len(chunk)), n)
        local = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
        rw = (chunk[:, 3] - chunk[:, 2])[rid]
        px = chunk[rid, 2] + local % rw
        py = chunk[rid, 4] + local // rw
        view = chunk[rid, 0]
        gid = chunk[rid, 1]
        ray = view * n_pix + py * w + px
        t_in, t_out, _, _ = _slab(origins[view], dirs[ray], centre[gid], half[gid], cs[gid], sn[gid])
        hit = (t_in <= t_out) & (t_in > NEAR)
        ray, gid, t_in = ray[hit], gid[hit], t_in[hit]
        key = (np.minimum(t_in * 1000.0, 2**40).astype(np.int64) << _KEY_BITS) | gid
        np.minimum.at(best, ray, key)
        projected += np.bincount(gid, minlength=len(boxes))
        start = stop

    # ---- nearest hits: recompute exact geometry for the winning boxes
    has_box = best != _NO_HIT
    ray_b = np.nonzero(has_box)[0]
    gid_b = (best[ray_b] & ((1 << _KEY_BITS) - 1)).astype(np.int64)
    view_b = ray_b // n_pix
    d_b = dirs[ray_b]
    t_b, _, (ox, oy, oz), (lx, ly, lz) = _slab(origins[view_b], d_b, centre[gid_b], half[gid_b],
                                              cs[gid_b], sn[gid_b])
    visible = np.bincount(gid_b, minlength=len(boxes))

    depth = np.zeros(n_view * n_pix, np.float32)
    hit_code = np.full(n_view * n_pix, SKY, np.int32)
    color = np.empty((n_view * n_pix, 3), np.float32)
    light = scene.light_dir.astype(np.float32)
    amb = np.float32(scene.ambient)

    # ground
    dz = dirs[:, 2]
    oz_all = np.repeat(origins[:, 2], n_pix)
    with np.errstate(divide="ignore"):
        t_g = np.where(dz < -1e-6, -oz_all / dz, np.inf).astype(np.float32)
    ground = (t_g < far) & ~has_box
    g = np.nonzero(ground)[0]
    tg = t_g[g]
    o_g = origins[g // n_pix]
    gx = o_g[:, 0] + tg * dirs[g, 0]
    gy = o_g[:, 1] + tg * dirs[g, 1]
    color[g] = _ground_albedo(scene, gx, gy) * (amb + (1 - amb) * max(float(light[2]), 0.0))
    depth[g] = tg
    hit_code[g] = GROUND

    # boxes
    px_l = ox + t_b * lx
    py_l = oy + t_b * ly
    pz_l = oz + t_b * lz
    e = half[gid_b]
    rel = np.stack([px_l / e[:, 0], py_l / e[:, 1], pz_l / e[:, 2]], axis=1)
    axis = np.argmax(np.abs(rel), axis=1)
    sgn = np.sign(rel[np.arange(len(rel)), axis]).astype(np.float32)
    n_loc = np.zeros((len(rel), 3), np.float32)
    n_loc[np.arange(len(rel)), axis] = sgn
    c_b, s_b = cs[gid_b], sn[gid_b]
    nx = c_b * n_loc[:, 0] - s_b * n_loc[:, 1]
    ny = s_b * n_loc[:, 0] + c_b * n_loc[:, 1]
    lam = np.maximum(nx * light[0] + ny * light[1] + n_loc[:, 2] * light[2], 0.0)
    code_b = codes[gid_b]
    albedo = _box_albedo(scene, code_b, m_static, (px_l, py_l, pz_l), e, axis, centre[gid_b, 2])
    shade = amb + (1 - amb) * lam
    shade = shade * (1.0 - 0.06 * (axis == 0))  # faces catch slightly different light
    color[ray_b] = albedo * shade[:, None]
    depth[ray_b] = t_b
    hit_code[ray_b] = code_b

    # sky and haze
    sky = hit_code == SKY
    s_idx = np.nonzero(sky)[0]
    ds = dirs[s_idx]
    elev = ds[:, 2] / np.linalg.norm(ds, axis=1)
    mix = np.clip(elev * 2.5, 0, 1)[:, None]
    color[s_idx] = scene.sky_horizon * (1 - mix) + scene.sky_zenith * mix
    solid = ~sky
    dist = depth[solid] * np.linalg.norm(dirs[solid], axis=1)
    fog = (1.0 - np.exp(-dist / scene.fog_distance))[:, None].astype(np.float32)
    color[solid] = color[solid] * (1 - fog) + scene.sky_horizon * fog
    if noise and scene.noise_sigma > 0:
        rng = np.random.default_rng(scene.noise_seed)
        color += rng.standard_normal(color.shape, dtype=np.float32) * np.float32(scene.noise_sigma)
    np.clip(color, 0.0, 1.0, out=color)

    # per-agent visibility statistics per frame
    agent_visible = np.zeros((len(frames), n_agents), np.int64)
    agent_projected = np.zeros((len(frames), n_agents), np.int64)
    is_agent = codes >= m_static
    ag = codes[is_agent] - m_static
    np.add.at(agent_visible, (gid_frame[is_agent], ag), visible[is_agent])
    np.add.at(agent_projected, (gid_frame[is_agent], ag), projected[is_agent])

    f, nc = len(frames), n_cam
    return {
        "images": color.reshape(f, nc, h, w, 3),
        "depth": depth.reshape(f, nc, h, w),
        "hit": hit_code.reshape(f, nc, h, w),
        "agent_visible": agent_visible,
        "agent_projected": agent_projected,
        "static_count": m_static,
    }


def _ground_albedo(scene: Scene, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    road = scene.road
    s, d = road.to_road(x, y)
    s = s.astype(np.float32)
    d = d.astype(np.float32)
    edge = np.where(d < 0, road.edge(-1), road.edge(1)).astype(np.float32)
    ad = np.abs(d)
    out = np.empty((len(x), 3), np.float32)
    on_road = ad < edge
    on_walk = ~on_road & (ad < edge + road.sidewalk_width)
    out[:] = scene.terrain
    out[on_walk] = scene.sidewalk
    # sidewalk slabs
    slab = on_walk & ((np.mod(s, 2.0) < 0.06) | (np.mod(ad - edge, 1.5) < 0.05))
    out[slab] *= 0.85
    out[on_road] = scene.asphalt
    tex = 1.0 + 0.04 * np.sin(0.9 * x + 0.3 * y) * np.sin(0.4 * x - 1.1 * y)
    out *= tex[:, None].astype(np.float32)
    lanes_w = road.lanes_per_direction * road.lane_width
    white = np.float32([0.92, 0.92, 0.9])
    # centre line (double yellow), lane dividers (dashed), edge lines (solid)
    centre = ad < 0.25
    centre &= np.abs(ad - 0.14) < 0.08
    divider = np.zeros_like(centre)
    for j in range(1, road.lanes_per_direction):
        divider |= np.abs(ad - j * road.lane_width) < 0.08
    divider &= np.mod(s, road.dashed_period) < road.dash_length
    edge_line = np.abs(ad - lanes_w) < 0.1
    # kerb stones
    kerb = np.abs(ad - edge) < 0.15
    out[divider | edge_line] = white
    out[centre] = np.float32([0.9, 0.75, 0.15])
    out[kerb] = np.float32([0.75, 0.74, 0.72])
    return out


def _box_albedo(scene: Scene, code, m_static, local, half, axis, centre_z) -> np.ndarray:
    px, py, pz = local
    out = np.empty((len(code), 3), np.float32)
    is_static = code < m_static
    st = np.nonzero(is_static)[0]
    ag = np.nonzero(~is_static)[0]
    if len(st):
        out[st] = scene.static_color[code[st]]
        cls = scene.static_class[code[st]]
        bld = st[cls == _B_BUILDING]
        if len(bld):
            # windows on the walls: face coordinate along the wall, height above the ground
            side = axis[bld] != 2
            along = np.where(axis[bld] == 0, py[bld], px[bld])
            zg = pz[bld] + centre_z[bld]
            top = 2 * half[bld, 2]
            win = side & (np.mod(along, 3.0) > 0.9) & (np.mod(along, 3.0) < 2.2) & \
                (np.mod(zg, 3.2) > 1.1) & (np.mod(zg, 3.2) < 2.5) & (zg > 1.0) & (zg < top - 0.6)
            out[bld[win]] = np.float32([0.16, 0.2, 0.28])
            out[bld[axis[bld] == 2]] *= 0.7  # roofs
    if len(ag):
        k = code[ag] - m_static
        out[ag] = scene.agent_color[k]
        cls = scene.agent_class[k]
        zr = (pz[ag] + half[ag, 2]) / (2 * half[ag, 2])  # 0 bottom .. 1 top
        xr = px[ag] / half[ag, 0]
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
