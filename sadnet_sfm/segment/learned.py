"""Masks from the learned SAM network (``sadnet_sfm.models.sam``, paper Sec. III-A).

- :func:`segment_sam`: a trained SAM (``pipelines/train_sam.py``) run on each image alone.
- :func:`segment_from_examples`: on-demand selection: a SAM network fitted (from a fixed
  seed, no pretrained weights exist) to the 1-3 masks the user drew, with augmentation
  (random crops, scale, flip, small rotation, brightness / contrast / colour), at a reduced
  working resolution, then run on every view; the 1/8 prediction is upsampled bilinearly
  and optionally refined with GrabCut.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from sadnet_sfm.models.sam import (
    DECISION_THRESHOLD,
    SAM,
    SamConfig,
    load_sam,
    standardise,
    weighted_bce,
)

logger = logging.getLogger("sadnet_sfm")

__all__ = ["ExamplesConfig", "segment_sam", "segment_from_examples", "sam_probabilities",
           "sam_masks", "drop_small", "image_tensor"]


def _check_image(name: str, img: np.ndarray) -> None:
    if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or not (
            img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        got = (getattr(img, "dtype", type(img)), getattr(img, "shape", None))
        raise ValueError(f"image {name!r}: expected uint8 (H, W) grey or (H, W, 3) RGB, "
                         f"got {got}")


def image_tensor(img: np.ndarray, in_channels: int) -> torch.Tensor:
    """uint8 (H, W) or (H, W, 3) RGB -> standardised float (1, in_channels, H, W)
    (:func:`sadnet_sfm.models.sam.standardise`)."""
    if in_channels == 1:
        grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        arr = grey[None]
    else:
        rgb = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)
        arr = np.ascontiguousarray(rgb.transpose(2, 0, 1))
    return torch.from_numpy(standardise(arr.astype(np.float32) / 255.0))[None]


@torch.no_grad()
def sam_probabilities(model: SAM, img: np.ndarray, device: str = "cpu",
                      max_side: int | None = None) -> np.ndarray:
    """float32 (K, H, W) sROI probabilities of ``model`` on one image (uint8 grey / RGB),
    computed at a longest side of ``max_side`` px (default: the image resized by
    ``model.conf.input_scale``) and resized back."""
    h, w = img.shape[:2]
    work = img
    s = (max_side / max(h, w) if max_side is not None
         else float(model.conf.input_scale))
    if s != 1.0:
        work = cv2.resize(img, (max(8, round(w * s)), max(8, round(h * s))),
                          interpolation=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    model.eval()
    x = image_tensor(work, model.conf.in_channels).to(device)
    prob = model.probabilities(x)[0].float().cpu().numpy()
    if prob.shape[1:] != (h, w):
        prob = np.stack([cv2.resize(p, (w, h), interpolation=cv2.INTER_LINEAR) for p in prob])
    return prob


def drop_small(mask: np.ndarray, min_area: int) -> np.ndarray:
    """bool (H, W) ``mask`` without its 8-connected components under ``min_area`` pixels."""
    if min_area <= 0 or not mask.any():
        return mask
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area
    keep[0] = False
    return keep[lab]


def sam_masks(model: SAM, img: np.ndarray, device: str = "cpu",
              threshold: float | None = None) -> np.ndarray:
    """bool (K, H, W) masks of ``model`` on one image: probabilities
    (:func:`sam_probabilities`) above ``threshold`` (default ``model.conf.threshold``),
    components under ``model.conf.min_area`` pixels dropped."""
    conf = model.conf
    t = conf.threshold if threshold is None else threshold
    prob = sam_probabilities(model, img, device)
    return np.stack([drop_small(p > t, conf.min_area) for p in prob])


def segment_sam(images: Mapping[str, np.ndarray], weights: str | Path,
                classes: Sequence[str] | None = None, device: str = "cpu",
                threshold: float | None = None) -> dict[str, np.ndarray]:
    """Masks of a trained SAM, each image predicted alone.

    Args:
        images: name -> uint8 (H, W, 3) RGB or (H, W) grey.
        weights: checkpoint of ``pipelines/train_sam.py``.
        classes: union of these classes' maps (None = every class the weights know).
        device: torch device.
        threshold: threshold of the sROI probability R (None: the one of the weights).

    Returns:
        name -> bool (H, W) mask.

    Raises:
        FileNotFoundError / ValueError: missing or foreign weights, a class the weights do
        not know, a bad image.
    """
    model = load_sam(weights).to(device)
    known = model.conf.classes
    wanted = tuple(known if classes is None else classes)
    bad = [c for c in wanted if c not in known]
    if bad:
        raise ValueError(f"SAM weights {weights} know the classes {list(known)}, not {bad}")
    idx = [known.index(c) for c in wanted]
    out = {}
    for name, img in images.items():
        _check_image(name, img)
        out[name] = sam_masks(model, img, device, threshold)[idx].any(axis=0)
    return out


@dataclass(frozen=True)
class ExamplesConfig:
    """Options of :func:`segment_from_examples`.

    Attributes:
        max_side: working resolution (longest side, px) of training and prediction.
        crop: side of the training crops (working px).
        steps, batch, lr: Adam with cosine decay (``models.checkpoint.fit``).
        w: positive weight of the weighted BCE (paper: 0.7).
        grabcut: refine each upsampled mask with GrabCut (at ``grabcut_side`` px) inside a
            band of ``band`` working px around its boundary.
        threads: torch threads while fitting (None = leave torch's setting).
    """

    max_side: int = 256
    crop: int = 128
    steps: int = 300
    batch: int = 8
    lr: float = 3e-3
    w: float = 0.7
    grabcut: bool = True
    grabcut_side: int = 512
    band: int = 6
    threads: int | None = None

    def __post_init__(self) -> None:
        if self.max_side < 32 or self.steps < 1 or self.batch < 1 or self.band < 1:
            raise ValueError("ExamplesConfig: max_side >= 32, steps, batch, band >= 1")


def _resize_to(img: np.ndarray, side: int, interp: int) -> np.ndarray:
    h, w = img.shape[:2]
    s = side / max(h, w)
    return cv2.resize(img, (max(8, round(w * s)), max(8, round(h * s))), interpolation=interp)


def _augment(img: np.ndarray, mask: np.ndarray, crop: int, rng: np.random.Generator
             ) -> tuple[np.ndarray, np.ndarray]:
    """A ``crop`` x ``crop`` window of the standardised float image (H, W, 3) around a random
    point (half of the time on the object) under a random similarity (scale 0.6-1.5,
    rotation +-20 deg), flip, contrast / brightness / colour jitter; float32 (3, crop, crop)
    and float32 (crop, crop). Crops (not whole frames) keep the network from learning where
    the object sits in the example frames."""
    ih, iw = img.shape[:2]
    pos = np.argwhere(mask > 0.5)
    if len(pos) and rng.random() < 0.5:
        cy, cx = pos[rng.integers(len(pos))]
    else:
        cy, cx = rng.uniform(0, ih), rng.uniform(0, iw)
    m = cv2.getRotationMatrix2D((float(cx), float(cy)), rng.uniform(-20, 20),
                                rng.uniform(0.6, 1.5))
    m[:, 2] += np.array([crop / 2 - cx, crop / 2 - cy])
    out = cv2.warpAffine(img, m, (crop, crop), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT)
    lab = cv2.warpAffine(mask.astype(np.float32), m, (crop, crop), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT)
    if rng.random() < 0.5:
        out, lab = out[:, ::-1], lab[:, ::-1]
    x = (out - 0.5) * rng.uniform(0.75, 1.33) + 0.5 + rng.uniform(-0.1, 0.1)
    x = (x - 0.5) * rng.uniform(0.9, 1.1, 3) + 0.5  # colour balance
    return (np.ascontiguousarray(x.transpose(2, 0, 1), np.float32),
            np.ascontiguousarray(lab, np.float32))


def _grabcut_refine(rgb: np.ndarray, prob: np.ndarray, band: int, threshold: float
                    ) -> np.ndarray:
    """GrabCut with the thresholded map as prior: sure object / background beyond ``band``
    px from its boundary, probable in between. bool (H, W)."""
    fg = prob > threshold
    if not fg.any() or fg.all():
        return fg
    k = np.ones((2 * band + 1, 2 * band + 1), np.uint8)
    inner = cv2.erode(fg.astype(np.uint8), k) > 0
    outer = cv2.dilate(fg.astype(np.uint8), k) > 0
    gc = np.full(fg.shape, cv2.GC_BGD, np.uint8)
    gc[outer] = cv2.GC_PR_BGD
    gc[fg] = cv2.GC_PR_FGD
    gc[inner] = cv2.GC_FGD
    if not inner.any() or (gc == cv2.GC_BGD).sum() == 0:
        return fg
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), gc, None, bgd, fgd, 3,
                    cv2.GC_INIT_WITH_MASK)
    except cv2.error as exc:
        logger.warning("GrabCut refinement failed (%s); keeping the network's mask", exc)
        return fg
    return (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)


def _training_set(images: Mapping[str, np.ndarray], examples: Mapping[str, np.ndarray],
                  conf: ExamplesConfig
                  ) -> tuple[dict[str, np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """(every image as RGB at ``conf.max_side``, the examples as (standardised float image,
    float32 mask) at that size); checks the images and the masks."""
    for name, img in images.items():
        _check_image(name, img)
    rgb_work: dict[str, np.ndarray] = {}
    for name, img in images.items():
        rgb = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)
        rgb_work[name] = _resize_to(rgb, conf.max_side, cv2.INTER_AREA)
    train = []
    for name, mask in examples.items():
        mask = np.asarray(mask).astype(bool)
        if not mask.any() or mask.all():
            raise ValueError(f"example mask of {name!r} is {'empty' if not mask.any() else 'full'}")
        work = rgb_work[name]
        m = cv2.resize(mask.astype(np.uint8), (work.shape[1], work.shape[0]),
                       interpolation=cv2.INTER_NEAREST).astype(np.float32)
        train.append((standardise(work.astype(np.float32) / 255.0), m))
    return rgb_work, train


def _predict(model: SAM, img: np.ndarray, work: np.ndarray, conf: ExamplesConfig
             ) -> np.ndarray:
    """bool (H, W) mask of one image (``work``: it at ``conf.max_side``), GrabCut-refined
    when ``conf.grabcut``."""
    prob = sam_probabilities(model, work)[0]
    h, w = img.shape[:2]
    if conf.grabcut:
        gside = min(conf.grabcut_side, max(h, w))
        g_rgb = _resize_to(work if gside == conf.max_side else
                           (img if img.ndim == 3 else np.repeat(img[..., None], 3, 2)),
                           gside, cv2.INTER_AREA)
        g_prob = cv2.resize(prob, (g_rgb.shape[1], g_rgb.shape[0]),
                            interpolation=cv2.INTER_LINEAR)
        band = max(1, round(conf.band * gside / conf.max_side))
        soft = _grabcut_refine(g_rgb, g_prob, band, DECISION_THRESHOLD).astype(np.float32)
    else:
        soft = (prob > DECISION_THRESHOLD).astype(np.float32)
    return cv2.resize(soft, (w, h), interpolation=cv2.INTER_LINEAR) > 0.5


def segment_from_examples(images: Mapping[str, np.ndarray], examples: Mapping[str, np.ndarray],
                          seed: int = 0, conf: ExamplesConfig = ExamplesConfig()
                          ) -> dict[str, np.ndarray]:
    """On-demand selection: fit SAM to the example masks, predict every view.

    Args:
        images: name -> uint8 (H, W, 3) RGB or (H, W) grey, every view of the capture.
        examples: name -> bool (H, W) mask the user gave, for 1-3 of ``images`` (any size:
            resized nearest to its image).
        seed: torch / numpy seed (the result is deterministic on one machine).
        conf: options.

    Returns:
        name -> bool (H, W) mask for every image (examples included: predicted too).

    Raises:
        ValueError: no examples, an example naming no image, an empty / full example mask,
        a bad image.
    """
    from sadnet_sfm.models.checkpoint import fit

    if not examples:
        raise ValueError("segment_from_examples needs at least one example mask")
    missing = sorted(set(examples) - set(images))
    if missing:
        raise ValueError(f"example masks {missing} name no image (images: "
                         f"{sorted(images)[:5]}{' ...' if len(images) > 5 else ''})")
    rgb_work, train = _training_set(images, examples, conf)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    old_threads = torch.get_num_threads()
    if conf.threads is not None:
        torch.set_num_threads(conf.threads)
    model = SAM(SamConfig(in_channels=3, classes=("object",)))
    crop = max(32, min(conf.crop, *train[0][0].shape[:2]) // 8 * 8)

    def batch_loss(step: int) -> torch.Tensor:
        xs, ys = [], []
        for _ in range(conf.batch):
            img, lab = train[rng.integers(len(train))]
            x, y = _augment(img, lab, crop, rng)
            xs.append(x)
            ys.append(y)
        x = torch.from_numpy(np.stack(xs))
        y = F.avg_pool2d(torch.from_numpy(np.stack(ys))[:, None], 8)
        return weighted_bce(model(x), y, conf.w)

    t0 = time.perf_counter()
    try:
        stats = fit(model, batch_loss, conf.steps, conf.lr, log_every=max(conf.steps, 1))
        logger.info("examples: SAM fitted on %d views in %.0f s (loss %.4f)", len(train),
                    stats["seconds"], stats["final_loss"])
        out = {name: _predict(model, img, rgb_work[name], conf)
               for name, img in images.items()}
        logger.info("examples: %d views predicted in %.0f s", len(out), time.perf_counter() - t0)
        return out
    finally:
        torch.set_num_threads(old_threads)
