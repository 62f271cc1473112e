"""Checkpoints and the training loop of the project's own learned modules.

A checkpoint is a ``torch.save`` dict ``{"format", "config", "state_dict", "meta"}``;
``format`` names the module and version, ``config`` is the module's dataclass as a dict.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = ["save_checkpoint", "load_checkpoint", "fit"]


def save_checkpoint(model: nn.Module, conf: Any, path: str | Path, fmt: str,
                    meta: dict[str, Any] | None = None) -> None:
    """Write ``model``'s weights, its config dataclass ``conf`` and ``meta`` to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": fmt, "config": asdict(conf), "state_dict": model.state_dict(),
                "meta": dict(meta or {})}, path)


def load_checkpoint(path: str | Path, fmt: str, build: Any, what: str, trainer: str,
                    foreign_hint: str = "") -> nn.Module:
    """The module ``build(config dict)`` with the weights of ``path``, in eval mode.

    Args:
        fmt: the expected ``format``; what: the module's name for messages; trainer: the
            pipeline that writes such checkpoints; foreign_hint: appended when the file is
            a torch checkpoint of another kind.

    Raises:
        FileNotFoundError: ``path`` does not exist; ValueError: not such a checkpoint, or
        weights that do not fit (each message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} weights {path} do not exist; train them with "
                                f"`python {trainer} --out PATH` or pass another path")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling error: say which file
        raise ValueError(f"{path} is not a readable torch checkpoint ({exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != fmt:
        raise ValueError(f"{path} is not a checkpoint of the {what} written by {trainer} "
                         f"(format {fmt!r})" + foreign_hint)
    model = build(ckpt["config"])
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise ValueError(f"{path}: weights do not fit {what}{ckpt['config']} ({exc})") from exc
    return model.eval()


def fit(model: nn.Module, batch_loss: Any, steps: int, lr: float, log_every: int = 100
        ) -> dict[str, float]:
    """Adam with cosine decay for ``steps`` steps of ``batch_loss(step) -> loss tensor``;
    prints the mean loss every ``log_every`` steps. Returns ``final_loss`` (mean of the last
    ``log_every``) and ``seconds``."""
    import time

    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    start, history = time.perf_counter(), []
    model.train()
    for step in range(1, steps + 1):
        loss = batch_loss(step)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history.append(float(loss.detach()))
        if step % log_every == 0 or step == steps:
            recent = history[-log_every:]
            print(f"step {step}/{steps}: loss {sum(recent) / len(recent):.4f} "
                  f"({time.perf_counter() - start:.0f} s)", flush=True)
    recent = history[-log_every:]
    return {"final_loss": sum(recent) / len(recent), "seconds": time.perf_counter() - start}
