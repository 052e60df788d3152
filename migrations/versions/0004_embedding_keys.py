"""Vectors keyed by what names them: ``embeddings`` without its surrogate ``id``.

The primary key becomes (method, model_id, task_id), which was the table's unique
constraint; the ``id`` column goes. Nothing read it or referred to it (every query finds a
vector by method, model and task), and on PostgreSQL each vector written drew a sequence
value and went into one more index: the primary key on ``id`` (docs/performance.md,
21 December). The indexes on ``task_id`` (the cascade from ``tasks``) and on (method,
model_id, seq) stay.

Every vector, norm, dim and ``seq`` is kept; only the ``id`` numbers go. The downgrade
numbers the rows 1..n again (in key order on PostgreSQL, in the rows' order on SQLite), as
the table's last column. On PostgreSQL the constraints change in place; on
SQLite the table is copied (a batch migration), as 0002 copied ``tasks``. The upgrade runs
in the one transaction that :func:`taskkb.store.upgrade` holds, so a process killed in the
middle leaves the 0003 database as it was.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-21
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_KEY = ["method", "model_id", "task_id"]


def upgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.drop_constraint(op.f("pk_embeddings"), "embeddings", type_="primary")
        op.drop_constraint(op.f("uq_embeddings_method_model_id_task_id"), "embeddings",
                           type_="unique")
        op.drop_column("embeddings", "id")  # and its sequence, which the column owns
        op.create_primary_key(op.f("pk_embeddings"), "embeddings", _KEY)
        return
    with op.batch_alter_table("embeddings", recreate="always") as batch:
        batch.drop_constraint(op.f("uq_embeddings_method_model_id_task_id"), type_="unique")
        batch.drop_column("id")
        batch.create_primary_key(op.f("pk_embeddings"), _KEY)


def downgrade() -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.drop_constraint(op.f("pk_embeddings"), "embeddings", type_="primary")
        op.execute("ALTER TABLE embeddings ADD COLUMN id SERIAL")
        op.execute("UPDATE embeddings e SET id = k.n FROM (SELECT method, model_id, task_id, "
                   "row_number() OVER (ORDER BY method, model_id, task_id) AS n "
                   "FROM embeddings) k WHERE (e.method, e.model_id, e.task_id) = "
                   "(k.method, k.model_id, k.task_id)")
        op.execute("SELECT setval(pg_get_serial_sequence('embeddings', 'id'), "
                   "(SELECT COALESCE(MAX(id), 0) + 1 FROM embeddings), false)")
        op.create_primary_key(op.f("pk_embeddings"), "embeddings", ["id"])
        op.create_unique_constraint(op.f("uq_embeddings_method_model_id_task_id"),
                                    "embeddings", _KEY)
        return
    with op.batch_alter_table("embeddings", recreate="always") as batch:
        batch.drop_constraint(op.f("pk_embeddings"), type_="primary")
        batch.add_column(sa.Column("id", sa.Integer(), nullable=True))
        batch.create_unique_constraint(op.f("uq_embeddings_method_model_id_task_id"), _KEY)
    op.execute("UPDATE embeddings SET id = rowid")  # the copy's rowids: 1..n, in old order
    with op.batch_alter_table("embeddings", recreate="always") as batch:
        batch.alter_column("id", existing_type=sa.Integer(), nullable=False)
        batch.create_primary_key(op.f("pk_embeddings"), ["id"])
