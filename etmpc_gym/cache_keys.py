"""Content keys of the on-disk cache: canonical JSON of what an entry depends on, and its sha256.

`content_key(...)` is the sha256 of the canonical JSON of everything an entry depends on (arrays as lists,
mapping keys sorted, bytes by their own sha256, floats exact). `model_content(model)` lists the whole
content of a `pin.Model` (every inertia, placement, limit, the gravity), so that two URDFs with the same
file name but one different mass never share an entry. The entries themselves live in `etmpc_gym.cache`.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["canonical", "content_key", "model_content"]


def canonical(value: Any) -> Any:
    """`value` as plain JSON types: arrays and tuples to lists, numpy scalars to Python, keys to strings.

    Bytes become `{"sha256": ...}` of their content. Floats keep their exact value (`repr` in JSON);
    `nan` and `inf` become strings, so that the canonical JSON is valid JSON.

    Raises:
        ValueError: A value that is not JSON-like (numbers, strings, bytes, arrays, mappings, paths).
    """
    if isinstance(value, Mapping):
        return {str(k): canonical(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        return canonical(value.tolist())
    if isinstance(value, list | tuple):
        return [canonical(v) for v in value]
    if isinstance(value, np.generic):
        return canonical(value.item())
    if isinstance(value, bytes | bytearray | memoryview):
        return {"sha256": hashlib.sha256(bytes(value)).hexdigest()}
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    raise ValueError(
        f"cache key values must be JSON-like (numbers, strings, bytes, arrays, dicts), got {type(value)}"
    )


def content_key(*parts: Any) -> str:
    """sha256 (hex) of the canonical JSON of `parts` (order of mapping keys does not matter)."""
    text = json.dumps(canonical(list(parts)), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def model_content(model: Any) -> dict[str, Any]:
    """Everything a `pin.Model` holds that its dynamics depend on, as JSON-like data.

    Joint names and types, the kinematic tree, every joint placement (4x4), every body inertia (mass,
    centre of mass, rotational inertia), position, velocity and effort limits, friction, damping,
    armature, rotor inertia and gear ratios, and the gravity vector.
    """
    joints = []
    for j in range(model.njoints):
        inertia = model.inertias[j]
        joints.append(
            {
                "name": model.names[j],
                "type": model.joints[j].shortname(),
                "parent": int(model.parents[j]),
                "placement": np.asarray(model.jointPlacements[j].homogeneous).tolist(),
                "mass": float(inertia.mass),
                "lever": np.asarray(inertia.lever).tolist(),
                "inertia": np.asarray(inertia.inertia).tolist(),
            }
        )
    vectors = {}
    for name in (
        "lowerPositionLimit",
        "upperPositionLimit",
        "velocityLimit",
        "effortLimit",
        "friction",
        "damping",
        "armature",
        "rotorInertia",
        "rotorGearRatio",
    ):
        if hasattr(model, name):
            vectors[name] = np.asarray(getattr(model, name)).tolist()
    return {
        "nq": int(model.nq),
        "nv": int(model.nv),
        "joints": joints,
        "gravity": np.asarray(model.gravity.linear).tolist(),
        **vectors,
    }
