"""Task rows: how a batch of trees is planned against what is stored (content hashes and
(file, tree ID) keys), written, moved between files, pruned and removed."""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy import bindparam

from taskkb.store.packing import PackedText, pack, text_hash
from taskkb.store.records import STDIN_SOURCE, AddOutcome, Status, TaskRecord
from taskkb.store.schema import embeddings, removals, sources, subtree_refs, task_sources, tasks
from taskkb.store.sql import _chunks, _in, _insert_rows, _insert_rows_with_ids, _utcnow
from taskkb.store.writes.base import _SOURCE_TEXT, Key
from taskkb.store.writes.texts import SourceTexts, _packed_source
from taskkb.store.writes.vectors import VectorWrites


@dataclass(eq=False)
class _Slot:
    """A task row as :meth:`Transaction.add_tasks` plans it (``id`` None: to be inserted).

    ``occs`` are the (file, tree ID) keys holding its content, ``stdin`` whether a read from
    standard input holds it too, ``source`` the primary source kept in ``tasks.source``.
    """

    id: int | None
    hash: str
    source: str
    occs: set[Key]
    stdin: bool
    values: dict[str, Any] | None = None
    text_hash: str | None = None  # the hash of the source text it refers to now
    new_text: str | PackedText | None = None  # a newer text of its primary file, same content
    dropped: bool = False
    alias: _Slot | None = None
    stdin_changed: bool = False

    def orphan(self) -> bool:
        """Nothing holds this content any more."""
        return not self.occs and not self.stdin

    def final(self) -> _Slot:
        slot = self
        while slot.alias is not None:
            slot = slot.alias
        return slot


class Transaction(SourceTexts, VectorWrites):
    """One all-or-nothing write, from :meth:`Store.transaction`.

    Attributes:
        seq: the revision this transaction commits as (stamped on the rows it writes).
    """

    def add_tasks(self, batch: Sequence[TaskRecord]) -> list[AddOutcome]:
        """Store a batch of trees, one outcome per record in order (see :class:`AddOutcome`).

        Content already stored (by hash) is a ``duplicate``: the record's file is noted as one
        more place holding that task. A record whose (file, tree ID) held other content moves
        that key to the new content: the old task is updated in place (same id; its vectors
        and sub-tree references dropped, for the caller to write anew) when nothing else
        holds it, deleted when the new content is already stored, and kept untouched when
        another file (or standard input) still holds it. Records of source ``"-"`` are never
        matched by source. Later records of the batch see the earlier ones.
        """
        return self._add(batch)[0]

    def add_files(self, batch: Sequence[TaskRecord], keep: Mapping[str, Collection[str]]
                  ) -> tuple[list[AddOutcome], list[int]]:
        """:meth:`add_tasks`, then :meth:`prune_sources` of ``keep`` (the tree IDs each file
        holds now): the outcomes, and the ids of the tasks the prune deleted. The files'
        other keys, which :meth:`add_tasks` reads anyway, are not read a second time."""
        if STDIN_SOURCE in keep:
            raise ValueError("trees from standard input have no file to prune by")
        outcomes, others = self._add(batch)
        stale: list[tuple[str, str, int]] = []
        unread: dict[str, Collection[str]] = {}
        for rec in batch:  # a key given now but not kept: read the file's keys again
            if rec.source in keep and rec.tree_id not in keep[rec.source]:
                unread[rec.source] = keep[rec.source]
        for source, ids in keep.items():
            held = others.get(source)
            if held is None:
                unread[source] = ids
            elif source not in unread:
                stale.extend((source, tid, task) for tid, task in held.items() if tid not in ids)
        stale.extend(self._stale_keys(unread))
        return outcomes, self._forget(stale) if stale else []

    def _add(self, batch: Sequence[TaskRecord]
             ) -> tuple[list[AddOutcome], dict[str, dict[str, int]]]:
        """:meth:`add_tasks`, and the keys of the batch's files that the batch does not
        give (``{source: {tree_id: task_id}}``, for each source it read), as they are after
        it: it leaves them as they were."""
        if not batch:
            return [], {}
        now = _utcnow()
        by_hash, key_owner, others = self._load_slots(batch)
        initial = dict(key_owner)
        new_slots: list[_Slot] = []
        updated: dict[int, _Slot] = {}  # db id -> slot, in order of last change
        plan: list[tuple[Status, _Slot, _Slot | None]] = []

        def rehash(slot: _Slot, new_hash: str) -> None:
            if by_hash.get(slot.hash) is slot:
                del by_hash[slot.hash]
            slot.hash = new_hash
            by_hash[new_hash] = slot

        def attach(slot: _Slot, key: Key | None) -> None:
            if key is None:
                if not slot.stdin:
                    slot.stdin = slot.stdin_changed = True
            else:
                slot.occs.add(key)
                key_owner[key] = slot

        hashed: dict[int, str] = {}  # id(text) -> its hash: a file's trees share one str
        for rec in batch:
            key = None if rec.source == STDIN_SOURCE else (rec.source, rec.tree_id)
            dup = by_hash.get(rec.content_hash)
            old = key_owner.get(key) if key is not None else None
            if old is not None and old is dup:  # unchanged
                if rec.source_xml is not None and rec.source == dup.source and dup.id:
                    # Same tree, but its file's text may have changed elsewhere (comments,
                    # other trees): the task's source follows its primary file.
                    packed = _packed_source(rec)
                    if packed is not None:
                        h = packed.hash
                    else:
                        h = hashed.get(id(rec.source_xml))
                        if h is None:
                            h = hashed[id(rec.source_xml)] = text_hash(rec.source_xml)
                    if h != dup.text_hash:
                        dup.new_text, dup.text_hash = packed or rec.source_xml, h
                plan.append(("duplicate", dup, None))
                continue
            replaced = None
            if old is not None:
                assert key is not None
                old.occs.discard(key)
                del key_owner[key]
                if old.orphan():
                    if dup is None:  # the key's content changed and nothing else holds it
                        rehash(old, rec.content_hash)
                        old.source = rec.source
                        old.values = self._row(rec, now, created=old.id is None)
                        attach(old, key)
                        if old.id is not None:
                            updated.pop(old.id, None)
                            updated[old.id] = old
                        plan.append(("updated" if old.id is not None else "stored", old, None))
                        continue
                    old.dropped, old.alias = True, dup  # its new content is stored already
                    if by_hash.get(old.hash) is old:
                        del by_hash[old.hash]
                    if old.id is not None:
                        updated.pop(old.id, None)
                    replaced = old
            if dup is not None:
                attach(dup, key)
                plan.append(("duplicate", dup, replaced))
            else:
                slot = _Slot(None, rec.content_hash, rec.source, set(), False)
                slot.values = self._row(rec, now, created=True)
                by_hash[slot.hash] = slot
                new_slots.append(slot)
                attach(slot, key)
                plan.append(("stored", slot, replaced))

        self._apply(initial, key_owner, new_slots, updated, plan)
        out: list[AddOutcome] = []
        for status, slot, replaced in plan:
            final = slot.final()
            assert final.id is not None
            out.append(AddOutcome(status, final.id, replaced.id if replaced else None))
        return out, others

    @staticmethod
    def _row(rec: TaskRecord, now: datetime, *, created: bool) -> dict[str, Any]:
        row: dict[str, Any] = {
            "tree_id": rec.tree_id,
            "source": rec.source,
            "category": rec.category,
            "tags": list(rec.tags),
            "meta": dict(rec.meta),
            "tree_json": (rec.packed_json if rec.packed_json is not None
                          else pack(rec.canonical_json)),
            _SOURCE_TEXT: _packed_source(rec) or rec.source_xml,
            "content_hash": rec.content_hash,
            "updated_at": now,
        }
        if created:
            row["created_at"] = now
            row["from_stdin"] = False  # set from the slot just before the insert
        return row

    def _load_slots(
        self, batch: Sequence[TaskRecord]
    ) -> tuple[dict[str, _Slot], dict[Key, _Slot], dict[str, dict[str, int]]]:
        """Slots of the stored tasks the batch can meet: by content hash and by key; and the
        other keys of the batch's files (``{source: {tree_id: task_id}}``)."""
        t, o = tasks.c, task_sources.c
        keys = {(r.source, r.tree_id) for r in batch if r.source != STDIN_SOURCE}
        owner_of: dict[Key, int] = {}
        wanted = list(dict.fromkeys(src for src, _ in keys))
        others: dict[str, dict[str, int]] = {src: {} for src in wanted}
        for chunk in _chunks(wanted, self._chunk):
            q = sa.select(o.source, o.tree_id, o.task_id).where(_in(self._conn, o.source, chunk))
            for r in self._conn.execute(q):
                if (r.source, r.tree_id) in keys:
                    owner_of[(r.source, r.tree_id)] = r.task_id
                else:
                    others[r.source][r.tree_id] = r.task_id
        rows: dict[int, Any] = {}
        with_text = tasks.outerjoin(sources, t.source_id == sources.c.id)
        select = sa.select(t.id, t.content_hash, t.source, t.from_stdin,
                           sources.c.hash.label("text_hash")).select_from(with_text)
        for chunk in _chunks(list(dict.fromkeys(r.content_hash for r in batch)), self._chunk):
            rows.update((r.id, r) for r in self._conn.execute(
                select.where(_in(self._conn, t.content_hash, chunk))
            ))
        for chunk in _chunks(sorted(set(owner_of.values()) - set(rows)), self._chunk):
            rows.update((r.id, r) for r in self._conn.execute(
                select.where(_in(self._conn, t.id, chunk))
            ))
        slots = {
            i: _Slot(i, r.content_hash, r.source, set(), bool(r.from_stdin),
                     text_hash=r.text_hash)
            for i, r in rows.items()
        }
        for chunk in _chunks(sorted(slots), self._chunk):
            q = sa.select(o.task_id, o.source, o.tree_id).where(_in(self._conn, o.task_id, chunk))
            for r in self._conn.execute(q):
                slots[r.task_id].occs.add((r.source, r.tree_id))
        by_hash = {slot.hash: slot for slot in slots.values()}
        return by_hash, {k: slots[i] for k, i in owner_of.items()}, others

    def _apply(
        self,
        initial: dict[Key, _Slot],
        key_owner: dict[Key, _Slot],
        new_slots: list[_Slot],
        updated: dict[int, _Slot],
        plan: list[tuple[Status, _Slot, _Slot | None]],
    ) -> None:
        """Write the plan. Order matters for the unique content hash: deletions, then
        updates, then inserts; keys are moved off a task before it is deleted."""
        t, o = tasks.c, task_sources.c
        moved = [k for k, slot in key_owner.items() if initial.get(k) is not slot]
        stale = [k for k in moved if k in initial]
        if stale:
            self._conn.execute(
                sa.delete(task_sources).where(
                    o.source == bindparam("b_s"), o.tree_id == bindparam("b_t")
                ),
                [{"b_s": src, "b_t": tid} for src, tid in stale],
            )
        dropped = [r.id for _, _, r in plan if r is not None and r.id is not None]
        if dropped:
            self.remove_tasks(dropped)
        live = [slot for slot in new_slots if not slot.dropped]
        for slot in [*live, *updated.values()]:  # name a source that holds the content now
            assert slot.values is not None
            holders = {src for src, _ in slot.occs} | ({STDIN_SOURCE} if slot.stdin else set())
            if slot.values["source"] not in holders:
                slot.values["source"] = slot.source = min(holders)
        self._intern_sources([slot.values for slot in [*live, *updated.values()]
                              if slot.values is not None])
        if updated:
            self._update_in_place(updated)
        for slot in live:
            assert slot.values is not None
            slot.values["from_stdin"], slot.stdin_changed = slot.stdin, False
        if live:
            # A plain executemany (COPY on PostgreSQL), the ids known without a query (drawn
            # from PostgreSQL's sequence first, or read from SQLite's), else looked up by
            # content hash (unique): much faster than INSERT ... RETURNING in parameter
            # order, which SQLite runs one row at a time.
            made = _insert_rows_with_ids(self._conn, tasks, [slot.values or {} for slot in live])
            if made is not None:
                for slot, task_id in zip(live, made, strict=True):
                    slot.id = task_id
            else:
                new_ids: dict[str, int] = {}
                for chunk in _chunks([slot.hash for slot in live], self._chunk):
                    q = sa.select(t.content_hash, t.id).where(
                        _in(self._conn, t.content_hash, chunk))
                    new_ids.update((h, int(i)) for h, i in self._conn.execute(q))
                for slot in live:
                    slot.id = new_ids[slot.hash]
            self._bare.update(int(slot.id) for slot in live if slot.id is not None)
        if moved:
            # In key order: files come in path order, so the primary key grows at its right
            # end, whose B-tree pages split full (in a file's tree order, PostgreSQL's were
            # left half empty).
            _insert_rows(
                self._conn,
                task_sources,
                [{"source": k[0], "tree_id": k[1], "task_id": key_owner[k].id}
                 for k in sorted(moved)],
            )
        live_slots = {id(slot): slot for _, slot, _ in plan if not slot.dropped}
        self._refresh_texts([slot for slot in live_slots.values()
                             if slot.new_text is not None and slot.id not in updated
                             and slot.values is None])
        stdin_ids = [slot.id for slot in live_slots.values() if slot.stdin_changed]
        for chunk in _chunks(stdin_ids, self._chunk):
            self._conn.execute(
                sa.update(tasks).where(_in(self._conn, t.id, chunk)).values(from_stdin=True))
        # A task that lost the key of its primary source names another holder instead.
        losers = {
            id(slot): slot
            for k, slot in initial.items()
            if key_owner.get(k) is not slot and not slot.dropped and slot.id not in updated
        }
        self._set_primary(list(losers.values()))
        if stale or moved or dropped or updated or live or stdin_ids:
            self.dirty = True

    def _update_in_place(self, updated: dict[int, _Slot]) -> None:
        """New content for existing rows; their vectors and references go."""
        t = tasks.c
        ids = list(updated)
        self._release_sources_of(ids)
        # Park the rows' hashes first: one batch may move a hash from one row to another.
        # A parked value is the id in 16 hex digits: hex (PostgreSQL stores its bytes), and
        # never the 64 of a real hash.
        self._conn.execute(
            sa.update(tasks).where(t.id == bindparam("b_id")).values(
                content_hash=bindparam("b_park")
            ),
            [{"b_id": i, "b_park": f"{i:016x}"} for i in ids],
        )
        cols = [c for c in updated[ids[0]].values or {} if c not in ("created_at", "from_stdin")]
        upd = sa.update(tasks).where(t.id == bindparam("b_id"))
        self._conn.execute(
            upd.values({c: bindparam(f"b_{c}") for c in cols}),
            [{"b_id": i, **{f"b_{c}": (updated[i].values or {})[c] for c in cols}} for i in ids],
        )
        for chunk in _chunks(ids, self._chunk):
            self._conn.execute(
                sa.delete(embeddings).where(_in(self._conn, embeddings.c.task_id, chunk)))
            self._conn.execute(
                sa.delete(subtree_refs).where(_in(self._conn, subtree_refs.c.task_id, chunk)))
        self._now_bare(ids)
        self._log_removals(ids)

    def _now_bare(self, task_ids: Iterable[int]) -> None:
        """These tasks have no vector or reference rows now (deleted by this transaction)."""
        ids = set(task_ids)
        self._bare |= ids
        self._bare_put = {key for key in self._bare_put if key[2] not in ids}
        self._bare_refs_put -= ids

    def _set_primary(self, slots: Sequence[_Slot]) -> None:
        """Point ``tasks.source`` of each slot at a source that still holds it."""
        changes = []
        for slot in slots:
            holders = {src for src, _ in slot.occs} | ({STDIN_SOURCE} if slot.stdin else set())
            if slot.source not in holders and holders:
                slot.source = min(holders)
                changes.append({"b_id": slot.id, "b_source": slot.source})
        if changes:
            self._conn.execute(
                sa.update(tasks).where(tasks.c.id == bindparam("b_id")).values(
                    source=bindparam("b_source")
                ),
                changes,
            )
            self.dirty = True

    def replace_content(
        self, task_id: int, canonical_json: str, content_hash: str
    ) -> AddOutcome:
        """Give a stored task new content for every file holding it (e.g. its sub-trees were
        resolved since): ``"updated"`` in place (same id; vectors and references dropped),
        ``"duplicate"`` when nothing changed, or, when that content is stored already as
        another task, ``"duplicate"`` of it with this one merged into it (``replaced``)."""
        t = tasks.c
        row = self._conn.execute(
            sa.select(t.content_hash, t.from_stdin).where(t.id == task_id)
        ).first()
        if row is None:
            raise ValueError(f"no task {task_id}")
        if row.content_hash == content_hash:
            return AddOutcome("duplicate", task_id)
        other = self._conn.execute(
            sa.select(t.id, t.from_stdin).where(t.content_hash == content_hash)
        ).first()
        if other is not None:
            self._conn.execute(
                sa.update(task_sources)
                .where(task_sources.c.task_id == task_id)
                .values(task_id=other.id)
            )
            if row.from_stdin and not other.from_stdin:
                self._conn.execute(
                    sa.update(tasks).where(t.id == other.id).values(from_stdin=True)
                )
            self.remove_tasks([task_id])
            return AddOutcome("duplicate", int(other.id), task_id)
        self._conn.execute(
            sa.update(tasks)
            .where(t.id == task_id)
            .values(tree_json=pack(canonical_json), content_hash=content_hash,
                    updated_at=_utcnow())
        )
        self._conn.execute(sa.delete(embeddings).where(embeddings.c.task_id == task_id))
        self._conn.execute(sa.delete(subtree_refs).where(subtree_refs.c.task_id == task_id))
        self._now_bare([task_id])
        self._log_removals([task_id])
        self.dirty = True
        return AddOutcome("updated", task_id)

    def _log_removals(self, task_ids: Sequence[int]) -> None:
        if task_ids:
            _insert_rows(self._conn, removals,
                         [{"task_id": int(i), "seq": self.seq} for i in task_ids])

    def remove_tasks(self, task_ids: Sequence[int]) -> list[int]:
        """Delete tasks (their vectors, references and file keys go with them); returns the
        ids that were there (an id no task can have here is not)."""
        gone: list[int] = []
        unique = self._storable(task_ids)
        t = tasks.c
        for chunk in _chunks(unique, self._chunk):
            q = sa.delete(tasks).where(_in(self._conn, t.id, chunk)).returning(t.id, t.source_id)
            for task_id, source_id in self._conn.execute(q):
                gone.append(int(task_id))
                if source_id is not None:
                    self._released.add(int(source_id))
        if gone:
            self._log_removals(gone)
            self.dirty = True
        return sorted(gone)

    def remove_task(self, task_id: int) -> bool:
        """Delete one task; False when there was none."""
        return bool(self.remove_tasks([task_id]))

    def prune_source(self, source: str, keep: Collection[str] = ()) -> list[int]:
        """Forget the trees of a file whose IDs are not in ``keep`` (trees that left the file
        since it was last read; ``keep=()``: the file is gone). Tasks that nothing else holds
        are deleted; returns their ids."""
        if source == STDIN_SOURCE:
            raise ValueError("trees from standard input have no file to prune by")
        return self.prune_sources({source: keep})

    def prune_sources(self, keep: Mapping[str, Collection[str]]) -> list[int]:
        """:meth:`prune_source` for many files at once (one query per chunk of files)."""
        if STDIN_SOURCE in keep:
            raise ValueError("trees from standard input have no file to prune by")
        stale = self._stale_keys(keep)
        return self._forget(stale) if stale else []

    def _stale_keys(self, keep: Mapping[str, Collection[str]]) -> list[tuple[str, str, int]]:
        """The stored (file, tree ID, task id) holdings of these files whose tree IDs are not
        kept (one query per chunk of files)."""
        o = task_sources.c
        wanted = {source: set(ids) for source, ids in keep.items()}
        stale: list[tuple[str, str, int]] = []
        for chunk in _chunks(list(wanted), self._chunk):
            q = sa.select(o.source, o.tree_id, o.task_id).where(_in(self._conn, o.source, chunk))
            stale.extend(
                (r.source, r.tree_id, r.task_id)
                for r in self._conn.execute(q)
                if r.tree_id not in wanted[r.source]
            )
        return stale

    def _forget(self, stale: Sequence[tuple[str, str, int]]) -> list[int]:
        """Drop (source, tree ID) holdings; delete the tasks nothing holds any more."""
        o, t = task_sources.c, tasks.c
        self._conn.execute(
            sa.delete(task_sources).where(
                o.source == bindparam("b_s"), o.tree_id == bindparam("b_t")
            ),
            [{"b_s": source, "b_t": tree_id} for source, tree_id, _ in stale],
        )
        self.dirty = True
        ids = sorted({task_id for _, _, task_id in stale})
        held: dict[int, set[str]] = {i: set() for i in ids}
        primary: dict[int, tuple[str, bool]] = {}
        for chunk in _chunks(ids, self._chunk):
            for r in self._conn.execute(
                sa.select(o.task_id, o.source).where(_in(self._conn, o.task_id, chunk))
            ):
                held[r.task_id].add(r.source)
            for r in self._conn.execute(
                sa.select(t.id, t.source, t.from_stdin).where(_in(self._conn, t.id, chunk))
            ):
                primary[r.id] = (r.source, bool(r.from_stdin))
        orphans = [i for i in ids if not held[i] and not primary[i][1]]
        slots = [
            _Slot(i, "", primary[i][0], {(src, "") for src in held[i]}, primary[i][1])
            for i in ids
            if i not in orphans
        ]
        self._set_primary(slots)
        return self.remove_tasks(orphans)
