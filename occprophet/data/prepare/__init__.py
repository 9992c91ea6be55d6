"""Raw nuScenes / Lyft -> the Cam4DOcc layout the readers use (``occprophet data prepare``).

Modules: ``tables`` (the devkit JSON tables, read directly), ``splits`` (train/val scenes),
``instances`` (tracks and their refinement), ``labels`` (rasterisation and flow), ``depth``
(sparse LiDAR depth targets), ``scene`` (one scene's Ray task), ``run`` (the driver, manifest).
"""

from .instances import Track, record_tracks, semantic_id
from .labels import LabelGrid, Window, window_labels
from .run import PrepareOptions, prepare
from .tables import PrepareDataError, Tables

__all__ = ["LabelGrid", "PrepareDataError", "PrepareOptions", "Tables", "Track", "Window", "prepare",
           "record_tracks", "semantic_id", "window_labels"]
