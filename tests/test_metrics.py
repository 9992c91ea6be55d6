"""Hand-computed checks of the Cam4DOcc IoU protocol and the non-learned baselines."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from occprophet.baselines import (BASELINES, all_free, oracle_static_world,
                                  register_baseline, run_baseline, static_world)
from occprophet.config import load_config
from occprophet.metrics import OccupancyMetric, confusion_matrix, format_table, iou_from_confusion

torch.set_num_threads(1)
IGN = 255


def grid(values, shape=(2, 2, 1)) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.uint8).reshape(shape)


def seq(*frames) -> torch.Tensor:
    """(1, S, X, Y, Z) from S label grids."""
    return torch.stack(frames).unsqueeze(0)


def preds(*frames) -> torch.Tensor:
    return torch.stack(frames).unsqueeze(0)


# ----------------------------------------------------------------------------- hand-computed

def test_two_class_hand_computed_and_slot_mapping():
    m = OccupancyMetric(num_classes=2, future_frames=1)  # T' = 3: t-1, t, t+1
    junk = grid([1, 0, 1, 0])  # frame 0: not one of the last T' frames, must be skipped
    gt_present = grid([1, 1, 1, 0])
    gt_future = grid([0, 0, 1, 1])
    target = seq(junk, grid([0, 0, 0, 0]), gt_present, gt_future)  # S = 4
    pred = preds(grid([0, 0, 0, 0]),
                 grid([1, 1, 0, 1]),   # present: TP 2 (v0, v1), FN 1 (v2), FP 1 (v3)
                 grid([1, 0, 1, 1]))   # future: TP 2 (v2, v3), FP 1 (v0), FN 0
    m.update_labels(pred, target)
    assert m.confusion.dtype == torch.int64
    assert m.confusion[1].tolist() == [[0, 1], [1, 2]]  # hist[gt, pred]
    assert m.confusion[2].tolist() == [[1, 1], [0, 2]]
    assert m.confusion[0].tolist() == [[4, 0], [0, 0]]
    r = m.compute()
    assert r["iou_c/gmo"] == pytest.approx(100 * 2 / 4)
    assert r["iou_f/gmo"] == pytest.approx(100 * 2 / 3)
    assert r["iou_h1/gmo"] == pytest.approx(100 * 2 / 3)
    assert r["iou_f_pooled/gmo"] == pytest.approx(100 * 2 / 3)
    assert r["iou_c/mean"] == r["iou_c/gmo"]
    assert r["voxels_counted"] == 12.0 and r["samples_counted"] == 1.0
    assert "iou_c/gso" not in r


def test_ignore_voxels_are_excluded():
    target = seq(grid([0, 0, 0, 0]), grid([1, IGN, 0, IGN]), grid([1, 1, IGN, 0]))
    results = []
    for fill in (0, 1):
        m = OccupancyMetric(2, future_frames=1)
        p = preds(grid([0, 0, 0, 0]), grid([1, 0, 1, 0]), grid([1, 0, 0, 0])).clone()
        p[target == IGN] = fill  # change predictions only where the label is ignored
        m.update_labels(p, target)
        results.append((m.confusion.clone(), m.compute()))
    assert torch.equal(results[0][0], results[1][0])
    assert results[0][1]["voxels_counted"] == 4 + 2 + 3
    assert results[0][1]["iou_c/gmo"] == pytest.approx(50.0)  # TP 1, FP 1 (v2), ignore v1, v3
    assert results[0][1]["iou_f/gmo"] == pytest.approx(50.0)  # TP 1, FN 1 (v1), ignore v2


def test_empty_class_is_nan_and_mean_uses_defined_classes():
    m = OccupancyMetric(num_classes=3, future_frames=1)
    gt = grid([1, 0, 1, 0])  # no GSO anywhere, none predicted
    m.update_labels(preds(gt, gt, grid([1, 0, 0, 0])), seq(gt, gt, gt))
    r = m.compute()
    assert math.isnan(r["iou_c/gso"]) and math.isnan(r["iou_f/gso"])
    assert r["iou_c/gmo"] == pytest.approx(100.0)
    assert r["iou_c/mean"] == pytest.approx(100.0)  # mean over defined classes only
    assert r["iou_f/gmo"] == pytest.approx(50.0)
    assert r["iou_f/mean"] == pytest.approx(50.0)
    assert math.isnan(r["iou_f_mean_of_horizons/gso"])
    # nothing counted at all: every IoU is NaN, means too
    r0 = OccupancyMetric(3, 2).compute()
    assert all(math.isnan(v) for k, v in r0.items() if k.startswith("iou"))
    assert r0["voxels_counted"] == 0
    # an empty class is NaN, a present but missed class is 0
    assert iou_from_confusion(torch.tensor([[4, 0], [0, 0]]))[1].isnan()
    assert iou_from_confusion(torch.tensor([[3, 0], [1, 0]]))[1] == 0


def test_pooling_differs_from_mean_of_horizons():
    m = OccupancyMetric(2, future_frames=2)  # T' = 4: t-1, t, t+1, t+2
    z = grid([0, 0, 0, 0])
    gt_h1 = grid([1, 0, 0, 0])  # h1 predicted perfectly: TP 1 -> 100
    gt_h2 = grid([1, 1, 1, 0])  # h2 all missed: FN 3 -> 0
    m.update_labels(preds(z, z, gt_h1, z), seq(z, z, gt_h1, gt_h2))
    r = m.compute()
    assert r["iou_h1/gmo"] == pytest.approx(100.0)
    assert r["iou_h2/gmo"] == pytest.approx(0.0)
    assert r["iou_f/gmo"] == pytest.approx(0.0)
    assert r["iou_f_mean_of_horizons/gmo"] == pytest.approx(50.0)
    assert r["iou_f_pooled/gmo"] == pytest.approx(100 * 1 / (1 + 3))  # sum TP / sum (TP+FP+FN)
    assert math.isnan(r["iou_c/gmo"])  # no GMO in the present, none predicted
    text = format_table(r)
    assert "~IoU_f" in text and "25.00" in text and "50.00" in text and "gmo" in text


def test_three_class_gmo_gso_mean():
    m = OccupancyMetric(num_classes=3, future_frames=1)
    gt = grid([1, 1, 2, 2, 0, 0, 2, 0], (2, 2, 2))
    pr = grid([1, 2, 2, 2, 0, 1, 0, 0], (2, 2, 2))
    # GMO: TP 1 (v0), FN 1 (v1->2), FP 1 (v5)  -> 1/3
    # GSO: TP 2 (v2, v3), FN 1 (v6->0), FP 1 (v1) -> 2/4
    m.update_labels(preds(gt, pr, gt), seq(gt, gt, gt))
    r = m.compute()
    assert r["iou_c/gmo"] == pytest.approx(100 / 3)
    assert r["iou_c/gso"] == pytest.approx(50.0)
    assert r["iou_c/mean"] == pytest.approx((100 / 3 + 50) / 2)
    assert r["iou_f/mean"] == pytest.approx(100.0)
    assert m.confusion[1].tolist() == [[2, 1, 0], [0, 1, 1], [1, 0, 2]]


# ----------------------------------------------------------------------------- streaming

def _random_case(seed: int, b: int = 2, k: int = 3, f: int = 2):
    g = torch.Generator().manual_seed(seed)
    target = torch.randint(0, k, (b, f + 3, 4, 4, 2), generator=g, dtype=torch.uint8)
    target[torch.rand(target.shape, generator=g) < 0.2] = IGN
    pred = torch.randint(0, k, (b, f + 2, 4, 4, 2), generator=g, dtype=torch.uint8)
    return pred, target


def test_merge_equals_single_pass_and_state_round_trip():
    pred, target = _random_case(0, b=4)
    whole = OccupancyMetric(3, 2)
    whole.update_labels(pred, target)
    a, b = OccupancyMetric(3, 2), OccupancyMetric(3, 2)
    a.update_labels(pred[:2], target[:2])
    b.update_labels(pred[2:], target[2:])
    assert a.merge(b) is a
    assert torch.equal(a.confusion, whole.confusion) and a.samples == whole.samples == 4
    assert a.compute() == pytest.approx(whole.compute(), nan_ok=True)
    # merge from a state dict, and the round trip
    c = OccupancyMetric(3, 2)
    c.update_labels(pred[:2], target[:2])
    c.merge(b.state_dict())
    assert torch.equal(c.confusion, whole.confusion)
    restored = OccupancyMetric.from_state_dict(whole.state_dict())
    assert torch.equal(restored.confusion, whole.confusion) and restored.samples == 4
    fresh = OccupancyMetric(3, 2)
    fresh.load_state_dict(whole.state_dict())
    assert fresh.compute() == pytest.approx(whole.compute(), nan_ok=True)
    state = whole.state_dict()
    state["confusion"][0, 0, 0] += 1  # a copy, not a view
    assert not torch.equal(state["confusion"], whole.confusion)
    with pytest.raises(ValueError, match="incompatible"):
        OccupancyMetric(2, 2).merge(whole)
    with pytest.raises(ValueError, match="incompatible"):
        OccupancyMetric(3, 4).load_state_dict(state)


def test_counts_are_exact_int64():
    m = OccupancyMetric(2, future_frames=1)
    state = m.state_dict()
    state["confusion"][1, 1, 1] = 2 ** 53  # beyond float64's exact integers
    m.load_state_dict(state)
    gt = grid([1, 0, 0, 0])
    m.update_labels(preds(gt, gt, gt), seq(gt, gt, gt))
    assert m.confusion.dtype == torch.int64
    assert int(m.confusion[1, 1, 1]) == 2 ** 53 + 1
    assert int(m.confusion[1, 0, 0]) == 3
    cm = confusion_matrix(gt, gt, 2)
    assert cm.dtype == torch.int64 and cm.tolist() == [[3, 0], [0, 1]]
    with pytest.raises(TypeError):
        state["confusion"] = state["confusion"].double()
        m.load_state_dict(state)


def test_reduce_is_noop_without_process_group_and_sums_with_one(tmp_path):
    import torch.distributed as dist

    pred, target = _random_case(1)
    m = OccupancyMetric(3, 2)
    m.update_labels(pred, target)
    before = m.confusion.clone()
    assert not dist.is_initialized()
    assert m.reduce_() is m and torch.equal(m.confusion, before)
    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0, world_size=1)
    try:
        m.reduce_()
        assert torch.equal(m.confusion, before) and m.samples == 2
        assert m.confusion.dtype == torch.int64 and m.confusion.device.type == "cpu"
    finally:
        dist.destroy_process_group()


def test_input_validation():
    m = OccupancyMetric(2, future_frames=1)
    gt = grid([1, 0, 2, 0])  # GSO label in a 2-class task
    with pytest.raises(ValueError, match="outside"):
        m.update_labels(preds(gt, gt, gt), seq(gt, gt, gt))
    ok = grid([1, 0, 0, 0])
    with pytest.raises(ValueError, match="fewer"):
        m.update_labels(preds(ok, ok, ok), seq(ok, ok))
    with pytest.raises(ValueError, match="T'=3"):
        m.update_labels(preds(ok, ok), seq(ok, ok, ok))
    with pytest.raises(ValueError):
        OccupancyMetric(4, 1)
    assert (m.confusion == 0).all()  # failed updates add nothing


# ----------------------------------------------------------------------------- logits path

def test_logits_upsampled_to_label_grid():
    """Feature grid 2x2x1 -> label grid 4x4x2: logits of +-1 per feature voxel.

    With scale 2 (align_corners=False) a label voxel takes 9/16 of its own feature voxel in
    the x-y bilinear blend (z has one feature voxel), so the argmax equals each feature voxel
    repeated into a 2x2x2 block.
    """
    m = OccupancyMetric(2, future_frames=1)
    feat_labels = torch.tensor([[[1], [0]], [[0], [0]]])  # (2, 2, 1): GMO at feature voxel (0, 0)
    margin = torch.where(feat_labels == 1, 1.0, -1.0)
    slot = torch.stack([-margin, margin])  # (K, 2, 2, 1): class 1 logit minus class 0 = 2*margin
    logits = slot.expand(1, 3, 2, 2, 2, 1).clone()  # (B, T', K, x, y, z)
    expected = feat_labels.repeat_interleave(2, 0).repeat_interleave(2, 1).repeat_interleave(2, 2)
    assert expected.shape == (4, 4, 2) and int(expected.sum()) == 8
    target = expected.to(torch.uint8).expand(1, 3, 4, 4, 2).clone()
    m.update_logits(logits, target)
    r = m.compute()
    assert r["iou_c/gmo"] == r["iou_f/gmo"] == pytest.approx(100.0)
    assert m.confusion[1].tolist() == [[24, 0], [0, 8]]
    # one off-block target voxel: exactly one FN
    shifted = target.clone()
    shifted[0, :, 2, 0, 0] = 1
    m2 = OccupancyMetric(2, future_frames=1)
    m2.update_logits(logits, shifted)
    assert m2.confusion[1].tolist() == [[23, 0], [1, 8]]


def test_logits_path_matches_manual_upsample_argmax():
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(2, 4, 3, 2, 2, 1, generator=g)  # (B, T'=4, K=3, 2, 2, 1)
    _, target = _random_case(4, b=2, k=3, f=2)           # (2, 5, 4, 4, 2)
    via_logits = OccupancyMetric(3, 2)
    via_logits.update_logits(logits, target)
    manual = torch.stack([F.interpolate(logits[:, t], size=(4, 4, 2), mode="trilinear",
                                        align_corners=False).argmax(1) for t in range(4)], 1)
    via_labels = OccupancyMetric(3, 2)
    via_labels.update_labels(manual.to(torch.uint8), target)
    assert torch.equal(via_logits.confusion, via_labels.confusion)
    # logits already at the label grid are argmaxed directly; bf16 is accepted
    full = torch.randn(2, 4, 3, 4, 4, 2, generator=g)
    a, b = OccupancyMetric(3, 2), OccupancyMetric(3, 2)
    a.update_logits(full, target)
    b.update_labels(full.argmax(2), target)
    assert torch.equal(a.confusion, b.confusion)
    OccupancyMetric(3, 2).update_logits(full.bfloat16(), target)
    with pytest.raises(ValueError, match="K=2"):
        OccupancyMetric(2, 2).update_logits(full, target)


# ----------------------------------------------------------------------------- baselines

@pytest.fixture(scope="module")
def cfg():
    return load_config("cpu-smoke", {"model.future_frames": 2})  # T' = 4, S = 5


def _static_batch(cfg, b=2):
    g = torch.Generator().manual_seed(5)
    x, y, z = 4, 4, 2
    s = cfg.model.past_frames + cfg.model.future_frames
    frame = torch.randint(0, 2, (b, 1, x, y, z), generator=g, dtype=torch.uint8)
    frame[:, :, 0, 0, 0] = 1
    frame[:, :, 3, 3, 1] = IGN
    return {"occupancy": frame.expand(b, s, x, y, z).clone()}


def _scored(name, batch, cfg):
    metric = OccupancyMetric.from_config(cfg)
    metric.update_labels(run_baseline(name, batch, cfg), batch["occupancy"])
    return metric.compute()


def test_oracle_static_world_on_static_sequence_is_perfect(cfg):
    batch = _static_batch(cfg)
    pred = oracle_static_world(batch, cfg)
    assert pred.dtype == torch.uint8 and pred.shape == (2, 4, 4, 4, 2)
    assert (pred != IGN).all() and int(pred[0, 0, 3, 3, 1]) == 0  # ignore -> free
    r = _scored("oracle-static-world", batch, cfg)
    for key in ("iou_c/gmo", "iou_f/gmo", "iou_f_pooled/gmo", "iou_h1/gmo", "iou_h2/gmo",
                "iou_f_mean_of_horizons/gmo", "iou_f/mean"):
        assert r[key] == pytest.approx(100.0), key
    # the copied frame is the present (index past_frames-1), not the last observed image frame
    moving = batch["occupancy"].clone()
    moving[:, cfg.model.past_frames - 1] = 0
    moving[:, cfg.model.past_frames - 1, 1, 1, 1] = 1
    assert int(oracle_static_world({"occupancy": moving}, cfg).sum()) == 2 * 4 * 1


def test_all_free_gives_zero(cfg):
    batch = _static_batch(cfg)
    pred = all_free(batch, cfg)
    assert pred.dtype == torch.uint8 and pred.shape == (2, 4, 4, 4, 2) and (pred == 0).all()
    r = _scored("all-free", batch, cfg)
    assert r["iou_c/gmo"] == 0.0 and r["iou_f/gmo"] == 0.0 and r["iou_f_pooled/gmo"] == 0.0


def test_static_world_and_registry(cfg):
    batch = _static_batch(cfg)
    present = torch.zeros(2, 4, 4, 2, dtype=torch.long)
    present[:, 0, 0, 0] = 1
    out = static_world(present, cfg)
    assert out.dtype == torch.uint8 and out.shape == (2, 4, 4, 4, 2)
    assert all(torch.equal(out[:, t], present.to(torch.uint8)) for t in range(4))
    assert torch.equal(run_baseline("static-world", batch, cfg, present_prediction=present), out)
    assert torch.equal(run_baseline("static-world", {**batch, "present_prediction": present}, cfg), out)
    with pytest.raises(ValueError, match="present_prediction"):
        run_baseline("static-world", batch, cfg)
    assert {"all-free", "oracle-static-world", "static-world"} <= set(BASELINES)
    with pytest.raises(KeyError, match="unknown baseline 'nope'") as err:
        run_baseline("nope", batch, cfg)
    assert all(name in str(err.value) for name in BASELINES)

    @register_baseline("test-dummy")
    def dummy(batch, cfg, **_):
        return all_free(batch, cfg)

    try:
        assert torch.equal(run_baseline("test-dummy", batch, cfg), all_free(batch, cfg))
        with pytest.raises(ValueError, match="already registered"):
            register_baseline("test-dummy")(lambda b, c: None)
    finally:
        BASELINES.pop("test-dummy")
