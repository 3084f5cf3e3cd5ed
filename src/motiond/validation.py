"""Small argument checks shared by every subpackage, with messages that say how to fix."""

from __future__ import annotations

from typing import Any

import numpy as np

from motiond.errors import MotiondError, SpecError

__all__ = ["check_int"]


def check_int(
    name: str,
    value: Any,
    minimum: int,
    *,
    why: str = "",
    error: type[MotiondError] = SpecError,
) -> int:
    """``value`` as an int, or ``error`` saying that ``name`` must be an integer >= ``minimum``.

    Booleans are refused although Python counts them as ints: ``window=True``
    is a mistake, not a window of one frame.

    Parameters
    ----------
    name : str
        The argument's name, as the caller knows it.
    value : object
    minimum : int
    why : str
        Optional reason for the bound, added to the message.
    error : subclass of MotiondError
        ``SpecError`` for a bad argument, ``ConfigError`` for a bad setting.
    """
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        reason = f" ({why})" if why else ""
        raise error(f"{name} must be an integer >= {minimum}{reason}, got {value!r}")
    return int(value)
