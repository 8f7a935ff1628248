"""Weight files of the learned policies: one format rule and one set of checks for every model.

A weight file is ``torch.save({"format": ..., "meta": {...}, "state_dict": ...})`` with plain-JSON
metadata, so that loading stays ``weights_only`` (no arbitrary unpickling). ``pack`` writes one,
``unpack`` reads one and raises ``WeightsError`` (one line) when it is missing, corrupt, of another
model, or trained for other constants (``check_meta``).
"""

from __future__ import annotations

import io
import json
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

#: Most characters of torch's account of a state dict that does not fit kept in the one-line error.
MAX_DETAIL = 400


class WeightsError(ValueError):
    """A weight file that is missing, corrupt or made for something else (one line for the user)."""


def pack(fmt: str, meta: dict, state_dict: dict, path: Path | None = None) -> bytes:
    """The bytes of a weight file (written to ``path`` too when given)."""
    meta = json.loads(json.dumps(meta, default=str))
    buf = io.BytesIO()
    torch.save({"format": fmt, "meta": meta, "state_dict": state_dict}, buf)
    data = buf.getvalue()
    if path is not None:
        Path(path).write_bytes(data)
    return data


def unpack(path: Path | str, fmt: str, label: str) -> tuple[dict, Any, Path]:
    """(metadata, state dict, path) of the weight file of model ``label`` ("GCN", "GNN") in format
    ``fmt``; WeightsError naming the file when it is missing, corrupt or of another model."""
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"{label} weights not found: {p}")
    try:
        with warnings.catch_warnings():  # e.g. a plain pickle: torch warns in 2 lines before it fails
            warnings.simplefilter("ignore")
            blob = torch.load(io.BytesIO(p.read_bytes()), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise WeightsError(f"{label} weights file {p} is corrupt or not a torch file ({type(exc).__name__})") \
            from None
    if not isinstance(blob, dict) or blob.get("format") != fmt:
        other = str(blob.get("format", "")) if isinstance(blob, dict) else ""
        model = other.split("/")[0].removeprefix("explore-bench-").upper()
        what = f"a {model} file" if other.startswith("explore-bench-") else f"not an explore-bench {label} file"
        raise WeightsError(f"{label} weights file {p} is {what} (format {fmt})")
    return dict(blob.get("meta", {})), blob.get("state_dict"), p


def check_meta(meta: dict, wanted: Iterable[tuple[str, Any]], label: str, path: Path, profile: str) -> None:
    """WeightsError when the metadata records another value of a constant the model depends on."""
    for key, want in wanted:
        if key in meta and meta[key] != want:
            raise WeightsError(f"{label} weights {path} were trained with {key}={meta[key]!r} but the {profile} "
                               f"profile uses {want!r}")


def load_state(model: torch.nn.Module, state_dict: Any, label: str, path: Path) -> None:
    """Load the state dict into ``model`` (then eval mode); WeightsError when it does not fit."""
    try:
        model.load_state_dict(state_dict)
    except (RuntimeError, KeyError, TypeError, ValueError, AttributeError) as exc:
        # torch says what differs on the lines after "Error(s) in loading state_dict for GCN:"
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        what = "; ".join(lines[1:] if len(lines) > 1 else lines)
        what = what if len(what) <= MAX_DETAIL else what[:MAX_DETAIL - 3] + "..."
        raise WeightsError(f"{label} weights {path} do not match the model: {what}") from None
    model.eval()
