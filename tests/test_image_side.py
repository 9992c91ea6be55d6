"""Image side: encoder, depth net, frustum + voxel pooling, and the geometry of temporal alignment."""

from __future__ import annotations

import math

import pytest
import torch
import torchvision

from occprophet.geometry import (
    frustum_points, past_to_present, pose_channels, pose_vector, rigid_inverse, warp_to_present,
)
from occprophet.model.image_encoder import DeformableContextBasicBlock, ImageEncoder
from occprophet.model.layers import count_parameters
from occprophet.model.lift import DepthNet, LiftSplat, camera_params, voxel_pool

torch.set_num_threads(1)


def _yaw(angle: float, translation=(0.0, 0.0, 0.0)) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    m = torch.eye(4)
    m[:2, :2] = torch.tensor([[c, -s], [s, c]])
    m[:3, 3] = torch.tensor(translation)
    return m


# camera looking along ego +x: camera x (right) = ego -y, camera y (down) = ego -z, camera z = ego x
_CAM_AXES_IN_EGO = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _front_camera(height: float = 1.5) -> tuple[torch.Tensor, torch.Tensor]:
    cam_to_ego = torch.eye(4)
    cam_to_ego[:3, :3] = _CAM_AXES_IN_EGO
    cam_to_ego[2, 3] = height
    intrinsics = torch.tensor([[100.0, 0.0, 4.0], [0.0, 100.0, 2.0], [0.0, 0.0, 1.0]])
    return intrinsics, cam_to_ego


# ----------------------------------------------------------------------------- image encoder

@pytest.mark.parametrize("backbone", ["r18", "r34", "r34-dcn-gc", "r50"])
@pytest.mark.parametrize("out_stride", [8, 16])
def test_encoder_shapes(backbone, out_stride):
    encoder = ImageEncoder(backbone, fpn_channels=8, out_stride=out_stride).eval()
    with torch.no_grad():
        out = encoder(torch.randn(1, 3, 64, 112))
    assert encoder.out_channels == 32
    assert out.shape == (1, 32, 64 // out_stride, 112 // out_stride)


def test_unknown_backbone_lists_allowed_names():
    with pytest.raises(ValueError, match="r34-dcn-gc"):
        ImageEncoder("r101")


def test_stem_is_frozen_and_its_bn_stays_in_eval():
    encoder = ImageEncoder("r18", fpn_channels=8).train()
    trunk = encoder.trunk
    assert not any(p.requires_grad for p in [*trunk.conv1.parameters(), *trunk.bn1.parameters()])
    assert all(p.requires_grad for p in trunk.layer1.parameters())
    assert not trunk.bn1.training and trunk.layer1[0].bn1.training
    before = trunk.bn1.running_mean.clone()
    encoder(torch.randn(2, 3, 64, 64))
    assert torch.equal(trunk.bn1.running_mean, before)


def test_dcn_gc_block_with_zero_offsets_equals_plain_block():
    plain = torchvision.models.resnet.BasicBlock(16, 16).eval()
    for bn in (plain.bn1, plain.bn2):  # non-trivial BN statistics
        bn.running_mean.uniform_(-0.5, 0.5)
        bn.running_var.uniform_(0.5, 1.5)
    wrapped = DeformableContextBasicBlock(plain).eval()
    assert wrapped.conv2.weight is plain.conv2.weight
    x = torch.randn(2, 16, 9, 11)
    with torch.no_grad():
        torch.testing.assert_close(wrapped(x), plain(x), rtol=1e-4, atol=1e-5)


def test_r34_dcn_gc_paper_size_params():
    with torch.device("meta"):
        encoder = ImageEncoder("r34-dcn-gc", fpn_channels=128, out_stride=16)
        out = encoder(torch.empty(2, 3, 448, 800))
    assert out.shape == (2, 512, 28, 50)
    assert count_parameters(encoder.trunk) / 1e6 == pytest.approx(22.50, rel=0.01)
    assert count_parameters(encoder.neck) / 1e6 == pytest.approx(0.49, rel=0.01)


def test_pretrained_loading(tmp_path):
    source = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(source.state_dict(), path)
    encoder = ImageEncoder("r18", fpn_channels=8, pretrained=str(path))
    assert torch.equal(encoder.trunk.layer3[1].conv2.weight, source.layer3[1].conv2.weight)
    assert torch.equal(encoder.trunk.bn1.running_var, source.bn1.running_var)


def test_pretrained_missing_file_and_wrong_keys(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        ImageEncoder("r18", pretrained=str(missing))
    state = torchvision.models.resnet18(weights=None).state_dict()
    state["extra.weight"] = torch.zeros(1)
    del state["layer1.0.conv1.weight"]
    bad = tmp_path / "bad.pth"
    torch.save(state, bad)
    with pytest.raises(ValueError, match="bad.pth.*layer1.0.conv1.weight.*extra.weight"):
        ImageEncoder("r18", pretrained=str(bad))


def test_pretrained_resnet34_file_loads_into_dcn_gc(tmp_path):
    """Only the offset-conv and context-block keys are new; conv2 weights land in the DCNs."""
    source = torchvision.models.resnet34(weights=None)
    path = tmp_path / "resnet34.pth"
    torch.save(source.state_dict(), path)
    encoder = ImageEncoder("r34-dcn-gc", fpn_channels=8, pretrained=str(path))
    assert torch.equal(encoder.trunk.layer3[2].conv2.weight, source.layer3[2].conv2.weight)
    assert torch.equal(encoder.trunk.layer1[0].conv2.weight, source.layer1[0].conv2.weight)


# ----------------------------------------------------------------------------- depth net / lift

def test_depthnet_paper_size_params():
    with torch.device("meta"):
        depth_net = DepthNet(512, 512, 64, 112, 22)
        depth, context = depth_net(torch.empty(6, 512, 28, 50), torch.empty(6, 22))
    assert depth.shape == (6, 112, 28, 50) and context.shape == (6, 64, 28, 50)
    assert count_parameters(depth_net) / 1e6 == pytest.approx(27.8, rel=0.03)


def test_camera_params_layout():
    intrinsics, cam_to_ego = _front_camera()
    img_aug = torch.tensor([[0.5, 0.0, -3.0], [0.0, 0.5, -7.0], [0.0, 0.0, 1.0]])
    vector = camera_params(intrinsics[None], img_aug[None], cam_to_ego[None])
    assert vector.shape == (1, 22)
    assert vector[0, :4].tolist() == [100.0, 100.0, 4.0, 2.0]
    assert vector[0, 4:10].tolist() == [0.5, 0.0, -3.0, 0.0, 0.5, -7.0]
    assert torch.equal(vector[0, 10:], cam_to_ego[:3].flatten())


def test_frustum_point_lands_in_the_right_voxel():
    intrinsics, cam_to_ego = _front_camera(height=1.5)
    shape = (1, 1, 1)
    # image 5x9, features 3x5: u = 0,2,4,6,8 and v = 0,2,4, so feature pixel (1, 2) is the centre
    points = frustum_points(
        intrinsics.expand(*shape, 3, 3), cam_to_ego.expand(*shape, 4, 4), torch.eye(3).expand(*shape, 3, 3),
        (5, 9), (3, 5), torch.tensor([10.0, 20.0]),
    )
    assert points.shape == (1, 1, 1, 2, 3, 5, 3)
    torch.testing.assert_close(points[0, 0, 0, 0, 1, 2], torch.tensor([10.0, 0.0, 1.5]))
    torch.testing.assert_close(points[0, 0, 0, 1, 1, 3], torch.tensor([20.0, -0.4, 1.5]))  # u=6: 2 px right

    feats = torch.zeros(1, 2 * 3 * 5, 1)
    feats[0, 0 * 15 + 1 * 5 + 2] = 1.0  # depth 10 m, centre pixel
    feats[0, 1 * 15 + 1 * 5 + 3] = 2.0  # depth 20 m, one feature pixel to the right
    grid = voxel_pool(points.reshape(1, -1, 3), feats, (-16.0, -16.0, -2.0), (1.0, 1.0, 1.0), (32, 32, 4))
    assert grid.shape == (1, 1, 32, 32, 4)
    assert grid[0, 0, 26, 16, 3] == 1.0  # (10, 0, 1.5) - lower = (26, 16, 3.5)
    assert grid.sum() == 1.0  # the 20 m point is beyond x = 16 m and dropped


def test_image_augmentation_is_undone():
    intrinsics, cam_to_ego = _front_camera()
    shape = (1, 1, 1)
    img_aug = torch.tensor([[0.5, 0.0, -1.0], [0.0, 0.5, 3.0], [0.0, 0.0, 1.0]])  # scale + crop/pad
    depth = torch.tensor([7.0])
    plain = frustum_points(intrinsics.expand(*shape, 3, 3), cam_to_ego.expand(*shape, 4, 4),
                           torch.eye(3).expand(*shape, 3, 3), (5, 9), (5, 9), depth)
    augmented = frustum_points(intrinsics.expand(*shape, 3, 3), cam_to_ego.expand(*shape, 4, 4),
                               img_aug.expand(*shape, 3, 3), (5, 9), (5, 9), depth)
    # augmented pixel (u', v') = (0.5 u - 1, 0.5 v + 3): original (4, 2) -> (1, 4) sees the same point
    torch.testing.assert_close(augmented[0, 0, 0, 0, 4, 1], plain[0, 0, 0, 0, 2, 4])


def test_voxel_pool_sums_duplicates_drops_outside_and_floors():
    points = torch.tensor([[
        [0.5, 0.5, 0.5], [0.9, 0.1, 0.2],  # both in voxel (0, 0, 0)
        [1.5, 0.5, 0.5],  # voxel (1, 0, 0)
        [-0.3, 0.5, 0.5],  # just below the lower bound: truncation would put it in voxel 0
        [2.5, 0.5, 0.5], [0.5, 0.5, 7.0],  # beyond the upper bounds
    ]])
    feats = torch.tensor([[[1.0, 10.0], [2.0, 20.0], [4.0, 40.0], [8.0, 80.0], [16.0, 0.0], [32.0, 0.0]]])
    grid = voxel_pool(points, feats, (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (2, 1, 1))
    assert grid.shape == (1, 2, 2, 1, 1)
    assert grid[0, :, 0, 0, 0].tolist() == [3.0, 30.0]
    assert grid[0, :, 1, 0, 0].tolist() == [4.0, 40.0]

    two_grids = voxel_pool(points.expand(2, -1, -1), torch.cat([feats, 2 * feats]), (0, 0, 0), (1, 1, 1), (2, 1, 1))
    torch.testing.assert_close(two_grids[1], 2 * grid[0])


def test_voxel_pool_runs_on_meta():
    with torch.device("meta"):
        grid = voxel_pool(torch.empty(3, 1000, 3), torch.empty(3, 1000, 8), (-1.0, -1.0, -1.0), (0.5, 0.5, 0.5),
                          (4, 4, 4))
    assert grid.shape == (3, 8, 4, 4, 4) and grid.device.type == "meta"


def _tiny_lift() -> LiftSplat:
    return LiftSplat(
        in_channels=8, mid_channels=8, context_channels=4, depth_start=2.0, depth_stop=10.0, depth_step=2.0,
        image_size=(32, 64), out_stride=8, grid_lower=(-8.0, -8.0, -2.0), voxel_size=(1.0, 1.0, 1.0),
        grid_shape=(16, 16, 4),
    )


def _tiny_geometry(batch: int, frames: int, cams: int):
    intrinsics = torch.tensor([[32.0, 0.0, 32.0], [0.0, 32.0, 16.0], [0.0, 0.0, 1.0]])
    cams_to_ego = []
    for index in range(cams):  # cameras fanned around the ego, all looking outwards
        cam_to_ego = torch.eye(4)
        cam_to_ego[:3, :3] = _yaw(2 * math.pi * index / cams)[:3, :3] @ _CAM_AXES_IN_EGO
        cam_to_ego[2, 3] = 0.5
        cams_to_ego.append(cam_to_ego)
    shape = (batch, frames, cams)
    return (intrinsics.expand(*shape, 3, 3), torch.stack(cams_to_ego).expand(*shape, 4, 4),
            torch.eye(3).expand(*shape, 3, 3))


def test_lift_splat_shapes_and_gradients():
    lift = _tiny_lift()
    assert lift.depth_values.tolist() == [2.0, 4.0, 6.0, 8.0] and lift.out_channels == 4
    feats = torch.randn(1, 2, 3, 8, 4, 8, requires_grad=True)
    voxels = lift(feats, *_tiny_geometry(1, 2, 3))
    assert voxels.shape == (1, 2, 4, 16, 16, 4)
    assert voxels.abs().sum() > 0
    voxels.square().sum().backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0
    depth_net = lift.depth_net
    for param in (depth_net.reduce_conv[0].weight, depth_net.context_conv.weight, depth_net.depth_conv[-1].weight,
                  depth_net.depth_mlp[0].weight):
        assert param.grad is not None and param.grad.abs().sum() > 0


def test_lift_splat_runs_on_meta():
    with torch.device("meta"):
        lift = _tiny_lift()
        geometry = [g.to("meta") for g in _tiny_geometry(1, 2, 3)]
        voxels = lift(torch.empty(1, 2, 3, 8, 4, 8), *geometry)
    assert voxels.shape == (1, 2, 4, 16, 16, 4)


def test_lift_splat_rejects_wrong_feature_size():
    with pytest.raises(ValueError, match="expected"):
        _tiny_lift()(torch.randn(1, 1, 3, 8, 5, 8), *_tiny_geometry(1, 1, 3))


# ----------------------------------------------------------------------------- geometry

def test_pose_vector_of_known_motion():
    matrix = _yaw(0.3, (1.0, -2.0, 0.5))
    torch.testing.assert_close(pose_vector(matrix), torch.tensor([1.0, -2.0, 0.5, 0.0, 0.0, 0.3]))
    roll = torch.eye(4)
    c, s = math.cos(0.2), math.sin(0.2)
    roll[1:3, 1:3] = torch.tensor([[c, -s], [s, c]])  # about x
    pitch = torch.eye(4)
    c, s = math.cos(-0.4), math.sin(-0.4)
    pitch[0, 0], pitch[0, 2], pitch[2, 0], pitch[2, 2] = c, s, -s, c  # about y
    torch.testing.assert_close(pose_vector(roll)[3:], torch.tensor([0.2, 0.0, 0.0]))
    torch.testing.assert_close(pose_vector(pitch)[3:], torch.tensor([0.0, -0.4, 0.0]))


def test_pose_channels_and_past_to_present_chaining():
    motions = torch.stack([_yaw(0.1 * (k + 1), (k + 1.0, 0.0, 0.0)) for k in range(7)])[None]  # (1, 7, 4, 4)
    channels = pose_channels(motions, 3)
    assert channels.shape == (1, 3, 6)
    assert torch.equal(channels[0, 0], torch.zeros(6))
    torch.testing.assert_close(channels[0, 1:], pose_vector(motions[0, :2]))

    to_present = past_to_present(motions, 3)
    assert to_present.shape == (1, 3, 4, 4)
    torch.testing.assert_close(to_present[0, 2], torch.eye(4))
    torch.testing.assert_close(to_present[0, 1], motions[0, 1])
    torch.testing.assert_close(to_present[0, 0], motions[0, 1] @ motions[0, 0])
    torch.testing.assert_close(rigid_inverse(to_present[0, 0]) @ to_present[0, 0], torch.eye(4))


_WARP_GRID = dict(grid_lower=(-3.2, -3.2, -0.8), voxel_size=(0.8, 0.8, 0.8))  # 8 x 8 x 2 voxels, centred in x, y


def test_warp_translation_of_two_voxels():
    voxels = torch.zeros(1, 2, 1, 8, 8, 2)
    voxels[0, 0, 0, 3, 5, 1] = 1.0  # past frame
    voxels[0, 1, 0, 3, 5, 1] = 7.0  # present frame
    transforms = torch.stack([_yaw(0.0, (1.6, 0.0, 0.0)), torch.eye(4)])[None]  # past -> present: +2 voxels in x
    warped = warp_to_present(voxels, transforms, mode="nearest", **_WARP_GRID)
    assert warped[0, 0, 0, 5, 5, 1] == 1.0 and warped[0, 0].sum() == 1.0
    assert torch.equal(warped[0, 1], voxels[0, 1])
    trilinear = warp_to_present(voxels, transforms, mode="bilinear", **_WARP_GRID)
    torch.testing.assert_close(trilinear, warped)
    assert warped[0, 0, 0, :2].abs().sum() == 0  # nothing to sample at x < -1.6 m: zeros, not clamped


def test_warp_yaw_of_90_degrees_about_the_grid_centre():
    voxels = torch.zeros(1, 1, 2, 8, 8, 2)
    voxels[0, 0, :, 6, 1, 0] = torch.tensor([1.0, 2.0])
    warped = warp_to_present(voxels, _yaw(math.pi / 2)[None, None], mode="nearest", **_WARP_GRID)
    # (x, y) -> (-y, x): voxel (i, j) -> (7 - j, i)
    assert warped[0, 0, :, 6, 6, 0].tolist() == [1.0, 2.0]
    assert warped.sum() == 3.0


def test_warp_runs_on_meta():
    with torch.device("meta"):
        warped = warp_to_present(torch.empty(2, 3, 4, 8, 8, 2), torch.empty(2, 3, 4, 4), **_WARP_GRID)
    assert warped.shape == (2, 3, 4, 8, 8, 2)


def test_warp_rejects_unknown_mode():
    with pytest.raises(ValueError, match="nearest"):
        warp_to_present(torch.zeros(1, 1, 1, 2, 2, 2), torch.eye(4)[None, None], (0, 0, 0), (1, 1, 1), mode="cubic")

