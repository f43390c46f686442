"""Start-up checks of a composed config against its dataclass schema (shared by the apps).

OmegaConf's structured configs refuse wrong types, but not a key added with ``+`` that no
field reads, nor NaN/inf in a float field (a NaN passes every ``x < 0`` range check). Plain
dataclass walks; no Hydra or OmegaConf import (``node`` only needs ``keys()`` and ``[key]``).
"""

from __future__ import annotations

import dataclasses
import math


def unknown_keys(node, obj, where: str = "") -> list[str]:
    """Dotted keys of the OmegaConf ``node`` that are no field of its dataclass ``obj``."""
    names = {f.name for f in dataclasses.fields(obj)}
    out = []
    for key in node.keys():
        if key not in names:
            out.append(f"{where}{key}")
        elif dataclasses.is_dataclass(getattr(obj, key)):
            out += unknown_keys(node[key], getattr(obj, key), f"{where}{key}.")
    return out


def check_finite(obj, where: str = "") -> None:
    """Refuse NaN and ±inf in every float field (and float list) of a config dataclass: the
    frozen configs' range checks compare, and a NaN passes every ``x < 0`` test."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            check_finite(value, f"{where}{f.name}.")
            continue
        values = value if isinstance(value, list | tuple) else [value]
        if any(isinstance(v, float) and not math.isfinite(v) for v in values):
            raise ValueError(f"{where}{f.name}={value}: must be a finite number")
