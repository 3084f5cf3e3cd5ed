"""The one exception hierarchy of motiond.

Every error motiond raises on purpose derives from :class:`MotiondError`, so a
caller can catch all of them in one place; the subclasses say which kind of
input was wrong.
"""

from __future__ import annotations

from pathlib import Path


class MotiondError(Exception):
    """Base class of every error motiond raises on purpose."""


class MocapFormatError(MotiondError, ValueError):
    """A motion-capture file does not follow its format.

    Parameters
    ----------
    path : file that was being read
    line : 1-based line number of the offending line, or None when the
        problem is not tied to one line (a missing section, say)
    message : what was expected and what was found
    """

    def __init__(self, path: str | Path, line: int | None, message: str) -> None:
        self.path = str(path)
        self.line = line
        self.message = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


class SpecError(MotiondError, ValueError):
    """An argument is of the wrong type, shape or range, or does not fit the object given it.

    The general "bad argument" error of the library API (a preprocessing spec
    that does not fit a motion, a window shorter than two frames, an array of
    the wrong shape). Settings read from files, flags or the environment raise
    :class:`ConfigError` instead; bytes from the wire raise :class:`FrameError`.
    """


class NotFittedError(MotiondError, RuntimeError):
    """A fitted-state attribute was used before ``fit`` was called."""


class KernelMatrixError(MotiondError, ArithmeticError):
    """A kernel matrix stayed non positive definite even with jitter on its diagonal."""


class BundleError(MotiondError):
    """A model bundle is missing, corrupt, or of an unsupported format version."""


class ConfigError(MotiondError, ValueError):
    """A configuration value is missing, of the wrong type, or out of range."""


class FrameError(MotiondError, ValueError):
    """A frame from the wire was rejected.

    Parameters
    ----------
    reason : short machine-readable reason (used as a metric label)
    detail : human-readable explanation
    """

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")
