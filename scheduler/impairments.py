"""The channel's random impairments as pure functions of ``(seed, loop, tick)`` (spec §5).

* :class:`GilbertElliott`: a two-state (good / bad) Markov chain over the channel's ticks.
  Its state at tick ``t`` is a function of ``(seed, chain key, t)`` alone: the chain is
  stepped tick by tick from a stationary start with uniforms drawn in blocks of
  :data:`BLOCK` ticks, each block from its own generator, so asking for any tick, in any
  order (a late reply in real time), gives the same state, and the in-process run, the
  scheduler process and a test draw the same chain.
* :func:`delay_ticks`: a delay drawn from a :class:`~schemas.scenario.DelaySpec` by
  inversion of its distribution function, from one uniform of the packet's generator.
* :func:`winners`: who of the loops a slot grants gets through a capacity shared by
  priority, ties broken by a draw of ``(seed, t)``: static data and the tick only, never a
  loop's state, so every loop stays independent of the others (spec §5).
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Sequence

import numpy as np
from numpy.random import default_rng

from schemas.scenario import DelaySpec, LossSpec

CHAIN_STREAM = 3  # rng stream ids (the plant's noise is 1, a packet's fate 2)
CONTENTION_STREAM = 4
SHARED_CHAIN = 1 << 20  # the chain key of a chain shared by the whole channel (> any loop)
BLOCK = 1024


class GilbertElliott:
    """One two-state chain, good (False) and bad (True); :meth:`bad` is its state at a tick.

    ``P(bad at 0)`` is the stationary ``p_good_bad / (p_good_bad + p_bad_good)``; then per
    tick good -> bad with ``p_good_bad``, bad -> good with ``p_bad_good``.
    """

    def __init__(self, spec: LossSpec, *, seed: int, key: int) -> None:
        self.spec = spec
        self.seed, self.key = seed, key
        self._starts: list[bool] = []  # the state at the first tick of each block made
        self._block = -1
        self._states = np.zeros(0, dtype=bool)

    def bad(self, t: int) -> bool:
        b, k = divmod(t, BLOCK)
        if b != self._block:
            self._make(b)
        return bool(self._states[k])

    def _make(self, b: int) -> None:
        while len(self._starts) <= b:  # every block start up to b, in order, once
            n = len(self._starts)
            start = self._start_of_first() if n == 0 else self._step_block(n - 1)[1]
            self._starts.append(start)
        self._states, _ = self._step_block(b)
        self._block = b

    def _uniforms(self, b: int) -> np.ndarray:
        rng = default_rng([self.seed, CHAIN_STREAM, self.key, b])
        return rng.random(BLOCK)

    def _start_of_first(self) -> bool:
        sp = self.spec
        rng = default_rng([self.seed, CHAIN_STREAM, self.key, 1 << 40])
        return bool(rng.random() < sp.p_good_bad / (sp.p_good_bad + sp.p_bad_good))

    def _step_block(self, b: int) -> tuple[np.ndarray, bool]:
        """The states of block ``b`` (from its start) and the start of block ``b + 1``."""
        u = self._uniforms(b)
        to_bad = (u < self.spec.p_good_bad).tolist()
        to_good = (u < self.spec.p_bad_good).tolist()
        states = np.empty(BLOCK, dtype=bool)
        s = self._starts[b]
        for k in range(BLOCK):
            states[k] = s
            s = not to_good[k] if s else to_bad[k]
        return states, s


def delay_ticks(spec: DelaySpec, u: float) -> int:
    """The delay whose distribution function first exceeds ``u`` (``0 <= u < 1``)."""
    if spec.distribution == "geometric":
        if spec.p >= 1.0:
            return 0
        # P(delay >= k) = (1 - p)^k: the k with (1-p)^(k+1) <= 1 - u < (1-p)^k
        return int(math.floor(math.log1p(-u) / math.log1p(-spec.p)))
    cdf = list(itertools.accumulate(spec.probabilities))
    i = bisect.bisect_right(cdf, u)
    return spec.ticks[min(i, len(spec.ticks) - 1)]


def winners(
    granted: Sequence[int], *, capacity: int, priority: Sequence[int], seed: int, t: int
) -> frozenset[int]:
    """The ``capacity`` loops of ``granted`` (a slot, sorted) that get through at tick
    ``t``: highest priority first, ties in an order drawn from ``(seed, t)``."""
    if len(granted) <= capacity:
        return frozenset(granted)
    draw = default_rng([seed, CONTENTION_STREAM, t]).random(len(granted)).tolist()
    prio = [priority[i] if i < len(priority) else 0 for i in granted]
    order = sorted(range(len(granted)), key=lambda k: (-prio[k], draw[k]))
    return frozenset(granted[k] for k in order[:capacity])
