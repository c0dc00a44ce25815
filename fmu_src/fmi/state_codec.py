"""The serialised FMU state of the project's FMUs (``fmi2SerializeFMUstate``).

A pickle restricted to built-in types (numpy arrays are encoded as dtype, shape and raw bytes), so
that deserialising bytes cannot execute code or depend on which copy of a project package the
process has imported; a magic prefix and a format number say whose bytes they are.
"""
from __future__ import annotations

import io
import pickle
from typing import Any

import numpy as np

__all__ = ["encode_state", "decode_state"]

_STATE_MAGIC = b"NFBC-FMU-STATE\x00"
_STATE_FORMAT = 1


def _to_plain(obj, path="state"):
    """Copy of ``obj`` with numpy arrays replaced by tagged tuples; rejects anything not plain data."""
    if isinstance(obj, np.generic):  # before the built-in types: np.float64 is a float
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        return obj
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise TypeError(f"{path}: object arrays cannot be serialised")
        a = np.ascontiguousarray(obj)
        return ("__ndarray__", a.dtype.str, a.shape, a.tobytes())
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise TypeError(f"{path}: keys must be str, got {k!r}")
            out[k] = _to_plain(v, f"{path}[{k!r}]")
        return out
    if isinstance(obj, (list, tuple)):
        items = [_to_plain(v, f"{path}[{i}]") for i, v in enumerate(obj)]
        return ("__tuple__", items) if isinstance(obj, tuple) else items
    raise TypeError(f"{path}: {type(obj).__name__} is not plain data (numbers, str, bytes, "
                    "numpy arrays, lists, tuples, dicts); convert it in capture_state()")


def _from_plain(obj):
    if isinstance(obj, tuple):
        if len(obj) == 4 and obj[0] == "__ndarray__":
            _, dtype, shape, data = obj
            return np.frombuffer(data, dtype=np.dtype(dtype)).reshape(shape).copy()
        if len(obj) == 2 and obj[0] == "__tuple__":
            return tuple(_from_plain(v) for v in obj[1])
        raise ValueError("unknown tagged value in serialised state")
    if isinstance(obj, list):
        return [_from_plain(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _from_plain(v) for k, v in obj.items()}
    return obj


class _PlainUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module == "builtins" and name == "complex":
            return complex
        raise pickle.UnpicklingError(f"serialised FMU state refers to {module}.{name}: not allowed")


def encode_state(state: dict[str, Any]) -> bytes:
    """Serialise a captured state (plain data and numpy arrays) to bytes."""
    payload = pickle.dumps((_STATE_FORMAT, _to_plain(state)), protocol=pickle.HIGHEST_PROTOCOL)
    return _STATE_MAGIC + payload


def decode_state(data: bytes) -> dict[str, Any]:
    """Inverse of :func:`encode_state`; raises ValueError on foreign or corrupt bytes."""
    data = bytes(data)
    if not data.startswith(_STATE_MAGIC):
        raise ValueError("bytes are not a serialised state of this project's FMUs")
    try:
        version, plain = _PlainUnpickler(io.BytesIO(data[len(_STATE_MAGIC):])).load()
    except Exception as exc:  # any corruption: truncated, wrong opcodes, ...
        raise ValueError(f"corrupt serialised FMU state: {exc}") from None
    if version != _STATE_FORMAT:
        raise ValueError(f"serialised FMU state has format {version}, expected {_STATE_FORMAT}")
    return _from_plain(plain)
