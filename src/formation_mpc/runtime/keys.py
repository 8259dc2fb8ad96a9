"""A fleet's keys and certificates (``formation-mpc keys init|rotate``; docs/security.md).

Layout of a keys directory ``DIR`` (what the processes read; secrets mode 0600, the identity
directories 0700)::

    ca.pem                 the fleet CA certificate (every process: the TLS root)
    fleet.json             fleet name and the identities in index order (public)
    <identity>/auth.json   the identity's HMAC keys K[me→b] and K[a→me] (onboard/auth.py)
    <identity>/cert.pem    its TLS certificate, CN = the identity, signed by the CA
    <identity>/key.pem     its TLS private key (ECDSA P-256)

The CA's private key is never in ``DIR``: ``init_keys(..., ca_key_dir=CA)`` writes it to
``CA/ca-key.pem`` (directory 0700, file 0600; keep it offline: it is needed only to issue
certificates, :func:`rotate_keys`), and without ``ca_key_dir`` it is not kept at all (an
ephemeral fleet). :func:`tls_files` refuses a keys directory that holds ``ca-key.pem``.

Deploy ``ca.pem`` and the identity's own directory on each machine, nothing else. The
certificates carry the identity as common name, which Zenoh's access control matches
(``cert_common_names``). Uses :mod:`cryptography` (imported here only, never on the vehicle's
message path).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import secrets
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from formation_mpc.errors import InputError
from formation_mpc.onboard.auth import KEY_FILE, check_private, load_keyring

__all__ = [
    "CA_KEY_FILE",
    "COORDINATOR",
    "PLANT",
    "TlsFiles",
    "init_keys",
    "rotate_keys",
    "tls_files",
]

COORDINATOR = "coordinator"
PLANT = "plant"  # the plant stand-in (runtime.plant_node): its own certificate and HMAC keys
CA_KEY_FILE = "ca-key.pem"
_VALID_DAYS = 365


@dataclass(frozen=True)
class TlsFiles:
    """The TLS files of one identity (paths as Zenoh's ``transport/link/tls`` wants them)."""

    ca: Path
    certificate: Path
    private_key: Path


_CN_OID = bytes.fromhex("0603550403")  # 2.5.4.3, commonName
_ECDSA_SHA256 = bytes.fromhex("06082a8648ce3d040302")  # 1.2.840.10045.4.3.2


def _tlv(data: bytes, i: int) -> tuple[int, int, int]:
    """DER at ``data[i]``: (tag, start of the value, end of the value)."""
    tag, n = data[i], data[i + 1]
    j = i + 2
    if n & 0x80:
        k = n & 0x7F
        n = int.from_bytes(data[j : j + k], "big")
        j += k
    if j + n > len(data):
        raise ValueError("truncated DER")
    return tag, j, j + n


def _children(data: bytes, start: int, end: int) -> list[tuple[int, int, int, int]]:
    """(tag, value start, value end, element start) of every element in a constructed value."""
    out, i = [], start
    while i < end:
        tag, a, b = _tlv(data, i)
        out.append((tag, a, b, i))
        i = b
    return out


@dataclass(frozen=True)
class _Cert:
    """The fields of an X.509 certificate the start-up checks need (read with a small DER
    walker: :mod:`cryptography.x509` alone costs ~30 ms to import, the budget is 50 ms)."""

    tbs: bytes
    algorithm: bytes
    signature: bytes
    issuer: bytes
    subject: bytes
    common_name: str | None
    not_before: dt.datetime
    not_after: dt.datetime
    spki: bytes


def _time(data: bytes, tag: int, a: int, b: int) -> dt.datetime:
    text = data[a:b].decode("ascii")
    fmt = "%y%m%d%H%M%SZ" if tag == 0x17 else "%Y%m%d%H%M%SZ"
    return dt.datetime.strptime(text, fmt).replace(tzinfo=dt.UTC)


def _read_cert(path: Path) -> _Cert:
    import base64

    text = path.read_text(encoding="ascii", errors="replace")
    try:
        body = text.split("-----BEGIN CERTIFICATE-----", 1)[1].split("-----END CERTIFICATE", 1)[0]
        der = base64.b64decode("".join(body.split()), validate=True)
        _, a, b = _tlv(der, 0)
        (_, ta, tb, t0), (_, aa, ab, _), (_, sa, sb, _) = _children(der, a, b)[:3]
        tbs = _children(der, ta, tb)
        if tbs[0][0] == 0xA0:  # [0] version
            tbs = tbs[1:]
        issuer, validity, subject, spki = tbs[2], tbs[3], tbs[4], tbs[5]
        cn = None
        for _, ra, rb, _ in _children(der, subject[1], subject[2]):  # RDN sets
            for _, xa, xb, _ in _children(der, ra, rb):  # AttributeTypeAndValue
                oid, value = _children(der, xa, xb)[:2]
                if der[oid[3] : oid[2]] == _CN_OID:
                    cn = der[value[1] : value[2]].decode("utf-8")
        nb, na = _children(der, validity[1], validity[2])[:2]
        return _Cert(
            tbs=der[t0:tb],
            algorithm=der[aa:ab],
            signature=der[sa + 1 : sb],  # BIT STRING: skip the unused-bits byte
            issuer=der[issuer[3] : issuer[2]],
            subject=der[subject[3] : subject[2]],
            common_name=cn,
            not_before=_time(der, nb[0], nb[1], nb[2]),
            not_after=_time(der, na[0], na[1], na[2]),
            spki=der[spki[3] : spki[2]],
        )
    except (IndexError, ValueError, UnicodeDecodeError) as exc:
        raise InputError("--keys", f"{path}: not a PEM certificate ({exc})") from None


def tls_files(directory: Path, identity: str) -> TlsFiles:
    """The identity's TLS files in a keys directory, checked before any link is made.

    Refused with one line (:class:`InputError` on ``--keys``): a missing file; ``ca-key.pem``
    in the directory; the identity's directory or ``key.pem`` readable by group or others; a
    certificate whose CN is not ``identity``, that ``ca.pem`` did not sign or that is outside
    its validity; a private key that is not the certificate's.
    """
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    d = Path(directory)
    files = TlsFiles(d / "ca.pem", d / identity / "cert.pem", d / identity / "key.pem")
    for p in (files.ca, files.certificate, files.private_key):
        if not p.is_file():
            raise InputError("--keys", f"{p} not found (run: formation-mpc keys init DIR)")
    if (d / CA_KEY_FILE).exists():
        raise InputError(
            "--keys",
            f"{d / CA_KEY_FILE}: the CA's private key must not be in a keys directory a process "
            "reads: move it offline (formation-mpc keys init DIR --ca-dir CA keeps it apart)",
        )
    check_private(d / identity, directory=True)
    check_private(files.private_key)
    ca, cert = _read_cert(files.ca), _read_cert(files.certificate)
    if cert.common_name != identity:
        raise InputError(
            "--keys",
            f"{files.certificate} is the certificate of {cert.common_name!r}, not of {identity!r}",
        )
    unsigned = InputError("--keys", f"{files.certificate} is not signed by {files.ca}")
    if cert.issuer != ca.subject or _ECDSA_SHA256 not in cert.algorithm:
        raise unsigned
    try:
        ca_key = serialization.load_der_public_key(ca.spki)
        if not isinstance(ca_key, ec.EllipticCurvePublicKey):
            raise unsigned
        ca_key.verify(cert.signature, cert.tbs, ec.ECDSA(hashes.SHA256()))
    except (ValueError, InvalidSignature):
        raise unsigned from None
    now = dt.datetime.now(dt.UTC)
    if not cert.not_before <= now <= cert.not_after:
        raise InputError(
            "--keys",
            f"{files.certificate} is valid from {cert.not_before:%Y-%m-%d} to "
            f"{cert.not_after:%Y-%m-%d} (now {now:%Y-%m-%d}): "
            "formation-mpc keys rotate DIR --certificates",
        )
    try:
        key = serialization.load_pem_private_key(files.private_key.read_bytes(), None)
    except (ValueError, TypeError) as exc:
        raise InputError("--keys", f"{files.private_key}: not a PEM private key: {exc}") from None
    spki = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    if key.public_key().public_bytes(*spki) != cert.spki:
        raise InputError(
            "--keys", f"{files.private_key} does not belong to {files.certificate} (swapped keys?)"
        )
    return files


def _write(path: Path, data: bytes, secret: bool) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _private_dir(path: Path) -> None:
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(path, 0o700)


def _name(fleet: str, cn: str) -> Any:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, fleet),
            x509.NameAttribute(NameOID.COMMON_NAME, cn),
        ]
    )


def _validity() -> tuple[dt.datetime, dt.datetime]:
    now = dt.datetime.now(dt.UTC)
    return now - dt.timedelta(minutes=5), now + dt.timedelta(days=_VALID_DAYS)


def _leaf(d: Path, ident: str, fleet: str, ca_key: Any, ca_name: Any) -> None:
    """``d/<ident>/{cert,key}.pem``: a new key pair, its certificate signed by the CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    key = ec.generate_private_key(ec.SECP256R1())
    valid = _validity()
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(fleet, ident))
        .issuer_name(ca_name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid[0])
        .not_valid_after(valid[1])
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.SubjectAlternativeName([x509.DNSName(ident)]), critical=False)
        .add_extension(
            x509.ExtendedKeyUsage(
                [x509.ExtendedKeyUsageOID.SERVER_AUTH, x509.ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .sign(ca_key, hashes.SHA256())
    )
    pem = serialization.Encoding.PEM
    _private_dir(d / ident)
    _write(d / ident / "cert.pem", cert.public_bytes(pem), secret=False)
    pkcs8, none = serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    _write(d / ident / "key.pem", key.private_bytes(pem, pkcs8, none), secret=True)


def _hmac_keys(d: Path, fleet: str, ids: Sequence[str]) -> None:
    """``d/<id>/auth.json`` for every identity: fresh random 32-byte keys per directed pair."""
    pair = {(a, b): secrets.token_bytes(32) for a in ids for b in ids if a != b}
    for ident in ids:
        doc = {
            "version": 1,
            "fleet": fleet,
            "identity": ident,
            "identities": list(ids),
            "send": {b: pair[(ident, b)].hex() for b in ids if b != ident},
            "receive": {a: pair[(a, ident)].hex() for a in ids if a != ident},
        }
        _private_dir(d / ident)
        _write(d / ident / KEY_FILE, json.dumps(doc, indent=1).encode(), secret=True)


def _check_apart(d: Path, ca_key_dir: Path) -> None:
    a, b = d.resolve(), ca_key_dir.resolve()
    if a == b or a in b.parents or b in a.parents:
        raise InputError(
            "--ca-dir", f"{ca_key_dir} must be outside the keys directory {d} (and not contain it)"
        )


def init_keys(
    directory: Path,
    vehicle_ids: Sequence[str],
    fleet: str = "formation",
    ca_key_dir: Path | None = None,
) -> None:
    """Create a fleet's CA, one certificate and one HMAC key file per identity in ``directory``.

    The identities: ``coordinator``, the vehicles, ``plant`` (the plant stand-in).
    ``directory`` must not exist or be empty (keys are never overwritten). The CA's private key
    goes to ``ca_key_dir/ca-key.pem`` (a directory apart, 0700, the file 0600, never
    overwritten); with ``ca_key_dir=None`` it is not kept (nothing can be issued later).
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec

    d = Path(directory)
    if d.exists() and (not d.is_dir() or any(d.iterdir())):
        raise InputError("DIR", f"{d} exists and is not an empty directory")
    ids = (COORDINATOR, *vehicle_ids, PLANT)  # the plant last: the others' indices as before
    if len(set(ids)) != len(ids):
        raise InputError("vehicles", f"identities must be unique, got {list(ids)}")
    if ca_key_dir is not None:
        ca_key_dir = Path(ca_key_dir)
        _check_apart(d, ca_key_dir)
        if (ca_key_dir / CA_KEY_FILE).exists():
            raise InputError("--ca-dir", f"{ca_key_dir / CA_KEY_FILE} exists (never overwritten)")
    d.mkdir(parents=True, exist_ok=True)
    valid = _validity()
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = _name(fleet, f"{fleet} fleet CA")
    ca = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(valid[0])
        .not_valid_after(valid[1])
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(False, False, False, False, False, True, True, False, False), True
        )
        .sign(ca_key, hashes.SHA256())
    )
    pem = serialization.Encoding.PEM
    _write(d / "ca.pem", ca.public_bytes(pem), secret=False)
    if ca_key_dir is not None:
        _private_dir(ca_key_dir)
        pkcs8, none = serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        _write(ca_key_dir / CA_KEY_FILE, ca_key.private_bytes(pem, pkcs8, none), secret=True)
    for ident in ids:
        _leaf(d, ident, fleet, ca_key, ca_name)
    _hmac_keys(d, fleet, ids)
    fleet_doc = {"version": 1, "fleet": fleet, "identities": list(ids)}
    _write(d / "fleet.json", json.dumps(fleet_doc, indent=1).encode(), secret=False)


def rotate_keys(
    directory: Path, ca_key_dir: Path | None = None, certificates: bool = False
) -> Path:
    """Renew a fleet's keys in place; returns where the old ones were moved (``DIR.old-<UTC>``).

    New HMAC keys for every pair always; with ``certificates`` also a new key pair and
    certificate per identity, signed by the kept CA key (``ca_key_dir/ca-key.pem``, checked to
    be the key of ``DIR/ca.pem``), else the certificates are carried over. Written into a
    sibling ``DIR.new-<UTC>`` first, then swapped in by two renames: ``DIR`` is at every moment
    either the complete old or the complete new set (or briefly absent), never half written.
    The old set is kept (mode 0700) for a roll-back: delete it once the fleet runs on the new.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    d = Path(directory)
    try:
        doc = json.loads((d / "fleet.json").read_text(encoding="utf-8"))
        fleet, ids = str(doc["fleet"]), [str(i) for i in doc["identities"]]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError("DIR", f"{d / 'fleet.json'}: not a fleet's keys ({exc})") from None
    ca_key = ca_name = None
    if certificates:
        if ca_key_dir is None:
            raise InputError("--ca-dir", "new certificates need the CA's private key (--ca-dir)")
        _check_apart(d, Path(ca_key_dir))
        path = Path(ca_key_dir) / CA_KEY_FILE
        if not path.is_file():
            raise InputError("--ca-dir", f"{path} not found")
        check_private(path)
        try:
            ca_key = serialization.load_pem_private_key(path.read_bytes(), None)
        except (ValueError, TypeError) as exc:  # corrupt, or protected by a password
            why = f"{path}: not an unencrypted PEM private key ({exc})"
            raise InputError("--ca-dir", why) from None
        try:
            ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
        except (OSError, ValueError) as exc:
            raise InputError("DIR", f"{d / 'ca.pem'}: not a PEM certificate ({exc})") from None
        spki = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
        if ca_key.public_key().public_bytes(*spki) != ca.public_key().public_bytes(*spki):
            raise InputError("--ca-dir", f"{path} is not the key of {d / 'ca.pem'}")
        ca_name = ca.subject
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    new, old = d.with_name(f"{d.name}.new-{stamp}"), d.with_name(f"{d.name}.old-{stamp}")
    if new.exists() or old.exists():
        raise InputError("DIR", f"{new} or {old} exists (one rotation per second)")
    try:
        new.mkdir(mode=0o755)
        shutil.copy2(d / "ca.pem", new / "ca.pem")
        shutil.copy2(d / "fleet.json", new / "fleet.json")
        for ident in ids:
            if certificates:
                _leaf(new, ident, fleet, ca_key, ca_name)
            else:
                _private_dir(new / ident)
                for name in ("cert.pem", "key.pem"):
                    shutil.copy2(d / ident / name, new / ident / name)
        _hmac_keys(new, fleet, ids)
        for ident in ids:  # the new set must pass the start-up checks before it is swapped in
            tls_files(new, ident)
            load_keyring(new, ident)
    except BaseException:
        shutil.rmtree(new, ignore_errors=True)
        raise
    os.rename(d, old)
    os.rename(new, d)
    os.chmod(old, 0o700)
    return old
