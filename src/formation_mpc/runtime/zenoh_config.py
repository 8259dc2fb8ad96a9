"""Zenoh session configuration of a runtime process (docs/runtime.md, docs/security.md).

Without keys: ``tcp`` on loopback only. With keys: ``tls`` with mutual authentication against
the fleet CA (``transport/link/tls``: ``root_ca_certificate``, ``listen_certificate``,
``listen_private_key``, ``connect_certificate``, ``connect_private_key``, ``enable_mtls``; the
names of Zenoh 1.x's DEFAULT_CONFIG.json5), only the ``tls`` protocol, any interface, and the
``access_control`` table of :func:`formation_mpc.runtime.security.access_control`.
"""

from __future__ import annotations

import ipaddress
import json
import re
from dataclasses import dataclass
from typing import Any

from formation_mpc.errors import InputError

__all__ = [
    "FLOOD_DEFAULTS",
    "FLOOD_LIMITS",
    "TLS_HANDSHAKE_TIMEOUT_MS",
    "ZenohSettings",
    "parse_peer",
]

#: Zenoh 1.x's defaults of the settings below (DEFAULT_CONFIG.json5), as before issue 18.
FLOOD_DEFAULTS = {
    "transport/unicast/accept_timeout": "10000",
    "transport/unicast/accept_pending": "100",
    "transport/unicast/max_sessions": "1000",
    "transport/unicast/max_links": "1",
}
#: With keys: a link that has not finished Zenoh's handshake 2 s after its TLS handshake is
#: dropped (a fleet member needs milliseconds), at most 100 of them pending, 256 sessions.
FLOOD_LIMITS = {
    "transport/unicast/accept_timeout": "2000",
    "transport/unicast/accept_pending": "100",
    "transport/unicast/max_sessions": "256",
    "transport/unicast/max_links": "1",
}
#: A TLS handshake not done within 2 s is dropped (Zenoh's default 10 s), set on every TLS
#: listen endpoint (``#tls_handshake_timeout_ms=``, a link option of zenoh-link-tls).
TLS_HANDSHAKE_TIMEOUT_MS = 2000


def _check_endpoint(endpoint: str, secure: bool) -> str:
    m = re.fullmatch(r"(tcp|tls)/(\d+\.\d+\.\d+\.\d+):(\d+)", endpoint)
    if m is None:
        raise InputError("endpoint", f"expected tcp/<IPv4>:<port> or tls/..., got {endpoint!r}")
    try:
        addr = ipaddress.ip_address(m.group(2))
    except ValueError:
        raise InputError("endpoint", f"not an IPv4 address: {m.group(2)}") from None
    if not secure and not addr.is_loopback:
        raise InputError(
            "endpoint", f"{m.group(2)} is not loopback: other interfaces need --keys (TLS)"
        )
    port = int(m.group(3))
    if not 0 <= port < 65536:
        raise InputError("endpoint", f"port out of range: {port}")
    return endpoint


def parse_peer(value: str) -> tuple[str, int]:
    """``PORT`` (on 127.0.0.1) or ``HOST:PORT``."""
    host, _, port = value.rpartition(":")
    try:
        p = int(port)
    except ValueError:
        raise InputError("--connect", f"expected PORT or HOST:PORT, got {value!r}") from None
    if not 1 <= p <= 65535:
        raise InputError("--connect", f"port must be in [1, 65535], got {p}")
    return (host or "127.0.0.1", p)


@dataclass(frozen=True)
class ZenohSettings:
    """A Zenoh peer: where it listens, whom it connects to, and its transport security.

    ``listen_ports`` on ``host`` (port 0: the system picks one) and ``connect_ports`` on
    127.0.0.1 or ``peers`` (``(host, port)`` pairs) become endpoints. Without ``tls`` the
    protocol is ``tcp`` and every address must be loopback; with ``tls``
    (:class:`~formation_mpc.runtime.keys.TlsFiles`) it is ``tls`` with mutual authentication,
    on any interface, and ``acl`` (a Zenoh ``access_control`` table,
    :func:`formation_mpc.runtime.security.access_control`) is enforced. ``lease_ms``: 1 s.
    """

    listen_ports: tuple[int, ...] = ()
    connect_ports: tuple[int, ...] = ()
    host: str = "127.0.0.1"
    lease_ms: int = 1000
    gossip: bool = True
    peers: tuple[tuple[str, int], ...] = ()
    tls: Any = None
    acl: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        for name in ("listen_ports", "connect_ports"):
            for p in getattr(self, name):
                if isinstance(p, bool) or not isinstance(p, int) or not 0 <= p < 65536:
                    raise InputError(name, f"ports must be integers in [0, 65535], got {p!r}")
        if 0 in self.connect_ports:
            raise InputError("connect_ports", "cannot connect to port 0")
        if not self.listen_ports and not self.connect_ports and not self.peers:
            raise InputError("listen_ports", "a peer needs a port to listen on or to connect to")
        if not isinstance(self.lease_ms, int) or self.lease_ms < 100:
            raise InputError("lease_ms", f"must be an integer ≥ 100, got {self.lease_ms!r}")
        if self.acl is not None and self.tls is None:
            raise InputError("acl", "access control by certificate needs TLS")
        for ep in (*self.listen_endpoints, *self.connect_endpoints):
            _check_endpoint(ep, self.tls is not None)

    @property
    def protocol(self) -> str:
        """``tls`` with keys, else ``tcp``."""
        return "tcp" if self.tls is None else "tls"

    @property
    def listen_endpoints(self) -> list[str]:
        """``<proto>/<host>:<port>`` for every listen port."""
        return [f"{self.protocol}/{self.host}:{p}" for p in self.listen_ports]

    @property
    def connect_endpoints(self) -> list[str]:
        """``<proto>/<host>:<port>`` for every peer to connect to."""
        pairs = [("127.0.0.1", p) for p in self.connect_ports] + list(self.peers)
        return [f"{self.protocol}/{h}:{p}" for h, p in pairs]

    def config_entries(self) -> dict[str, str]:
        """The JSON5 values inserted into ``zenoh.Config`` (documented in docs/runtime.md)."""
        entries = {
            "mode": json.dumps("peer"),
            "listen/endpoints": json.dumps(
                self.listen_endpoints
                if self.tls is None
                else [
                    f"{e}#tls_handshake_timeout_ms={TLS_HANDSHAKE_TIMEOUT_MS}"
                    for e in self.listen_endpoints
                ]
            ),
            "connect/endpoints": json.dumps(self.connect_endpoints),
            "scouting/multicast/enabled": "false",
            "scouting/gossip/enabled": json.dumps(self.gossip),
            "transport/link/tx/lease": str(self.lease_ms),
        }
        if self.tls is not None:
            t = self.tls
            entries.update(
                {
                    "transport/link/protocols": json.dumps(["tls"]),
                    "transport/link/tls/root_ca_certificate": json.dumps(str(t.ca)),
                    "transport/link/tls/listen_certificate": json.dumps(str(t.certificate)),
                    "transport/link/tls/listen_private_key": json.dumps(str(t.private_key)),
                    "transport/link/tls/connect_certificate": json.dumps(str(t.certificate)),
                    "transport/link/tls/connect_private_key": json.dumps(str(t.private_key)),
                    "transport/link/tls/enable_mtls": "true",
                    "transport/link/tls/verify_name_on_connect": "false",
                    **FLOOD_LIMITS,
                }
            )
        if self.acl is not None:
            entries["access_control"] = json.dumps(self.acl)
        return entries
