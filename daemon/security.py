"""CURVE encryption and client allow-listing for the daemon's ZeroMQ sockets.

With ``curve_secret_key`` set, the ingest (PULL/SUB) and publish (PUB)
sockets are CURVE servers: traffic is encrypted, and a ZAP authenticator
admits only clients whose public key is in ``curve_allow_dir``. Without the
authenticator anyone who knows the server's public key could connect, so
:func:`start_authenticator` must run before the sockets bind.

Failed handshakes are counted with libzmq socket monitors
(:class:`~motiond.daemon.monitor.SocketMonitor`), not in the authenticator: the authenticator only
sees clients whose CURVE handshake got as far as asking it (refused keys,
``auth``), while the monitor also sees peers that use the wrong server key or
no CURVE at all (``protocol``). Operators' setup is in ``docs/security.md``.

Certificates are :mod:`zmq.auth` files: ``zmq.auth.create_certificates(dir,
"name")`` writes ``name.key`` (public key) and ``name.key_secret`` (both keys).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils import z85

from motiond.errors import ConfigError

__all__ = [
    "CurveClient",
    "apply_client",
    "apply_server",
    "load_client_keys",
    "load_curve_client",
    "load_public_key",
    "load_server_keys",
    "reload_allow_list",
    "start_authenticator",
]

log = logging.getLogger(__name__)

_KEY_HELP = "docs/security.md shows how to create certificates with zmq.auth.create_certificates"


def _check_key(key: bytes, path: str, which: str) -> bytes:
    # A bad key would only fail later, as EINVAL from setsockopt.
    try:
        valid = len(key) == 40 and len(z85.decode(key)) == 32
    except (ValueError, KeyError, TypeError):
        valid = False
    if not valid:
        raise ConfigError(
            f"{path}: the {which} key is not a 40-character Z85 CURVE key; {_KEY_HELP}"
        )
    return key


def _load(path: str | os.PathLike[str], what: str) -> tuple[bytes, bytes | None]:
    name = os.fspath(path)
    if not os.path.isfile(name):
        raise ConfigError(f"{what} {name} does not exist or is not a file; {_KEY_HELP}")
    try:
        public, secret = zmq.auth.load_certificate(name)
    except (OSError, ValueError) as err:
        raise ConfigError(
            f"{what} {name} is not a zmq.auth certificate ({err}); {_KEY_HELP}"
        ) from None
    return _check_key(public, name, "public"), secret


def _load_pair(path: str | os.PathLike[str], what: str) -> tuple[bytes, bytes]:
    public, secret = _load(path, what)
    if secret is None:
        raise ConfigError(
            f"{what} {os.fspath(path)} holds only a public key: give the .key_secret file "
            "that zmq.auth.create_certificates wrote beside it"
        )
    return public, _check_key(secret, os.fspath(path), "secret")


def load_server_keys(secret_key_file: str | os.PathLike[str]) -> tuple[bytes, bytes]:
    """The server's ``(public, secret)`` Z85 keys from its ``.key_secret`` certificate.

    Raises
    ------
    ConfigError
        If the file is missing, not a certificate, or has no secret key.
    """
    return _load_pair(secret_key_file, "curve_secret_key: the server certificate")


def load_client_keys(cert_file: str | os.PathLike[str]) -> tuple[bytes, bytes]:
    """A client's ``(public, secret)`` Z85 keys from its ``.key_secret`` certificate.

    Raises
    ------
    ConfigError
        If the file is missing, not a certificate, or has no secret key.
    """
    return _load_pair(cert_file, "the client certificate")


def load_public_key(key_file: str | os.PathLike[str]) -> bytes:
    """The public Z85 key of a certificate (``.key`` or ``.key_secret``).

    Raises
    ------
    ConfigError
        If the file is missing or not a certificate.
    """
    return _load(key_file, "the public key file")[0]


def _allowed_keys(allow_dir: str | os.PathLike[str]) -> dict[bytes, bool]:
    name = os.fspath(allow_dir)
    if not os.path.isdir(name):
        raise ConfigError(
            f"curve_allow_dir {name} is not a directory; create it and copy each allowed "
            "client's public .key file into it"
        )
    try:
        keys = zmq.auth.load_certificates(name)
    except (OSError, ValueError) as err:
        raise ConfigError(
            f"curve_allow_dir {name}: a .key file is not a certificate ({err}); {_KEY_HELP}"
        ) from None
    if not keys:
        raise ConfigError(
            f"curve_allow_dir {name} holds no client public keys (*.key), so no client could "
            "connect; copy each client's .key file into it"
        )
    for key in keys:
        _check_key(key, name, "public")
    secrets = sorted(p.name for p in Path(name).glob("*.key_secret"))
    if secrets:
        # Only public keys belong there; a secret key lets anyone impersonate its client.
        log.warning("curve_allow_dir %s holds secret keys %s; remove them", name, secrets)
    return keys


def start_authenticator(
    context: zmq.Context[zmq.Socket[bytes]], allow_dir: str
) -> ThreadAuthenticator:
    """Start a ZAP authenticator that admits the CURVE clients of ``allow_dir``.

    Start it before binding CURVE server sockets in ``context``; stop it
    (``.stop()``) after closing them.

    Parameters
    ----------
    context : zmq.Context
        The context of the sockets to protect.
    allow_dir : str
        Directory of allowed client public keys (``*.key``).

    Raises
    ------
    ConfigError
        If the directory is missing, holds no key, or holds a broken one
        (checked here: pyzmq itself only logs such problems).
    """
    _allowed_keys(allow_dir)
    auth = ThreadAuthenticator(context, log=logging.getLogger(f"{__name__}.zap"))
    auth.start()
    auth.configure_curve(domain="*", location=os.fspath(allow_dir))
    return auth


def reload_allow_list(auth: ThreadAuthenticator, allow_dir: str) -> int:
    """Re-read ``allow_dir`` (after adding or removing a client key); returns the key count.

    Raises
    ------
    ConfigError
        As :func:`start_authenticator`; the old allow-list then stays in force.
    """
    count = len(_allowed_keys(allow_dir))
    auth.configure_curve(domain="*", location=os.fspath(allow_dir))
    return count


@dataclass(frozen=True)
class CurveClient:
    """Keys of a CURVE client (Z85): the server's public key and the client's pair."""

    server_public: bytes
    client_public: bytes
    client_secret: bytes


def load_curve_client(
    server_key_file: str | os.PathLike[str] | None,
    client_cert_file: str | os.PathLike[str] | None,
) -> CurveClient | None:
    """Keys for a client tool from the server's public key file and the client's certificate.

    Both None: no CURVE (returns None).

    Raises
    ------
    ConfigError
        If only one is given, or a file is missing or not a certificate.
    """
    if server_key_file is None and client_cert_file is None:
        return None
    if server_key_file is None or client_cert_file is None:
        raise ConfigError(
            "CURVE needs both the server's public key (--curve-server-key FILE.key) and the "
            "client's certificate (--curve-client-key FILE.key_secret); give both or neither"
        )
    public, secret = load_client_keys(client_cert_file)
    return CurveClient(load_public_key(server_key_file), public, secret)


def apply_server(socket: zmq.Socket[bytes], public: bytes, secret: bytes) -> None:
    """Make ``socket`` a CURVE server with these keys (before it binds)."""
    socket.curve_secretkey = secret
    socket.curve_publickey = public
    socket.curve_server = True


def apply_client(
    socket: zmq.Socket[bytes], server_public: bytes, client_public: bytes, client_secret: bytes
) -> None:
    """Make ``socket`` a CURVE client of the server with ``server_public`` (before it connects)."""
    socket.curve_serverkey = server_public
    socket.curve_publickey = client_public
    socket.curve_secretkey = client_secret
