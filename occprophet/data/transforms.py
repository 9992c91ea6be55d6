"""Camera image resize/crop augmentation and the matching pixel transform (``img_aug``).

The Cam4DOcc / OccProphet image pipeline (BEVDet ``LoadMultiViewImageFromFiles_BEVDet``,
reference ``cam4docc_benchmark.md`` §4.2), without PIL and without the BGR quirk:

- **train**: scale ``r = W_net / W_src + U(-0.06, 0.11)``; resize to ``(int(W_src r), int(H_src r))``;
  crop an ``H_net x W_net`` window whose **bottom** edge is the image bottom and whose left edge is
  ``int(U(0, 1) * max(0, W_new - W_net))``; regions outside the resized image are zero (black)
  before normalisation, as PIL's crop pads them.  No flip, no rotation, no colour jitter.
- **test**: scale ``W_net / W_src``; bottom crop, horizontally centred (``int(max(0, W_new - W_net) / 2)``).
  For nuScenes (900x1600 -> 448x800) that is scale 0.5 and rows 2..449 of the 450x800 image.

One draw (:class:`ImageAug`) per sample, shared by every frame and camera, from a generator seeded
by (seed, sample index, epoch) (:func:`augmentation_rng`), so a sample is deterministic.  The draw
holds the *relative* quantities (scale offset, horizontal crop fraction); the pixel numbers are
worked out per image size, so cameras of different sizes (Lyft) each get a consistent transform
(for same-size rigs like nuScenes this is exactly upstream's "size of the first image" rule).

Pixel convention: continuous pixel coordinates with pixel ``(i, j)`` covering ``[j, j+1) x [i, i+1)``
(the synthetic renderer casts its rays through ``(j + 0.5, i + 0.5)``).  In this convention a
resize by ``W_new / W_src`` is exactly ``u' = u * W_new / W_src`` (this is also how ``cv2.resize``
places pixel centres), so ``img_aug = [[sx, 0, -crop_x], [0, sy, -crop_y], [0, 0, 1]]`` with the
exact per-axis ratios ``sx = W_new / W_src``, ``sy = H_new / H_src`` (upstream uses the drawn ``r``
for both axes; the difference is below one part in ``W_src``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from .batch import IMAGE_MEAN, IMAGE_STD

#: train-time scale offset range added to W_net / W_src (upstream ``resize_lim`` 0.44..0.61 at 1600 px)
TRAIN_SCALE_OFFSET = (-0.06, 0.11)

_MEAN = np.asarray(IMAGE_MEAN, np.float32) * 255.0
_INV_STD = 1.0 / (np.asarray(IMAGE_STD, np.float32) * 255.0)


@dataclass(frozen=True)
class ImageAug:
    """One augmentation draw: relative quantities, independent of the image size."""

    scale_offset: float = 0.0  # added to W_net / W_src
    crop_fraction: float = 0.5  # left edge = int(fraction * max(0, W_new - W_net)); 0.5 = centred

    @classmethod
    def test(cls) -> ImageAug:
        return cls(0.0, 0.5)


def augmentation_rng(seed: int, index: int, epoch: int = 0) -> np.random.Generator:
    """The generator of one sample's draw: a ``SeedSequence`` of (seed, index, epoch)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), int(epoch), 0xA06]))


def draw_augmentation(train: bool, rng: np.random.Generator | None = None) -> ImageAug:
    """Train: ``U(-0.06, 0.11)`` scale offset and ``U(0, 1)`` crop fraction; test: the fixed draw."""
    if not train:
        return ImageAug.test()
    if rng is None:
        raise ValueError("a train-time augmentation draw needs a seeded generator (augmentation_rng)")
    offset = float(rng.uniform(*TRAIN_SCALE_OFFSET))
    fraction = float(rng.uniform(0.0, 1.0))
    return ImageAug(offset, fraction)


@dataclass(frozen=True)
class ResizeCrop:
    """The pixel operation for one image size: resize to ``resized`` then take a window at ``crop``."""

    source: tuple[int, int]  # (H_src, W_src)
    resized: tuple[int, int]  # (H_new, W_new)
    crop: tuple[int, int]  # (x0, y0): top-left of the network window in the resized image (may be < 0)
    output: tuple[int, int]  # (H_net, W_net)

    @property
    def matrix(self) -> np.ndarray:
        """3x3 float32 ``img_aug``: original pixel (u, v, 1) -> network pixel."""
        (h, w), (nh, nw), (x0, y0) = self.source, self.resized, self.crop
        return np.array([[nw / w, 0.0, -x0], [0.0, nh / h, -y0], [0.0, 0.0, 1.0]], np.float32)

    def apply(self, image: np.ndarray) -> np.ndarray:
        """(H_src, W_src, C) uint8 -> (H_net, W_net, C) uint8 (zero where the window leaves the image)."""
        if image.shape[:2] != self.source:
            raise ValueError(f"image is {image.shape[:2]}, this transform is for {self.source}")
        (nh, nw), (x0, y0), (oh, ow) = self.resized, self.crop, self.output
        if (nh, nw) == self.source == (oh, ow) and (x0, y0) == (0, 0):
            return image  # the identity (test-time crop of a network-sized image, e.g. a cache)
        if (nh, nw) != self.source:
            shrink = nh < self.source[0] and nw < self.source[1]
            image = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        out = np.zeros((oh, ow) + image.shape[2:], image.dtype)
        # overlap of the window [x0, x0+ow) x [y0, y0+oh) with the resized image
        sx0, sy0 = max(x0, 0), max(y0, 0)
        sx1, sy1 = min(x0 + ow, nw), min(y0 + oh, nh)
        if sx1 > sx0 and sy1 > sy0:
            out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = image[sy0:sy1, sx0:sx1]
        return out


def resize_crop(source_hw: tuple[int, int], output_hw: tuple[int, int], aug: ImageAug) -> ResizeCrop:
    """Pixel numbers of a draw for one source size (BEVDet ``sample_augmentation`` arithmetic)."""
    h, w = (int(v) for v in source_hw)
    oh, ow = (int(v) for v in output_hw)
    scale = ow / w + aug.scale_offset
    if scale <= 0:
        raise ValueError(f"non-positive resize scale {scale} for a {h}x{w} image")
    nw, nh = int(w * scale), int(h * scale)
    y0 = nh - oh  # bottom crop (upstream crop_h range (0, 0)); negative -> zero rows on top
    x0 = int(aug.crop_fraction * max(0, nw - ow))
    return ResizeCrop((h, w), (nh, nw), (x0, y0), (oh, ow))


def normalise(image_rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (3, H, W) float32, ImageNet mean/std (``batch.IMAGE_MEAN/STD``)."""
    out = np.empty((3,) + image_rgb.shape[:2], np.float32)
    normalise_into(torch.from_numpy(out), image_rgb)
    return out


_MEAN_T = torch.from_numpy(_MEAN).view(3, 1, 1)
_INV_STD_T = torch.from_numpy(_INV_STD).view(3, 1, 1)


def normalise_into(out: torch.Tensor, image_rgb: np.ndarray) -> torch.Tensor:
    """:func:`normalise` written into ``out`` (3, H, W) float32, e.g. a slice of the batch tensor.

    The same float32 ``(x - mean) * inv_std`` as numpy (bit-identical), but in three in-place
    passes instead of five array copies: ~8x faster at 448x800, where normalising had cost more
    than the JPEG decode.
    """
    out.copy_(torch.from_numpy(np.ascontiguousarray(image_rgb)).permute(2, 0, 1))
    return out.sub_(_MEAN_T).mul_(_INV_STD_T)


def denormalise(image: np.ndarray) -> np.ndarray:
    """(3, H, W) normalised float -> (H, W, 3) uint8 RGB (rounded, clipped)."""
    rgb = np.asarray(image, np.float32).transpose(1, 2, 0) / _INV_STD + _MEAN
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
