"""What every part of a :class:`~taskkb.store.writes.Transaction` shares: its connection
(a :class:`Reader`'s), the revision it commits as, and what it has written so far."""

from __future__ import annotations

from sqlalchemy.engine import Connection

from taskkb.store.reads import Reader

Key = tuple[str, str]  # (source file, tree ID)
_SOURCE_TEXT = "~source_text"  # a planned row's source text, until it becomes a source_id


class WriteState(Reader):
    """A write transaction's state; :class:`~taskkb.store.writes.Transaction` is made of
    the parts that use it (task rows, source texts, vectors and references).

    Attributes:
        seq: the revision this transaction commits as (stamped on the rows it writes).
    """

    def __init__(self, conn: Connection, seq: int) -> None:
        super().__init__(conn)
        self.seq = seq
        self.dirty = False
        self._model_dims: dict[int, int] = {}
        self._released: set[int] = set()  # source ids that tasks stopped referring to
        # Tasks that had no vector and no sub-tree reference rows at all when this
        # transaction inserted them (or deleted those rows), and the (method, model, task)
        # vectors and the tasks' references put for them since: a put for such a task has
        # nothing to replace, and skips its DELETE (on PostgreSQL the DELETE of a thousand
        # fresh tasks' vectors was a quarter of an ingest's time, on tables whose statistics
        # lag: autovacuum analyzes a minute later).
        self._bare: set[int] = set()
        self._bare_put: set[tuple[str, int, int]] = set()
        self._bare_refs_put: set[int] = set()
