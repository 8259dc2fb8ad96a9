"""The fleet's Zenoh access control, default deny (issue 18; docs/security.md), over real
sessions on loopback TLS in this process: every genuine kind of traffic is delivered, a
vehicle's forgeries are not, and a certificate of the fleet CA with an unlisted common name
gets nothing in or out on any key.

The keys are written out here in the run-scoped layout (``formation/<run>/...``), not taken from
the bus: the table must match the layout itself. Every wait polls against a deadline.
"""

from __future__ import annotations

import datetime as dt
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID

from formation_mpc.errors import InputError
from formation_mpc.runtime.keys import CA_KEY_FILE, TlsFiles, init_keys, tls_files
from formation_mpc.runtime.security import access_control
from formation_mpc.runtime.zenoh_config import ZenohSettings

RUN = "acl-test"
VEHICLES = ("v1", "v2")
FLEET = ("coordinator", *VEHICLES, "plant")
PARAMS = f"formation/{RUN}/params"


def state(v: str) -> str:
    return f"formation/{RUN}/vehicle/{v}/state"


def schedule(v: str) -> str:
    return f"formation/{RUN}/vehicle/{v}/schedule"


def pose(v: str) -> str:
    return f"formation/{RUN}/plant/{v}/pose"


def alive(role: str, ident: str) -> str:
    return f"formation/{RUN}/alive/{role}/{ident}"


EVERY_KEY = (PARAMS, state("v1"), schedule("v1"), pose("v1"), state("v2"), pose("v2"))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def poll(predicate: Callable[[], bool], timeout: float, poll_s: float = 0.01) -> bool:
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() >= end:
            return False
        time.sleep(poll_s)
    return True


def issue(ca_key_pem: Path, ca_pem: Path, cn: str, out: Path) -> TlsFiles:
    """A certificate with common name ``cn`` signed by the fleet's CA (an unlisted identity)."""
    ca_key = serialization.load_pem_private_key(ca_key_pem.read_bytes(), None)
    assert isinstance(ca_key, ec.EllipticCurvePrivateKey)
    ca = x509.load_pem_x509_certificate(ca_pem.read_bytes())
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.SubjectAlternativeName([x509.DNSName(cn)]), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    out.mkdir(mode=0o700)
    (out / "cert.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    pkcs8 = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    (out / "key.pem").write_bytes(pkcs8)
    return TlsFiles(ca_pem, out / "cert.pem", out / "key.pem")


class Peer:
    """A raw Zenoh session with the fleet's settings; counts what reaches its subscribers."""

    def __init__(self, name: str, settings: ZenohSettings) -> None:
        self.name = name
        config = zenoh.Config()
        for key, value in settings.config_entries().items():
            config.insert_json5(key, value)
        self.session: Any = zenoh.open(config)
        self.got: list[tuple[str, bytes]] = []
        self.tokens: set[str] = set()
        self.token_events: list[str] = []
        self._lock = threading.Lock()
        self._entities: list[Any] = []

    def subscribe(self, expr: str) -> None:
        def store(sample: Any) -> None:
            with self._lock:
                self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

        self._entities.append(self.session.declare_subscriber(expr, store))

    def watch(self, expr: str) -> None:
        def note(sample: Any) -> None:
            with self._lock:
                key = str(sample.key_expr)
                self.token_events.append(key)
                if sample.kind == zenoh.SampleKind.PUT:
                    self.tokens.add(key)
                else:
                    self.tokens.discard(key)

        sub = self.session.liveliness().declare_subscriber(expr, note, history=True)
        self._entities.append(sub)

    def token(self, key: str) -> None:
        self._entities.append(self.session.liveliness().declare_token(key))

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)

    def count(self, key: str, prefix: bytes) -> int:
        with self._lock:
            return sum(k == key and p.startswith(prefix) for k, p in self.got)

    def close(self) -> None:
        for e in self._entities:
            e.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, TlsFiles]:
    root = tmp_path_factory.mktemp("acl")
    init_keys(root / "keys", list(VEHICLES), ca_key_dir=root / "ca")
    intruder = issue(root / "ca" / CA_KEY_FILE, root / "keys" / "ca.pem", "intruder", root / "x")
    return root / "keys", intruder


@pytest.fixture
def peers(fleet: tuple[Path, TlsFiles]) -> Iterator[dict[str, Peer]]:
    keydir, intruder_tls = fleet
    acl = access_control(FLEET)
    port = free_port()
    opened: dict[str, Peer] = {}
    try:
        opened["coordinator"] = Peer(
            "coordinator",
            ZenohSettings(listen_ports=(port,), tls=tls_files(keydir, "coordinator"), acl=acl),
        )
        for ident in (*VEHICLES, "plant", "intruder"):
            tls = intruder_tls if ident == "intruder" else tls_files(keydir, ident)
            settings = ZenohSettings(listen_ports=(0,), connect_ports=(port,), tls=tls, acl=acl)
            opened[ident] = Peer(ident, settings)
        yield opened
    finally:
        for p in opened.values():
            p.close()


def test_default_deny_delivers_genuine_traffic_only(peers: dict[str, Peer]) -> None:
    c, v1, v2, plant, intruder = (peers[i] for i in (*FLEET, "intruder"))
    for p in peers.values():  # everyone listens on everything it may declare
        p.subscribe(f"formation/{RUN}/**")
        p.watch(f"formation/{RUN}/alive/**")
    c.token(alive("coordinator", "0"))
    v1.token(alive("vehicle", "v1"))
    plant.token(alive("plant", "0"))
    v2.token(alive("vehicle", "v2"))  # its own
    forged_tokens = {alive("coordinator", "9"), alive("vehicle", "v3"), alive("plant", "9")}
    for key in forged_tokens:  # v2 forging the coordinator's, another vehicle's, the plant's
        v2.token(key)
    intruder_tokens = {*forged_tokens, alive("vehicle", "v1"), alive("vehicle", "intruder")}
    for key in intruder_tokens:
        intruder.token(key)
    genuine = [  # (sender, key, receiver that consumes it)
        (c, PARAMS, v1),
        (c, PARAMS, v2),
        (v1, state("v1"), c),
        (v1, state("v1"), v2),  # a parent's state to its child
        (v1, schedule("v1"), plant),
        (plant, pose("v1"), v1),
    ]

    sends = list(dict.fromkeys((sender, key) for sender, key, _ in genuine))

    def all_arrive() -> bool:
        for sender, key in sends:
            sender.put(key, b"warm-up")
        time.sleep(0.05)
        return all(rx.count(key, b"warm-up") > 0 for _, key, rx in genuine)

    assert poll(all_arrive, 20.0, 0.0)
    forged = [(v2, k) for k in (PARAMS, state("v1"), schedule("v1"), pose("v1"))]
    forged += [(v1, PARAMS), (v1, pose("v1")), (plant, PARAMS), (c, state("v1"))]
    forged += [(intruder, k) for k in EVERY_KEY]
    n = 20
    for i in range(n):
        for sender, key in forged:  # first, so anything they could reach arrives before
            sender.put(key, b"forged-by-" + sender.name.encode())
        for sender, key in sends:
            sender.put(key, b"genuine-%d" % i)
        time.sleep(0.01)
    last = b"genuine-%d" % (n - 1)
    assert poll(lambda: all(rx.count(k, last) for _, k, rx in genuine), 10.0)
    time.sleep(0.3)  # anything forged, sent before the last genuine, has had its chance

    for _, key, rx in genuine:  # every genuine message, once
        assert rx.count(key, b"genuine-") == n
    # nothing forged reached anyone; the intruder got nothing at all
    # (a session's own subscriber sees its own puts: Zenoh delivers those locally)
    reached = {
        (p.name, s.name, k): p.count(k, b"forged-by-" + s.name.encode())
        for p in peers.values()
        for s, k in forged
        if p is not s
    }
    assert sum(reached.values()) == 0, {k: n for k, n in reached.items() if n}
    assert [k for k, _ in intruder.got if not k.startswith("formation/" + RUN)] == []
    assert {p for _, p in intruder.got} == {b"forged-by-intruder"}  # its own, locally

    # a vehicle gets its own pose only; the plant no state, the coordinator no schedule
    assert v2.count(pose("v1"), b"genuine-") == 0
    assert plant.count(state("v1"), b"genuine-") == 0
    assert c.count(schedule("v1"), b"genuine-") == 0
    listed = {alive("coordinator", "0"), alive("vehicle", "v1"), alive("vehicle", "v2")}
    listed.add(alive("plant", "0"))
    seen = {  # a session's liveliness subscriber sees its own tokens too
        "coordinator": listed,
        "v1": listed,
        "v2": listed | forged_tokens,
        "plant": listed,
        "intruder": intruder_tokens,
    }
    assert poll(lambda: all(peers[i].tokens == t for i, t in seen.items()), 5.0), {
        i: sorted(p.tokens) for i, p in peers.items()
    }


def test_access_control_refuses_a_malformed_fleet() -> None:
    with pytest.raises(InputError, match=r"^identities: must start with 'coordinator'"):
        access_control(["v1", "coordinator"])
    with pytest.raises(InputError, match=r"^identities: must be letters"):
        access_control(["coordinator", "v/1"])
