"""The message counts of a distributed run (docs/runtime.md, "run --distributed").

:func:`communication` compares what every receiver got (its ``[epoch, lo, hi, n]`` rows of
sequence numbers, :mod:`formation_mpc.runtime.tally`) with what each sender's report says it
published, and adds the rejections, the injected drops, latency, safe-mode and stale events.
The work is bounded by the number of rows and of recorded drops, never by a sequence range.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from typing import Any

import numpy as np

from formation_mpc.errors import InputError
from formation_mpc.onboard.modes import StateFlag

__all__ = ["COMM_KEYS", "communication"]

Report = Mapping[str, Any]

COMM_KEYS = (
    "messages_sent",
    "messages_lost",
    "messages_lost_params",
    "messages_superseded_params",
    "messages_superseded_states",
    "messages_lost_states",
    "messages_lost_schedules",
    "messages_lost_poses",
    "messages_sent_schedules",
    "messages_sent_poses",
    "messages_dropped_injected",
    "messages_rejected",
    "param_latency_ms_p50",
    "param_latency_ms_p99",
    "safe_mode_events",
    "stale_events",
)


def _t0(coordinators: Sequence[Report]) -> float:
    """The first period of the run: of the first coordinator, also when it was killed (a
    resumed coordinator carries it in its checkpoint)."""
    times = [c["log"]["sample_times"][0] for c in coordinators if c["log"]["sample_times"]]
    times += [c["t_start"] for c in coordinators if c.get("t_start") is not None]
    if not times:
        raise InputError("coordinator", "no coordinator ran a single period")
    return float(min(times))


def _transitions(
    flags: Sequence[int], times: Sequence[float], bit: int, lo: float, hi: float
) -> int:
    """Ticks in ``[lo, hi]`` at which ``bit`` came on after the vehicle's first active tick."""
    n, prev, active = 0, None, False
    for f, t in zip(flags, times, strict=True):
        on = bool(f & bit)
        if lo <= t <= hi and active and on and prev is False:
            n += 1
        active = active or not (f & StateFlag.SAFE_MODE)
        prev = on
    return n


def _spans(*row_sets: Sequence[Sequence[int]]) -> dict[int, tuple[int, int, int]]:
    """``[epoch, lo, hi, n]`` rows (queued, superseded, ...) merged per epoch: ``(lo, hi, n)``."""
    out: dict[int, tuple[int, int, int]] = {}
    for rows in row_sets:
        for epoch, lo, hi, n in rows:
            e = int(epoch)
            a, b, c = out.get(e, (int(lo), int(hi), 0))
            out[e] = (min(a, int(lo)), max(b, int(hi)), c + int(n))
    return out


def _missing(lo: int, hi: int, got: int, sent: int | None, gone: Collection[int] = ()) -> int:
    """Messages of one sender epoch a receiver did not get: the sequence numbers in ``[lo, hi]``
    (its lowest and highest received, ``hi`` clipped to the sender's last ``sent - 1``), less
    those the sender's own loss injection dropped (``gone``), less the ``got`` received.

    Arithmetic, never a loop over the range: the work is ``len(gone)`` whatever the numbers.
    """
    if sent is not None:
        hi = min(hi, sent - 1)
        got = min(got, max(0, hi - max(lo, 0) + 1))
    lo = max(lo, 0)
    if hi < lo:
        return 0
    expected = hi - lo + 1 - sum(1 for q in gone if lo <= int(q) <= hi)
    return max(0, expected - got)


def communication(
    coordinators: Sequence[Report],
    vehicles: Mapping[str, Sequence[Report]],
    duration: float,
    plants: Sequence[Report] = (),
) -> dict[str, Any]:
    """The message counts of the run (docs/runtime.md, "run --distributed").

    ``messages_lost``: messages a sender says it published (its report: its epoch and count,
    less its own injected drops) within the seq range a receiver got of that epoch, that the
    receiver did not get (less its injected incoming drops and the ones its full inbox dropped
    for a newer one: ``messages_superseded_params`` / ``_states``). Only a sender's report
    says what is genuine: a range of an epoch no sender reported (a forged one, a killed
    process without a report) counts nothing as lost, and a range is clipped to the sender's
    count (a stray seq far ahead cannot make thousands "lost"). Parameters: the coordinators
    to every vehicle; states: every vehicle to the coordinator, from its first period on.
    """
    t0 = _t0(coordinators)
    hi = t0 + duration
    sent = sum(int(c["messages"]) for c in coordinators)
    sent += sum(int(r["sent"]) for rs in vehicles.values() for r in rs)
    injected = sum(int(c["dropped_out"]) for c in coordinators)
    injected += sum(int(r["dropped_out"]) for rs in vehicles.values() for r in rs)
    published = {
        int(c["epoch"]): (int(c["messages"]), set(c["dropped_seqs"])) for c in coordinators
    }
    lost = superseded = 0
    rejected: dict[str, int] = {}

    def add(prefix: str, counts: Mapping[str, int]) -> None:
        for why, n in counts.items():
            # a docking message for another vehicle is not a rejection
            if why not in ("injected-loss", "other-target"):
                rejected[f"{prefix}:{why}"] = rejected.get(f"{prefix}:{why}", 0) + int(n)

    latency: list[float] = []
    safe = stale = 0
    for rs in vehicles.values():
        for r in rs:
            inj = int(r["gate_rejected"].get("injected-loss", 0))
            injected += inj + int(r["parent_gate_rejected"].get("injected-loss", 0))
            # queued and superseded messages (the inbox dropped an older one of a target for a
            # newer one: judged by its newer peer, not lost) per coordinator epoch
            missing = 0
            for epoch, (lo_s, hi_s, n) in _spans(
                r["param_seqs"], r.get("param_superseded", ())
            ).items():
                if epoch in published:
                    count, gone = published[epoch]
                    missing += _missing(lo_s, hi_s, n, count, gone)
            superseded += sum(int(q[3]) for q in r.get("param_superseded", ()))
            lost += max(0, missing - inj)
            add("params", r["gate_rejected"])
            add("parent-state", r["parent_gate_rejected"])
            add("filter", {k: v for k, v in r["rejected"].items() if not k.startswith("state:")})
            add(
                "parent-state",
                {k[6:]: v for k, v in r["rejected"].items() if k.startswith("state:")},
            )
            latency.extend(r["latency_ms"])
            safe += _transitions(r["flags"], r["times"], StateFlag.SAFE_MODE, t0, hi)
            stale += int(r.get("parent_stale_events", 0))
    state_lost = states_superseded = 0
    for c in coordinators:
        add("state", c["rejected"])
        stale += int(c.get("lost_events", 0))
        inj = int(c["rejected"].get("injected-loss", 0))
        injected += inj
        missing = 0
        for vid, ranges in c["state_seqs"].items():
            sup = c.get("state_superseded", {}).get(vid, ())
            states_superseded += sum(int(q[3]) for q in sup)
            senders = {int(r["epoch"]): r for r in vehicles.get(vid, ()) if "epoch" in r}
            for epoch, (lo_s, hi_s, n) in _spans(ranges, sup).items():
                v = senders.get(epoch)
                if v is not None:
                    missing += _missing(lo_s, hi_s, n, int(v["sent"]), _state_gone(v))
        state_lost += max(0, missing - inj)
    link = _plant_link(vehicles, plants, add)
    sent += link["sent_schedules"] + link["sent_poses"]
    injected += link["injected"]
    stale += link["lost_events"]
    lat = np.asarray(latency, dtype=float)
    return {
        "messages_sent": sent,
        "messages_lost": lost + state_lost + link["lost_schedules"] + link["lost_poses"],
        "messages_lost_params": lost,
        "messages_superseded_params": superseded,
        "messages_superseded_states": states_superseded,
        "messages_lost_states": state_lost,
        "messages_lost_schedules": link["lost_schedules"],
        "messages_lost_poses": link["lost_poses"],
        "messages_sent_schedules": link["sent_schedules"],
        "messages_sent_poses": link["sent_poses"],
        "messages_dropped_injected": injected,
        "messages_rejected": dict(sorted(rejected.items())),
        "param_latency_ms_p50": float(np.percentile(lat, 50)) if lat.size else None,
        "param_latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
        "safe_mode_events": safe,
        "stale_events": stale,
    }


def _state_gone(v: Report) -> Collection[int]:
    """The state seqs a vehicle's loss injection dropped (an older report has only the count:
    then every drop is taken to be in the range)."""
    if "dropped_seqs" in v:
        return set(v["dropped_seqs"])
    return range(int(v["sent"]) - int(v["dropped_out"]), int(v["sent"]))


def _plant_link(
    vehicles: Mapping[str, Sequence[Report]],
    plants: Sequence[Report],
    add: Any,
) -> dict[str, int]:
    """The vehicles' schedules to the plant and the plant's poses to them (counted as the
    parameter and state messages are: against the sender's report, within the seq range a
    receiver got, less the drops)."""
    out = dict.fromkeys(
        ("sent_schedules", "sent_poses", "lost_schedules", "lost_poses", "injected", "lost_events"),
        0,
    )
    links = {
        (vid, int(r["plant_link"]["epoch"])): r["plant_link"]
        for vid, rs in vehicles.items()
        for r in rs
        if r.get("plant_link")
    }
    # (plant epoch, vehicle) -> poses published (None: not reported), seqs dropped at the plant
    poses_out: dict[tuple[int, str], tuple[int | None, set[int]]] = {}
    for p in plants:
        out["sent_poses"] += int(p["sent"])
        out["injected"] += int(p["dropped_out"])
        counts = p.get("pose_sent", {})
        for vid, seqs in p["dropped_seqs"].items():
            n_out = counts.get(vid)
            poses_out[(int(p["epoch"]), vid)] = (None if n_out is None else int(n_out), set(seqs))
        inj = int(p["gate_rejected"].get("injected-loss", 0))
        out["injected"] += inj
        add("schedule", p["gate_rejected"])
        add("schedule", p["rejected"])
        missing = 0
        for vid, ranges in p["schedule_seqs"].items():
            for epoch, (lo, hi, n) in _spans(ranges).items():
                lk = links.get((vid, epoch))
                if lk is not None:
                    gone = set(lk.get("schedule_dropped_seqs", ()))
                    missing += _missing(lo, hi, n, int(lk["schedules_sent"]), gone)
        out["lost_schedules"] += max(0, missing - inj)
    for (vid, _e), lk in links.items():
        out["sent_schedules"] += int(lk["schedules_sent"])
        out["injected"] += int(lk["schedules_dropped_out"])
        inj = int(lk["pose_gate_rejected"].get("injected-loss", 0))
        out["injected"] += inj
        out["lost_events"] += int(lk["lost_events"])
        add("pose", lk["pose_gate_rejected"])
        add("pose", lk["pose_rejected"])
        missing = 0
        for epoch, (lo, hi, n) in _spans(lk["pose_seqs"], lk.get("pose_superseded", ())).items():
            if (epoch, vid) in poses_out:
                count, gone = poses_out[(epoch, vid)]
                missing += _missing(lo, hi, n, count, gone)
        out["lost_poses"] += max(0, missing - inj)
    return out
