"""A small learned cross-modal dense descriptor (the "deep feature" F^{1/8} of eq. 12).

The paper reads F^{1/8} from MatchFormer's pre-trained backbone, which does not exist here.
This is a compact fully convolutional network (7 convolutions, stride 8, 128 channels,
receptive field ~60 px) shared by both modalities, trained by
``pipelines/train_xdesc.py`` with an InfoNCE loss on corresponding points of registered
infrared/visible pairs (TNO, LLVIP) under random intensity changes (inversion, gamma) and
small affine warps, so that it is modality-invariant. Registered as the dense-descriptor
backend ``"learned_xmodal"`` (``sadnet_sfm/features/learned.py``); no weights ship.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from sadnet_sfm.models.checkpoint import load_checkpoint, save_checkpoint

__all__ = ["XDescConfig", "XDesc", "info_nce", "load_xdesc", "save_xdesc"]

CHECKPOINT_FORMAT = "sadnet_sfm.xdesc.v1"


@dataclass(frozen=True)
class XDescConfig:
    width: int = 32  # channels of the first stage (doubled at each stride)
    dim: int = 128  # descriptor length


def _conv(cin: int, cout: int, stride: int = 1, relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = [nn.Conv2d(cin, cout, 3, stride=stride, padding=1,
                                         padding_mode="reflect")]
    if relu:
        layers += [nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class XDesc(nn.Module):
    """Grey image (B, 1, H, W) in [0, 1] -> L2-normalised descriptor map (B, D, H/8, W/8)."""

    def __init__(self, conf: XDescConfig = XDescConfig()) -> None:
        super().__init__()
        self.conf = conf
        w = conf.width
        self.net = nn.Sequential(
            _conv(1, w // 2), _conv(w // 2, w, 2), _conv(w, w), _conv(w, 2 * w, 2),
            _conv(2 * w, 2 * w), _conv(2 * w, 4 * w, 2), _conv(4 * w, 4 * w),
            _conv(4 * w, conf.dim, relu=False),
        )

    @staticmethod
    def normalise(x: torch.Tensor) -> torch.Tensor:
        """Per-image zero mean, unit variance (the modalities' grey levels differ)."""
        mu = x.mean(dim=(2, 3), keepdim=True)
        sd = x.std(dim=(2, 3), keepdim=True).clamp(min=1e-3)
        return (x - mu) / sd

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.net(self.normalise(x)), dim=1)

    @staticmethod
    def sample(desc: torch.Tensor, xy: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """Descriptors (B, N, D) at pixel positions xy (B, N, 2) of an image of ``size``
        (H, W): bilinear in the stride-8 map (cell centres at 8 i + 3.5), re-normalised."""
        h, w = size
        gx = (xy[..., 0] + 0.5) / w * 2.0 - 1.0
        gy = (xy[..., 1] + 0.5) / h * 2.0 - 1.0
        grid = torch.stack([gx, gy], dim=-1)[:, :, None]  # (B, N, 1, 2)
        s = F.grid_sample(desc, grid, mode="bilinear", align_corners=False,
                          padding_mode="border")[..., 0]  # (B, D, N)
        return F.normalize(s.transpose(1, 2), dim=-1)


def info_nce(a: torch.Tensor, b: torch.Tensor, temperature: float = 0.07) -> torch.Tensor:
    """Symmetric InfoNCE of (B, N, D) descriptors where a[:, i] and b[:, i] correspond and
    the other points of the same image are the negatives."""
    logits = torch.bmm(a, b.transpose(1, 2)) / temperature  # (B, N, N)
    target = torch.arange(a.shape[1]).expand(a.shape[0], -1)
    return 0.5 * (F.cross_entropy(logits.flatten(0, 1), target.flatten())
                  + F.cross_entropy(logits.transpose(1, 2).flatten(0, 1), target.flatten()))


def save_xdesc(model: XDesc, path: str | Path, meta: dict[str, Any] | None = None) -> None:
    """Write a checkpoint :func:`load_xdesc` reads (state dict, config, ``meta``)."""
    save_checkpoint(model, model.conf, path, CHECKPOINT_FORMAT, meta)


def load_xdesc(path: str | Path) -> XDesc:
    """An :class:`XDesc` in eval mode from a ``pipelines/train_xdesc.py`` checkpoint.

    Raises:
        FileNotFoundError: ``path`` does not exist; ValueError: not such a checkpoint.
    """
    return load_checkpoint(path, CHECKPOINT_FORMAT, lambda c: XDesc(XDescConfig(**c)),
                           "descriptor", "pipelines/train_xdesc.py")
