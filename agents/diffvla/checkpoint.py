"""Checkpoints of DiffVLA and the ego-status MLP: one torch file of plain tensors and values, loaded with
`torch.load(weights_only=True)` and checked before any weight is used, so that a missing, truncated or
mismatched file is a clear error, never a silent partial load.

torch is imported inside the functions: the CLI imports this module for its error type alone.

Layout: {"format", "kind", "config", "state_dict", "extra", "metadata"}; `extra` holds what the model is
built from besides its config (the trajectory anchors, the normaliser, the prompt vocabulary).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

FORMAT = "simdrive-checkpoint/1"
WEIGHTS_DIR = Path(__file__).with_name("weights")  # the shipped checkpoints (package data)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used as asked; the message names the file and what is wrong."""


def shipped(kind: str) -> Path:
    return WEIGHTS_DIR / f"{kind}.pt"


def array_digest(array) -> str:
    """A short content hash of an array (the anchors' identity in metadata and checks)."""
    data = np.ascontiguousarray(np.asarray(array, dtype=np.float32))
    return hashlib.sha256(data.tobytes() + str(data.shape).encode()).hexdigest()[:16]


def save(path, kind: str, config: dict, model, extra: dict, metadata: dict) -> Path:
    """Write atomically (a temporary file renamed), with the metadata also beside it as JSON for people."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    config, metadata = _plain_json(config), _plain_json(metadata)  # weights_only loads plain values only
    payload = {
        "format": FORMAT, "kind": kind, "config": config,
        "state_dict": {name: tensor.detach().cpu().clone() for name, tensor in model.state_dict().items()},
        "extra": extra, "metadata": metadata,
    }
    partial = path.with_suffix(path.suffix + ".partial")
    torch.save(payload, partial)
    partial.replace(path)
    path.with_suffix(".json").write_text(json.dumps({"kind": kind, "config": config, **metadata}, indent=2,
                                                    sort_keys=True) + "\n")
    return path


def read(path, kind: str) -> dict:
    """The checked payload of a checkpoint of `kind` (weights not yet loaded into a model)."""
    import torch

    path = Path(path)
    if not path.is_file():
        hint = " (the shipped one is rebuilt by `make train`)" if path.parent == WEIGHTS_DIR else ""
        raise CheckpointError(f"{path}: checkpoint not found{hint}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated zip, foreign pickle, ...
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated or corrupt?): {error}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(f"{path}: field 'format' is {found!r}, expected {FORMAT!r}")
    if payload.get("kind") != kind:
        raise CheckpointError(f"{path}: field 'kind' is {payload.get('kind')!r}, expected {kind!r}")
    for field in ("config", "state_dict", "extra", "metadata"):
        if not isinstance(payload.get(field), dict):
            raise CheckpointError(f"{path}: field {field!r} is missing")
    return payload


def check_config(path, stored: dict, expected: dict, ignore: tuple[str, ...] = ()) -> None:
    """The architecture a caller asks for must be the one stored (inference switches may differ: `ignore`)."""
    differing = sorted(key for key in set(stored) | set(expected)
                       if key not in ignore and _plain(stored.get(key)) != _plain(expected.get(key)))
    if differing:
        detail = ", ".join(f"{key}: checkpoint {stored.get(key)!r} vs asked {expected.get(key)!r}" for key in differing)
        raise CheckpointError(f"{path}: field 'config' does not match: {detail}")


def _plain_json(value: dict) -> dict:
    return json.loads(json.dumps(value, default=_json_default))


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _plain(value):
    return list(value) if isinstance(value, tuple) else value


def load_into(path, model, state_dict: dict) -> None:
    """Strict load: every parameter present with its shape, nothing extra."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    wrong = sorted(name for name in set(own) & set(state_dict) if own[name].shape != state_dict[name].shape)
    if missing or unexpected or wrong:
        parts = []
        if missing:
            parts.append(f"missing {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected {', '.join(unexpected[:5])}{' ...' if len(unexpected) > 5 else ''}")
        if wrong:
            parts.append("shape mismatch " + ", ".join(
                f"{name} {tuple(state_dict[name].shape)} vs model {tuple(own[name].shape)}" for name in wrong[:5]))
        raise CheckpointError(f"{path}: field 'state_dict' does not fit the model: {'; '.join(parts)}")
    model.load_state_dict(state_dict, strict=True)
