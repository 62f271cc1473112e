"""The semantic-aware module SAM (paper Sec. III-A, Fig. 4): image -> sROI probability map.

The paper reads F^{1/8} from MatchFormer's frozen backbone, whose weights do not exist here;
a small trainable CNN of ours (three stride-2 stages) gives the 1/8 features instead. Then,
as in Fig. 4:

1. channel-reducing convolution blocks: F (B, C, h, w), h = H/8, w = W/8;
2. Local Window Self-Attention (LWS): ``lws_blocks`` Transformer encoder blocks restricted
   to non-overlapping 8 x 8 windows (scaled dot-product attention, eq. 3), each followed by
   a convolution block -> F^window;
3. Attention-Enhancing Strip Pool (AESP): row and column means (eqs. 4-5), a Transformer
   encoder block over each strip sequence, broadcast back to (h, w) (interpolation of an
   h x 1 / 1 x w map to h x w) and summed (eq. 6) -> F^strip;
4. R = sigmoid(Conv(Concat(F^window, F^strip))) (eqs. 7-8), one map per class.

Optional deviation from the paper (``out_stride`` < 8; default 8):
the features of step 4 before the last 1x1 convolution are upsampled x2 and concatenated
with the backbone's 1/4 features (and, for ``out_stride`` 2, once more with its 1/2
features), each followed by a conv block (an FPN / U-Net style skip); the sigmoid is then
taken at 1/4 (1/2) of the input. Attention stays on the 1/8 grid. ``out_stride`` 8 is the
paper's head exactly.

Ablation (i) (``attention``): ``"both"`` (the paper), ``"lws"`` or ``"aesp"``; the missing
branch is replaced by F itself, so the prediction head is the same in all three. Windows at
the border are zero-padded and the padded tokens are masked out of the attention.
Loss: the weighted BCE of Sec. III-D with w = 0.7 (:func:`weighted_bce`); training options
(not the paper): its focal form (:func:`focal_bce`) and a per-object Dice term
(:func:`object_dice`). Masks are
``R > conf.threshold`` after bilinear upsampling of the 1/``out_stride`` logits, on the
image resized by ``conf.input_scale``, without components under ``conf.min_area`` pixels
(``segment.learned.sam_masks``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sadnet_sfm.models.checkpoint import load_checkpoint, save_checkpoint

__all__ = ["SamConfig", "SAM", "window_attention", "strip_means", "weighted_bce", "focal_bce",
           "object_regions", "object_dice", "standardise", "save_sam", "load_sam",
           "ATTENTION_MODES", "CHECKPOINT_FORMAT", "DECISION_THRESHOLD", "OUT_STRIDES",
           "CALIBRATION_THRESHOLDS", "CALIBRATION_MIN_AREAS"]

CHECKPOINT_FORMAT = "sadnet_sfm.sam.v1"
ATTENTION_MODES = ("both", "lws", "aesp")
STRIDE = 8
OUT_STRIDES = (8, 4, 2)
#: default threshold of the upsampled sROI probability R (``SamConfig.threshold``)
DECISION_THRESHOLD = 0.5
#: grid searched for ``SamConfig.threshold`` x ``min_area`` (original pixels) on training
#: images for maps trained with the object Dice (``train_sam.py --loss *+dice``,
#: ``bench_sam.py calibrate --wide-grid``)
CALIBRATION_THRESHOLDS = (0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.7, 0.8, 0.9)
CALIBRATION_MIN_AREAS = (0, 40, 80, 160, 320)


@dataclass(frozen=True)
class SamConfig:
    """Architecture of :class:`SAM`.

    Attributes:
        in_channels: 1 (grey: infrared / visible, as in the paper) or 3 (RGB).
        width: channels of the backbone's first stage (doubled at each stride; 4 x width
            at 1/8).
        dim: channels after the channel-reducing blocks (attention width d).
        heads: attention heads (d / heads per head; d_k of eq. 3).
        window: side of the local attention windows in 1/8 cells (8 in the paper).
        lws_blocks: window Transformer blocks, each followed by a conv block.
        attention: ``"both"``, ``"lws"`` or ``"aesp"`` (ablation (i)).
        classes: the class names, one output map each (e.g. ``("person",)``).
        input_scale: images are resized by this factor before the network (1/8 of the
            scaled image is the output grid; 2 gives a 1/4 grid of the original pixels).
        threshold: decision threshold of the upsampled R (chosen on training images).
        min_area: predicted components smaller than this (original pixels) are dropped.
        out_stride: stride of the output map: 8 (the paper) or 4 / 2 (skips from the
            backbone's 1/4 / 1/2 features before the sigmoid; module docstring).
    """

    in_channels: int = 1
    width: int = 16
    dim: int = 32
    heads: int = 2
    window: int = 8
    lws_blocks: int = 2
    attention: str = "both"
    classes: tuple[str, ...] = ("person",)
    input_scale: float = 1.0
    threshold: float = 0.5
    min_area: int = 0
    out_stride: int = 8

    def __post_init__(self) -> None:
        if self.in_channels not in (1, 3):
            raise ValueError(f"in_channels must be 1 or 3, got {self.in_channels}")
        if self.attention not in ATTENTION_MODES:
            raise ValueError(f"attention must be one of {ATTENTION_MODES}, got "
                             f"{self.attention!r}")
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} is not divisible by heads {self.heads}")
        if self.window < 1 or self.lws_blocks < 1 or self.width < 1:
            raise ValueError("window, lws_blocks and width must be >= 1")
        if not self.classes:
            raise ValueError("classes must name at least one class")
        if not 0.1 <= self.input_scale <= 8:
            raise ValueError(f"input_scale must be in [0.1, 8], got {self.input_scale}")
        if not 0.0 < self.threshold < 1.0 or self.min_area < 0:
            raise ValueError(f"threshold must be in (0, 1) and min_area >= 0, got "
                             f"{self.threshold}, {self.min_area}")
        if self.out_stride not in OUT_STRIDES:
            raise ValueError(f"out_stride must be one of {OUT_STRIDES}, got {self.out_stride}")
        object.__setattr__(self, "classes", tuple(str(c) for c in self.classes))


def conv_block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    """3x3 convolution, batch norm, ReLU."""
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def scaled_dot_product(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                       key_valid: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 3: softmax(Q K^T / sqrt(d_k)) V over the last two dims.

    Shapes: q, k, v (..., N, d); key_valid bool (..., N) or broadcastable (False = key
    ignored); returns (..., N, d).
    """
    logits = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
    if key_valid is not None:
        logits = logits.masked_fill(~key_valid[..., None, :], float("-inf"))
    return torch.softmax(logits, dim=-1) @ v


def window_partition(x: torch.Tensor, window: int) -> tuple[torch.Tensor, torch.Tensor, int, int]:
    """(B, C, h, w) -> tokens (B * nW, window^2, C), valid (B * nW, window^2), padded h, w.

    The map is zero-padded at the bottom / right to multiples of ``window``.
    """
    b, c, h, w = x.shape
    hp, wp = -(-h // window) * window, -(-w // window) * window
    valid = torch.zeros(b, 1, hp, wp, dtype=torch.bool, device=x.device)
    valid[:, :, :h, :w] = True
    x = F.pad(x, (0, wp - w, 0, hp - h))

    def split(t: torch.Tensor) -> torch.Tensor:
        ch = t.shape[1]
        t = t.view(b, ch, hp // window, window, wp // window, window)
        return t.permute(0, 2, 4, 3, 5, 1).reshape(-1, window * window, ch)

    return split(x), split(valid)[..., 0], hp, wp


def window_merge(tokens: torch.Tensor, b: int, hp: int, wp: int, h: int, w: int,
                 window: int) -> torch.Tensor:
    """Inverse of :func:`window_partition`: (B * nW, window^2, C) -> (B, C, h, w)."""
    c = tokens.shape[-1]
    t = tokens.view(b, hp // window, wp // window, window, window, c)
    t = t.permute(0, 5, 1, 3, 2, 4).reshape(b, c, hp, wp)
    return t[:, :, :h, :w]


def window_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                     window: int) -> torch.Tensor:
    """Eq. 3 inside non-overlapping ``window`` x ``window`` windows of (B, d, h, w) maps
    q, k, v (padded tokens never attended to); returns (B, d, h, w)."""
    b, _, h, w = q.shape
    tq, valid, hp, wp = window_partition(q, window)
    tk, _, _, _ = window_partition(k, window)
    tv, _, _, _ = window_partition(v, window)
    out = scaled_dot_product(tq, tk, tv, valid)
    return window_merge(out, b, hp, wp, h, w, window)


def strip_means(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eqs. 4-5: row means y^h (B, C, h) (mean over the w columns) and column means
    y^w (B, C, w) (mean over the h rows) of (B, C, h, w)."""
    return x.mean(dim=3), x.mean(dim=2)


class EncoderBlock(nn.Module):
    """Pre-norm Transformer encoder block on tokens (..., N, d): multi-head eq. 3 + MLP."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int = 2) -> None:
        super().__init__()
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_ratio * dim), nn.GELU(),
                                 nn.Linear(mlp_ratio * dim, dim))

    def attend(self, t: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """Multi-head eq. 3 on normalised tokens; t (M, N, d), valid (M, N) -> (M, N, d)."""
        m, n, d = t.shape
        q, k, v = self.qkv(t).view(m, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        kv = None if valid is None else valid[:, None, :]
        out = scaled_dot_product(q, k, v, kv)  # (M, heads, N, d / heads)
        return self.proj(out.transpose(1, 2).reshape(m, n, d))

    def forward(self, t: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        t = t + self.attend(self.norm1(t), valid)
        return t + self.mlp(self.norm2(t))


class LocalWindowSelfAttention(nn.Module):
    """LWS: window Transformer blocks (8 x 8 windows), each followed by a conv block.
    (B, d, h, w) -> F^window (B, d, h, w)."""

    def __init__(self, dim: int, heads: int, window: int, blocks: int) -> None:
        super().__init__()
        self.window = window
        self.blocks = nn.ModuleList(EncoderBlock(dim, heads) for _ in range(blocks))
        self.convs = nn.ModuleList(conv_block(dim, dim) for _ in range(blocks))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        for block, conv in zip(self.blocks, self.convs, strict=True):
            tokens, valid, hp, wp = window_partition(x, self.window)
            tokens = block(tokens, valid)
            x = conv(window_merge(tokens, b, hp, wp, h, w, self.window))
        return x


class AttentionStripPool(nn.Module):
    """AESP: strip means (eqs. 4-5), a Transformer block over each strip, broadcast back and
    summed (eq. 6). (B, d, h, w) -> F^strip (B, d, h, w)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.row_block = EncoderBlock(dim, heads)
        self.col_block = EncoderBlock(dim, heads)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[2:]
        y_h, y_w = strip_means(x)  # (B, d, h), (B, d, w)
        t_h = self.row_block(y_h.transpose(1, 2)).transpose(1, 2)  # ~y^h (B, d, h)
        t_w = self.col_block(y_w.transpose(1, 2)).transpose(1, 2)  # ~y^w (B, d, w)
        # eq. 6: ~y_{i,j,c} = ~y^h_{i,c} + ~y^w_{j,c} (the strips interpolated to h x w)
        return t_h[..., :, None].expand(-1, -1, h, w) + t_w[..., None, :].expand(-1, -1, h, w)


class SAM(nn.Module):
    """Image (B, in_channels, H, W), standardised (:func:`standardise`) -> sROI logits
    (B, K, ceil(H/s), ceil(W/s)), s = conf.out_stride (8: the paper),
    K = len(conf.classes); R = sigmoid(logits) (eqs. 7-8). Any H, W >= 8."""

    def __init__(self, conf: SamConfig = SamConfig()) -> None:
        super().__init__()
        self.conf = conf
        w, d = conf.width, conf.dim
        self.backbone = nn.Sequential(  # ours, trainable: 1/8 features with 4 w channels
            conv_block(conf.in_channels, w, 2),
            conv_block(w, 2 * w, 2), conv_block(2 * w, 2 * w),
            conv_block(2 * w, 4 * w, 2), conv_block(4 * w, 4 * w),
        )
        self.reduce = nn.Sequential(conv_block(4 * w, 2 * d), conv_block(2 * d, d))
        self.lws = (LocalWindowSelfAttention(d, conf.heads, conf.window, conf.lws_blocks)
                    if conf.attention in ("both", "lws") else None)
        self.aesp = (AttentionStripPool(d, conf.heads)
                     if conf.attention in ("both", "aesp") else None)
        k = len(conf.classes)
        self.head = nn.Sequential(conv_block(2 * d, d), conv_block(d, d), nn.Conv2d(d, k, 1))
        # skips (out_stride < 8): 1/8 head features + backbone 1/4 (2 w) [+ 1/2 (w)] features
        self.up4 = conv_block(d + 2 * w, d) if conf.out_stride <= 4 else None
        self.up2 = conv_block(d + w, d) if conf.out_stride <= 2 else None
        self.fine = nn.Conv2d(d, k, 1) if conf.out_stride < 8 else None

    @staticmethod
    def normalise(x: torch.Tensor) -> torch.Tensor:
        """Fixed affine map of [0, 1] inputs to ~zero mean, unit variance (the per-image
        standardisation is :func:`standardise`, done on the whole image before any crop)."""
        return (x - 0.5) / 0.25

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != self.conf.in_channels or min(x.shape[2:]) < STRIDE:
            raise ValueError(f"SAM expects (B, {self.conf.in_channels}, H, W) with H, W >= "
                             f"{STRIDE}, got {tuple(x.shape)}")
        t = self.normalise(x)
        skips = []
        for i, layer in enumerate(self.backbone):
            t = layer(t)
            if i in (0, 2):  # 1/2 (w channels), 1/4 (2 w channels)
                skips.append(t)
        f = self.reduce(t)  # F: (B, d, h, w)
        f_window = self.lws(f) if self.lws is not None else f
        f_strip = self.aesp(f) if self.aesp is not None else f
        g = torch.cat([f_window, f_strip], dim=1)
        if self.fine is None:
            return self.head(g)
        g = self.head[:-1](g)  # (B, d, h, w) before the 1x1 of eq. 7
        for skip, up in ((skips[1], self.up4), (skips[0], self.up2)):
            if up is None:
                break
            g = F.interpolate(g, size=skip.shape[2:], mode="bilinear", align_corners=False)
            g = up(torch.cat([g, skip], dim=1))
        return self.fine(g)

    def probabilities(self, x: torch.Tensor) -> torch.Tensor:
        """sigmoid(logits) bilinearly upsampled to the input size: (B, K, H, W) in [0, 1]."""
        logits = self(x)
        up = F.interpolate(logits, scale_factor=self.conf.out_stride, mode="bilinear",
                           align_corners=False)
        return torch.sigmoid(up[:, :, : x.shape[2], : x.shape[3]])


def standardise(img: np.ndarray) -> np.ndarray:
    """float32 image (H, W) or (H, W, C) in [0, 1] -> per-image standardised
    0.5 + 0.25 (x - mean) / std (over all pixels and channels): SAM's input, computed on the
    whole image (training crops are cut from it afterwards)."""
    x = np.asarray(img, dtype=np.float32)
    return (0.5 + 0.25 * (x - x.mean()) / max(float(x.std()), 1e-3)).astype(np.float32)


def weighted_bce(logits: torch.Tensor, target: torch.Tensor, w: float = 0.7,
                 weight: torch.Tensor | None = None) -> torch.Tensor:
    """The SAM loss of Sec. III-D: -1/N sum [w y log r + (1 - w)(1 - y) log(1 - r)],
    r = sigmoid(logits), computed stably from the logits.

    Args:
        logits, target: same shape (B, K, h, w); target in [0, 1].
        w: weight of the positive term (0.7 in the paper).
        weight: optional per-pixel weights of the same shape (0 = ignored); N is then the
            sum of the weights.
    """
    if logits.shape != target.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} differ")
    log_r = F.logsigmoid(logits)
    log_1r = F.logsigmoid(-logits)
    per = -(w * target * log_r + (1.0 - w) * (1.0 - target) * log_1r)
    if weight is None:
        return per.mean()
    return (per * weight).sum() / weight.sum().clamp(min=1e-6)


def focal_bce(logits: torch.Tensor, target: torch.Tensor, w: float = 0.7,
              gamma: float = 2.0) -> torch.Tensor:
    """:func:`weighted_bce` with each cell's term scaled by |target - r|^gamma (focal loss
    for soft targets; gamma 0 = :func:`weighted_bce`): the many easy background cells count
    less than the hard ones (small people, warm clutter). Shapes (B, K, h, w)."""
    if logits.shape != target.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and target {tuple(target.shape)} differ")
    if gamma < 0:
        raise ValueError(f"gamma must be >= 0, got {gamma}")
    r = torch.sigmoid(logits)
    per = -(w * target * F.logsigmoid(logits) + (1.0 - w) * (1.0 - target) * F.logsigmoid(-logits))
    return (per * (target - r).abs().pow(gamma)).mean()


def object_regions(cells: np.ndarray, margin: float = 0.5, min_mass: float = 0.05
                   ) -> list[tuple[int, int, int, int, int]]:
    """Regions (k, y0, y1, x0, x1) (cell slices) of the labelled objects of float (K, h, w)
    cell targets: the bounding box of each 8-connected component of ``cells[k] > min_mass``,
    grown by ``margin`` x its size (at least one cell) on every side, clipped to the map."""
    from scipy import ndimage

    out = []
    kk, h, w = cells.shape
    for k in range(kk):
        comps, _ = ndimage.label(cells[k] > min_mass, structure=np.ones((3, 3), bool))
        for sl in ndimage.find_objects(comps):
            if sl is None:
                continue
            (y0, y1), (x0, x1) = (sl[0].start, sl[0].stop), (sl[1].start, sl[1].stop)
            gy = max(1, round(margin * (y1 - y0)))
            gx = max(1, round(margin * (x1 - x0)))
            out.append((k, max(0, y0 - gy), min(h, y1 + gy), max(0, x0 - gx), min(w, x1 + gx)))
    return out


def object_dice(logits: torch.Tensor, target: torch.Tensor,
                regions: list[list[tuple[int, int, int, int, int]]], eps: float = 1.0
                ) -> torch.Tensor:
    """Mean over labelled objects of the soft Dice loss 1 - (2 sum r y + eps) / (sum r +
    sum y + eps) inside each object's region (:func:`object_regions`; ``regions[b]`` for
    batch item b): every person counts the same whatever its size, and spill into the
    region around it (merging, too-big components) is penalised. Shapes (B, K, h, w);
    0 when there is no object."""
    if logits.shape != target.shape or len(regions) != logits.shape[0]:
        raise ValueError(f"logits {tuple(logits.shape)}, target {tuple(target.shape)} and "
                         f"{len(regions)} region lists do not agree")
    r = torch.sigmoid(logits)
    losses = []
    for b, regs in enumerate(regions):
        for k, y0, y1, x0, x1 in regs:
            rr, yy = r[b, k, y0:y1, x0:x1], target[b, k, y0:y1, x0:x1]
            losses.append(1.0 - (2.0 * (rr * yy).sum() + eps) / (rr.sum() + yy.sum() + eps))
    if not losses:
        return logits.sum() * 0.0
    return torch.stack(losses).mean()


def save_sam(model: SAM, path: str | Path, meta: dict[str, Any] | None = None) -> None:
    """Write a checkpoint :func:`load_sam` reads (state dict, config, ``meta``)."""
    save_checkpoint(model, model.conf, path, CHECKPOINT_FORMAT, meta)


def _build(conf: dict[str, Any]) -> SAM:
    conf = dict(conf)
    conf["classes"] = tuple(conf.get("classes", ("person",)))
    return SAM(SamConfig(**conf))


def load_sam(path: str | Path) -> SAM:
    """A :class:`SAM` in eval mode from a ``pipelines/train_sam.py`` checkpoint
    (``weights_only=True``, ``strict=True``).

    Raises:
        FileNotFoundError: ``path`` does not exist; ValueError: not a SAM checkpoint.
    """
    return load_checkpoint(path, CHECKPOINT_FORMAT, _build, "SAM",
                           "pipelines/train_sam.py")
