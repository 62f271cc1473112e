"""Dense-descriptor interface and registry (the "deep feature" F^{1/8} of eq. 12).

A dense descriptor samples one L2-normalised descriptor per keypoint of a grey image.
Backends register themselves by name with :func:`register_descriptor` and are built with
:func:`get_descriptor`; every module of this package is a candidate backend and is imported
on the first look-up, so a learned backbone plugs in by adding one module.
"""

from __future__ import annotations

import importlib
import pkgutil
from collections.abc import Callable
from typing import Protocol, TypeVar, runtime_checkable

import numpy as np

__all__ = ["DenseDescriptor", "register_descriptor", "get_descriptor", "list_descriptors"]


@runtime_checkable
class DenseDescriptor(Protocol):
    """Per-keypoint descriptor of a grey image.

    Attributes:
        name: registry name of the backend.
        dim: descriptor length D.
    """

    name: str
    dim: int

    def __call__(self, image: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
        """Describe ``keypoints`` of ``image``.

        Args:
            image: float32 (H, W) grey image in [0, 1].
            keypoints: float32 (N, 2) (x, y), pixel centres at integers.

        Returns:
            float32 (N, D) descriptors with L2-normalised rows (row i belongs to keypoint i).
        """
        ...


_T = TypeVar("_T")
_REGISTRY: dict[str, Callable[..., DenseDescriptor]] = {}


def _load_builtins() -> None:
    """Import every backend module of ``sadnet_sfm.features`` so that it registers itself.

    Backends are plain modules of the package that apply :func:`register_descriptor`; a
    module that fails to import raises (no silent skip).
    """
    import sadnet_sfm.features as package

    for info in pkgutil.iter_modules(package.__path__):
        if info.name != "base" and not info.name.startswith("_"):
            importlib.import_module(f"{package.__name__}.{info.name}")


def register_descriptor(name: str) -> Callable[[_T], _T]:
    """Class/factory decorator that registers a dense-descriptor backend under ``name``.

    Args:
        name: registry key (lower case, unique).

    Returns:
        The decorator; it returns the decorated factory unchanged.

    Raises:
        ValueError: if ``name`` is already registered by a different factory.
    """

    def decorator(factory: _T) -> _T:
        old = _REGISTRY.get(name)
        if old is not None and getattr(old, "__qualname__", None) != getattr(
            factory, "__qualname__", None
        ):
            raise ValueError(f"dense descriptor {name!r} is already registered by {old!r}")
        _REGISTRY[name] = factory  # type: ignore[assignment]
        return factory

    return decorator


def list_descriptors() -> list[str]:
    """Sorted names of the registered dense-descriptor backends."""
    _load_builtins()
    return sorted(_REGISTRY)


def get_descriptor(name: str, **options: object) -> DenseDescriptor:
    """Build the registered backend ``name`` with keyword ``options``.

    Args:
        name: registry name, e.g. ``"rootsift"``.
        **options: forwarded to the backend's constructor.

    Returns:
        The dense descriptor.

    Raises:
        ValueError: unknown ``name`` (the message lists the registered names).
    """
    _load_builtins()
    if name not in _REGISTRY:
        raise ValueError(
            f"unknown dense descriptor {name!r}; registered descriptors: {sorted(_REGISTRY)}"
        )
    return _REGISTRY[name](**options)
