"""The learned fuser: the paper's IFM (``sadnet_sfm.models.ifm``) behind the ``Fuser`` registry.

``get_fuser("ifm", weights=PATH)`` loads a checkpoint written by ``pipelines/train_ifm.py``.
No weights ship with the package: the Laplacian-pyramid fuser stays the default, and
``pipelines/bench_fusion.py`` compares the two (BENCHMARKS.md). torch is imported only when
an IFM fuser is built.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sadnet_sfm.fusion.classical import _check_pair, register_fuser

__all__ = ["IFMFuser"]


@register_fuser("ifm")
class IFMFuser:
    """IFM fusion of a grey infrared and visible image (float32 (H, W) in [0, 1]).

    Args:
        weights: an IFM checkpoint of ``pipelines/train_ifm.py`` (required: none ship).
        num_threads: torch threads for the forward pass (None: torch's default).

    Raises:
        ValueError: no ``weights`` given; FileNotFoundError / ValueError from
        :func:`sadnet_sfm.models.ifm.load_ifm` for a missing or foreign file.
    """

    name = "ifm"

    def __init__(self, weights: str | Path | None = None, num_threads: int | None = None
                 ) -> None:
        if weights is None:
            raise ValueError("the 'ifm' fuser needs weights: train them with `python "
                             "pipelines/train_ifm.py --out W` and pass W (register: "
                             "--ifm-weights W); the weight-free default is 'laplacian'")
        from sadnet_sfm.models.ifm import load_ifm

        self.weights = Path(weights)
        self.model = load_ifm(self.weights)
        self.num_threads = num_threads

    def __call__(self, ir: np.ndarray, vis: np.ndarray) -> np.ndarray:
        import torch

        ir, vis = _check_pair(ir, vis)
        previous = torch.get_num_threads()
        if self.num_threads:
            torch.set_num_threads(self.num_threads)
        try:
            with torch.inference_mode():
                out = self.model.fuse(torch.from_numpy(np.ascontiguousarray(ir))[None, None],
                                      torch.from_numpy(np.ascontiguousarray(vis))[None, None])
        finally:
            torch.set_num_threads(previous)
        return np.clip(out[0, 0].numpy(), 0.0, 1.0).astype(np.float32)
