"""systemd's readiness protocol (``sd_notify``) without libsystemd.

With ``Type=notify`` systemd passes ``$NOTIFY_SOCKET``, an ``AF_UNIX`` datagram
socket (a path, or an abstract name written with a leading ``@``); the service
sends newline-separated ``KEY=VALUE`` lines to it: ``READY=1`` once it serves,
``RELOADING=1`` with ``MONOTONIC_USEC`` then ``READY=1`` around a reload,
``STOPPING=1`` when it shuts down, ``WATCHDOG=1`` as a keep-alive when
``WatchdogSec=`` is set. Without ``$NOTIFY_SOCKET`` (not under systemd) every
call does nothing.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Mapping

__all__ = ["notify", "reloading_states", "watchdog_interval"]

log = logging.getLogger(__name__)


def notify(*states: str, env: Mapping[str, str] | None = None) -> bool:
    """Send ``states`` (``"READY=1"``, ...) as one datagram to ``$NOTIFY_SOCKET``.

    Returns
    -------
    bool
        Whether a datagram was sent: False when the variable is unset, names
        an unsupported address, or the send fails (logged; never raised, a
        notification must not take the daemon down).
    """
    address = (os.environ if env is None else env).get("NOTIFY_SOCKET", "")
    if not address or not states:
        return False
    if address.startswith("@"):
        target = "\0" + address[1:]  # Linux abstract namespace
    elif address.startswith("/"):
        target = address
    else:
        log.warning("NOTIFY_SOCKET %r is not an AF_UNIX path or @name; not notifying", address)
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(target)
            sock.sendall("\n".join(states).encode())
    except OSError as err:
        log.warning("cannot notify systemd at %s: %s", address, err)
        return False
    return True


def reloading_states() -> tuple[str, str]:
    """``RELOADING=1`` and ``MONOTONIC_USEC=<now>`` (CLOCK_MONOTONIC, as systemd wants)."""
    return "RELOADING=1", f"MONOTONIC_USEC={time.monotonic_ns() // 1000}"


def watchdog_interval(env: Mapping[str, str] | None = None) -> float | None:
    """Seconds between ``WATCHDOG=1`` pings (half of ``$WATCHDOG_USEC``), or None.

    None when systemd set no watchdog, or set it for another process
    (``$WATCHDOG_PID``).
    """
    env = os.environ if env is None else env
    usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
    if not usec.isdigit() or int(usec) == 0:
        return None
    if pid and pid != str(os.getpid()):
        return None
    return int(usec) / 2e6
