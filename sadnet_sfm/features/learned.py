"""Dense-descriptor backend ``"learned_xmodal"``: the learned cross-modal descriptor of
``sadnet_sfm.models.xdesc`` (weights from ``pipelines/train_xdesc.py``; none ship).

``get_descriptor("learned_xmodal", weights=PATH)``; torch is imported only when one is built.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sadnet_sfm.features.base import register_descriptor


@register_descriptor("learned_xmodal")
class LearnedCrossModal:
    """Per-keypoint descriptors from a trained :class:`sadnet_sfm.models.xdesc.XDesc`.

    Args:
        weights: checkpoint of ``pipelines/train_xdesc.py`` (required).
    """

    name = "learned_xmodal"

    def __init__(self, weights: str | Path | None = None) -> None:
        if weights is None:
            raise ValueError("the 'learned_xmodal' descriptor needs weights: train them with "
                             "`python pipelines/train_xdesc.py --out W` and pass weights=W")
        from sadnet_sfm.models.xdesc import load_xdesc

        self.weights = Path(weights)
        self.model = load_xdesc(self.weights)
        self.dim = self.model.conf.dim

    def __repr__(self) -> str:
        return f"LearnedCrossModal(weights={str(self.weights)!r})"

    def __call__(self, image: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        import torch

        img = np.asarray(image, dtype=np.float32)
        if img.ndim != 2:
            raise ValueError(f"{self.name} expects a grey (H, W) image, got shape {img.shape}")
        kps = np.asarray(keypoints, dtype=np.float32).reshape(-1, 2)
        if len(kps) == 0:
            return np.zeros((0, self.dim), np.float32)
        with torch.inference_mode():
            desc = self.model(torch.from_numpy(np.ascontiguousarray(img))[None, None])
            out = self.model.sample(desc, torch.from_numpy(kps)[None], img.shape)[0]
        return out.numpy().astype(np.float32)
