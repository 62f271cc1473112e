"""Named configurations (presets), like hloc's ``confs``: plain nested dicts that
:func:`sadnet_sfm.config.from_dict` turns into the options of a command.

    from sadnet_sfm.confs import reconstruct_conf, register_conf
    conf = reconstruct_conf("sift", {"mapper": "global"})    # ReconstructConfig
    rconf = register_conf("paper")                            # RegisterConfig

``sadnet-sfm reconstruct --preset NAME [--config FILE.json]`` does the same on the
command line; options given as flags override the file, which overrides the preset.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

#: ``reconstruct`` presets (ReconstructConfig)
RECONSTRUCT: dict[str, dict[str, Any]] = {
    # the default: HDM in canonical frames + pair frames, incremental mapping, model check
    "hdm": {},
    # views matched as they are (no canonical / pair frames): only for sets taken upright
    "hdm-upright": {"features": {"orientation": "upright"}},
    # HDM matches, GLOMAP's global mapper
    "hdm-global": {"mapper": "global"},
    # classical: OpenCV SIFT inside the masks, RootSIFT, mutual NN + ratio
    "sift": {"matcher": "sift"},
}

#: ``register`` presets (RegisterConfig)
REGISTER: dict[str, dict[str, Any]] = {
    # the default: two-stage HDM, fine level, dense stage, TPS chosen by UBRE
    "irvis": {},
    # the paper's own path (Sec. III-B / IV): one HDM pass with its sub-cell fine level (the
    # coarse-to-fine of MatchFormer), RANSAC, an exact TPS through the inliers (eq. 24 with
    # lambda = 0); no guided, dense or rescale stage
    "paper": {"guided": {"enabled": False}, "dense": {"stride": 0},
              "rescale_tol": 0.0, "transform": "tps", "tps_reg": 0.0},
}


def merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``override``, nested dicts merged key by key (new dict)."""
    out = copy.deepcopy(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def preset_values(kind: str, name: str) -> dict[str, Any]:
    """The options of preset ``name`` of ``kind`` ("reconstruct" or "register")."""
    table = {"reconstruct": RECONSTRUCT, "register": REGISTER}[kind]
    if name not in table:
        raise ValueError(f"unknown {kind} preset {name!r}; presets: {sorted(table)}")
    return copy.deepcopy(table[name])


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Options from a JSON file (as ``config.json`` of a run holds them)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        values = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"config file {path} is not valid JSON ({exc}); write the options "
                         "as a JSON object, e.g. the config.json of an earlier run") from exc
    if not isinstance(values, dict):
        raise ValueError(f"config file {path} must hold a JSON object of options")
    return values


def reconstruct_conf(name: str = "hdm", override: dict[str, Any] | None = None) -> Any:
    """:class:`~sadnet_sfm.sfm.config.ReconstructConfig` of preset ``name`` with
    ``override`` merged in."""
    from sadnet_sfm.sfm.config import nest_legacy_options, reconstruct_config_from_dict

    return reconstruct_config_from_dict(merge(preset_values("reconstruct", name),
                                              nest_legacy_options(override or {})))


def register_conf(name: str = "irvis", override: dict[str, Any] | None = None) -> Any:
    """:class:`~sadnet_sfm.registration.pipeline.RegisterConfig` of preset ``name`` with
    ``override`` merged in."""
    from sadnet_sfm.config import from_dict
    from sadnet_sfm.registration.pipeline import RegisterConfig

    return from_dict(RegisterConfig, merge(preset_values("register", name), override or {}))
