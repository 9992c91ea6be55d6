"""Instance tracks of one window from the annotation boxes (reference §2.2).

Upstream: Cam4DOcc ``record_instance`` and ``refine_instance_poly`` (``cam4docc_dataset.py``,
``cam4docc_lyft_dataset.py``).  Rules, in order:

- class: an annotation counts if a configured class name is a **substring** of its category
  name; its semantic id is ``1 + index`` of the first name of the id chain that matches (GMO: all
  1).  nuScenes MMO quirk kept: ``human.pedestrian.construction_worker`` matches "construction"
  (id 4) before "pedestrian".
- nuScenes only: an annotation with ``visibility_token == "1"`` (0-40 %) is skipped unless its
  instance was accepted earlier in the window, and an instance whose first acceptance would be
  in a future frame (index >= past) is skipped.  Lyft has neither rule at this stage.
- ids: 1, 2, ... in order of first acceptance (frames in order, annotations in file order).
- refinement from the first recorded frame on: a missing frame copies the previous pose (held
  at the last pose when it vanishes); a pose that moved <= 1 m in both global x and y from the
  (possibly already replaced) previous one is replaced by the previous one.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: (filter names, semantic-id chain) per dataset and class set
CLASS_SETS = {
    ("nuscenes", "gmo"): (("vehicle", "human"), ()),
    ("nuscenes", "mmo"): (("vehicle.bicycle", "bus", "car", "construction", "motorcycle", "trailer",
                           "truck", "pedestrian"),) * 2,
    # Lyft's categories are flat names (car, pedestrian, ...): OccProphet's Lyft config lists all 9
    ("lyft", "gmo"): (("car", "truck", "bus", "emergency_vehicle", "other_vehicle", "motorcycle",
                       "bicycle", "pedestrian", "animal"), ()),
    ("lyft", "mmo"): (("bicycle", "bus", "car", "construction", "motorcycle", "trailer", "truck",
                       "pedestrian"),) * 2,
}
HOLD_THRESHOLD_M = 1.0
LOW_VISIBILITY = "1"  # nuScenes visibility token of 0-40 % visible


@dataclass
class Track:
    """One instance over a window: per recorded frame its global pose; fixed size and ids."""

    token: str
    instance_id: int
    semantic_id: int
    size: list[float]  # w, l, h (m), nuScenes order
    timesteps: list[int] = field(default_factory=list)
    translations: list[list[float]] = field(default_factory=list)
    rotations: list[list[float]] = field(default_factory=list)

    def pose_at(self, t: int) -> tuple[list[float], list[float]] | None:
        """(translation, wxyz rotation) at window frame ``t``, or None when not recorded."""
        if t not in self.timesteps:
            return None
        i = self.timesteps.index(t)
        return self.translations[i], self.rotations[i]


def semantic_id(category: str, dataset: str, classes: str) -> int | None:
    """Semantic id of a category (None: not a movable object of this class set)."""
    if (dataset, classes) not in CLASS_SETS:
        raise ValueError(f"no class set for dataset {dataset!r} / classes {classes!r}; allowed: "
                         f"{sorted(CLASS_SETS)}")
    names, chain = CLASS_SETS[(dataset, classes)]
    if not any(name in category for name in names):
        return None
    for i, name in enumerate(chain):
        if name in category:
            return i + 1
    return 1


def record_tracks(window_boxes: list[list[dict]], dataset: str, classes: str, past: int) -> list[Track]:
    """The tracks of a window (``window_boxes[t]``: frame t's boxes in file order), refined,
    in order of first acceptance (= drawing order: later tracks overwrite earlier ones)."""
    nuscenes_rules = dataset == "nuscenes"
    tracks: dict[str, Track] = {}
    for t, boxes in enumerate(window_boxes):
        for box in boxes:
            sem = semantic_id(box["category_name"], dataset, classes)
            if sem is None:
                continue
            token = box["instance_token"]
            if nuscenes_rules and token not in tracks:
                if t >= past or box["visibility_token"] == LOW_VISIBILITY:
                    continue
            if token not in tracks:
                tracks[token] = Track(token, len(tracks) + 1, sem, list(box["size"]))
            track = tracks[token]
            track.timesteps.append(t)
            track.translations.append(list(box["translation"]))
            track.rotations.append(list(box["rotation"]))
    for track in tracks.values():
        refine(track, len(window_boxes))
    return list(tracks.values())


def refine(track: Track, length: int) -> None:
    """Upstream ``refine_instance_poly``: fill missing frames, hold moves of <= 1 m (in place)."""
    pointer = 1
    for t in range(track.timesteps[0] + 1, length):
        if t not in track.timesteps:  # missing frame: copy the previous pose
            track.timesteps.insert(pointer, t)
            track.translations.insert(pointer, track.translations[pointer - 1])
            track.rotations.insert(pointer, track.rotations[pointer - 1])
            pointer += 1
            continue
        if _within_hold(track.translations[pointer], track.translations[pointer - 1]):
            track.translations[pointer] = track.translations[pointer - 1]
            track.rotations[pointer] = track.rotations[pointer - 1]
        pointer += 1


def _within_hold(translation: list[float], previous: list[float]) -> bool:
    """Upstream ``_check_consistency``: moved no more than the threshold in both x and y."""
    return (abs(translation[0] - previous[0]) <= HOLD_THRESHOLD_M
            and abs(translation[1] - previous[1]) <= HOLD_THRESHOLD_M)
