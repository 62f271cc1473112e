"""IFM: the paper's image fusion module (Sec. III-C, eqs. 17-18, losses eqs. 20-22).

An auto-encoder trained for image reconstruction, then used to fuse: each image is encoded
into shallow full-resolution features multiplied by a spatial attention map
``F^a = Conv1(UP(F^{1/4})) x Conv2(UP(F^{1/4}))`` (eqs. 17-18), the two feature maps are
fused by NestFuse's spatial/channel attention (SCA, Li et al. 2020) and decoded.

The paper takes ``F^{1/4}`` (128 channels) from MatchFormer's pre-trained backbone, which
does not exist here; this module computes its own 1/4-resolution context with two strided
convolutions, trained with the rest. So an official SA-DNet IFM checkpoint (built on
MatchFormer's features) does not load into it; :func:`load_ifm` reads checkpoints written
by ``pipelines/train_ifm.py``.

Training (the paper's second stage): reconstruct single grey images,
``L = 0.3 (1 - SSIM(I_out, I_in)) + 0.7 |I_out - I_in|_1`` (:func:`ifm_loss`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from sadnet_sfm.models.checkpoint import load_checkpoint, save_checkpoint

__all__ = ["IFMConfig", "IFM", "ifm_loss", "ssim_torch", "load_ifm", "save_ifm"]

CHECKPOINT_FORMAT = "sadnet_sfm.ifm.v1"


@dataclass(frozen=True)
class IFMConfig:
    """Widths of :class:`IFM`: ``channels`` shallow features (the paper's 48), ``context``
    channels of the 1/4-resolution branch (the paper's 128 from MatchFormer)."""

    channels: int = 48
    context: int = 32


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=1, padding_mode="reflect"),
        nn.ReLU(inplace=True),
    )


class IFM(nn.Module):
    """Encoder (shallow features x attention), SCA fusion, decoder; grey images in [0, 1].

    ``forward(x)`` reconstructs ``x`` (B, 1, H, W) (training); :meth:`fuse` fuses an infrared
    and a visible batch of the same size.
    """

    def __init__(self, conf: IFMConfig = IFMConfig()) -> None:
        super().__init__()
        self.conf = conf
        c, k = conf.channels, conf.context
        self.shallow = nn.Sequential(_block(1, 16), _block(16, 32), _block(32, c))
        self.context = nn.Sequential(_block(1, 16, 2), _block(16, k, 2), _block(k, k))
        self.att1 = nn.Sequential(nn.Conv2d(k, k, 3, padding=1, padding_mode="reflect"),
                                  nn.ReLU(inplace=True), nn.Conv2d(k, 1, 1), nn.Sigmoid())
        self.att2 = nn.Sequential(nn.Conv2d(k, k, 3, padding=1, padding_mode="reflect"),
                                  nn.ReLU(inplace=True), nn.Conv2d(k, 1, 1), nn.Sigmoid())
        self.decoder = nn.Sequential(_block(c, 32), _block(32, 16),
                                     nn.Conv2d(16, 1, 3, padding=1, padding_mode="reflect"),
                                     nn.Sigmoid())

    def attention(self, x: torch.Tensor) -> torch.Tensor:
        """F^a (B, 1, H, W) of eqs. 17-18 from the 1/4-resolution context, upsampled."""
        ctx = F.interpolate(self.context(x), size=x.shape[-2:], mode="bilinear",
                            align_corners=False)
        return self.att1(ctx) * self.att2(ctx)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """F^s (B, C, H, W): shallow features weighted by the attention map."""
        return self.shallow(x) * self.attention(x)

    def decode(self, f: torch.Tensor) -> torch.Tensor:
        return self.decoder(f)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x))

    @staticmethod
    def sca(f_ir: torch.Tensor, f_vi: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
        """NestFuse's spatial + channel attention fusion of two (B, C, H, W) feature maps.

        Spatial: per pixel, each source weighted by its share of the channels' l1 norm.
        Channel: per channel, a softmax over the sources of the globally average-pooled
        features. The fused map is the mean of the two.
        """
        e_ir, e_vi = f_ir.abs().sum(1, keepdim=True), f_vi.abs().sum(1, keepdim=True)
        w_ir = e_ir / (e_ir + e_vi + eps)
        spatial = w_ir * f_ir + (1.0 - w_ir) * f_vi
        g = torch.stack([f_ir.mean((2, 3)), f_vi.mean((2, 3))])  # (2, B, C)
        a = torch.softmax(g, dim=0)[..., None, None]
        channel = a[0] * f_ir + a[1] * f_vi
        return 0.5 * (spatial + channel)

    def fuse(self, ir: torch.Tensor, vi: torch.Tensor) -> torch.Tensor:
        """Fused image (B, 1, H, W) in [0, 1] of two registered grey batches."""
        if ir.shape != vi.shape:
            raise ValueError(f"IFM.fuse needs equal shapes, got {tuple(ir.shape)} and "
                             f"{tuple(vi.shape)}")
        return self.decode(self.sca(self.encode(ir), self.encode(vi)))


def _gaussian_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32) - (size - 1) / 2.0
    g = torch.exp(-(x**2) / (2.0 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None]


def ssim_torch(a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5
               ) -> torch.Tensor:
    """Mean SSIM (Wang et al. 2004) of (B, 1, H, W) images in [0, 1], Gaussian window,
    valid region (no padding); differentiable."""
    w = _gaussian_window(window, sigma).to(a)
    c1, c2 = 0.01**2, 0.03**2
    mu_a, mu_b = F.conv2d(a, w), F.conv2d(b, w)
    saa = F.conv2d(a * a, w) - mu_a**2
    sbb = F.conv2d(b * b, w) - mu_b**2
    sab = F.conv2d(a * b, w) - mu_a * mu_b
    s = ((2 * mu_a * mu_b + c1) * (2 * sab + c2)) / ((mu_a**2 + mu_b**2 + c1) * (saa + sbb + c2))
    return s.mean()


def ifm_loss(out: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The paper's IFM loss: 0.3 (1 - SSIM) + 0.7 L1 (eqs. 20-22)."""
    return 0.3 * (1.0 - ssim_torch(out, target)) + 0.7 * (out - target).abs().mean()


def save_ifm(model: IFM, path: str | Path, meta: dict[str, Any] | None = None) -> None:
    """Write a checkpoint :func:`load_ifm` reads (state dict, config, ``meta``)."""
    save_checkpoint(model, model.conf, path, CHECKPOINT_FORMAT, meta)


def load_ifm(path: str | Path) -> IFM:
    """An :class:`IFM` in eval mode from a ``pipelines/train_ifm.py`` checkpoint.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ValueError: the file is not such a checkpoint (the message names it).
    """
    return load_checkpoint(path, CHECKPOINT_FORMAT, lambda c: IFM(IFMConfig(**c)), "IFM",
                           "pipelines/train_ifm.py",
                           "; an official SA-DNet checkpoint expects MatchFormer's backbone "
                           "features and does not load here")
