"""Zenoh access control of a fleet (docs/security.md): default deny, one allow list per identity.

mTLS admits any certificate of the fleet CA; the table admits traffic only from and to the
fleet's listed identities (subjects by certificate common name). ``default_permission`` is
``deny``: a CA-signed certificate with a common name not in the list (or a lost spare) gets
nothing in and nothing out, on any key, in any message kind.

Zenoh 1.x applies a rule on a transport whose remote peer matches the subject: ``ingress`` to
what the peer sends to this process, ``egress`` to what this process sends to the peer; a rule
allows a message when one of its ``key_exprs`` *includes* the message's key expression. Every
process enforces the same table, so each message is checked twice (the sender's egress towards
the receiver, the receiver's ingress from the sender). The run is the key's second chunk and a
rule matches every run (``*``). Per identity ``X``:

ingress (what ``X`` may send)
    - put: its own keys only: the coordinator ``formation/*/params``; vehicle ``<id>``
      ``formation/*/vehicle/<id>/state`` and ``formation/*/vehicle/<id>/schedule``; the plant
      ``formation/*/plant/*/pose``;
    - liveliness_token: its own ``formation/*/alive/<role>/...`` (coordinator and plant: any
      id chunk, a vehicle: its own id);
    - declare_subscriber, declare_liveliness_subscriber, liveliness_query: ``formation/**``.

egress (what may be sent to ``X``)
    - put: what its role consumes: the coordinator every vehicle's state; a vehicle the
      parameters, every vehicle's state (its parent's) and the plant's pose of itself only; the
      plant every vehicle's schedule;
    - liveliness_token: ``formation/*/alive/**``; declare_subscriber,
      declare_liveliness_subscriber, liveliness_query: ``formation/**``.

Nothing else (delete, query, reply, declare_queryable, any key outside ``formation/``) is
allowed. The keys are those of Zenoh 1.x's ``access_control`` section (``enabled``,
``default_permission``, ``rules`` with ``id``, ``messages``, ``flows``, ``permission``,
``key_exprs``; ``subjects`` with ``cert_common_names``; ``policies``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

from formation_mpc.errors import InputError

__all__ = ["access_control"]

_COORDINATOR = "coordinator"
_PLANT = "plant"
_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
_DECLARE = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]


def _rule(rule_id: str, messages: list[str], flow: str, keys: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": messages,
        "flows": [flow],
        "permission": "allow",
        "key_exprs": keys,
    }


def _own_keys(name: str) -> tuple[list[str], list[str]]:
    """The keys ``name`` may put on, and its liveliness tokens."""
    if name == _COORDINATOR:
        return ["formation/*/params"], ["formation/*/alive/coordinator/*"]
    if name == _PLANT:
        return ["formation/*/plant/*/pose"], ["formation/*/alive/plant/*"]
    return (
        [f"formation/*/vehicle/{name}/state", f"formation/*/vehicle/{name}/schedule"],
        [f"formation/*/alive/vehicle/{name}"],
    )


def _consumed_keys(name: str) -> list[str]:
    """The keys whose puts are sent to ``name`` (what its role subscribes to)."""
    if name == _COORDINATOR:
        return ["formation/*/vehicle/*/state"]
    if name == _PLANT:
        return ["formation/*/vehicle/*/schedule"]
    return ["formation/*/params", "formation/*/vehicle/*/state", f"formation/*/plant/{name}/pose"]


def access_control(identities: Sequence[str]) -> dict[str, Any]:
    """The ``access_control`` table for a fleet (``identities[0]`` is the coordinator)."""
    ids = list(identities)
    if not ids or ids[0] != _COORDINATOR or len(set(ids)) != len(ids):
        raise InputError("identities", "must start with 'coordinator' and be unique")
    for name in ids:
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise InputError("identities", f"must be letters, digits, '_' or '-', got {name!r}")
    shared = [
        _rule("declare-in", _DECLARE, "ingress", ["formation/**"]),
        _rule("declare-out", _DECLARE, "egress", ["formation/**"]),
        _rule("tokens-out", ["liveliness_token"], "egress", ["formation/*/alive/**"]),
    ]
    rules = list(shared)
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for i, name in enumerate(ids):
        puts, tokens = _own_keys(name)
        own = [
            _rule(f"put-in-{i}", ["put"], "ingress", puts),
            _rule(f"token-in-{i}", ["liveliness_token"], "ingress", tokens),
            _rule(f"put-out-{i}", ["put"], "egress", _consumed_keys(name)),
        ]
        rules += own
        subjects.append({"id": f"cn-{i}", "cert_common_names": [name]})
        policies.append(
            {
                "id": f"identity-{i}",
                "rules": [r["id"] for r in (*shared, *own)],
                "subjects": [f"cn-{i}"],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
