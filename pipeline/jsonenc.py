"""The one fast JSON encoder of sutm's outputs (MCAP messages, batch result and volumes rows).

msgspec writes the shortest round-trip repr of every float (the values decode to the same doubles
as json.dumps would write) and non-finite floats as null, like `mcap_io._clean`; numpy arrays and
scalars become lists and numbers. About 6-8x faster than json.dumps(_clean(...)) on numeric rows.
"""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np


def _enc_hook(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot encode {type(obj).__name__} as JSON")


_ENCODER = msgspec.json.Encoder(enc_hook=_enc_hook)


def encode(obj) -> bytes:
    """Compact JSON (no newline) of obj."""
    return _ENCODER.encode(obj)
