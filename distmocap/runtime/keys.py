"""CURVE keys of a distributed run: who may talk to whom, and encrypted (zguide "Ironhouse").

Every host of a run has a key pair in pyzmq's certificate format (`make_keys`, the command
``distmocap keys``): ``NAME.key`` holds the public key, ``NAME.key_secret`` the public and the
secret key (mode 0600). The coordinator's pair is ``[runtime] secret_key``; a worker's is its
``--secret-key``; the coordinator knows each worker's public key (``public_key`` of its
``[[runtime.workers]]`` entry) and a worker knows the coordinators it accepts (the ``*.key``
files of its ``--authorized`` folder, like ssh's authorized_keys).

With keys, every tcp socket between the run's processes uses CURVE: a socket that binds is a
CURVE server with its host's key pair, a socket that connects is a CURVE client with its host's
key pair and the public key of the host that binds the other end. Each process with a server
socket runs a ZAP handler (`Authenticator`) that admits the listed public keys and nothing else,
so an unauthenticated or unknown peer completes no handshake and delivers no message. Secret keys
never travel: each process reads its own host's secret file.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator
from zmq.utils import z85

from ..errors import ConfigError

__all__ = ["Authenticator", "CurveKeys", "is_loopback", "key_paths_relative_to", "listener_keys",
           "load_authorized", "load_public", "load_secret", "make_keys", "valid_key"]

KEY_SUFFIX = ".key"
SECRET_SUFFIX = ".key_secret"


def valid_key(key) -> bool:
    """Whether `key` is a z85 CURVE key (40 characters, 32 bytes), as str or bytes."""
    if isinstance(key, str):
        key = key.encode("ascii", "replace")
    if not isinstance(key, bytes) or len(key) != 40:
        return False
    try:
        return len(z85.decode(key)) == 32
    except (ValueError, KeyError, TypeError):
        return False


@dataclass(frozen=True)
class CurveKeys:
    """One host's key pair, z85 text (40 characters each)."""

    public: str
    secret: str

    def server(self, sock) -> None:
        """Make `sock` a CURVE server (before it binds)."""
        sock.curve_secretkey = self.secret.encode("ascii")
        sock.curve_publickey = self.public.encode("ascii")
        sock.curve_server = True

    def client(self, sock, server_public: str) -> None:
        """Make `sock` a CURVE client of the server whose public key is `server_public` (before
        it connects)."""
        sock.curve_secretkey = self.secret.encode("ascii")
        sock.curve_publickey = self.public.encode("ascii")
        sock.curve_serverkey = server_public.encode("ascii")


def _load(path, what):
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what}: {p}: key file not found")
    try:
        public, secret = zmq.auth.load_certificate(p)
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what}: {p}: not a key file of `distmocap keys` "
                          f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") \
            from None
    if not valid_key(public) or (secret is not None and not valid_key(secret)):
        raise ConfigError(f"{what}: {p}: malformed key (a CURVE key is 40 z85 characters)")
    return public.decode("ascii"), secret.decode("ascii") if secret is not None else None


def load_public(path, what: str) -> str:
    """The public key in `path` (a ``.key`` or ``.key_secret`` file); `what` names the setting
    in the one-line ConfigError."""
    return _load(path, what)[0]


def load_secret(path, what: str) -> CurveKeys:
    """The key pair in a ``.key_secret`` file (ConfigError if it holds no secret key)."""
    public, secret = _load(path, what)
    if secret is None:
        raise ConfigError(f"{what}: {Path(path)}: holds no secret key (give the "
                          f"{SECRET_SUFFIX} file of `distmocap keys`, not the {KEY_SUFFIX} one)")
    return CurveKeys(public, secret)


def load_authorized(folder, what: str = "--authorized") -> tuple:
    """The public keys of every ``*.key`` file in `folder` (at least one)."""
    d = Path(folder)
    if not d.is_dir():
        raise ConfigError(f"{what}: {d}: not a folder")
    files = sorted(p for p in d.iterdir() if p.name.endswith(KEY_SUFFIX) and p.is_file())
    if not files:
        raise ConfigError(f"{what}: {d}: holds no public key (*{KEY_SUFFIX}); copy the "
                          f"coordinator's NAME{KEY_SUFFIX} there")
    return tuple(dict.fromkeys(load_public(p, what) for p in files))


def make_keys(name: str, out_dir, force: bool = False) -> tuple:
    """Write a key pair: ``out_dir/NAME.key`` (public, 0644) and ``out_dir/NAME.key_secret``
    (secret, 0600). Existing files are kept (ConfigError) unless `force`.

    Returns
    -------
    (public path, secret path)
    """
    if not name or "/" in name or name.startswith(".") or len(name) > 64:
        raise ConfigError(f"keys --name: {name!r} must be a plain file name (no '/', no leading "
                          "'.', at most 64 characters)")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"keys --out: cannot create {out}: {exc.strerror or exc}") from None
    public, secret = out / (name + KEY_SUFFIX), out / (name + SECRET_SUFFIX)
    if not force:
        for p in (public, secret):
            if os.path.lexists(p):
                raise ConfigError(f"keys: {p} exists; give --force to replace it")
    try:
        tmp = tempfile.mkdtemp(prefix=".keys-", dir=out)  # 0700: the secret is never readable
    except OSError as exc:
        raise ConfigError(f"keys --out: cannot write in {out}: {exc.strerror or exc}") from None
    try:
        made_public, made_secret = zmq.auth.create_certificates(tmp, name)
        os.chmod(made_secret, 0o600)
        os.chmod(made_public, 0o644)
        for src, dst in ((made_secret, secret), (made_public, public)):
            if force:
                os.replace(src, dst)
            else:
                os.link(src, dst)  # never replaces a file that appeared meanwhile
    except FileExistsError as exc:
        raise ConfigError(f"keys: {exc.filename2 or exc.filename} exists; give --force to "
                          "replace it") from None
    except OSError as exc:
        raise ConfigError(f"keys --out: cannot write in {out}: {exc.strerror or exc}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return public, secret


class _AllowList:
    """ZAP credentials provider: exactly these public keys."""

    def __init__(self, keys):
        self.keys = frozenset(k.encode("ascii") if isinstance(k, str) else k for k in keys)

    def callback(self, domain, key) -> bool:
        return key in self.keys


class Authenticator:
    """A ZAP handler for one `zmq.Context`: CURVE clients whose public key is in `allowed` are
    admitted, every other handshake fails. Start it before any CURVE server socket of the
    context binds (without a ZAP handler libzmq would admit any key).

    Parameters
    ----------
    ctx : zmq.Context
    allowed : iterable of z85 public keys (str or bytes)
    """

    def __init__(self, ctx, allowed):
        self.allowed = _AllowList(allowed)
        if not self.allowed.keys:
            raise ValueError("an authenticator needs at least one allowed key")
        self._auth = ThreadAuthenticator(ctx, log=_quiet_log())
        self._auth.start()
        self._auth.configure_curve_callback(domain="*", credentials_provider=self.allowed)

    def stop(self) -> None:
        if self._auth is not None:
            self._auth.stop()
            self._auth = None


def _quiet_log():
    log = logging.getLogger("distmocap.runtime.keys.zap")
    log.setLevel(logging.WARNING)  # a denied handshake per attempt is not worth a line
    return log


def listener_keys(endpoint: str, secret_key, authorized, insecure: bool, table: str,
                  peers: str) -> tuple:
    """The CURVE keys of a socket that listens at `endpoint` for peers outside the run (the
    live points stream's subscribers, the live cameras): (CurveKeys, allowed public keys), or
    (None, None) without keys. On loopback or ipc keys are optional; beyond it they are needed
    unless `insecure`. `table`: the config table named in the one-line errors (``output``,
    ``capture``); `peers`: who connects (``subscribers``, ``cameras``)."""
    if secret_key is None:
        if not insecure and not is_loopback(endpoint):
            raise ConfigError(f"{table}: {endpoint} listens beyond loopback: set "
                              f"{table}.secret_key and {table}.authorized (keys of `distmocap "
                              f"keys`), or {table}.insecure = true on a trusted network")
        return None, None
    if authorized is None:
        raise ConfigError(f"{table}.secret_key needs {table}.authorized (the {peers}' public "
                          "keys)")
    return (load_secret(secret_key, f"{table}.secret_key"),
            load_authorized(authorized, f"{table}.authorized"))


def key_paths_relative_to(config, base, fields=("secret_key", "authorized")):
    """`config` (a pydantic model) with its key paths `fields` read relative to `base` (the
    folder of the config file that names them)."""
    from pathlib import Path
    fix = {k: str(Path(base) / v) for k in fields if (v := getattr(config, k)) is not None}
    return config.model_copy(update=fix)


def is_loopback(endpoint: str) -> bool:
    """Whether a tcp endpoint listens on loopback only (``tcp://127.0.0.1:7100``,
    ``tcp://[::1]:7100``, ``tcp://localhost:7100``); ``*``, ``0.0.0.0`` and other addresses
    are not."""
    if not endpoint.startswith("tcp://"):
        return endpoint.startswith(("ipc://", "inproc://"))
    host = endpoint[len("tcp://"):].rsplit(":", 1)[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
