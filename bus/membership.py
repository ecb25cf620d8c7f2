"""Who is in a run: liveliness tokens, the ready barrier, and the nodes a node needs.

Every node declares a token ``ncs/<run>/alive/<node>`` (one per hosted loop for plants and
controllers); :meth:`Membership.join` waits until every node of the run is alive, then
declares ``alive/ready/<node>``. A node that sees another's token has also seen the
subscriptions declared before it, so once every node is ready, every message of the run has
a route to every subscriber (before that barrier, messages sent right after a peer joined
were lost). After :meth:`Membership.watch`, token changes arrive in the inbox as
:class:`~bus.inbox.Alive` items; :meth:`Membership.on_alive` keeps :attr:`alive` and starts
the grace period of a needed node that vanished, after which it is :class:`Lost`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from bus.inbox import Alive, Inbox
from schemas import keys
from schemas import scenario as sc
from schemas.errors import RunError
from schemas.validate import run_nodes

READY_PREFIX = keys.READY_PREFIX
# a needed node's token vanished: wait this long for the message that says it left in order
# (a RunStop, which may take another route than the token's end), then it is lost
LOST_GRACE_S = 0.5


class Lost(RunError):
    """A node this one needs has vanished (its liveliness token is gone)."""

    def __init__(self, who: str) -> None:
        super().__init__(f"node {who} vanished (its process died or lost the network)")
        self.who = who


class Membership:
    """The liveliness side of a node: its tokens, who else is alive, who it needs."""

    def __init__(self, session: Any, run_id: str, node: str, inbox: Inbox) -> None:
        self.session, self.run_id, self.node, self.inbox = session, run_id, node, inbox
        self.alive: set[str] = set()  # tokens seen (after watch)
        self.recorder_alive = True
        self._needed: set[str] = set()
        self._lost: tuple[str, float] | None = None  # (node, when it counts as lost)
        self._prefix = keys.liveliness(run_id, "x")[:-1]
        self.kept: list[Any] = []  # tokens and subscribers, undeclared at the end

    def who(self, sample: Any) -> str:
        return str(sample.key_expr)[len(self._prefix) :]

    def token(self, node: str | None = None) -> None:
        """Declare this node (or one of its loops) alive: ``ncs/<run>/alive/<node>``."""
        tok = self.session.liveliness().declare_token(
            keys.liveliness(self.run_id, node or self.node)
        )
        self.kept.append(tok)

    def join(
        self,
        scenario: sc.Scenario,
        names: list[str],
        timeout_s: float,
        stopping: Callable[[], None],
        wait: Callable[[float], None],
    ) -> None:
        """Declare ``names`` alive, wait until every node of the run is alive here, then
        declare them ready; ``stopping()`` raises to stop, ``wait(s)`` waits (and handles
        what arrives meanwhile)."""
        for n in names:
            self.token(n)
        need = run_nodes(scenario)
        seen: set[str] = set()

        def on_token(sample: Any) -> None:
            if sample.kind == zenoh.SampleKind.PUT:
                seen.add(self.who(sample))
                if need <= seen:
                    self.inbox.wake()

        sub = self.session.liveliness().declare_subscriber(
            keys.every_liveliness(self.run_id), on_token, history=True
        )
        try:
            deadline = time.monotonic() + timeout_s
            while not need <= seen:
                stopping()
                if time.monotonic() > deadline:
                    missing = ", ".join(sorted(need - seen))
                    raise RunError(
                        f"{self.node}: timed out after {timeout_s:.0f} s waiting for: {missing}"
                    )
                wait(min(0.05, max(0.0, deadline - time.monotonic())))
        finally:
            sub.undeclare()
        for n in names:
            self.token(READY_PREFIX + n)

    def watch(self, needed: Iterable[str] = ()) -> None:
        """Follow the run's tokens (as Alive items in the inbox) from now on."""
        self._needed = set(needed)
        put = self.inbox.put

        def on_token(sample: Any) -> None:
            who, up = self.who(sample), sample.kind == zenoh.SampleKind.PUT
            if who == "recorder" and not up:
                self.recorder_alive = False
            put(Alive(who, up))

        self.kept.append(
            self.session.liveliness().declare_subscriber(
                keys.every_liveliness(self.run_id), on_token, history=True
            )
        )

    def need(self, needed: Iterable[str]) -> None:
        """From now on a vanished node of ``needed`` is Lost (LOST_GRACE_S after its token
        went, unless ``need`` was called again meanwhile without it)."""
        self._needed = set(needed)
        if self._lost is not None and self._lost[0] not in self._needed:
            self._lost = None

    def on_alive(self, item: Alive) -> None:
        if item.up:
            self.alive.add(item.who)
        else:
            self.alive.discard(item.who)
            if item.who in self._needed and self._lost is None:
                self._lost = (item.who, time.monotonic() + LOST_GRACE_S)

    def lost_in(self) -> float | None:
        """Seconds until a vanished needed node counts as lost; raises Lost when it does."""
        if self._lost is None:
            return None
        left = self._lost[1] - time.monotonic()
        if left <= 0:
            raise Lost(self._lost[0])
        return left

    def close(self) -> None:
        for obj in reversed(self.kept):
            try:
                obj.undeclare()
            except Exception:  # noqa: BLE001 - best effort at teardown
                pass
        self.kept.clear()
