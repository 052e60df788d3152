"""A leaner schema: no index on ``tasks(source, tree_id)``, binary hashes on PostgreSQL.

- ``ix_tasks_source_tree_id`` goes, on both databases: no query looks a task up by
  ``tasks.source`` (a task's files are found through ``task_sources``, whose primary key is
  that same pair), and it was the largest index of a knowledge base of many-tree files.
- On PostgreSQL, ``tasks.content_hash`` and ``sources.hash`` become ``bytea``: the 32 bytes
  of the SHA-256 rather than its 64 hex digits, in the row and in the unique index (the code
  still reads and writes the hex text: :class:`taskkb.store.schema.HexDigest`). SQLite keeps
  the text.

Every value is kept: the hex text converts to its bytes and back exactly (``decode`` /
``encode`` with ``'hex'``, lower case as Python's ``hexdigest`` writes it). The upgrade runs
in the one transaction that :func:`taskkb.store.upgrade` holds, so a process killed in the
middle leaves the 0002 database as it was.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-16
"""

from __future__ import annotations

from collections.abc import Sequence

from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_HASHES = (("tasks", "content_hash"), ("sources", "hash"))


def upgrade() -> None:
    op.drop_index(op.f("ix_tasks_source_tree_id"), table_name="tasks")
    if op.get_bind().dialect.name == "postgresql":
        for table, column in _HASHES:  # the unique indexes are rebuilt by the rewrite
            op.execute(f"ALTER TABLE {table} ALTER COLUMN {column} TYPE bytea "
                       f"USING decode({column}, 'hex')")


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        for table, column in _HASHES:
            op.execute(f"ALTER TABLE {table} ALTER COLUMN {column} TYPE varchar(64) "
                       f"USING encode({column}, 'hex')")
    op.create_index(op.f("ix_tasks_source_tree_id"), "tasks", ["source", "tree_id"])
