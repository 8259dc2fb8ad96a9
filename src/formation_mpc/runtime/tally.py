"""What a receiver got of each sender's sequence numbers, for the loss counts of a run.

A :class:`SeqTally` keeps, per ``(sender, epoch)``, the lowest and highest sequence number and
the number of messages: ``[epoch, lo, hi, n]`` rows in the reports, which
:func:`formation_mpc.runtime.counts.communication` compares with what each sender says it
sent. A message enters only if its ``(epoch, seq)`` is plausible — newer than the sender's last
one noted, an epoch not from the future, a seq not further ahead than the sender can have sent
(:func:`~formation_mpc.onboard.filter.seq_jumps`, the parameter filter's bounds) — so one
message (a stray or forged seq + 2⁴⁰, an old replay) can stretch no range and never becomes
the newest. Messages a full inbox superseded are noted apart (``superseded=True``, from the
callback's thread: the tally is thread-safe). Work per message O(1).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Hashable

from formation_mpc.onboard.filter import FilterSettings, epoch_from_future, seq_jumps

__all__ = ["SeqTally"]


class SeqTally:
    """Per ``(sender, epoch)``: ``[lo, hi, n]`` of the plausible sequence numbers noted."""

    def __init__(self, bounds: FilterSettings | None = None) -> None:
        self.bounds = bounds or FilterSettings()
        self._rows: tuple[dict[tuple[Hashable, int], list[int]], ...] = ({}, {})
        self._newest: dict[Hashable, tuple[tuple[int, int], float]] = {}
        self._lock = threading.Lock()
        self.implausible = 0  # messages kept out of the ranges

    def note(
        self, sender: Hashable, epoch: int, seq: int, now: float, superseded: bool = False
    ) -> bool:
        """One message of ``sender`` with ``(epoch, seq)`` received at ``now``; ``False``: it
        was implausible and is not counted."""
        with self._lock:
            newest, since = self._newest.get(sender, (None, -math.inf))
            if (
                (newest is not None and (epoch, seq) <= newest)
                or epoch_from_future(epoch, now, self.bounds.max_age)
                or seq_jumps(epoch, seq, newest, since, now, self.bounds)
            ):
                self.implausible += 1
                return False
            self._newest[sender] = ((epoch, seq), now)
            rows = self._rows[int(superseded)]
            q = rows.get((sender, epoch))
            if q is None:
                rows[(sender, epoch)] = [seq, seq, 1]
            else:
                q[0], q[1], q[2] = min(q[0], seq), max(q[1], seq), q[2] + 1
            return True

    def rows(self, sender: Hashable, superseded: bool = False) -> list[list[int]]:
        """``[[epoch, lo, hi, n], ...]`` of ``sender`` (of the superseded ones), by epoch."""
        with self._lock:
            got = [[e, *v] for (s, e), v in self._rows[int(superseded)].items() if s == sender]
        return sorted(got)
