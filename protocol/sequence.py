"""Incarnations and sequence numbers: which message of a sender is new, which is stale or forged.

Every sender (agent process, host) picks an `incarnation` when it starts: its wall-clock ns, so a
restarted process has a larger one. `seq` counts from 1 within one incarnation. A receiver keeps,
per sender, the incarnation it follows, the last `seq` it accepted and when (its own clock):

- an incarnation in the receiver's future beyond `max_skew_ns` is rejected, and so is a `seq`
  further than the sender could have counted since it started (`max_jump + max_rate_hz ·
  lifetime`): even the first message of a sender cannot lock its real messages out;
- same incarnation: `seq` must be newer than the last one and not further ahead than the sender
  could have counted since (`max_jump + max_rate_hz · elapsed`): a `seq` of 10^12 is rejected,
  not adopted, so the sender's real messages keep flowing;
- a newer incarnation: the sender restarted; it is re-admitted and its counting starts again
  (a forger's fake old incarnation is superseded by the real sender's next message) -- provided
  the sender re-announced itself since (`announce`, called when its liveliness token appears: a
  restarted process declares a new token), so a message that merely claims a newer life is
  `unannounced_incarnation` and cannot lock the real one out;
- an older incarnation: a message of a previous life of the process (stale);
- incarnation 0 (a sender that does not know about incarnations) is one incarnation like any
  other, so the bare-seq behaviour is kept for it.

Pure: no clock of its own (the caller passes `now_ns`), no I/O.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

MAX_SEQ_JUMP = 1000  # seq values a sender may skip at once (lost or dropped messages)
MAX_RATE_HZ = 1000.0  # fastest a sender counts: a long silence allows a proportionally larger jump
MAX_SKEW_NS = 60 * 10**9  # an incarnation may be this far in the receiver's future (clock skew)

ACCEPTED = "accepted"
STALE_SEQ = "stale_seq"
SEQ_JUMP = "seq_jump"
OLD_INCARNATION = "old_incarnation"
FUTURE_INCARNATION = "future_incarnation"
UNANNOUNCED_INCARNATION = "unannounced_incarnation"


@dataclass(slots=True)
class _Sender:
    incarnation: int
    seq: int
    at_ns: int


@dataclass(slots=True)
class SequenceGate:
    """Per-sender incarnation + seq bookkeeping; `admit` says whether a message is new."""

    max_jump: int = MAX_SEQ_JUMP
    max_rate_hz: float = MAX_RATE_HZ
    max_skew_ns: int = MAX_SKEW_NS
    _senders: dict[str, _Sender] = field(default_factory=dict)
    restarts: dict[str, int] = field(default_factory=dict)  # sender → re-admissions after a restart
    _announced: set[str] = field(default_factory=set)
    # the host admits scans on its event loop and states on its core thread: one lock for both
    _lock: threading.Lock = field(default_factory=threading.Lock)

    def announce(self, sender: str) -> None:
        """The sender (re)declared its liveliness token: its next newer incarnation is a restart."""
        with self._lock:
            self._announced.add(sender)

    def admit(self, sender: str, incarnation: int, seq: int, now_ns: int) -> str:
        """`ACCEPTED` (and remember it) or the reason the message is not new."""
        with self._lock:
            return self._admit(sender, incarnation, seq, now_ns)

    def _admit(self, sender: str, incarnation: int, seq: int, now_ns: int) -> str:
        if incarnation > now_ns + self.max_skew_ns:
            return FUTURE_INCARNATION
        if incarnation > 0:
            # a sender that started at `incarnation` cannot have counted further than this
            lifetime_s = max(now_ns - incarnation, 0) * 1e-9 + self.max_skew_ns * 1e-9
            if seq > self.max_jump + self.max_rate_hz * lifetime_s:
                return SEQ_JUMP
        known = self._senders.get(sender)
        if known is None or incarnation > known.incarnation:
            if known is not None:
                if sender not in self._announced:
                    return UNANNOUNCED_INCARNATION
                self.restarts[sender] = self.restarts.get(sender, 0) + 1
                self._announced.discard(sender)  # an announcement admits one new life
            self._senders[sender] = _Sender(incarnation, seq, now_ns)
            return ACCEPTED
        if incarnation < known.incarnation:
            return OLD_INCARNATION
        if seq <= known.seq:
            return STALE_SEQ
        elapsed_s = max(now_ns - known.at_ns, 0) * 1e-9
        if seq - known.seq > self.max_jump + self.max_rate_hz * elapsed_s:
            return SEQ_JUMP
        known.seq, known.at_ns = seq, now_ns
        self._announced.discard(sender)  # back with the same life (a freeze): the announcement is used up
        return ACCEPTED

    def incarnation_of(self, sender: str) -> int | None:
        known = self._senders.get(sender)
        return None if known is None else known.incarnation

    def forget(self, sender: str) -> None:
        self._senders.pop(sender, None)
