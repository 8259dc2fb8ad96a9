"""Unauthenticated TCP connections at a keyed listener (issue 18 item 7; docs/security.md).

Measured with benchmarks/bench_connect_flood.py: Zenoh 1.10's TLS listener sleeps 100 ms
after every failed handshake (zenoh-link-tls ``accept_task``: ``TLS_ACCEPT_THROTTLE_TIME``,
fixed at build time), so N failed handshakes keep every new peer out for about N × 0.1 s,
whatever the configuration. What the configuration bounds is how long a silent connection may
hold a handshake slot (2 s instead of 10 s); the lockout itself is recorded as a strict xfail,
to turn into a failure (XPASS) the day a Zenoh release fixes it.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from formation_mpc.runtime.keys import init_keys, tls_files
from formation_mpc.runtime.launch import free_port
from formation_mpc.runtime.security import access_control
from formation_mpc.runtime.zenoh_config import TLS_HANDSHAKE_TIMEOUT_MS, ZenohSettings

IDS = ("coordinator", "v1", "plant")
KEY = "formation/flood/vehicle/v1/state"  # v1 may put it, the coordinator receives it


def session(settings: ZenohSettings) -> Any:
    config = zenoh.Config()
    for key, value in settings.config_entries().items():
        config.insert_json5(key, value)
    return zenoh.open(config)


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("flood") / "keys"
    init_keys(d, ["v1"])
    return d


@pytest.fixture
def listener(keys: Path) -> Iterator[tuple[int, threading.Event]]:
    port = free_port()
    tls = tls_files(keys, "coordinator")
    rx = session(ZenohSettings(listen_ports=(port,), tls=tls, acl=access_control(IDS)))
    got = threading.Event()
    sub = rx.declare_subscriber(KEY, lambda _s: got.set())
    try:
        yield port, got
    finally:
        sub.undeclare()
        rx.close()


def test_a_silent_connection_is_dropped_after_the_handshake_timeout(
    listener: tuple[int, threading.Event],
) -> None:
    """A TCP connection that never speaks TLS is closed by the listener after 2 s (Zenoh's
    default 10 s): tolerance 1.5-5 s for a loaded machine."""
    port, _ = listener
    with socket.create_connection(("127.0.0.1", port), timeout=15.0) as s:
        t0 = time.monotonic()
        assert s.recv(1) == b""  # the listener's close
        held = time.monotonic() - t0
    assert TLS_HANDSHAKE_TIMEOUT_MS == 2000
    assert 1.5 <= held <= 5.0, held


def first_delivery(keys: Path, port: int, got: threading.Event, bound: float) -> float:
    """Seconds from v1's session open to its first put delivered at the listener (or bound)."""
    tls = tls_files(keys, "v1")
    tx = session(ZenohSettings(connect_ports=(port,), tls=tls, acl=access_control(IDS)))
    try:
        start = time.monotonic()
        while not got.is_set() and time.monotonic() - start < bound:
            tx.put(KEY, b"x")
            got.wait(0.02)
        return time.monotonic() - start
    finally:
        tx.close()


def test_without_a_flood_a_valid_peer_gets_through_within_2_s(
    keys: Path, listener: tuple[int, threading.Event]
) -> None:
    port, got = listener
    assert first_delivery(keys, port, got, 10.0) < 2.0


@pytest.mark.xfail(
    strict=True,
    reason="Zenoh 1.10 TLS listener: 100 ms accept throttle per failed handshake (1,200 -> 120 s)",
)
@pytest.mark.slow
def test_a_valid_peer_gets_through_within_10_s_of_1200_connects(
    keys: Path, listener: tuple[int, threading.Event]
) -> None:
    """1,200 connect+close in ~1 s, then a valid peer's put must arrive within 10 s: unflooded
    it needs < 0.1 s (a loaded 2-core CI machine < 2 s, the test above); 10 s is "a few
    seconds" with a margin of 5 (measured: about 120 s on the old and on the new settings)."""
    port, got = listener
    t0 = time.monotonic()
    for i in range(1200):
        socket.create_connection(("127.0.0.1", port), timeout=2.0).close()
        pause = t0 + (i + 1) / 1200 - time.monotonic()
        if pause > 0:
            time.sleep(pause)
    assert first_delivery(keys, port, got, 10.0) < 10.0
