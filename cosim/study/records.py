"""Helpers of the study's JSON records: canonical text, digests; with the engine's JSON-ready
copy (``plain``) and one-line messages (``one_line``), re-exported for the study's modules."""
from __future__ import annotations

import hashlib
import json
import math
from typing import Any

from ..engine.base import one_line
from ..engine.recorder import plain

__all__ = ["canonical", "plain", "finite", "one_line", "sha256_bytes"]


def canonical(x: Any) -> str:
    """Compact JSON text with sorted keys: equal values give equal text (ids, fingerprints)."""
    return json.dumps(x, sort_keys=True, separators=(",", ":"), allow_nan=False)


def finite(x: Any) -> bool:
    """Is ``x`` a finite number (not a boolean)?"""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()
