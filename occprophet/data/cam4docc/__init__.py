"""Readers of the Cam4DOcc benchmark data (nuScenes, Lyft) into the batch contract, by job:

- ``layout.py``: where the files are, the info pickles, pose / sensor maths;
- ``windows.py``: the sliding windows of a split and their ego motion;
- ``labels.py``: the ragged and compact label formats (read and write), fine-grained labels;
- ``depth.py``: LiDAR sweeps and sparse depth targets (projected, or prepared by ``data prepare``);
- ``cameras.py``: a window's camera inputs;
- ``dataset.py``: :class:`Cam4DOccDataset` (the sample contract) and :func:`convert_labels`.

The names below are re-exported so ``from occprophet.data.cam4docc import X`` keeps working.
"""

from ..batch import collate
from .cameras import has_depth_source, prepared_depth_file, read_cameras, read_image
from .dataset import Cam4DOccDataset, convert_labels, missing_inputs
from .depth import (DEPTH_MODES, LIDAR_COLUMNS, MIN_DEPTH, prepared_depth_image, project_depth, read_lidar_points,
                    read_prepared_depth)
from .labels import (COMPACT_VERSION, FINE_GMO, FINE_GSO, SEGMENTATION_TASKS, WindowLabels, check_rows,
                     dense_labels, fine_class_map, fine_occupancy, fine_to_present, read_compact_labels,
                     read_fine_rows, read_ragged_labels, write_compact, write_ragged)
from .layout import (LAYOUTS, Cam4DOccDataError, DatasetFiles, Layout, default_subdir, frame_to_frame,
                     info_paths_of, label_key, layout_of, lidar_to_global, load_infos, load_split_infos,
                     matrix_to_quaternion, missing, quaternion_to_matrix, rigid, sensor_to_lidar,
                     trailing_path)
from .windows import build_windows, first_windows, window_ego_motion

__all__ = [
    "COMPACT_VERSION", "DEPTH_MODES", "FINE_GMO", "FINE_GSO", "LAYOUTS", "LIDAR_COLUMNS", "MIN_DEPTH",
    "SEGMENTATION_TASKS", "Cam4DOccDataError", "Cam4DOccDataset", "DatasetFiles", "Layout", "WindowLabels",
    "build_windows", "check_rows", "collate", "convert_labels", "default_subdir", "dense_labels",
    "fine_class_map", "fine_occupancy", "fine_to_present", "first_windows", "frame_to_frame", "has_depth_source",
    "info_paths_of", "label_key", "layout_of", "lidar_to_global", "load_infos", "load_split_infos",
    "matrix_to_quaternion", "missing", "missing_inputs", "prepared_depth_file", "prepared_depth_image",
    "project_depth", "quaternion_to_matrix",
    "read_cameras", "read_compact_labels", "read_fine_rows", "read_image", "read_lidar_points",
    "read_prepared_depth", "read_ragged_labels", "rigid", "sensor_to_lidar", "trailing_path", "window_ego_motion",
    "write_compact", "write_ragged",
]
