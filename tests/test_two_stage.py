"""Two-stage training (``model.voxel_init``): a camera model starts from the voxel part of an
occupancy-input (world-model) checkpoint; the F_motion-reading convs and the image side do not."""

import pytest
import torch

from occprophet.config import load_config
from occprophet.train.checkpoint import WEIGHTS_FILE, architecture_fingerprint, read_checkpoint
from occprophet.train.steps import CheckpointError, TrainRunner
from occprophet.train.voxel_init import check_voxel_init

SMALL = {"data.train_sequences": 2, "data.val_sequences": 1, "train.max_steps": 1,
         "train.warmup_iters": 1, "train.batch_size": 1,
         # C=16 > the 2 + 6 occupancy channels: each branch's first conv exists in both stages,
         # reading 8 channels in stage 1 and lift_channels + 6 = 14 in stage 2
         "model.voxel_channels": 16, "model.channels_per_head": 16}
READS_F_MOTION = {f"voxel_net.{b}_branch.observer.in_proj.0.weight" for b in ("occupancy", "flow")}


def camera_cfg(**overrides):
    return load_config("cpu-smoke", {**SMALL, **overrides})


@pytest.fixture(scope="module")
def stage1(tmp_path_factory):
    """A full and a weights-only checkpoint of an occupancy-input cpu-smoke run (another seed:
    its weights differ from the camera model's fresh ones)."""
    root = tmp_path_factory.mktemp("stage1")
    runner = TrainRunner(load_config("cpu-smoke", {**SMALL, "model.input": "occupancy",
                                                   "train.seed": 7}))
    runner.train_step(runner.next_batch())
    runner.save(root / "full")
    runner.save_weights(root / "weights")
    return root, {k: v.clone() for k, v in runner.model.state_dict().items()}


@pytest.mark.parametrize("kind", ["full", "weights"])
def test_camera_model_starts_from_the_occupancy_voxel_part(stage1, kind):
    root, saved = stage1
    fresh = TrainRunner(camera_cfg()).model.state_dict()
    runner = TrainRunner(camera_cfg(**{"model.voxel_init": str(root / kind)}))
    model, report = runner.model.state_dict(), runner.voxel_init

    voxel = {k for k in saved if k.startswith("voxel_net.")}
    assert set(report.loaded) == voxel - READS_F_MOTION
    assert all(torch.equal(model[k], saved[k]) for k in report.loaded)
    # the loaded convs are not what a fresh build has (the test would prove nothing otherwise)
    assert any(not torch.equal(model[k], fresh[k]) for k in report.loaded if model[k].dim() > 1)
    # the F_motion-reading first convs keep their fresh init, and say both shapes
    skipped = {name: (theirs, mine) for name, theirs, mine in report.skipped}
    assert set(skipped) == READS_F_MOTION
    for name in READS_F_MOTION:
        assert skipped[name] == ((16, 8, 3, 3, 3), (16, 14, 3, 3, 3))
        assert torch.equal(model[name], fresh[name])
    # the image side is untouched
    image_side = [k for k in model if not k.startswith("voxel_net.")]
    assert any(k.startswith("image_encoder.") for k in image_side)
    assert all(torch.equal(model[k], fresh[k]) for k in image_side)
    lines = report.lines()
    assert f"loaded {len(voxel) - 2} of the {len(voxel)} voxel_net tensors" in lines[0]
    assert any("observer.in_proj.0.weight: checkpoint (16, 8, 3, 3, 3) vs model (16, 14, 3, 3, 3)"
               in line for line in lines[1:])


def test_voxel_init_is_an_init_not_the_architecture(stage1, tmp_path, monkeypatch):
    root, _ = stage1
    started = camera_cfg(**{"model.voxel_init": str(root / "full")})
    assert "model.voxel_init" not in architecture_fingerprint(started)
    assert started.to_flat_dict()["model.voxel_init"] == str(root / "full")  # an MLflow param
    runner = TrainRunner(started)
    runner.save(tmp_path / "stage2")
    read_checkpoint(tmp_path / "stage2", camera_cfg())  # resumable without (or with another) init
    monkeypatch.chdir(root)  # a relative path is made absolute (Ray workers run elsewhere)
    assert load_config("cpu-smoke", {"model.voxel_init": "full"}).model.voxel_init == str(root / "full")


def test_bad_voxel_init_fails_naming_path_and_key(stage1, tmp_path):
    root, _ = stage1
    missing = tmp_path / "missing"
    with pytest.raises(CheckpointError, match=f"model.voxel_init: checkpoint {missing} does not exist"):
        TrainRunner(camera_cfg(**{"model.voxel_init": str(missing)}))
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="model.voxel_init: checkpoint .*empty is incomplete"):
        check_voxel_init(camera_cfg(**{"model.voxel_init": str(tmp_path / "empty")}))
    full = str(root / "full")
    with pytest.raises(CheckpointError, match=f"{full} has another voxel part .*"
                       "model.voxel_channels: checkpoint 16 vs config 8"):
        TrainRunner(load_config("cpu-smoke", {**SMALL, "model.voxel_init": full,
                                              "model.voxel_channels": 8, "model.channels_per_head": 8}))
    with pytest.raises(CheckpointError, match="model.architecture: checkpoint 'occprophet' vs config "
                       "'ocfnet'.*model.future_frames: checkpoint 4 vs config 2"):
        check_voxel_init(camera_cfg(**{"model.voxel_init": full, "model.input": "occupancy",
                                       "model.architecture": "ocfnet", "model.future_frames": 2,
                                       "model.ocfnet_fpn_channels": 16}))
    # a checkpoint of the same voxel part whose weights hold no voxel_net tensor
    odd = tmp_path / "odd"
    odd.mkdir()
    (odd / "meta.json").write_text((root / "weights" / "meta.json").read_text())
    torch.save({"lift.depth_net.weight": torch.zeros(1)}, odd / WEIGHTS_FILE)
    with pytest.raises(CheckpointError, match=f"{odd} holds no voxel_net tensor"):
        TrainRunner(camera_cfg(**{"model.voxel_init": str(odd)}))
