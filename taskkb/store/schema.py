"""The schema as the code sees it: SQLAlchemy Core tables, which the Alembic migrations
create exactly (a test compares)."""

from __future__ import annotations

from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    Column,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    PrimaryKeyConstraint,
    String,
    Table,
    TypeDecorator,
    UniqueConstraint,
)

SCHEMA_HEAD = "0004"
"""The newest migration this code knows; an up-to-date store is opened without Alembic."""

NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}



class HexDigest(TypeDecorator[str]):
    """A SHA-256 given and read back as its 64 hex digits: stored as that text on SQLite,
    and as its 32 bytes (``bytea``) on PostgreSQL, where the text costs twice the bytes in
    the row and in the unique index (migration 0003). SQLite keeps the text: its raw
    ``sqlite3`` read paths and its one-parameter ``IN`` lists (``json_each``) compare text."""

    impl = String(64)
    cache_ok = True

    def load_dialect_impl(self, dialect: Any) -> Any:
        if dialect.name == "postgresql":
            return dialect.type_descriptor(LargeBinary())
        return dialect.type_descriptor(String(64))

    def process_bind_param(self, value: str | None, dialect: Any) -> Any:
        if value is None or dialect.name != "postgresql":
            return value
        return bytes.fromhex(value)

    def process_result_value(self, value: Any, dialect: Any) -> str | None:
        if value is None or dialect.name != "postgresql":
            return value
        return bytes(value).hex()


metadata = MetaData(naming_convention=NAMING_CONVENTION)
"""The schema as the code sees it; the migrations create exactly this (a test compares)."""

meta = Table(
    "meta",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=False),
    Column("revision", BigInteger, nullable=False),
    CheckConstraint("id = 1", name="single_row"),
)

models = Table(
    "models",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("name", String(255), nullable=False),
    Column("dim", Integer, nullable=False),
    Column("checksum", String(128), nullable=False),
    Column("created_at", DateTime(timezone=True), nullable=False),
    UniqueConstraint("name", "dim", "checksum"),
)

sources = Table(
    "sources",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("hash", HexDigest(), nullable=False),
    Column("size", Integer, nullable=False),
    Column("data", LargeBinary, nullable=False),
    UniqueConstraint("hash"),
    sqlite_autoincrement=True,
)
"""Source texts, one row per distinct content: ``hash`` is the SHA-256 of the UTF-8
text (:class:`HexDigest`), ``size`` its length in bytes, ``data`` the text compressed
(:mod:`taskkb.store.packing`). Every task read from a file refers to that file's row; a row
nothing refers to is deleted by the transaction that let it go."""

tasks = Table(
    "tasks",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("tree_id", String, nullable=False),
    Column("source", String, nullable=False),
    Column("category", String, nullable=True),
    Column("tags", JSON, nullable=False),
    Column("meta", JSON, nullable=False),
    Column("content_hash", HexDigest(), nullable=False),
    Column("from_stdin", Boolean, nullable=False),
    Column("created_at", DateTime(timezone=True), nullable=False),
    Column("updated_at", DateTime(timezone=True), nullable=False),
    # In the order migration 0002 left them (it added these two): a new database's rows are
    # laid out as an upgraded one's.
    Column("tree_json", LargeBinary, nullable=False),
    Column("source_id", Integer, ForeignKey("sources.id"), nullable=True),
    UniqueConstraint("content_hash"),
    Index(None, "tree_id"),
    Index(None, "category"),
    Index(None, "source_id"),
    sqlite_autoincrement=True,  # ids are index ids: never reuse one
)
"""``tree_json`` is :meth:`taskkb.tree.Tree.canonical_json` compressed (it holds sub-trees
linked from other files, so it cannot be rebuilt from the task's source alone);
``source_id`` is the text it was read from (None when there is none). No query looks a
task up by ``tasks.source`` (that is ``task_sources``' key): 0003 dropped its index."""

task_sources = Table(
    "task_sources",
    metadata,
    Column("source", String, primary_key=True),
    Column("tree_id", String, primary_key=True),
    Column("task_id", Integer, ForeignKey("tasks.id", ondelete="CASCADE"), nullable=False),
    Index(None, "task_id"),
)
"""Where each task occurs: one row per (file, tree ID). A task is stored once however many
files hold the same tree; it is updated in place, or deleted, only when no other file (and no
read from standard input, ``tasks.from_stdin``) still holds its content."""

embeddings = Table(
    "embeddings",
    metadata,
    Column("task_id", Integer, ForeignKey("tasks.id", ondelete="CASCADE"), nullable=False),
    Column("method", String(32), nullable=False),
    Column("model_id", Integer, ForeignKey("models.id"), nullable=False),
    Column("dim", Integer, nullable=False),
    Column("vector", LargeBinary, nullable=False),
    Column("norm", Float, nullable=False),
    Column("seq", BigInteger, nullable=False),
    # (method, model, task) rather than (task, method, model): the key also serves the
    # keyset-paged scans of one (method, model) in task-id order.
    PrimaryKeyConstraint("method", "model_id", "task_id"),
    Index(None, "task_id"),
    Index(None, "method", "model_id", "seq"),
)
"""One vector per (method, model, task). Migration 0004 made that triple the primary key in
place of a surrogate ``id`` that nothing read: on PostgreSQL each vector written drew a
sequence value and went into one more index."""

subtree_refs = Table(
    "subtree_refs",
    metadata,
    Column("task_id", Integer, ForeignKey("tasks.id", ondelete="CASCADE"), primary_key=True),
    Column("ref_id", String, primary_key=True),
    Column("resolved", Boolean, nullable=False),
    Index(None, "ref_id"),
)

removals = Table(
    "removals",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("task_id", Integer, nullable=False),
    Column("seq", BigInteger, nullable=False),
    Index(None, "seq"),
)
"""Task ids whose vectors were dropped (task removed, or its content replaced), by revision."""
