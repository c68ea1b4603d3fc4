"""rov-bench: benchmarks that print numbers and write JSON (one module per bench)."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["json_safe"]


def json_safe(o: Any) -> Any:
    """``o`` for ``json.dumps`` without NaN / Infinity: non-finite floats become None (null),
    dict keys strings, tuples lists; everything else as it is."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    return o
