"""Small shared helpers."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import TypeVar

import torch
from threadpoolctl import threadpool_limits
from tqdm import tqdm

T = TypeVar("T")
R = TypeVar("R")


@contextmanager
def torch_threads(num: int) -> Iterator[None]:
    """Temporarily set torch's intra-op thread count."""
    old = torch.get_num_threads()
    torch.set_num_threads(max(1, num))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def parallel_map(fn: Callable[[T], R], items: Iterable[T], num_workers: int | None = None,
                 desc: str | None = None, unit: str = "pair",
                 on_result: Callable[[T, R], None] | None = None) -> list[R]:
    """``[fn(x) for x in items]`` on ``num_workers`` threads (torch, OpenCV and numpy's
    large ops release the GIL), each torch op single-threaded; results in input order, with
    a progress bar when ``desc`` is given; ``on_result(x, fn(x))`` is called on the calling
    thread as each result arrives (in input order)."""
    items = list(items)
    workers = max(1, num_workers or os.cpu_count() or 1)
    bar = tqdm(total=len(items), desc=desc, unit=unit, disable=desc is None)
    out: list[R] = []
    # one BLAS / torch thread per worker: the workers are the parallelism
    with torch_threads(1), threadpool_limits(1, user_api="blas"):
        if workers == 1:
            for x in items:
                out.append(fn(x))
                if on_result is not None:
                    on_result(x, out[-1])
                bar.update()
        else:
            with ThreadPoolExecutor(workers) as pool:
                for x, r in zip(items, pool.map(fn, items), strict=True):
                    out.append(r)
                    if on_result is not None:
                        on_result(x, r)
                    bar.update()
    bar.close()
    return out
