"""Helpers of the study's JSON records: plain JSON-ready copies, canonical text, digests,
one-line messages."""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["canonical", "plain", "finite", "one_line", "sha256_bytes"]


def canonical(x: Any) -> str:
    """Compact JSON text with sorted keys: equal values give equal text (ids, fingerprints)."""
    return json.dumps(x, sort_keys=True, separators=(",", ":"), allow_nan=False)


def plain(x: Any) -> Any:
    """JSON-ready copy: numpy scalars to Python, non-finite floats to None, paths to str."""
    if isinstance(x, dict):
        return {str(k): plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def finite(x: Any) -> bool:
    """Is ``x`` a finite number (not a boolean)?"""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def one_line(x: Any) -> str:
    """``str(x)`` with every run of whitespace (newlines too) made one space."""
    return " ".join(str(x).split())


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()
