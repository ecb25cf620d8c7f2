"""The plant's buffer of time-stamped control sequences (spec §5).

A sequence says "from tick ``t0`` apply ``u_0, u_1, ...``". The buffer keeps
the newest one (by the tick of the measurement it was computed from,
``t_sent``) and at tick ``t`` yields element ``t - t0``. A sequence older than
the buffered one is discarded (stale). When the buffer runs out, the
configured fallback applies: zero input or hold the last applied input.
"""

from __future__ import annotations

from enum import Enum

import numpy as np

from schemas.messages import ControlSequence, InputSource


class Offer(Enum):
    ACCEPTED = "accepted"
    STALE = "stale"


class SequenceBuffer:
    def __init__(self, m: int, *, underrun: str = "zero") -> None:
        if underrun not in ("zero", "hold"):
            raise ValueError(f"underrun must be 'zero' or 'hold', got {underrun!r}")
        self.m = m
        self.underrun = underrun
        self.seq: ControlSequence | None = None
        self._u: np.ndarray | None = None  # seq.u as (steps, m)
        self.last_u = np.zeros(m)

    def offer(self, seq: ControlSequence) -> Offer:
        if self.seq is not None and seq.t_sent <= self.seq.t_sent:
            return Offer.STALE
        u = np.asarray(seq.u, dtype=float)
        if seq.m != self.m or u.size % self.m:
            raise ValueError(f"sequence for m={seq.m} with {u.size} values, buffer has m={self.m}")
        self.seq, self._u = seq, u.reshape(-1, self.m)
        return Offer.ACCEPTED

    def input_at(self, t: int) -> tuple[np.ndarray, InputSource]:
        """The input for tick ``t`` and where it came from (buffer or fallback)."""
        if self.seq is not None:
            k = t - self.seq.t0
            if 0 <= k < self._u.shape[0]:
                u = self._u[k]
                self.last_u = u
                return u, InputSource.BUFFER
        if self.underrun == "hold":
            return self.last_u, InputSource.FALLBACK_HOLD
        self.last_u = np.zeros(self.m)
        return self.last_u, InputSource.FALLBACK_ZERO
