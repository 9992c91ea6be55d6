"""Windows ("sequences") of a Cam4DOcc split and the ego motion along one.

Infos are sorted by ``timestamp``; a window is every run of S = ``past_frames + future_frames``
(7) consecutive infos with the same ``scene_token``, stride 1.  So a scene of n key frames gives
``max(0, n - 6)`` windows and a dataset of K key frames in ``scenes`` scenes (all of >= 7 frames)
gives ``K - 6 * scenes``: 28130 - 6*700 = 23930 (nuScenes train), 6019 - 6*150 = 5119 (val).
Shorter scenes give none and are listed in ``dataset.skipped["short_scenes"]``.  The dataset uses
the first ``cfg.data.{train,val}_sequences`` windows (upstream's ``train_capacity`` /
``test_capacity``), or all of them when there are fewer.
"""

from __future__ import annotations

import logging

import numpy as np

from .layout import frame_to_frame

log = logging.getLogger(__name__)


def build_windows(infos: list[dict], length: int = 7) -> tuple[list[list[int]], dict]:
    """All stride-1 windows of ``length`` consecutive infos of one scene (upstream ``get_indices``).

    ``infos`` must be sorted by timestamp.  A scene appears as one run of consecutive infos (if
    timestamps interleave scenes, each run counts on its own, as upstream).  Returns the windows
    (lists of info indices) and a report: ``scenes``, ``keyframes`` and ``short_scenes``
    ({scene_token: frames} of runs shorter than ``length``, which give no window).
    Count = ``sum(max(0, n_run - length + 1))`` = keyframes - (length-1) * scenes when no run is short.
    """
    windows: list[list[int]] = []
    short: dict[str, int] = {}
    runs = 0
    start = 0
    n = len(infos)
    while start < n:
        end = start
        token = infos[start]["scene_token"]
        while end + 1 < n and infos[end + 1]["scene_token"] == token:
            end += 1
        size = end - start + 1
        runs += 1
        if size < length:
            short[token] = short.get(token, 0) + size
        for first in range(start, end - length + 2):
            windows.append(list(range(first, first + length)))
        start = end + 1
    return windows, {"scenes": runs, "keyframes": n, "short_scenes": short}

def window_ego_motion(infos: list[dict], window: list[int], beyond_window: bool = False) -> np.ndarray:
    """(S, 4, 4) float32 ``ego_motion`` of ``window`` (indices into timestamp-sorted ``infos``).

    ``[k] = inv(L2E_{k+1}) inv(E2G_{k+1}) E2G_k L2E_k``; identity for the last window frame (the
    contract), or, with ``beyond_window``, upstream's rule: the motion to the next key frame of the
    scene when there is one.
    """
    out = np.tile(np.eye(4), (len(window), 1, 1))
    for k, i in enumerate(window):
        nxt = i + 1
        if k + 1 < len(window) or (beyond_window and nxt < len(infos)
                                    and infos[nxt]["scene_token"] == infos[i]["scene_token"]):
            out[k] = frame_to_frame(infos[i], infos[nxt])
    return out.astype(np.float32)


def first_windows(windows: list[list[int]], capacity: int, what: str) -> list[list[int]]:
    """The first ``capacity`` windows (all of them when ``capacity`` is 0 or exceeds their number)."""
    if capacity and capacity < len(windows):
        return windows[:capacity]
    if capacity > len(windows):
        log.info("%s: config asks for %d windows, %d exist; using all", what, capacity, len(windows))
    return windows
