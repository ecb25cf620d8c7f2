"""Which entries of a ``Batch`` a node's subscriptions want.

A process hosting several loops sends the messages of one kind that it has at once in one
``Batch`` on ``ncs/<run>/batch/<kind>/<node>`` (:meth:`bus.node.Node.batching`). Every
subscriber of that kind receives the batch; :class:`EntryFilter` says for each entry's key
whether one of the node's subscriptions wants it (and with which schema), or whether the
key is not even one of the batch's kind (a protocol error).
"""

from __future__ import annotations

import zenoh

from schemas import keys
from schemas.errors import ProtocolError


def batch_kind_of_expr(key_expr: str) -> str | None:
    """The batch kind of the messages a subscription key expression (maybe with ``*``)
    receives: by the last chunk, as every batchable kind has its own last chunk."""
    last = key_expr.rsplit("/", 1)[-1]
    return last if last in keys.BATCH_KINDS else None


class EntryFilter:
    """The subscriptions of one batch kind, and what they make of an entry's key."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.want = keys.BATCH_KINDS[kind]
        self.filters: list[tuple[zenoh.KeyExpr, type | None]] = []
        self._cache: dict[str, type | None | ProtocolError] = {}

    def add(self, key_expr: str, schema: type | None) -> None:
        self.filters.append((zenoh.KeyExpr(key_expr), schema))
        self._cache.clear()

    def schema_of(self, entry_key: str) -> type | None:
        """The schema a subscription wants the entry on ``entry_key`` as, None if none wants
        it; ProtocolError if the key is not one of the batch's kind."""
        got = self._cache.get(entry_key, False)
        if got is False:
            got = self._match(entry_key)
            if len(self._cache) < 10_000:  # garbage keys must not grow it without end
                self._cache[entry_key] = got
        if isinstance(got, ProtocolError):
            raise got
        return got

    def _match(self, entry_key: str) -> type | None | ProtocolError:
        try:
            kind = keys.parse(entry_key)[1]
        except ProtocolError:
            kind = None
        if kind != self.want:
            return ProtocolError(f"batch entry key {entry_key!r} is not a {self.kind} key")
        ke = zenoh.KeyExpr(entry_key)
        for expr, schema in self.filters:
            if expr.intersects(ke):
                return schema or keys.KIND_SCHEMA[kind]
        return None
