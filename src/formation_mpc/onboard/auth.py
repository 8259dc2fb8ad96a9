"""End-to-end message authentication (docs/security.md): HMAC-SHA256 tags, one per receiver.

Standard library only (:mod:`hmac`, :mod:`hashlib`), so the vehicle side stays numpy + stdlib.

Every fleet identity (``coordinator`` and each vehicle id; ``identities[i]`` has index ``i``)
holds a random 32-byte key ``K[a→b]`` for every directed pair it is part of, and nothing else
(``formation-mpc keys init`` writes one key file per identity). A sender appends to the message
frame (:mod:`formation_mpc.onboard.messages`, CRC included) a trailer::

    offset size      field
    0      4         magic     b"FMAC"
    4      2         uint16    sender identity index
    6      2         uint16    n, number of tags
    8      18·n      n × (uint16 receiver index, 16-byte tag)

with ``tag[r] = HMAC-SHA256(K[sender→r], frame ‖ magic ‖ sender)[:16]`` (128-bit truncation, as
RFC 4868). A receiver ``r`` checks only its own tag with ``K[sender→r]``, which nobody but the
sender and ``r`` holds: another vehicle can neither forge the coordinator's commands nor a
sibling's state, and an outsider can forge nothing. Replays are rejected by the parameter filter
(newer ``(epoch, seq)`` only, send time within the age limit) after authentication.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import struct
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from formation_mpc.errors import InputError

__all__ = [
    "AUTH_MAGIC",
    "KEY_FILE",
    "TAG_SIZE",
    "AuthError",
    "KeyRing",
    "check_private",
    "load_keyring",
    "trailer_size",
]

AUTH_MAGIC = b"FMAC"
TAG_SIZE = 16
KEY_FILE = "auth.json"
_HEAD = struct.Struct("<4sHH")
_ENTRY = struct.Struct(f"<H{TAG_SIZE}s")
_MAX_TAGS = 1024
KEY_BYTES = 32


def trailer_size(n_tags: int) -> int:
    """Bytes the trailer adds for ``n_tags`` receivers."""
    return _HEAD.size + n_tags * _ENTRY.size


class AuthError(Exception):
    """A message that is not authentic; ``reason`` is the counter's name."""

    def __init__(self, reason: str) -> None:
        self.reason = reason
        super().__init__(reason)


@dataclass(frozen=True)
class KeyRing:
    """One identity's keys: ``send[b] = K[me→b]``, ``receive[a] = K[a→me]``."""

    fleet: str
    identity: str
    identities: tuple[str, ...]
    send: Mapping[str, bytes]
    receive: Mapping[str, bytes]

    def __post_init__(self) -> None:
        if self.identity not in self.identities:
            raise InputError("keys.identity", f"{self.identity!r} is not in the fleet")
        if len(set(self.identities)) != len(self.identities):
            raise InputError("keys.identities", "identities must be unique")
        for name, table in (("keys.send", self.send), ("keys.receive", self.receive)):
            for peer, key in table.items():
                if peer not in self.identities or len(key) < 32:
                    raise InputError(name, f"bad key for {peer!r} (unknown peer or < 32 bytes)")

    @property
    def index(self) -> int:
        """This identity's index."""
        return self.identities.index(self.identity)

    def seal(self, frame: bytes, receivers: Iterable[str]) -> bytes:
        """``frame`` plus the trailer with one tag for every receiver."""
        me = self.index
        signed = frame + AUTH_MAGIC + struct.pack("<H", me)
        entries = []
        for r in receivers:
            key = self.send.get(r)
            if key is None:
                raise InputError("keys.send", f"no key from {self.identity!r} to {r!r}")
            tag = hmac.new(key, signed, hashlib.sha256).digest()[:TAG_SIZE]
            entries.append(_ENTRY.pack(self.identities.index(r), tag))
        return frame + _HEAD.pack(AUTH_MAGIC, me, len(entries)) + b"".join(entries)

    def open(self, data: bytes, frame_size: int, sender: str | None = None) -> tuple[bytes, str]:
        """The frame and the sender's identity of an authentic message; :class:`AuthError` else.

        ``frame_size``: the frame's length for its kind; ``sender``: the identity the key
        expression allows (``None``: any). Constant-time tag comparison.
        """
        if len(data) < frame_size + _HEAD.size:
            raise AuthError("unauthenticated")
        magic, idx, n = _HEAD.unpack_from(data, frame_size)
        if magic != AUTH_MAGIC:
            raise AuthError("unauthenticated")
        if n > _MAX_TAGS or len(data) != frame_size + trailer_size(n):
            raise AuthError("bad-trailer")
        if idx >= len(self.identities):
            raise AuthError("unknown-sender")
        name = self.identities[idx]
        if sender is not None and name != sender:
            raise AuthError("wrong-sender")
        key = self.receive.get(name)
        if key is None:
            raise AuthError("unknown-sender")
        me = self.index
        for i in range(n):
            r, tag = _ENTRY.unpack_from(data, frame_size + _HEAD.size + i * _ENTRY.size)
            if r != me:
                continue
            signed = data[:frame_size] + AUTH_MAGIC + struct.pack("<H", idx)
            good = hmac.new(key, signed, hashlib.sha256).digest()[:TAG_SIZE]
            if not hmac.compare_digest(good, tag):
                raise AuthError("bad-mac")
            return bytes(data[:frame_size]), name
        raise AuthError("no-tag")


def check_private(path: Path, directory: bool = False) -> None:
    """Refuse a secret file (or a directory of secrets) that group or others may read."""
    if os.name != "posix":
        return
    mode = path.stat().st_mode & 0o777
    if mode & 0o077:
        want = "700" if directory else "600"
        raise InputError(
            "--keys", f"{path} is readable by others (mode {mode:04o}): chmod {want} {path}"
        )


def _hex_table(doc: object, field: str, path: Path, peers: Iterable[str]) -> dict[str, bytes]:
    """``{peer: key}``: one 32-byte hex key for every other identity, nothing else."""
    if not isinstance(doc, dict):
        raise InputError(field, f"{path}: must be a table of hex keys")
    want = set(peers)
    if set(doc) != want:
        missing, extra = sorted(want - set(doc)), sorted(set(doc) - want)
        raise InputError(
            field, f"{path}: keys for {sorted(want)} expected (missing {missing}, unknown {extra})"
        )
    out: dict[str, bytes] = {}
    for peer, value in doc.items():
        try:
            key = bytes.fromhex(str(value))
        except ValueError:
            raise InputError(f"{field}.{peer}", f"{path}: not hexadecimal") from None
        if len(key) != KEY_BYTES:
            raise InputError(
                f"{field}.{peer}",
                f"{path}: {len(key)} bytes, expected {KEY_BYTES} (truncated? copy the key "
                "file again or run formation-mpc keys rotate)",
            )
        out[str(peer)] = key
    return out


def load_keyring(directory: Path, identity: str) -> KeyRing:
    """``DIR/<identity>/auth.json`` as written by ``formation-mpc keys init``, checked.

    Refused with one line: a missing file; the file or the identity's directory readable by
    group or others (0600, 0700 wanted); a file of another identity; a key that is not 32
    bytes of hex, missing or for an unknown peer (the field is named, e.g. ``keys.send.v2``).
    """
    path = Path(directory) / identity / KEY_FILE
    if not path.is_file():
        raise InputError("--keys", f"{path} not found (run: formation-mpc keys init DIR)")
    check_private(path.parent, directory=True)
    check_private(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError("--keys", f"{path}: {exc}") from None
    if not isinstance(doc, dict) or doc.get("version") != 1:
        raise InputError("--keys", f"{path}: not a version-1 key file")
    ids = doc.get("identities")
    if not isinstance(ids, list) or not all(isinstance(v, str) for v in ids):
        raise InputError("keys.identities", f"{path}: must be a list of names")
    if doc.get("identity") != identity:
        raise InputError(
            "keys.identity", f"{path} belongs to {doc.get('identity')!r}, not to {identity!r}"
        )
    if identity not in ids or len(set(ids)) != len(ids):
        raise InputError("keys.identities", f"{path}: {identity!r} not listed once in {ids}")
    peers = [i for i in ids if i != identity]
    return KeyRing(
        fleet=str(doc.get("fleet", "")),
        identity=identity,
        identities=tuple(ids),
        send=_hex_table(doc.get("send"), "keys.send", path, peers),
        receive=_hex_table(doc.get("receive"), "keys.receive", path, peers),
    )
