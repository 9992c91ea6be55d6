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

from .scene import Scene
from .shading import add_noise, box_albedo, ground_albedo, sky_tables

NEAR = 0.05  # metres (camera z) below which geometry is clipped
SKY, GROUND = -1, -2  # hit codes; boxes are 0..M-1 (static) and M + k (agent k)
_KEY_BITS = 24
_NO_HIT = np.iinfo(np.int64).max
_EDGES = np.array([[0, 1], [1, 3], [3, 2], [2, 0], [4, 5], [5, 7], [7, 6], [6, 4],
                   [0, 4], [1, 5], [2, 6], [3, 7]])
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)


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


def _check_level(cam_to_ego: np.ndarray, ego_poses: np.ndarray) -> None:
    """The separable ray/box test below needs level cameras (camera y = -z) and flat ego poses."""
    down = cam_to_ego[:, :3, 1]
    if not np.allclose(down, [0, 0, -1], atol=1e-6):
        raise ValueError("render: cameras must be level (camera y axis pointing straight down)")
    if not np.allclose(ego_poses[:, 2, :3], [0, 0, 1], atol=1e-6):
        raise ValueError("render: ego poses must be yaw-only (flat world)")


def render(scene: Scene, intrinsics: np.ndarray, cam_to_ego: np.ndarray, image_size: tuple[int, int],
           frames, far: float = 200.0, pair_budget: int = 2_000_000, noise: bool = True,
           max_rays: int = 1 << 21) -> dict:
    """Render ``frames`` of ``scene`` in the N cameras.

    Returns ``images`` (F, N, H, W, 3) float32 in [0, 1], ``depth`` (F, N, H, W) float32 metres
    along the camera z axis (0 where the ray sees sky), ``hit`` (F, N, H, W) int32 hit codes
    (``SKY``, ``GROUND``, static box m, or M + agent k), and ``agent_visible`` /
    ``agent_projected`` (F, K) int64 pixel counts per agent: pixels where the agent is the nearest
    hit / pixels whose ray hits the agent's box at all (so visible / projected is the fraction of
    the agent seen across all cameras, the nuScenes notion of visibility).

    Cameras are level and boxes yaw-only, so in a box's frame a pixel ray's horizontal direction
    depends only on the pixel column and its vertical one only on the row: the slab test splits
    into an x/y interval per (box, column) and a z interval per (box, row), and each (ray, box)
    pair costs two gathers, a max, a min and a compare.
    """
    frames = list(frames)
    n_cam = intrinsics.shape[0]
    h, w = image_size
    per_frame = n_cam * h * w
    group = max(1, int(max_rays // max(per_frame, 1)))
    n_f = len(frames)
    # the groups write straight into the outputs (no concatenation copy of the images)
    out = {"images": np.empty((n_f, n_cam, h, w, 3), np.float32),
           "depth": np.empty((n_f, n_cam, h, w), np.float32),
           "hit": np.empty((n_f, n_cam, h, w), np.int32),
           "agent_visible": np.zeros((n_f, scene.num_agents), np.int64),
           "agent_projected": np.zeros((n_f, scene.num_agents), np.int64),
           "static_count": scene.static_boxes.shape[0]}
    for i in range(0, n_f, group):
        views = {k: out[k][i:i + group] for k in ("images", "depth", "hit", "agent_visible", "agent_projected")}
        _render_views(scene, intrinsics, cam_to_ego, image_size, frames[i:i + group], far, pair_budget,
                      noise, views, noise_offset=0 if group >= n_f else i)
    return out


def _render_views(scene: Scene, intrinsics, cam_to_ego, image_size, frames, far, pair_budget,
                  noise, out: dict, noise_offset: int = 0) -> None:
    """Render ``frames`` into ``out`` (the F-frame slices of :func:`render`'s arrays)."""
    frames = list(frames)
    h, w = image_size
    n_cam = intrinsics.shape[0]
    n_f = len(frames)
    n_pix = h * w
    n_view = n_f * n_cam
    m_static = scene.static_boxes.shape[0]
    n_agents = scene.num_agents
    k64 = np.asarray(intrinsics, np.float64)
    cam_to_ego = np.asarray(cam_to_ego, np.float64)
    _check_level(cam_to_ego, scene.ego_poses[frames])
    xtab = ((np.arange(w)[None] + 0.5 - k64[:, 0, 2, None]) / k64[:, 0, 0, None])  # (N,W)
    ytab = ((np.arange(h)[None] + 0.5 - k64[:, 1, 2, None]) / k64[:, 1, 1, None])  # (N,H)

    # ---- views: camera -> world per (frame, camera)
    cam_world = np.einsum("fij,njk->fnik", scene.ego_poses[frames], cam_to_ego).reshape(n_view, 4, 4)
    right = cam_world[:, :3, 0]  # world direction of camera +x (horizontal)
    fwd = cam_world[:, :3, 2]  # camera +z (horizontal)
    origin = cam_world[:, :3, 3]
    view_cam = np.tile(np.arange(n_cam), n_f)

    # ---- culling: per (view, box) pixel rectangle of the projected box
    all_boxes, all_codes, rect_list = [], [], []
    gid0 = 0
    for fi, f in enumerate(frames):
        boxes, codes = frame_boxes(scene, f)
        views = fi * n_cam + np.arange(n_cam)
        cw = cam_world[views]
        rel = box_corners(boxes)[None] - cw[:, None, None, :3, 3]  # (N,B,8,3)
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
    boxes = np.concatenate(all_boxes)
    codes = np.concatenate(all_codes)
    gid_frame = np.concatenate([np.full(len(b), i) for i, b in enumerate(all_boxes)]).astype(np.int64)
    rects = np.concatenate(rect_list).astype(np.int64)
    r_view, r_gid = rects[:, 0], rects[:, 1]
    u0, u1, v0, v1 = rects[:, 2], rects[:, 3], rects[:, 4], rects[:, 5]
    r_cam = view_cam[r_view]
    n_rect = len(rects)

    # per-rect box-local camera geometry: o' = Rb^T (o - c); local dir = xn * a + b + (0, 0, -yn)
    yaw = boxes[r_gid, 6]
    cb, sb = np.cos(yaw), np.sin(yaw)

    def to_local(vx, vy):
        return cb * vx + sb * vy, -sb * vx + cb * vy

    dx = origin[r_view] - boxes[r_gid, :3]
    ox, oy = to_local(dx[:, 0], dx[:, 1])
    oz = dx[:, 2]
    ax_, ay_ = to_local(right[r_view, 0], right[r_view, 1])
    bx_, by_ = to_local(fwd[r_view, 0], fwd[r_view, 1])
    ex, ey, ez = (boxes[r_gid, 3:6] / 2).T

    # columns: x/y slab interval
    rw = u1 - u0
    colstart = np.cumsum(rw) - rw
    c_rect = np.repeat(np.arange(n_rect), rw)
    c_px = u0[c_rect] + np.arange(len(c_rect)) - colstart[c_rect]
    xn = xtab[r_cam[c_rect], c_px]
    with np.errstate(divide="ignore", invalid="ignore"):
        lx = xn * ax_[c_rect] + bx_[c_rect]
        ly = xn * ay_[c_rect] + by_[c_rect]
        t1 = (-ex[c_rect] - ox[c_rect]) / lx
        t2 = (ex[c_rect] - ox[c_rect]) / lx
        t3 = (-ey[c_rect] - oy[c_rect]) / ly
        t4 = (ey[c_rect] - oy[c_rect]) / ly
        c_in = np.maximum(np.minimum(t1, t2), np.minimum(t3, t4)).astype(np.float32)
        c_out = np.minimum(np.maximum(t1, t2), np.maximum(t3, t4)).astype(np.float32)
    c_ok = (c_in <= c_out) & (c_out > NEAR)
    c_in[~c_ok] = np.inf
    c_out[~c_ok] = -np.inf
    # shrink each rect to its valid columns (they are contiguous: a convex footprint)
    big = np.iinfo(np.int64).max
    first = np.full(n_rect, big)
    last = np.full(n_rect, -1)
    np.minimum.at(first, c_rect[c_ok], c_px[c_ok])
    np.maximum.at(last, c_rect[c_ok], c_px[c_ok])
    lo_in = np.full(n_rect, np.inf, np.float32)
    hi_out = np.full(n_rect, -np.inf, np.float32)
    np.minimum.at(lo_in, c_rect, c_in)
    np.maximum.at(hi_out, c_rect, c_out)
    cu0 = np.where(last >= 0, first, u0)
    cw_ = np.where(last >= 0, last + 1 - first, 0)

    # rows: z slab interval (local z direction is -yn for a level camera)
    rh = np.where(cw_ > 0, v1 - v0, 0)
    rowstart = np.cumsum(rh) - rh
    q_rect = np.repeat(np.arange(n_rect), rh)
    q_py = v0[q_rect] + np.arange(len(q_rect)) - rowstart[q_rect]
    lz = -ytab[r_cam[q_rect], q_py]
    with np.errstate(divide="ignore", invalid="ignore"):
        z1 = (-ez[q_rect] - oz[q_rect]) / lz
        z2 = (ez[q_rect] - oz[q_rect]) / lz
    q_in = np.minimum(z1, z2).astype(np.float32)
    q_out = np.maximum(z1, z2).astype(np.float32)
    q_ok = (q_in <= hi_out[q_rect]) & (q_out >= lo_in[q_rect]) & (q_out > NEAR) & (q_in <= q_out)
    q_rect, q_py, q_in, q_out = q_rect[q_ok], q_py[q_ok], q_in[q_ok], q_out[q_ok]

    # pairs: every valid row x every valid column of its rect, chunked
    best = np.full(n_view * n_pix, _NO_HIT, np.int64)
    projected = np.zeros(n_rect, np.int64)
    q_n = cw_[q_rect]
    q_ray = r_view[q_rect] * n_pix + q_py * w + cu0[q_rect]
    q_col = colstart[q_rect] + (cu0 - u0)[q_rect]
    csum = np.cumsum(q_n)
    start = 0
    while start < len(q_n):
        base = csum[start - 1] if start else 0
        stop = max(start + 1, int(np.searchsorted(csum, base + pair_budget, side="right")))
        n = q_n[start:stop]
        total = int(n.sum())
        seg = np.repeat(np.cumsum(n) - n, n)
        local = np.arange(total) - seg
        col = np.repeat(q_col[start:stop], n) + local
        t_in = np.maximum(c_in[col], np.repeat(q_in[start:stop], n))
        t_out = np.minimum(c_out[col], np.repeat(q_out[start:stop], n))
        hit = (t_in <= t_out) & (t_in > NEAR)
        ray = (np.repeat(q_ray[start:stop], n) + local)[hit]
        col = col[hit]
        key = (np.minimum(t_in[hit] * 1000.0, 2.0**38).astype(np.int64) << _KEY_BITS) | col
        np.minimum.at(best, ray, key)
        projected += np.bincount(c_rect[col], minlength=n_rect)
        start = stop

    # ---- nearest hits: exact geometry of the winning boxes (float64, as the slab test)
    ray_b = np.nonzero(best != _NO_HIT)[0]
    col_b = best[ray_b] & ((1 << _KEY_BITS) - 1)
    rb = c_rect[col_b]
    gid_b = r_gid[rb]
    py_b = (ray_b % n_pix) // w
    lz_b = -ytab[r_cam[rb], py_b]
    with np.errstate(divide="ignore", invalid="ignore"):
        z1 = (-ez - oz)[rb] / lz_b
        z2 = (ez - oz)[rb] / lz_b
    t_b = np.maximum(c_in[col_b].astype(np.float64), np.minimum(z1, z2))
    del z1, z2
    xn_b = xn[col_b]
    lpx = ox[rb] + t_b * (xn_b * ax_[rb] + bx_[rb])
    lpy = oy[rb] + t_b * (xn_b * ay_[rb] + by_[rb])
    lpz = oz[rb] + t_b * lz_b
    visible = np.bincount(gid_b, minlength=len(boxes))
    proj_gid = np.bincount(r_gid, weights=projected, minlength=len(boxes)).astype(np.int64)

    color = out["images"].reshape(n_view, h, w, 3)
    depth = out["depth"].reshape(n_view, h, w)
    hit_code = out["hit"].reshape(n_view, h, w)
    light = scene.light_dir.astype(np.float32)
    amb = np.float32(scene.ambient)
    norm_cam, mix = sky_tables(xtab, ytab)  # (N, P): ray length per unit depth, sky gradient

    # ground: world dir z = -yn, hit at t = o_z / yn on the rows below the horizon that are
    # nearer than `far` (level rig: a row criterion), rows r0..H of every view; boxes overwrite it
    yrow = ytab[view_cam]  # (V,H)
    with np.errstate(divide="ignore"):
        t_row = np.where(yrow > 1e-6, origin[:, 2, None] / yrow, np.inf)
    rows = np.nonzero((t_row < far).all(axis=0))[0]
    r0 = int(rows[0]) if len(rows) else h
    if r0 < h:
        tg = t_row[:, r0:, None].astype(np.float32)  # (V,Hr,1)
        xb = xtab[view_cam][:, None, :].astype(np.float32)  # (V,1,W)
        f32 = lambda a: a.astype(np.float32)[:, None, None]  # noqa: E731
        gx = f32(origin[:, 0]) + tg * (xb * f32(right[:, 0]) + f32(fwd[:, 0]))
        gy = f32(origin[:, 1]) + tg * (xb * f32(right[:, 1]) + f32(fwd[:, 1]))
        gcol = ground_albedo(scene, gx.reshape(-1), gy.reshape(-1))
        gcol *= np.float32(amb + (1 - amb) * max(float(light[2]), 0.0))
        color[:, r0:] = gcol.reshape(n_view, h - r0, w, 3)
        depth[:, r0:] = tg
        hit_code[:, r0:] = GROUND
    # sky above (gradient by elevation, per camera): only rows 0..r0 can show it
    if r0 > 0:
        mix_rows = mix.reshape(n_cam, h, w)[:, :r0]
        sky = scene.sky_horizon + (scene.sky_zenith - scene.sky_horizon) * mix_rows[..., None]
        color[:, :r0] = sky[view_cam]
        depth[:, :r0] = 0.0
        hit_code[:, :r0] = SKY

    # boxes: face normal from the dominant normalised local coordinate (np.argmax's first-max rule)
    ex_b, ey_b, ez_b = ex[rb], ey[rb], ez[rb]
    rx, ry, rz = lpx / ex_b, lpy / ey_b, lpz / ez_b
    ax, ay, az = np.abs(rx), np.abs(ry), np.abs(rz)
    axis = np.where((ax >= ay) & (ax >= az), 0, np.where(ay >= az, 1, 2))
    sgn = np.sign(np.where(axis == 0, rx, np.where(axis == 1, ry, rz))).astype(np.int64)
    del rx, ry, rz, ax, ay, az
    # Lambert shade per (rect, face): 3 axes x signs -1/0/+1, the per-pixel formula on 9 normals
    shade_tab = np.empty((n_rect, 9), np.float32)
    for a in range(3):
        for sign in (-1, 0, 1):
            n_loc = np.zeros(3)
            n_loc[a] = sign
            nx = cb * n_loc[0] - sb * n_loc[1]
            ny = sb * n_loc[0] + cb * n_loc[1]
            lam = np.maximum(nx * light[0] + ny * light[1] + n_loc[2] * light[2], 0.0)
            shade_tab[:, 3 * a + sign + 1] = (amb + (1 - amb) * lam) * (1.0 - 0.06 * (np.full(n_rect, a) == 0))
    shade = shade_tab.reshape(-1)[rb * 9 + 3 * axis + sgn + 1]
    code_b = codes[gid_b]
    albedo = box_albedo(scene, code_b, m_static, (lpx, lpy, lpz), (ex_b, ey_b, ez_b), axis, boxes[gid_b, 2])
    flat_color = color.reshape(-1, 3)
    flat_color[ray_b] = albedo * shade[:, None]
    flat_depth = depth.reshape(-1)
    flat_depth[ray_b] = t_b
    hit_code.reshape(-1)[ray_b] = code_b

    # haze with distance, per view from its first row that is not pure sky (sky has depth 0, and
    # its haze factor is exactly 0); ray_b is sorted, so a view's first box hit is its top one
    fog_distance = np.float32(scene.fog_distance)
    norm_views = norm_cam.reshape(n_cam, h, w)
    first = np.searchsorted(ray_b, np.arange(n_view) * n_pix)
    for v in range(n_view):
        top = r0
        if first[v] < len(ray_b) and ray_b[first[v]] < (v + 1) * n_pix:
            top = min(top, int(py_b[first[v]]))
        if top < h:
            fog = 1.0 - np.exp(-(depth[v, top:] * norm_views[view_cam[v], top:]) / fog_distance)
            color[v, top:] += (scene.sky_horizon - color[v, top:]) * fog[..., None]
    if noise and scene.noise_sigma > 0:
        add_noise(flat_color.reshape(-1), scene.noise_seed + 7919 * noise_offset, np.float32(scene.noise_sigma))
    np.clip(color, 0.0, 1.0, out=color)

    # per-agent visibility statistics per frame
    is_agent = codes >= m_static
    ag = codes[is_agent] - m_static
    np.add.at(out["agent_visible"], (gid_frame[is_agent], ag), visible[is_agent])
    np.add.at(out["agent_projected"], (gid_frame[is_agent], ag), proj_gid[is_agent])
