"""Source texts: each distinct file text stored once (``sources``), shared by the tasks read
from it, and deleted when no task refers to it any more."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import sqlalchemy as sa
from sqlalchemy import bindparam

from taskkb.store.packing import PackedText, text_hash
from taskkb.store.records import TaskRecord
from taskkb.store.schema import embeddings, sources, tasks
from taskkb.store.sql import _chunks, _in, _insert_rows_with_ids, _utcnow
from taskkb.store.writes.base import _SOURCE_TEXT, WriteState

if TYPE_CHECKING:
    from taskkb.store.writes.tasks import _Slot


def _packed_source(rec: TaskRecord) -> PackedText | None:
    """The record's packed source text, when it is of the record's very text (an ingest's
    workers make them so); else None, and the store packs the text itself."""
    p = rec.packed_source
    return p if p is not None and p.text is rec.source_xml else None


class SourceTexts(WriteState):
    """Interning, releasing and collecting the ``sources`` rows of a transaction's tasks."""

    def _intern_sources(self, rows: Sequence[dict[str, Any]]) -> None:
        """Replace each planned row's source text by the id of its ``sources`` row, storing
        the texts not stored yet (each distinct text hashed and compressed once: the trees
        of one file share its text). A row's text is a ``str``, or a :class:`PackedText`
        hashed and compressed already."""
        s = sources.c
        ids: dict[str, int | None] = {}  # hash -> id
        hash_of: dict[int, str] = {}  # id(text) -> hash: a file's trees share one object
        texts: dict[str, str | PackedText] = {}
        for row in rows:
            text = row.get(_SOURCE_TEXT)
            if text is None:
                continue
            h = hash_of.get(id(text))
            if h is None:
                h = text.hash if isinstance(text, PackedText) else text_hash(text)
                hash_of[id(text)] = h
                texts.setdefault(h, text)
            ids[h] = None
        if ids:
            wanted = list(ids)
            for chunk in _chunks(wanted, self._chunk):
                q = sa.select(s.hash, s.id).where(_in(self._conn, s.hash, chunk))
                ids.update((h, int(i)) for h, i in self._conn.execute(q))
            missing = [h for h in wanted if ids[h] is None]
            if missing:
                new_rows = []
                for h in missing:
                    text = texts[h]
                    p = text if isinstance(text, PackedText) else PackedText.of(text)
                    new_rows.append({"hash": h, "size": p.size, "data": p.data})
                made = _insert_rows_with_ids(self._conn, sources, new_rows)
                if made is not None:
                    ids.update(zip(missing, made, strict=True))
                else:
                    for chunk in _chunks(missing, self._chunk):
                        q = sa.select(s.hash, s.id).where(_in(self._conn, s.hash, chunk))
                        ids.update((h, int(i)) for h, i in self._conn.execute(q))
        for row in rows:
            if _SOURCE_TEXT in row:
                text = row.pop(_SOURCE_TEXT)
                row["source_id"] = None if text is None else ids[hash_of[id(text)]]

    def _release_sources_of(self, task_ids: Sequence[int]) -> None:
        """Note the texts these tasks refer to now, about to be replaced or let go, for
        :meth:`collect_sources`."""
        t = tasks.c
        for chunk in _chunks(list(task_ids), self._chunk):
            q = sa.select(t.source_id).where(_in(self._conn, t.id, chunk))
            self._released.update(i for i in self._conn.execute(q).scalars() if i is not None)

    def collect_sources(self) -> int:
        """Delete the source texts that this transaction's changes left without a task;
        returns how many. Run by :meth:`Store.transaction` before it commits."""
        released = sorted(self._released)
        self._released.clear()
        gone = 0
        s = sources.c
        for chunk in _chunks(released, self._chunk):
            unused = (
                sa.delete(sources)
                .where(_in(self._conn, s.id, chunk))
                .where(~sa.exists().where(tasks.c.source_id == s.id))
            )
            gone += self._conn.execute(unused).rowcount or 0
        return gone

    def _refresh_texts(self, slots: Sequence[_Slot]) -> None:
        """Point unchanged tasks at the newer text of their primary file. Their vectors'
        ``seq`` moves to this revision, so that the indexes that catch up by revision read
        them again (the lexical index reads comments from the text)."""
        if not slots:
            return
        t = tasks.c
        rows = [{_SOURCE_TEXT: slot.new_text} for slot in slots]
        self._intern_sources(rows)
        ids = [int(slot.id) for slot in slots if slot.id is not None]
        self._release_sources_of(ids)
        now = _utcnow()
        self._conn.execute(
            sa.update(tasks).where(t.id == bindparam("b_id")).values(
                source_id=bindparam("b_src"), updated_at=now),
            [{"b_id": slot.id, "b_src": row["source_id"]} for slot, row in zip(
                slots, rows, strict=True)],
        )
        for chunk in _chunks(ids, self._chunk):
            self._conn.execute(
                sa.update(embeddings).where(_in(self._conn, embeddings.c.task_id, chunk))
                .values(seq=self.seq))
        for slot in slots:
            slot.new_text = None
        self.dirty = True
