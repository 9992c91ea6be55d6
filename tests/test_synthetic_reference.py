"""The synthetic world's pixels and labels are pinned to a reference made by the renderer before
its speed-up (commit 64ce502): speed work must not change what is rendered or labelled.

``tests/data/synthetic_reference.npz`` holds, for cpu-smoke train sequences 0 and 1 (noise off,
so that the images compress; the noise is one unchanged add at the end), the hit codes, images
(uint8, ``rint(255 x)``), depth (mm), occupancy and flow, written by ``python
tests/test_synthetic_reference.py --write`` run against that commit's package.  On the machine that
made it the comparison is exact; the tolerances absorb the last-bit differences of numpy's
transcendental functions (exp, sin) between CPUs, which may move a rare pixel across a box edge.
The frames are rendered one group per frame (``max_rays``), the path paper-size images take.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from occprophet.config import load_config
from occprophet.data.rig import surround_rig
from occprophet.data.synthetic import generate_sequence
from occprophet.data.synthetic.render import render

REFERENCE = Path(__file__).parent / "data" / "synthetic_reference.npz"
SEQUENCES = (0, 1)
MAX_MISMATCH = 1e-3  # fraction of pixels whose hit code may differ (CPU libm, see above)


def _cfg():
    return load_config("cpu-smoke")


def summary(index: int) -> dict[str, np.ndarray]:
    cfg = _cfg()
    seq = generate_sequence(cfg, "train", index)
    size = tuple(cfg.cameras.image_size)
    k, e = surround_rig(cfg.cameras.names, size)
    frames = range(cfg.model.past_frames)
    out = render(seq.scene, k, e, size, frames, noise=False, max_rays=6 * size[0] * size[1])
    return {"hit": out["hit"].astype(np.int16), "image": np.rint(out["images"] * 255).astype(np.uint8),
            "depth_mm": np.rint(out["depth"] * 1000).astype(np.int32),
            "visible": out["agent_visible"], "projected": out["agent_projected"],
            "occupancy": seq.occupancy, "flow": seq.flow, "flow_valid": seq.flow_valid}


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE) as ref:
        return {key: ref[key] for key in ref.files}


@pytest.mark.parametrize("index", SEQUENCES)
def test_render_and_labels_match_reference(reference, index):
    got = summary(index)
    ref = {key[len(f"{index}/"):]: v for key, v in reference.items() if key.startswith(f"{index}/")}
    assert set(ref) == set(got)
    same = got["hit"] == ref["hit"]
    assert 1 - same.mean() <= MAX_MISMATCH, f"{(~same).sum()} pixels see another surface"
    assert (got["hit"] >= 0).any() and (got["hit"] == -1).any()  # boxes and sky both in view
    diff = np.abs(got["image"].astype(np.int16) - ref["image"])[same]
    assert diff.max() <= 1, "a colour changed where the same surface is seen"
    assert np.abs(got["depth_mm"] - ref["depth_mm"])[same].max() <= 1
    tol = max(2, int(MAX_MISMATCH * same.size))  # visibility counts: the pixels that may flip
    np.testing.assert_allclose(got["visible"], ref["visible"], atol=tol)
    np.testing.assert_allclose(got["projected"], ref["projected"], atol=tol)
    np.testing.assert_array_equal(got["occupancy"], ref["occupancy"])
    np.testing.assert_array_equal(got["flow_valid"], ref["flow_valid"])
    np.testing.assert_allclose(got["flow"], ref["flow"], atol=1e-6)


@pytest.mark.parametrize("task", ["inflated-gmo", "fine-gmo"])
def test_sparse_instance_scan_equals_full_scan(monkeypatch, task):
    """Paper-size grids read the instance volume through the drawn blocks only; same labels."""
    from occprophet.data.synthetic import labels

    cfg = load_config("cpu-smoke", {"data.task": task, "data.synthetic_density": 3.0})
    seq = generate_sequence(cfg, "train", 2)
    monkeypatch.setattr(labels, "SPARSE_SCAN_VOXELS", 0)
    occ, flow, valid = labels.occupancy_and_flow(seq.scene, seq.tracks, cfg)
    assert valid.any()  # the test needs agents with flow
    np.testing.assert_array_equal(occ, seq.occupancy)
    np.testing.assert_array_equal(flow, seq.flow)
    np.testing.assert_array_equal(valid, seq.flow_valid)


def write_reference() -> None:
    arrays = {f"{i}/{k}": v for i in SEQUENCES for k, v in summary(i).items()}
    REFERENCE.parent.mkdir(exist_ok=True)
    np.savez_compressed(REFERENCE, **arrays)
    print(f"{REFERENCE}: {REFERENCE.stat().st_size} bytes")


if __name__ == "__main__":
    if "--write" in sys.argv:
        write_reference()
