"""OccProphet: camera-only 4D occupancy forecasting as a Ray-distributed training service."""

import os

__version__ = "0.1.0"

#: environment defaults for torch, set before torch is first imported (it reads them once, at its
#: first allocation); a user's own value wins.  ``THP_MEM_ALLOC_ENABLE``: torch's CPU allocator
#: asks for 2 MB pages (madvise) for its large tensors.  Every large CPU tensor is a fresh mmap
#: that the kernel zero-fills page by page; with 4 kB pages that was a third of a train step
#: (the voxel branch at the paper's input, 2 threads: 13-37 s of system time, backward 4.0 s ->
#: 2.6 s with 2 MB pages, peak RSS unchanged; docs/performance.md).  No effect where transparent
#: huge pages are "never" (nothing to ask for) or "always" (already given).
TORCH_ENV_DEFAULTS = {"THP_MEM_ALLOC_ENABLE": "1"}
#: those variables as this process was started with them (None: not set), for subprocesses that
#: must run as they would without this package (``occprophet profile --compare-ref``)
STARTED_WITH = {key: os.environ.get(key) for key in TORCH_ENV_DEFAULTS}
for _key, _value in TORCH_ENV_DEFAULTS.items():
    os.environ.setdefault(_key, _value)
