"""The embedded default dataset: a procedural synthetic multi-camera 4-D driving world.

- :mod:`.scene`   procedural scenes (road, static structure, agents as oriented boxes, ego poses)
- :mod:`.render`  vectorised numpy ray casting into the six rig cameras (RGB + depth)
- :mod:`.labels`  Cam4DOcc-style occupancy / flow labels, ego motion, constant-velocity baseline
- :mod:`.dataset` ``SyntheticDataset`` (torch), ``collate``, ``bench``
- :mod:`.pictures` PNG pictures of a sample (camera / depth mosaics, BEV labels, flow, overlay)
"""

from .dataset import (SyntheticDataset, SyntheticSequence, bench, collate, generate_sequence,
                      scene_extent, to_sample)
from .labels import (BoxTracks, build_tracks, constant_velocity_occupancy, ego_motion,
                     occupancy_and_flow)
from .pictures import show
from .render import render as render_scene
from .agents import AGENT_CLASSES
from .scene import STATIC_CLASSES, Scene, generate_scene, make_scene, scene_rng

__all__ = [
    "SyntheticDataset", "SyntheticSequence", "bench", "collate", "generate_sequence", "scene_extent",
    "to_sample", "BoxTracks", "build_tracks", "constant_velocity_occupancy", "ego_motion",
    "occupancy_and_flow", "render_scene", "AGENT_CLASSES", "STATIC_CLASSES", "Scene", "generate_scene",
    "make_scene", "scene_rng", "show",
]

