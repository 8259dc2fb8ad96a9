"""A fleet's keys are safe by default (issue 18; docs/security.md): the CA key apart, every
secret's mode checked, swapped or truncated keys refused at start-up with one line, and
``keys rotate`` renews them whole."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from formation_mpc.errors import InputError
from formation_mpc.onboard.auth import AuthError, load_keyring
from formation_mpc.runtime.keys import CA_KEY_FILE, init_keys, rotate_keys, tls_files

IDS = ("coordinator", "v1", "v2", "plant")


@pytest.fixture
def fleet(tmp_path: Path) -> Path:
    init_keys(tmp_path / "keys", ["v1", "v2"], ca_key_dir=tmp_path / "ca")
    return tmp_path / "keys"


def refused(directory: Path, identity: str) -> str:
    """The one-line refusal of ``identity``'s start-up checks (keyring, then TLS files)."""
    with pytest.raises(InputError) as exc:
        load_keyring(directory, identity)
        tls_files(directory, identity)
    text = str(exc.value)
    assert "\n" not in text
    return text


def test_the_ca_key_is_kept_apart_or_not_at_all(tmp_path: Path, fleet: Path) -> None:
    ca_key = tmp_path / "ca" / CA_KEY_FILE
    assert ca_key.stat().st_mode & 0o777 == 0o600
    assert ca_key.parent.stat().st_mode & 0o777 == 0o700
    assert sorted(p.name for p in fleet.iterdir()) == ["ca.pem", "coordinator", "fleet.json",
                                                       "plant", "v1", "v2"]  # fmt: skip
    for ident in IDS:
        assert (fleet / ident).stat().st_mode & 0o777 == 0o700
        for name in ("auth.json", "key.pem"):
            assert (fleet / ident / name).stat().st_mode & 0o777 == 0o600
        assert tls_files(fleet, ident).certificate == fleet / ident / "cert.pem"
    # an ephemeral fleet (positional call of before): no CA key anywhere
    init_keys(tmp_path / "eph", ["v1"], "formation")
    assert list(tmp_path.glob(f"**/eph*/**/{CA_KEY_FILE}")) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ca", "eph", "keys"]
    # never overwritten, never inside the keys directory
    with pytest.raises(InputError, match=r"^--ca-dir: .*ca-key.pem exists"):
        init_keys(tmp_path / "k2", ["v1"], ca_key_dir=tmp_path / "ca")
    with pytest.raises(InputError, match=r"^--ca-dir: .* must be outside the keys directory"):
        init_keys(tmp_path / "k3", ["v1"], ca_key_dir=tmp_path / "k3" / "ca")
    # a keys directory holding the CA key is refused by every process
    shutil.copy(ca_key, fleet / CA_KEY_FILE)
    assert refused(fleet, "v1") == (
        f"--keys: {fleet / CA_KEY_FILE}: the CA's private key must not be in a keys directory "
        "a process reads: move it offline (formation-mpc keys init DIR --ca-dir CA keeps it "
        "apart)"
    )


@pytest.mark.parametrize(
    ("path", "mode", "want"),
    [("v1/auth.json", 0o644, "600"), ("v1/key.pem", 0o640, "600"), ("v1", 0o755, "700")],
)
def test_a_secret_readable_by_others_is_refused(
    fleet: Path, path: str, mode: int, want: str
) -> None:
    os.chmod(fleet / path, mode)
    p = fleet / path
    assert refused(fleet, "v1") == (
        f"--keys: {p} is readable by others (mode {mode:04o}): chmod {want} {p}"
    )


def test_swapped_truncated_and_foreign_keys_are_refused(tmp_path: Path, fleet: Path) -> None:
    # v2's certificate and key in v1's directory
    for name in ("cert.pem", "key.pem"):
        shutil.copy(fleet / "v2" / name, fleet / "v1" / name)
    assert refused(fleet, "v1") == (
        f"--keys: {fleet / 'v1' / 'cert.pem'} is the certificate of 'v2', not of 'v1'"
    )
    shutil.copy(fleet / "v2" / "auth.json", fleet / "v1" / "auth.json")
    assert refused(fleet, "v1") == (
        f"keys.identity: {fleet / 'v1' / 'auth.json'} belongs to 'v2', not to 'v1'"
    )
    # v1's certificate with v2's private key
    init_keys(tmp_path / "fresh", ["v1", "v2"])
    shutil.copy(tmp_path / "fresh" / "v1" / "cert.pem", fleet / "v2" / "cert.pem")
    assert refused(fleet, "v2").startswith(f"--keys: {fleet / 'v2' / 'cert.pem'} is the cert")
    shutil.copy(tmp_path / "fresh" / "v2" / "cert.pem", fleet / "v2" / "cert.pem")
    assert refused(fleet, "v2") == (
        f"--keys: {fleet / 'v2' / 'cert.pem'} is not signed by {fleet / 'ca.pem'}"
    )
    shutil.copy(tmp_path / "fresh" / "ca.pem", fleet / "ca.pem")  # now signed, key not its own
    assert refused(fleet, "v2") == (
        f"--keys: {fleet / 'v2' / 'key.pem'} does not belong to {fleet / 'v2' / 'cert.pem'} "
        "(swapped keys?)"
    )
    # a truncated HMAC key names its field
    doc = json.loads((tmp_path / "fresh" / "v1" / "auth.json").read_text())
    doc["receive"]["coordinator"] = doc["receive"]["coordinator"][:40]
    (tmp_path / "fresh" / "v1" / "auth.json").write_text(json.dumps(doc))
    p = tmp_path / "fresh" / "v1" / "auth.json"
    assert refused(tmp_path / "fresh", "v1") == (
        f"keys.receive.coordinator: {p}: 20 bytes, expected 32 (truncated? copy the key file "
        "again or run formation-mpc keys rotate)"
    )
    del doc["send"]["plant"]
    p.write_text(json.dumps(doc))
    assert refused(tmp_path / "fresh", "v1").startswith(
        f"keys.send: {p}: keys for ['coordinator', 'plant', 'v2'] expected (missing ['plant']"
    )


def test_rotate_renews_every_key_and_swaps_the_directory_whole(tmp_path: Path, fleet: Path) -> None:
    old_c, old_v1 = load_keyring(fleet, "coordinator"), load_keyring(fleet, "v1")
    old_cert = (fleet / "v1" / "cert.pem").read_bytes()
    tag = old_c.seal(b"frame", ["v1"])
    moved = rotate_keys(fleet)
    assert moved.name.startswith("keys.old-") and moved.stat().st_mode & 0o777 == 0o700
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ca", "keys", moved.name]
    new_c, new_v1 = load_keyring(fleet, "coordinator"), load_keyring(fleet, "v1")
    pairs = [(a, b) for a in IDS for b in IDS if a != b]
    old_keys = {(a, b): load_keyring(moved, a).send[b] for a, b in pairs}
    new_keys = {(a, b): load_keyring(fleet, a).send[b] for a, b in pairs}
    assert all(old_keys[p] != new_keys[p] for p in pairs)  # every pair renewed
    assert all(load_keyring(fleet, b).receive[a] == new_keys[(a, b)] for a, b in pairs)
    with pytest.raises(AuthError, match="bad-mac"):  # an old tag no longer verifies
        new_v1.open(tag, 5, "coordinator")
    assert old_v1.open(tag, 5, "coordinator") == (b"frame", "coordinator")
    assert new_v1.open(new_c.seal(b"frame", ["v1"]), 5, "coordinator") == (
        b"frame",
        "coordinator",
    )  # the fleet on the new keys works at the gate
    assert (fleet / "v1" / "cert.pem").read_bytes() == old_cert  # certificates carried over
    for ident in IDS:
        tls_files(fleet, ident)
    # with the CA key: new certificates too, still signed by ca.pem
    time.sleep(1.0)  # one rotation per second (the directory names carry the second)
    rotate_keys(fleet, tmp_path / "ca", certificates=True)
    assert (fleet / "v1" / "cert.pem").read_bytes() != old_cert
    for ident in IDS:
        assert tls_files(fleet, ident).private_key.stat().st_mode & 0o777 == 0o600
    with pytest.raises(InputError, match=r"^--ca-dir: new certificates need"):
        rotate_keys(fleet, None, certificates=True)
    before = sorted(p.name for p in tmp_path.iterdir())
    init_keys(tmp_path / "other", ["v1"], ca_key_dir=tmp_path / "other-ca")
    with pytest.raises(InputError, match=r"^--ca-dir: .* is not the key of "):
        rotate_keys(fleet, tmp_path / "other-ca", certificates=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*before, "other", "other-ca"])


def test_cli_keys_init_and_rotate(tmp_path: Path) -> None:
    cli = [sys.executable, "-m", "formation_mpc.cli"]
    run = subprocess.run([*cli, "keys", "init", str(tmp_path / "k")], capture_output=True,
                         text=True, check=True)  # fmt: skip
    assert (tmp_path / "k.ca" / CA_KEY_FILE).is_file() and "keep it offline" in run.stdout
    run = subprocess.run([*cli, "keys", "rotate", str(tmp_path / "k"), "--certificates"],
                         capture_output=True, text=True, check=True)  # fmt: skip
    assert "new HMAC keys and certificates" in run.stdout
    run = subprocess.run([*cli, "keys", "init", str(tmp_path / "e"), "--no-ca-key"],
                         capture_output=True, text=True, check=True)  # fmt: skip
    assert "no CA key kept" in run.stdout
    assert sorted(p.name for p in tmp_path.iterdir() if "old" not in p.name) == ["e", "k", "k.ca"]
