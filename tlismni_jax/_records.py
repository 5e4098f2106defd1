"""What the command line's JSON records (results.json, fit.json) share: values made JSON-safe
(`jsonable`), the machine that ran them (`machine`), writing them (`write_json`), and the
tables' number format (`fmt`)."""

from __future__ import annotations

import json
import math
import os
import platform

import numpy as np


def machine():
    import jax

    return {
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "jax_devices": [str(d) for d in jax.devices()],
        "jax_backend": jax.default_backend(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax_version": jax.__version__,
    }


def jsonable(x):
    """Python scalars/lists for json; NaN and ±Inf become null (JSON has no NaN)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray) or hasattr(x, "__array__") and not isinstance(x, (str, bytes)):
        a = np.asarray(x)
        return jsonable(a.item() if a.ndim == 0 else a.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def fmt(v, spec):
    return "-" if v is None else format(v, spec)


def write_json(path, results):
    """`results` (JSON-safe: `jsonable`) as indented UTF-8 JSON, NaN refused."""
    text = json.dumps(results, indent=2, allow_nan=False, ensure_ascii=False)
    path.write_text(text + "\n", encoding="utf-8")
