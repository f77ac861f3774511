"""Zenoh session configuration: a validated, secure-by-default dataclass and its zenoh.Config.

Invariants
----------
- Defaults are secure: peer mode, listening on 127.0.0.1 only, multicast and gossip scouting
  off, admin space off, no credentials.
- Errors are one ConfigError line naming the source file and the ``zenoh.<key>``.
- The password is read from its file only while the ``zenoh.Config`` is built and kept in no
  attribute; ``str(zenoh.Config)`` shows it, so a built config is never logged.
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Mapping

import zenoh

from ftc_common.errors import ConfigError
from ftc_common.paths import resolve_in_file

log = logging.getLogger(__name__)

_MODES = ("peer", "client", "router")
_CHUNK = re.compile(r"[A-Za-z0-9_.-]+")  # one key-expression chunk without wildcards or '$'
_FILE_KEYS = ("tls_root_ca", "tls_cert", "tls_key", "password_file", "auth_dictionary_file",
              "acl_file")


_RUST_LOCATION = re.compile(r"\s*at /\S+?\.rs:\d+\.?")
_SINGLE = re.compile(r"Single\(([^()]*)\)")


def zenoh_text(exc: BaseException) -> str:
    """zenoh's error message on one line, without its Rust source locations."""
    text = _SINGLE.sub(r"\1", _RUST_LOCATION.sub("", str(exc)))
    return " ".join(text.split()).rstrip(" .!") or type(exc).__name__


def _is_endpoint(value: object) -> bool:
    return isinstance(value, str) and "/" in value and all(value.split("/", 1))


@dataclass(frozen=True, slots=True)
class ZenohConfig:
    """Zenoh settings of one process, validated on construction.

    Attributes
    ----------
    mode : str
        ``"peer"``, ``"client"`` (connects to one router) or ``"router"``.
    listen : tuple of str
        Endpoints to listen on, ``<proto>/<address>:<port>``; port 0 lets the OS pick.
    connect : tuple of str
        Endpoints to connect to at start-up (a router for ``mode="client"``).
    multicast_scouting, gossip : bool
        UDP multicast and gossip discovery. Off: peers only meet through ``connect``.
    key_prefix : str
        First chunk(s) of every key, ``<prefix>/<vehicle>/<kind>``.
    decimation : int
        ``u_add`` and ``residual`` are published every N-th sample (1 = every sample).
    tls_root_ca, tls_cert, tls_key : str or None
        PEM files: CA that verifies the other side; this node's certificate and private key,
        used both when listening on ``tls/`` and, with ``mtls``, when connecting.
    mtls : bool
        Mutual TLS. Must be true on both sides, or a client never sends its certificate.
    user, password_file : str or None
        User/password authentication; the password is the file's content (trailing newline
        stripped), read only when the zenoh config is built.
    auth_dictionary_file : str or None
        ``user:password`` lines that this node accepts from nodes connecting to it (routers).
    acl_file : str or None
        JSON5 ``access_control`` block, inserted as-is.
    adminspace : bool
        Zenoh's read-only admin space. Needed by :meth:`ZenohBus.local_endpoints` to report the
        port picked for a port-0 endpoint; it also lets any connected node read this node's
        locators, sessions and metrics, so keep it off where ports are fixed.
    source : str
        Where the values came from (a file name); used in error messages only.
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = False
    key_prefix: str = "ftc"
    decimation: int = 10
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    mtls: bool = False
    user: str | None = None
    password_file: str | None = None
    auth_dictionary_file: str | None = None
    acl_file: str | None = None
    adminspace: bool = False
    source: str = field(default="<ZenohConfig>", compare=False)

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any], *, source: str) -> ZenohConfig:
        """Build from a ``[zenoh]`` TOML table; raise ConfigError naming ``source`` and the key."""
        if not isinstance(d, Mapping):
            raise ConfigError(f"{source}: [zenoh]: expected a table, got {type(d).__name__}")
        known = [f.name for f in fields(cls) if f.name != "source"]
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if key not in known:
                raise ConfigError(f"{source}: key 'zenoh.{key}': unknown, expected one of {known}")
            # TOML arrays arrive as lists; the dataclass holds tuples so that it stays hashable.
            kwargs[key] = tuple(value) if isinstance(value, list) else value
        return cls(**kwargs, source=source)

    def __post_init__(self) -> None:
        def bad(key: str, expected: str, value: Any) -> ConfigError:
            return ConfigError(f"{self.source}: key 'zenoh.{key}': expected {expected}, "
                               f"got {value!r}")

        if self.mode not in _MODES:
            raise bad("mode", f"one of {_MODES}", self.mode)
        for key in ("listen", "connect"):
            value = getattr(self, key)
            if not isinstance(value, tuple):
                raise bad(key, "a list of '<proto>/<address>' strings", value)
            for entry in value:     # the entry at fault, not the whole list
                if not _is_endpoint(entry):
                    raise bad(key, "endpoints '<proto>/<address>:<port>' such as "
                              "'tcp/127.0.0.1:7447'", entry)
        for key in ("multicast_scouting", "gossip", "mtls", "adminspace"):
            if not isinstance(getattr(self, key), bool):
                raise bad(key, "true or false", getattr(self, key))
        prefix = self.key_prefix
        if not isinstance(prefix, str) or not all(_CHUNK.fullmatch(c) for c in prefix.split("/")):
            raise bad("key_prefix", "chunks of [A-Za-z0-9_.-] separated by '/'", prefix)
        if type(self.decimation) is not int or self.decimation < 1:
            raise bad("decimation", "an integer >= 1", self.decimation)
        for key in ("tls_root_ca", "tls_cert", "tls_key", "password_file",
                    "auth_dictionary_file", "acl_file"):
            value = getattr(self, key)
            if value is not None and not (isinstance(value, str) and Path(value).is_file()):
                raise bad(key, "the path of an existing file", value)
        if self.user is not None and (not isinstance(self.user, str) or not self.user):
            raise bad("user", "a non-empty string", self.user)
        if (self.user is None) != (self.password_file is None):
            raise bad("password_file" if self.user else "user",
                      "user and password_file to be set together", None)
        if (self.tls_cert is None) != (self.tls_key is None):
            raise bad("tls_key" if self.tls_cert else "tls_cert",
                      "tls_cert and tls_key to be set together", None)
        if self.mtls and self.tls_cert is None:
            raise bad("tls_cert", "a certificate when mtls = true", None)
        if self.tls_cert is None and any(e.startswith("tls/") for e in self.listen):
            raise bad("tls_cert", "a certificate to listen on a tls/ endpoint", None)
        if self.mode == "client" and not self.connect:
            raise bad("connect", "at least one router endpoint in client mode", self.connect)

    def to_zenoh_config(self) -> zenoh.Config:
        """Translate into a ``zenoh.Config`` (never log the result: it contains the password)."""
        config = zenoh.Config()

        def insert(key: str, json5_text: str, name: str) -> None:
            try:
                config.insert_json5(key, json5_text)
            except zenoh.ZError as exc:  # e.g. an ACL block with an unknown field
                raise ConfigError(f"{self.source}: key 'zenoh.{name}': rejected by zenoh: "
                                  f"{zenoh_text(exc)}") from None

        def put(key: str, value: Any, name: str) -> None:
            insert(key, json.dumps(value), name)

        put("mode", self.mode, "mode")
        put("listen/endpoints", list(self.listen), "listen")
        put("connect/endpoints", list(self.connect), "connect")
        put("scouting/multicast/enabled", self.multicast_scouting, "multicast_scouting")
        put("scouting/gossip/enabled", self.gossip, "gossip")
        put("adminspace/enabled", self.adminspace, "adminspace")
        if self.adminspace:
            put("adminspace/permissions", {"read": True, "write": False}, "adminspace")
        if self.tls_root_ca is not None:
            put("transport/link/tls/root_ca_certificate", self.tls_root_ca, "tls_root_ca")
        if self.tls_cert is not None and self.tls_key is not None:
            for side in ("listen", "connect"):
                put(f"transport/link/tls/{side}_certificate", self.tls_cert, "tls_cert")
                put(f"transport/link/tls/{side}_private_key", self.tls_key, "tls_key")
        if self.tls_root_ca is not None or self.tls_cert is not None:
            put("transport/link/tls/enable_mtls", self.mtls, "mtls")
        if self.user is not None and self.password_file is not None:
            put("transport/auth/usrpwd/user", self.user, "user")
            put("transport/auth/usrpwd/password", self._read_password(), "password_file")
        if self.auth_dictionary_file is not None:
            put("transport/auth/usrpwd/dictionary_file", self.auth_dictionary_file,
                "auth_dictionary_file")
        if self.acl_file is not None:
            insert("access_control", Path(self.acl_file).read_text(encoding="utf-8"), "acl_file")
        return config

    def _read_password(self) -> str:
        assert self.password_file is not None
        path = Path(self.password_file)
        if path.stat().st_mode & 0o077:
            log.warning("%s: key 'zenoh.password_file': %s is readable by group or others",
                        self.source, path)
        password = path.read_text(encoding="utf-8").rstrip("\r\n")
        if not password:
            raise ConfigError(f"{self.source}: key 'zenoh.password_file': {path} is empty")
        return password


def read_zenoh_table(path: str | Path | None) -> tuple[dict[str, Any], str]:
    """The ``[zenoh]`` table of a TOML file (empty without a file) and the source name to
    quote in errors; ConfigError naming the file if it cannot be read or parsed. Relative
    paths in the table are made relative to the file."""
    import tomllib

    if path is None:
        return {}, "<command line>"
    source = str(path)
    try:
        with open(path, "rb") as fh:
            table = tomllib.load(fh).get("zenoh", {})
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{source}: cannot read: {exc}") from None
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [zenoh] must be a table")
    table = dict(table)
    for key in _FILE_KEYS:          # paths in the file are relative to the file
        if isinstance(table.get(key), str):
            table[key] = resolve_in_file(table[key], source, f"zenoh.{key}")
    return table, source
