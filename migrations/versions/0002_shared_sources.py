"""One copy of each source text, and compressed trees.

``tasks.source_xml`` (the whole text of the task's file, repeated for every tree of the
file) becomes ``sources``: one row per distinct text, named by its SHA-256, compressed with
Zstandard; ``tasks.source_id`` refers to it. ``tasks.canonical_json`` becomes
``tasks.tree_json``, the same text compressed.

The whole upgrade runs in the one transaction that :func:`taskkb.store.upgrade` holds (DDL
is transactional on SQLite and PostgreSQL alike), so a process killed in the middle leaves
the 0001 database as it was, and the next run starts again. The codec is written out here,
not imported, so that this revision keeps doing what it did when the codec changes.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-16
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_PAGE = 250  # tasks converted per round trip (each holds its whole file's text in 0001)
_LEVEL = 3  # Zstandard level, as taskkb.store.packing.LEVEL was when this was written


def _pack(text: str) -> bytes:
    import zstandard

    return zstandard.ZstdCompressor(level=_LEVEL).compress(text.encode("utf-8"))


def _unpack(data: bytes) -> str:
    import zstandard

    return zstandard.ZstdDecompressor().decompress(bytes(data)).decode("utf-8")


def _autoincrement_seq(conn: sa.engine.Connection) -> int | None:
    """SQLite's highest task id ever given (ids are never reused), or None elsewhere."""
    if conn.dialect.name != "sqlite":
        return None
    return conn.exec_driver_sql(
        "SELECT seq FROM sqlite_sequence WHERE name = 'tasks'").scalar_one_or_none()


def _refuse_cascades(conn: sa.engine.Connection) -> None:
    """On SQLite the batch steps copy ``tasks``: with foreign keys on, dropping the old copy
    would cascade into every table that refers to it."""
    if conn.dialect.name == "sqlite" and conn.exec_driver_sql("PRAGMA foreign_keys").scalar():
        raise RuntimeError("run this migration with PRAGMA foreign_keys = OFF "
                           "(taskkb db upgrade does)")


def upgrade() -> None:
    conn = op.get_bind()
    _refuse_cascades(conn)
    seq = _autoincrement_seq(conn)
    sources = op.create_table(
        "sources",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("hash", sa.String(length=64), nullable=False),
        sa.Column("size", sa.Integer(), nullable=False),
        sa.Column("data", sa.LargeBinary(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_sources")),
        sa.UniqueConstraint("hash", name=op.f("uq_sources_hash")),
        sqlite_autoincrement=True,
    )
    with op.batch_alter_table("tasks") as batch:  # plain ALTER ... ADD on both databases
        batch.add_column(sa.Column("tree_json", sa.LargeBinary(), nullable=True))
        batch.add_column(sa.Column("source_id", sa.Integer(), nullable=True))
    _convert(conn, sources)
    with op.batch_alter_table(
        "tasks", table_kwargs={"sqlite_autoincrement": True}
    ) as batch:  # on SQLite: a copy of the table, keeping AUTOINCREMENT
        batch.drop_column("canonical_json")
        batch.drop_column("source_xml")
        batch.alter_column("tree_json", existing_type=sa.LargeBinary(), nullable=False)
        batch.create_foreign_key(
            op.f("fk_tasks_source_id_sources"), "sources", ["source_id"], ["id"])
        batch.create_index(op.f("ix_tasks_source_id"), ["source_id"])
    if seq is not None:  # the copy restarts the counter at the highest id still there
        conn.exec_driver_sql(
            "UPDATE sqlite_sequence SET seq = MAX(seq, ?) WHERE name = 'tasks'", (seq,))


def _convert(conn: sa.engine.Connection, sources: sa.Table) -> None:
    """Fill ``tree_json`` and ``source_id`` page by page, storing each distinct text once."""
    tasks = sa.table(
        "tasks", sa.column("id", sa.Integer), sa.column("canonical_json", sa.Text),
        sa.column("source_xml", sa.Text), sa.column("tree_json", sa.LargeBinary),
        sa.column("source_id", sa.Integer),
    )
    page = (
        sa.select(tasks.c.id, tasks.c.canonical_json, tasks.c.source_xml)
        .where(tasks.c.id > sa.bindparam("after"))
        .order_by(tasks.c.id)
        .limit(_PAGE)
    )
    update = (
        sa.update(tasks)
        .where(tasks.c.id == sa.bindparam("b_id"))
        .values(tree_json=sa.bindparam("b_tree"), source_id=sa.bindparam("b_source"))
    )
    last = 0
    while True:
        rows = conn.execute(page, {"after": last}).all()
        if not rows:
            return
        hashes = {}
        for row in rows:
            if row.source_xml is not None and row.source_xml not in hashes:
                hashes[row.source_xml] = hashlib.sha256(row.source_xml.encode("utf-8")).hexdigest()
        ids = _source_ids(conn, sources, hashes)
        conn.execute(update, [
            {"b_id": row.id, "b_tree": _pack(row.canonical_json),
             "b_source": None if row.source_xml is None else ids[hashes[row.source_xml]]}
            for row in rows
        ])
        last = rows[-1].id


def _source_ids(
    conn: sa.engine.Connection, sources: sa.Table, hashes: dict[str, str]
) -> dict[str, int]:
    """The ``sources`` ids of these texts (``{text: hash}``), storing the new ones."""
    by_hash = {h: text for text, h in hashes.items()}
    if not by_hash:
        return {}
    lookup = sa.select(sources.c.hash, sources.c.id).where(sources.c.hash.in_(list(by_hash)))
    ids = {h: int(i) for h, i in conn.execute(lookup)}
    missing = [h for h in by_hash if h not in ids]
    if missing:
        conn.execute(sources.insert(), [
            {"hash": h, "size": len(by_hash[h].encode("utf-8")), "data": _pack(by_hash[h])}
            for h in missing
        ])
        ids.update({h: int(i) for h, i in conn.execute(lookup)})
    return ids


def downgrade() -> None:
    """Back to 0001: the texts unpacked into every task's row again (the two columns come
    back last in ``tasks``, not where 0001 created them)."""
    conn = op.get_bind()
    _refuse_cascades(conn)
    seq = _autoincrement_seq(conn)
    with op.batch_alter_table("tasks") as batch:
        batch.add_column(sa.Column("canonical_json", sa.Text(), nullable=True))
        batch.add_column(sa.Column("source_xml", sa.Text(), nullable=True))
    tasks = sa.table(
        "tasks", sa.column("id", sa.Integer), sa.column("canonical_json", sa.Text),
        sa.column("source_xml", sa.Text), sa.column("tree_json", sa.LargeBinary),
        sa.column("source_id", sa.Integer),
    )
    sources = sa.table("sources", sa.column("id", sa.Integer), sa.column("data", sa.LargeBinary))
    joined = tasks.outerjoin(sources, tasks.c.source_id == sources.c.id)
    page = (
        sa.select(tasks.c.id, tasks.c.tree_json, sources.c.data)
        .select_from(joined)
        .where(tasks.c.id > sa.bindparam("after"))
        .order_by(tasks.c.id)
        .limit(_PAGE)
    )
    update = (
        sa.update(tasks)
        .where(tasks.c.id == sa.bindparam("b_id"))
        .values(canonical_json=sa.bindparam("b_json"), source_xml=sa.bindparam("b_xml"))
    )
    last = 0
    while rows := conn.execute(page, {"after": last}).all():
        conn.execute(update, [
            {"b_id": r.id, "b_json": _unpack(r.tree_json),
             "b_xml": None if r.data is None else _unpack(r.data)}
            for r in rows
        ])
        last = rows[-1].id
    with op.batch_alter_table("tasks", table_kwargs={"sqlite_autoincrement": True}) as batch:
        batch.drop_index(op.f("ix_tasks_source_id"))
        batch.drop_constraint(op.f("fk_tasks_source_id_sources"), type_="foreignkey")
        batch.drop_column("tree_json")
        batch.drop_column("source_id")
        batch.alter_column("canonical_json", existing_type=sa.Text(), nullable=False)
    op.drop_table("sources")
    if seq is not None:
        conn.exec_driver_sql(
            "UPDATE sqlite_sequence SET seq = MAX(seq, ?) WHERE name = 'tasks'", (seq,))
