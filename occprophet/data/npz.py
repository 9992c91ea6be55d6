"""Byte-deterministic ``.npz`` archives, written atomically.

``np.savez`` stamps every member with the current time, so two runs that compute the same arrays
write different bytes.  :func:`save_npz` writes the same archive layout (``<key>.npy`` members,
readable by ``np.load``) with a fixed member date, members in the given order, and a fixed
deflate level; the file appears under its name only when it is complete (tmp + ``os.replace``),
so a reader never sees a half-written archive.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

#: member timestamp of every archive (the earliest a zip can hold)
ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
DEFLATE_LEVEL = 6  # zlib's default, as np.savez_compressed


def tmp_path_for(path: Path) -> Path:
    """A sibling temporary name (``.<name>.tmp-<pid>``) that no reader ever opens."""
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray], *, compress: bool,
             allow_pickle: bool = False) -> int:
    """Write ``arrays`` as ``path`` (exact name, no ``.npz`` appended); returns its size in bytes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path_for(path)
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    try:
        with zipfile.ZipFile(tmp, mode="w", compression=method,
                             compresslevel=DEFLATE_LEVEL if compress else None) as archive:
            for key, value in arrays.items():
                member = zipfile.ZipInfo(key + ".npy", date_time=ZIP_EPOCH)
                member.compress_type = method
                member.external_attr = 0o644 << 16
                with archive.open(member, "w", force_zip64=True) as fh:
                    np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=allow_pickle)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path.stat().st_size


def verify_npz(path: str | os.PathLike, members: tuple[str, ...] = ()) -> str | None:
    """None if ``path`` is a complete archive (every member's CRC checks) holding ``members``;
    otherwise why not."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
            names = set(archive.namelist())
    except (OSError, zipfile.BadZipFile, EOFError) as err:
        return f"unreadable ({type(err).__name__}: {err})"
    if bad is not None:
        return f"member {bad} fails its CRC check"
    lacking = [m for m in members if m + ".npy" not in names]
    return f"lacks members {lacking}" if lacking else None
