"""Guards at the core API: a NaN or inf never reaches the planner, the buffer or the motor."""
from __future__ import annotations

import sys

import numpy as np


class InvalidInput(ValueError):
    """A state, action or message that must be refused; the message names what was bad."""


class CheckpointError(Exception):
    """A checkpoint file that is missing, truncated, corrupt, foreign or of another version."""


def require_finite(name: str, value) -> None:
    """Raise InvalidInput naming ``name`` and the offending entries if any are NaN or inf."""
    # torch is imported by whoever made a tensor: commands that never do need not load it
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(value, torch.Tensor):
        ok = bool(torch.isfinite(value).all())
        array = value.detach().cpu().numpy() if not ok else None
    else:
        array = np.asarray(value, dtype=float)
        ok = bool(np.isfinite(array).all())
    if not ok:
        bad = np.flatnonzero(~np.isfinite(array.reshape(-1)))
        raise InvalidInput(f"{name} contains non-finite values at {bad[:8].tolist()}: "
                           f"{np.asarray(array).reshape(-1)[bad[:8]].tolist()}")
