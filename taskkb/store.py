"""The persistent store: tasks, embeddings, models and sub-tree references in SQL.

Any SQLAlchemy URL works; the default is one SQLite file (see :func:`resolve_url`). The schema
is owned by the Alembic migrations shipped as ``taskkb.migrations`` (top-level ``migrations/``
in a checkout); :func:`open_store` applies them on first use and :func:`upgrade` on demand.

The store is thin: it keeps what the knowledge base computes (trees as canonical JSON, vectors
as float32 bytes) and knows nothing about embedding. Written with SQLAlchemy Core rather than
the ORM because everything here moves in batches (``executemany``, keyset pages of blobs
read straight into numpy); an identity map and unit of work would only add per-row cost, and
the public API is plain frozen dataclasses either way.

Content is stored once (``tasks.content_hash`` is unique); ``task_sources`` records every
(file, tree ID) that holds it. Re-reading a file whose tree changed moves that key to the new
content; the old task is updated in place, or deleted, only when nothing else holds it.

Catching up (for an index): ``iter_embeddings(..., since=rev)`` gives every vector written
after revision ``rev`` (new tasks, and tasks whose vectors were replaced), and
``removed_since(rev)`` every task whose vectors were dropped (removed, or content replaced).
Remove the latter and the ids of the former, then add the former.

Writers. Every write runs in a :meth:`Store.transaction`, which first takes the store's
writer lock and bumps the one-row ``meta.revision`` counter (``BEGIN IMMEDIATE`` on SQLite,
the ``meta`` row lock on other databases), so concurrent writers are serialised and each
write sees the others' committed rows. A transaction that changed nothing is rolled back, so
the revision counts only real changes. Rows written by a transaction carry its revision in
``seq`` (embeddings, removals), so comparing :meth:`Store.revision` with an index manifest's is
the one cheap query that tells whether any process wrote since.
"""

from __future__ import annotations

import functools
import importlib.util
import json
import os
from collections.abc import Callable, Collection, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import sqlalchemy as sa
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
    String,
    Table,
    Text,
    UniqueConstraint,
    bindparam,
    event,
)
from sqlalchemy.engine import Connection, Engine

from taskkb.errors import TaskKBError
from taskkb.location import DB_ENV, default_db_path

if TYPE_CHECKING:
    import numpy as np

    from taskkb.tree import Tree

STDIN_SOURCE = "-"
"""The ``source`` of trees read from standard input: never matched for in-place updates."""

SCHEMA_HEAD = "0001"
"""The newest migration this code knows; an up-to-date store is opened without Alembic."""

SQLITE_BUSY_TIMEOUT_MS = 30_000
"""How long a SQLite writer waits for another process's write to finish."""

SQLITE_CACHE_KIB = 65536  # page cache per connection, at most (SQLite's default is 2 MiB)
SQLITE_CHECKPOINT_PAGES = 16384  # WAL pages (4 KiB) between automatic checkpoints
_CHUNK = 500  # ids per IN (...) list: far below SQLite's and PostgreSQL's parameter limits
_WRITE = "taskkb_write"  # execution option marking a writer's connection
_PG_MIGRATION_LOCK = 0x7461736B6B62  # "taskkb": advisory lock held while migrating

# -- schema -------------------------------------------------------------------------------

NAMING_CONVENTION = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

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

tasks = Table(
    "tasks",
    metadata,
    Column("id", Integer, primary_key=True),
    Column("tree_id", String, nullable=False),
    Column("source", String, nullable=False),
    Column("category", String, nullable=True),
    Column("tags", JSON, nullable=False),
    Column("meta", JSON, nullable=False),
    Column("canonical_json", Text, nullable=False),
    Column("source_xml", Text, nullable=True),
    Column("content_hash", String(64), nullable=False),
    Column("from_stdin", Boolean, nullable=False),
    Column("created_at", DateTime(timezone=True), nullable=False),
    Column("updated_at", DateTime(timezone=True), nullable=False),
    UniqueConstraint("content_hash"),
    Index(None, "tree_id"),
    Index(None, "category"),
    Index(None, "source", "tree_id"),
    sqlite_autoincrement=True,  # ids are index ids: never reuse one
)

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
    Column("id", Integer, primary_key=True),
    Column("task_id", Integer, ForeignKey("tasks.id", ondelete="CASCADE"), nullable=False),
    Column("method", String(32), nullable=False),
    Column("model_id", Integer, ForeignKey("models.id"), nullable=False),
    Column("dim", Integer, nullable=False),
    Column("vector", LargeBinary, nullable=False),
    Column("norm", Float, nullable=False),
    Column("seq", BigInteger, nullable=False),
    # (method, model, task) rather than (task, method, model): the same uniqueness, and the
    # index also serves the keyset-paged scans of one (method, model) in task-id order.
    UniqueConstraint("method", "model_id", "task_id"),
    Index(None, "task_id"),
    Index(None, "method", "model_id", "seq"),
)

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

# -- records ------------------------------------------------------------------------------

Status = Literal["stored", "duplicate", "updated"]


class ModelLike(Protocol):
    """What identifies a model (``taskkb.encoders.identity.ModelIdentity`` is one)."""

    @property
    def name(self) -> str: ...

    @property
    def dim(self) -> int: ...

    @property
    def checksum(self) -> str: ...


@dataclass(frozen=True, slots=True)
class TaskRecord:
    """One tree to store, as the knowledge base computed it.

    Attributes:
        tree_id: the ``<BehaviorTree ID>``.
        source: the file it came from (as given), or ``"-"`` for standard input.
        canonical_json: :meth:`taskkb.tree.Tree.canonical_json`.
        content_hash: :attr:`taskkb.tree.Tree.content_hash`; the same hash is stored once.
        source_xml: the source text as given (``None`` when there is none).
        category, tags, meta: the user's labels and free metadata (JSON-ready).
    """

    tree_id: str
    source: str
    canonical_json: str
    content_hash: str
    source_xml: str | None = None
    category: str | None = None
    tags: tuple[str, ...] = ()
    meta: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def from_tree(
        cls,
        tree: Tree,
        source: str,
        *,
        source_xml: str | None = None,
        category: str | None = None,
        tags: Iterable[str] = (),
        meta: Mapping[str, Any] | None = None,
    ) -> TaskRecord:
        """The record of a tree read from ``source``."""
        import hashlib

        canonical = tree.canonical_json()  # once: the hash is of this very text
        return cls(
            tree.id,
            source,
            canonical,
            hashlib.sha256(canonical.encode("utf-8")).hexdigest(),
            source_xml,
            category,
            tuple(tags),
            dict(meta or {}),
        )


@dataclass(frozen=True, slots=True)
class AddOutcome:
    """What :meth:`Transaction.add_tasks` did with one record.

    ``status`` is ``"stored"`` (a new row), ``"updated"`` (the row of the same file and tree
    ID got the new content, same id, its old vectors and references dropped) or
    ``"duplicate"`` (this content is already stored as ``task_id``). ``replaced`` is the id of
    the task that the same file and tree ID held before, deleted because the new content was
    stored already and nothing else held the old one (so nothing stale is left).
    """

    status: Status
    task_id: int
    replaced: int | None = None


@dataclass(frozen=True, slots=True)
class TaskSummary:
    """The light form of a stored task: what a search result shows."""

    id: int
    tree_id: str
    category: str | None
    source: str


@dataclass(frozen=True, slots=True)
class StoredTask:
    """A task as stored."""

    id: int
    tree_id: str
    source: str
    category: str | None
    tags: tuple[str, ...]
    meta: dict[str, Any]
    canonical_json: str
    source_xml: str | None
    content_hash: str
    created_at: datetime
    updated_at: datetime

    def tree(self) -> Tree:
        """The tree, parsed back from its canonical JSON."""
        from taskkb.tree import Tree

        return Tree.from_dict(json.loads(self.canonical_json))


@dataclass(frozen=True, slots=True)
class StoredModel:
    """A model that made stored vectors."""

    id: int
    name: str
    dim: int
    checksum: str


@dataclass(frozen=True, slots=True)
class EmbeddingRow:
    """One vector to store for a task (replaces the task's vector of the same method/model)."""

    task_id: int
    method: str
    model_id: int
    vector: np.ndarray


@dataclass(frozen=True, slots=True)
class EmbeddingStats:
    """Aggregates of one (method, model): how many vectors, highest task id, newest ``seq``."""

    count: int
    max_task_id: int
    max_seq: int


@dataclass(frozen=True, slots=True)
class UpgradeResult:
    """Schema revisions before and after :func:`upgrade` (``before`` is None on a new store)."""

    before: str | None
    after: str


# -- URLs and engines ---------------------------------------------------------------------


def resolve_url(db: str | os.PathLike[str] | None = None) -> str:
    """The database URL: ``db`` (a path or a SQLAlchemy URL), else ``$TASKKB_DB``, else the
    default file. A plain path becomes ``sqlite:///<absolute path>``."""
    value = os.fspath(db) if db is not None else ""
    if not value.strip():
        value = os.environ.get(DB_ENV, "")
    if not value.strip():
        return f"sqlite:///{default_db_path()}"
    value = value.strip()
    if "://" in value:
        try:
            sa.engine.make_url(value)
        except sa.exc.ArgumentError:
            raise TaskKBError(f"not a database URL: {value!r}") from None
        return value
    return f"sqlite:///{Path(value).expanduser().resolve()}"


def display_url(url: str) -> str:
    """The URL with any password masked, for messages."""
    return sa.engine.make_url(url).render_as_string(hide_password=True)


def _sqlite_is_memory(url: sa.engine.URL) -> bool:
    return url.database in (None, "", ":memory:") or url.query.get("mode") == "memory"


def _on_sqlite_connect(dbapi_conn: Any, _record: Any) -> None:
    """Pragmas of every SQLite connection; transactions are begun by :func:`_on_sqlite_begin`."""
    dbapi_conn.isolation_level = None  # the driver must not BEGIN on its own
    cur = dbapi_conn.cursor()
    try:
        cur.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
        cur.execute("PRAGMA foreign_keys = ON")
        _set_wal(cur)
        cur.execute("PRAGMA synchronous = NORMAL")  # safe with WAL: consistent after a crash
        # A page cache that holds the indexes of a large knowledge base (content hashes are
        # random keys: with the 2 MiB default, every insert reads index pages back).
        cur.execute(f"PRAGMA cache_size = -{SQLITE_CACHE_KIB}")
        # Checkpoint the WAL into the database every 64 MiB rather than every 4 MiB: an
        # ingest batch writes about 4 MiB, and each checkpoint ends in an fsync.
        cur.execute(f"PRAGMA wal_autocheckpoint = {SQLITE_CHECKPOINT_PAGES}")
    finally:
        cur.close()


def _set_wal(cur: Any) -> None:
    """Switch to the WAL journal, retrying while another process holds the file.

    Changing the journal mode needs the file to itself, and SQLite may answer "database is
    locked" at once instead of waiting the busy timeout when a second process opens a brand
    new file at the same moment; once the file is in WAL mode this is a cheap no-op.
    """
    import sqlite3
    import time

    deadline = time.monotonic() + SQLITE_BUSY_TIMEOUT_MS / 1000
    while True:
        try:
            cur.execute("PRAGMA journal_mode = WAL")
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def _on_sqlite_begin(conn: Connection) -> None:
    """``BEGIN IMMEDIATE`` for writers (take the lock up front, waiting up to the busy
    timeout, instead of failing on a read-to-write upgrade), ``BEGIN`` for readers."""
    write = conn.get_execution_options().get(_WRITE, False)
    conn.exec_driver_sql("BEGIN IMMEDIATE" if write else "BEGIN")


def make_engine(url: str) -> Engine:
    """An engine for ``url`` with taskkb's connection settings (SQLite pragmas, pooling)."""
    try:
        u = sa.engine.make_url(url)
    except sa.exc.ArgumentError:
        raise TaskKBError(f"not a database URL: {url!r}") from None
    backend = u.get_backend_name()
    if (
        u.drivername == "postgresql"
        and importlib.util.find_spec("psycopg2") is None
        and importlib.util.find_spec("psycopg") is not None
    ):
        u = u.set(drivername="postgresql+psycopg")
    kwargs: dict[str, Any] = {}
    if backend == "sqlite":
        kwargs["connect_args"] = {
            "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000,
            "check_same_thread": False,
        }
        if _sqlite_is_memory(u):
            kwargs["poolclass"] = sa.pool.StaticPool  # one connection, or one DB per connection
        else:
            try:
                Path(u.database or "").parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise TaskKBError(f"cannot create the directory of {u.database}: {exc}") from None
    else:
        kwargs["pool_pre_ping"] = True
    try:
        engine = sa.create_engine(u, **kwargs)
    except (ImportError, sa.exc.NoSuchModuleError) as exc:
        raise TaskKBError(f"no database driver for {display_url(url)}: {exc}") from None
    if backend == "sqlite":
        event.listen(engine, "connect", _on_sqlite_connect)
        event.listen(engine, "begin", _on_sqlite_begin)
    return engine


# -- schema versions and migrations -------------------------------------------------------


def migrations_dir() -> Path:
    """The Alembic script directory: ``taskkb/migrations`` when installed from a wheel,
    top-level ``migrations/`` in a checkout."""
    here = Path(__file__).resolve().parent
    candidates = [here / "migrations", here.parent / "migrations"]
    spec = importlib.util.find_spec("taskkb.migrations")
    if spec is not None and spec.submodule_search_locations:
        candidates.extend(Path(p) for p in spec.submodule_search_locations)
    for cand in candidates:
        if (cand / "env.py").is_file() and (cand / "versions").is_dir():
            return cand
    raise TaskKBError(f"taskkb's database migrations are missing (looked in {here})")


def alembic_config(connection: Connection | None = None) -> Any:
    """An Alembic ``Config`` built in code (there is no alembic.ini)."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(migrations_dir()))
    if connection is not None:
        cfg.attributes["connection"] = connection
    return cfg


def _schema_version(conn: Connection) -> str | None:
    """The revision in ``alembic_version``, or None when the table is absent or empty."""
    if not sa.inspect(conn).has_table("alembic_version"):
        return None
    versions = [r[0] for r in conn.exec_driver_sql("SELECT version_num FROM alembic_version")]
    if len(versions) > 1:
        raise TaskKBError(f"the database has several schema heads: {', '.join(versions)}")
    return versions[0] if versions else None


def _wrap_db_error(exc: sa.exc.SQLAlchemyError, url: str) -> TaskKBError:
    text = " ".join(str(getattr(exc, "orig", None) or exc).split())
    return TaskKBError(f"cannot open database {display_url(url)}: {text[:300]}")


def _migrate(engine: Engine, url: str) -> UpgradeResult:
    """Upgrade to head under the writer lock; refuse a schema newer than the code."""
    from alembic import command
    from alembic.script import ScriptDirectory
    from alembic.util.exc import CommandError

    cfg = alembic_config()
    script = ScriptDirectory.from_config(cfg)
    head = script.get_current_head()
    with engine.execution_options(**{_WRITE: True}).connect() as conn:
        sqlite = conn.dialect.name == "sqlite"
        if sqlite:  # batch migrations copy tables: no cascades meanwhile (not settable in a tx)
            conn.connection.driver_connection.execute("PRAGMA foreign_keys = OFF")
        try:
            with conn.begin():
                if conn.dialect.name == "postgresql":
                    conn.execute(
                        sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK}
                    )
                before = _schema_version(conn)
                if before is not None:
                    try:
                        script.get_revision(before)
                    except CommandError:
                        raise TaskKBError(
                            f"database {display_url(url)} has schema revision {before!r}, newer"
                            f" than this taskkb (which knows up to {head!r}): upgrade taskkb"
                        ) from None
                if before != head:
                    cfg.attributes["connection"] = conn
                    command.upgrade(cfg, "head")
                    if sqlite and conn.exec_driver_sql("PRAGMA foreign_key_check").first():
                        raise TaskKBError("the migration left rows breaking foreign keys")
        finally:
            if sqlite:
                conn.connection.driver_connection.execute("PRAGMA foreign_keys = ON")
    return UpgradeResult(before, head or "")


def _ensure_schema(engine: Engine, url: str, migrate: bool) -> None:
    """Open-time check: a cheap look at ``alembic_version``; Alembic only when behind."""
    with engine.connect() as conn:
        current = _schema_version(conn)
    if current == SCHEMA_HEAD:
        return
    if not migrate:
        raise TaskKBError(
            f"database {display_url(url)} is at schema {current or 'none'}, not "
            f"{SCHEMA_HEAD}: run 'taskkb db upgrade'"
        )
    _migrate(engine, url)


def upgrade(db: str | os.PathLike[str] | None = None) -> UpgradeResult:
    """Bring the database's schema to the newest revision (``taskkb db upgrade``)."""
    url = resolve_url(db)
    engine = make_engine(url)
    try:
        return _migrate(engine, url)
    except sa.exc.SQLAlchemyError as exc:
        raise _wrap_db_error(exc, url) from None
    finally:
        engine.dispose()


def open_store(db: str | os.PathLike[str] | None = None, *, migrate: bool = True) -> Store:
    """Open (creating and migrating as needed) the store named by ``db``; see
    :func:`resolve_url`. With ``migrate=False`` a missing or old schema is an error."""
    url = resolve_url(db)
    engine = make_engine(url)
    try:
        _ensure_schema(engine, url, migrate)
    except sa.exc.SQLAlchemyError as exc:
        engine.dispose()
        raise _wrap_db_error(exc, url) from None
    except BaseException:
        engine.dispose()
        raise
    return Store(engine, url)


# -- helpers ------------------------------------------------------------------------------


def _utcnow() -> datetime:
    return datetime.now(UTC)


def _aware(value: datetime) -> datetime:
    """SQLite hands back naive datetimes; everything is stored in UTC."""
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def _in(conn: Connection, column: Any, values: Sequence[Any]) -> sa.ColumnElement[bool]:
    """``column IN values`` with the values in one bound parameter.

    SQLite reads them from a JSON array (``json_each``), PostgreSQL from an array
    (``= ANY``): the statement is then the same whatever the number of values, compiled and
    cached once, where ``IN (?, ?, ...)`` is rendered anew for every list (a fifth of the
    database time of an ingest). Other databases get the plain ``IN``.
    """
    name = conn.dialect.name
    if name == "sqlite":
        array = sa.bindparam(None, json.dumps(list(values)), type_=sa.String)
        return column.in_(sa.select(sa.literal_column("value")).select_from(
            sa.func.json_each(array)))
    if name == "postgresql":
        from sqlalchemy.dialects.postgresql import ARRAY

        return column == sa.any_(sa.bindparam(None, list(values), type_=ARRAY(column.type)))
    return column.in_(values)


def _chunks(items: Sequence[Any], size: int = _CHUNK) -> Iterator[Sequence[Any]]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


_TASK_COLUMNS = (
    tasks.c.id,
    tasks.c.tree_id,
    tasks.c.source,
    tasks.c.category,
    tasks.c.tags,
    tasks.c.meta,
    tasks.c.canonical_json,
    tasks.c.source_xml,
    tasks.c.content_hash,
    tasks.c.created_at,
    tasks.c.updated_at,
)


def _task(row: Any) -> StoredTask:
    return StoredTask(
        id=row.id,
        tree_id=row.tree_id,
        source=row.source,
        category=row.category,
        tags=tuple(row.tags or ()),
        meta=dict(row.meta or {}),
        canonical_json=row.canonical_json,
        source_xml=row.source_xml,
        content_hash=row.content_hash,
        created_at=_aware(row.created_at),
        updated_at=_aware(row.updated_at),
    )


def _vectors(blobs: Sequence[bytes], context: str) -> np.ndarray:
    """``(n, d)`` float32 from little-endian float32 blobs of one length."""
    import numpy as np

    if not blobs:
        return np.zeros((0, 0), dtype=np.float32)
    width = len(blobs[0])
    if width % 4 or any(len(b) != width for b in blobs):
        raise TaskKBError(f"corrupt vectors in the store ({context}): lengths differ")
    buf = bytearray(b"".join(blobs))  # one copy, writable
    return np.frombuffer(buf, dtype="<f4").reshape(len(blobs), width // 4).astype(
        np.float32, copy=False
    )


@functools.lru_cache(maxsize=16)  # a batch's rows share one timestamp
def _sqlite_datetime(value: datetime) -> str:
    """What SQLAlchemy's SQLite ``DateTime`` stores (naive UTC, microseconds always)."""
    return value.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S.%f")


_SQLITE_BIND: dict[type, Any] = {JSON: json.dumps, DateTime: _sqlite_datetime, Boolean: int}


def _memoized(convert: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """``convert`` with its results kept for the values of one bulk insert, which repeat
    (the batch's time stamps, a file's tags, the same small metadata object).

    The key keeps the type of every value, at every depth, beside it, and floats by their
    exact bits: ``True``, ``1``, ``1.0`` and ``0.0``, ``-0.0`` (equal, and hashing alike)
    are not mixed up. A value that cannot be hashed is converted each time.
    """
    seen: dict[Any, Any] = {}

    def key_of(value: Any) -> Any:
        kind = type(value)
        if kind is dict:
            return (dict, tuple((type(k), k, key_of(v)) for k, v in value.items()))
        if kind is list or kind is tuple:
            return (kind, tuple(key_of(v) for v in value))
        if kind is float:
            return (float, value.hex())
        return (kind, value)

    def converted(value: Any) -> Any:
        try:
            key = key_of(value)
            return seen[key]
        except KeyError:
            seen[key] = out = convert(value)
            return out
        except TypeError:  # unhashable inside
            return convert(value)

    return converted


def _insert_rows(conn: Connection, table: Table, rows: Sequence[Mapping[str, Any]]) -> None:
    """A bulk INSERT. On SQLite it goes straight to the driver's ``executemany`` (values
    converted as SQLAlchemy's types would), which is about three times faster for the
    thousand-row batches of an ingest; elsewhere it is SQLAlchemy's own executemany."""
    if not rows:
        return
    if conn.dialect.name != "sqlite":
        conn.execute(sa.insert(table), list(rows))
        return
    cols = list(rows[0])
    convert = [
        (i, _memoized(f)) for i, c in enumerate(cols)
        if (f := _SQLITE_BIND.get(type(table.c[c].type)))
    ]
    params = []
    for row in rows:
        values = [row[c] for c in cols]
        for i, f in convert:
            if values[i] is not None:
                values[i] = f(values[i])
        params.append(tuple(values))
    sql = f"INSERT INTO {table.name} ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})"
    conn.exec_driver_sql(sql, params)


Key = tuple[str, str]  # (source file, tree ID)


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


# -- reading ------------------------------------------------------------------------------


class Reader:
    """Queries over one connection (a :meth:`Store.snapshot` or a :class:`Transaction`)."""

    def __init__(self, conn: Connection) -> None:
        self._conn = conn

    def revision(self) -> int:
        """The store's generation: it grows with every committed change, by any process."""
        return int(self._conn.execute(sa.select(meta.c.revision)).scalar_one())

    def count(self) -> int:
        """Number of stored tasks."""
        return int(self._conn.execute(sa.select(sa.func.count()).select_from(tasks)).scalar_one())

    def get_task(self, task_id: int) -> StoredTask | None:
        """One task by id, or None."""
        row = self._conn.execute(sa.select(*_TASK_COLUMNS).where(tasks.c.id == task_id)).first()
        return _task(row) if row is not None else None

    def get_tasks(self, task_ids: Sequence[int]) -> list[StoredTask]:
        """Tasks by id, in the order asked; unknown ids are left out."""
        found: dict[int, StoredTask] = {}
        unique = list(dict.fromkeys(int(i) for i in task_ids))
        for chunk in _chunks(unique):
            q = sa.select(*_TASK_COLUMNS).where(_in(self._conn, tasks.c.id, chunk))
            found.update((r.id, _task(r)) for r in self._conn.execute(q))
        return [found[i] for i in unique if i in found]

    def get_task_summaries(self, task_ids: Sequence[int]) -> list[TaskSummary]:
        """What a result prints (id, tree ID, category, source), in the order asked;
        unknown ids are left out. No tree or source text is fetched."""
        t = tasks.c
        found: dict[int, TaskSummary] = {}
        unique = list(dict.fromkeys(int(i) for i in task_ids))
        for chunk in _chunks(unique):
            q = sa.select(t.id, t.tree_id, t.category, t.source).where(
                _in(self._conn, t.id, chunk))
            found.update((r[0], TaskSummary(r[0], r[1], r[2], r[3]))
                         for r in self._conn.execute(q))
        return [found[i] for i in unique if i in found]

    def find_tasks(
        self,
        *,
        tree_id: str | None = None,
        category: str | None = None,
        source: str | None = None,
        limit: int | None = None,
    ) -> list[StoredTask]:
        """Tasks matching every given field, by id (``source``: a file holding the tree,
        or ``"-"`` for trees read from standard input)."""
        q = sa.select(*_TASK_COLUMNS).order_by(tasks.c.id)
        if tree_id is not None:
            q = q.where(tasks.c.tree_id == tree_id)
        if category is not None:
            q = q.where(tasks.c.category == category)
        if source == STDIN_SOURCE:
            q = q.where(tasks.c.from_stdin.is_(True))
        elif source is not None:
            held = sa.select(task_sources.c.task_id).where(task_sources.c.source == source)
            q = q.where(tasks.c.id.in_(held))
        if limit is not None:
            q = q.limit(limit)
        return [_task(r) for r in self._conn.execute(q)]

    def tasks_by_tree_id(self, tree_id: str) -> list[StoredTask]:
        """Every task whose tree has this ID (for resolving ``<SubTree ID>`` across files)."""
        return self.find_tasks(tree_id=tree_id)

    def ids_by_content_hash(self, hashes: Sequence[str]) -> dict[str, int]:
        """The ids of the stored tasks with these content hashes (absent ones left out)."""
        found: dict[str, int] = {}
        for chunk in _chunks(list(dict.fromkeys(hashes))):
            q = sa.select(tasks.c.content_hash, tasks.c.id).where(
                _in(self._conn, tasks.c.content_hash, chunk))
            found.update((r[0], r[1]) for r in self._conn.execute(q))
        return found

    def sources_of(self, task_id: int) -> list[str]:
        """The files holding a task's tree (``"-"`` first when it was read from stdin)."""
        o = task_sources.c
        q = sa.select(o.source).where(o.task_id == task_id).order_by(o.source)
        files = list(self._conn.execute(q).scalars())
        stdin = self._conn.execute(
            sa.select(tasks.c.from_stdin).where(tasks.c.id == task_id)
        ).scalar_one_or_none()
        return [STDIN_SOURCE, *files] if stdin else files

    def task_ids(self) -> list[int]:
        """Every task id, ascending."""
        return list(self._conn.execute(sa.select(tasks.c.id).order_by(tasks.c.id)).scalars())

    def models(self) -> list[StoredModel]:
        """Every model that was recorded, by id."""
        q = sa.select(models.c.id, models.c.name, models.c.dim, models.c.checksum)
        return [StoredModel(*r) for r in self._conn.execute(q.order_by(models.c.id))]

    def find_model(self, identity: ModelLike) -> StoredModel | None:
        """The recorded model with this identity, or None."""
        q = sa.select(models.c.id, models.c.name, models.c.dim, models.c.checksum).where(
            models.c.name == identity.name,
            models.c.dim == int(identity.dim),
            models.c.checksum == identity.checksum,
        )
        row = self._conn.execute(q).first()
        return StoredModel(*row) if row is not None else None

    def embedding_stats(self, method: str, model_id: int) -> EmbeddingStats:
        """Count, highest task id and newest ``seq`` of one (method, model)'s vectors."""
        e = embeddings.c
        q = sa.select(sa.func.count(), sa.func.max(e.task_id), sa.func.max(e.seq)).where(
            e.method == method, e.model_id == model_id
        )
        n, max_id, max_seq = self._conn.execute(q).one()
        return EmbeddingStats(int(n), int(max_id or 0), int(max_seq or 0))

    def max_embedding_id(self, method: str, model_id: int) -> int:
        """Highest task id with a vector of this (method, model); 0 when none."""
        return self.embedding_stats(method, model_id).max_task_id

    def iter_embeddings(
        self,
        method: str,
        model_id: int,
        *,
        after_id: int = 0,
        since: int = 0,
        batch: int = 10_000,
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """``(task_ids int64 (n,), vectors float32 (n, d))`` chunks in task-id order.

        Only tasks with ids above ``after_id`` and vectors written after revision ``since``
        (``since=0``: all). Each chunk is one keyset-paged query, so memory stays bounded.
        """
        import numpy as np

        if batch <= 0:
            raise ValueError("batch must be positive")
        e = embeddings.c
        q = (
            sa.select(e.task_id, e.vector)
            .where(e.method == method, e.model_id == model_id)
            .where(e.task_id > bindparam("after"))
            .order_by(e.task_id)
            .limit(batch)
        )
        if since:
            q = q.where(e.seq > since)
        last = int(after_id)
        while True:
            rows = self._conn.execute(q, {"after": last}).all()
            if not rows:
                return
            ids = np.fromiter((r[0] for r in rows), dtype=np.int64, count=len(rows))
            yield ids, _vectors([r[1] for r in rows], f"{method}/{model_id}")
            last = int(ids[-1])
            if len(rows) < batch:
                return

    def get_embeddings(
        self, method: str, model_id: int, task_ids: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """The vectors of some tasks (those that have one), in ascending task-id order."""
        import numpy as np

        e = embeddings.c
        found: dict[int, bytes] = {}
        for chunk in _chunks(list(dict.fromkeys(int(i) for i in task_ids))):
            q = sa.select(e.task_id, e.vector).where(
                e.method == method, e.model_id == model_id, _in(self._conn, e.task_id, chunk)
            )
            found.update((r[0], r[1]) for r in self._conn.execute(q))
        ids = sorted(found)
        return np.array(ids, dtype=np.int64), _vectors([found[i] for i in ids], method)

    def text_rows(
        self, task_ids: Sequence[int] | None = None, *, after_id: int = 0, batch: int = 2_000
    ) -> Iterator[list[tuple[int, str, str, str | None, bool]]]:
        """``(id, tree_id, canonical_json, source_xml, is_main)`` pages in id order, for the
        lexical index: every task, or only ``task_ids``. Nothing else is fetched."""
        t = tasks.c
        cols = (t.id, t.tree_id, t.canonical_json, t.source_xml, t.meta)

        def rows(q: Any) -> list[tuple[int, str, str, str | None, bool]]:
            return [(r[0], r[1], r[2], r[3], bool((r[4] or {}).get("main", False)))
                    for r in self._conn.execute(q)]

        if task_ids is not None:
            wanted = sorted({int(i) for i in task_ids})
            for chunk in _chunks(wanted):
                yield rows(sa.select(*cols).where(_in(self._conn, t.id, chunk)).order_by(t.id))
            return
        q = sa.select(*cols).where(t.id > bindparam("after")).order_by(t.id).limit(batch)
        last = int(after_id)
        while True:
            page = rows(q.params(after=last))
            if not page:
                return
            yield page
            last = page[-1][0]
            if len(page) < batch:
                return

    def written_since(self, revision: int) -> np.ndarray:
        """Ids of tasks that got vectors (of any method) after ``revision``: new tasks and
        tasks whose content was replaced."""
        import numpy as np

        q = sa.select(embeddings.c.task_id).where(embeddings.c.seq > revision).distinct()
        return np.array(sorted(self._conn.execute(q).scalars()), dtype=np.int64)

    def removed_since(self, revision: int) -> np.ndarray:
        """Ids of tasks whose vectors were dropped after ``revision`` (removed or replaced)."""
        import numpy as np

        q = sa.select(removals.c.task_id).where(removals.c.seq > revision).distinct()
        return np.array(sorted(self._conn.execute(q).scalars()), dtype=np.int64)

    def refs_of(self, task_id: int) -> dict[str, bool]:
        """The sub-tree IDs a task refers to, each with whether it was resolved."""
        s = subtree_refs.c
        q = sa.select(s.ref_id, s.resolved).where(s.task_id == task_id).order_by(s.ref_id)
        return {r[0]: bool(r[1]) for r in self._conn.execute(q)}

    def tasks_referring_to(self, ref_id: str, *, unresolved_only: bool = False) -> list[int]:
        """Ids of the tasks whose trees use ``<SubTree ID="ref_id">``, ascending."""
        s = subtree_refs.c
        q = sa.select(s.task_id).where(s.ref_id == ref_id).order_by(s.task_id)
        if unresolved_only:
            q = q.where(s.resolved.is_(False))
        return list(self._conn.execute(q).scalars())

    def tasks_referring_to_any(self, ref_ids: Collection[str]) -> list[int]:
        """Ids of the tasks whose trees use any of these sub-tree IDs, ascending."""
        s = subtree_refs.c
        found: set[int] = set()
        for chunk in _chunks(sorted(set(ref_ids))):
            q = sa.select(s.task_id).where(_in(self._conn, s.ref_id, chunk))
            found.update(self._conn.execute(q).scalars())
        return sorted(found)

    def unresolved_refs(self) -> list[str]:
        """Every sub-tree ID that some task uses and nothing resolved yet, sorted."""
        s = subtree_refs.c
        q = sa.select(s.ref_id).where(s.resolved.is_(False)).distinct().order_by(s.ref_id)
        return list(self._conn.execute(q).scalars())


# -- writing ------------------------------------------------------------------------------


class Transaction(Reader):
    """One all-or-nothing write, from :meth:`Store.transaction`.

    Attributes:
        seq: the revision this transaction commits as (stamped on the rows it writes).
    """

    def __init__(self, conn: Connection, seq: int) -> None:
        super().__init__(conn)
        self.seq = seq
        self.dirty = False
        self._model_dims: dict[int, int] = {}

    def get_or_create_model(self, identity: ModelLike) -> StoredModel:
        """The model's row, recorded now if it is new."""
        found = self.find_model(identity)
        if found is not None:
            return found
        row = {
            "name": identity.name,
            "dim": int(identity.dim),
            "checksum": identity.checksum,
            "created_at": _utcnow(),
        }
        new_id = self._conn.execute(models.insert().returning(models.c.id), row).scalar_one()
        self.dirty = True
        return StoredModel(int(new_id), row["name"], row["dim"], row["checksum"])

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
        if not batch:
            return []
        now = _utcnow()
        by_hash, key_owner = self._load_slots(batch)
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

        for rec in batch:
            key = None if rec.source == STDIN_SOURCE else (rec.source, rec.tree_id)
            dup = by_hash.get(rec.content_hash)
            old = key_owner.get(key) if key is not None else None
            if old is not None and old is dup:  # unchanged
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
        return out

    @staticmethod
    def _row(rec: TaskRecord, now: datetime, *, created: bool) -> dict[str, Any]:
        row: dict[str, Any] = {
            "tree_id": rec.tree_id,
            "source": rec.source,
            "category": rec.category,
            "tags": list(rec.tags),
            "meta": dict(rec.meta),
            "canonical_json": rec.canonical_json,
            "source_xml": rec.source_xml,
            "content_hash": rec.content_hash,
            "updated_at": now,
        }
        if created:
            row["created_at"] = now
            row["from_stdin"] = False  # set from the slot just before the insert
        return row

    def _load_slots(
        self, batch: Sequence[TaskRecord]
    ) -> tuple[dict[str, _Slot], dict[Key, _Slot]]:
        """Slots of the stored tasks the batch can meet: by content hash and by key."""
        t, o = tasks.c, task_sources.c
        keys = {(r.source, r.tree_id) for r in batch if r.source != STDIN_SOURCE}
        owner_of: dict[Key, int] = {}
        for chunk in _chunks(list(dict.fromkeys(src for src, _ in keys))):
            q = sa.select(o.source, o.tree_id, o.task_id).where(_in(self._conn, o.source, chunk))
            owner_of.update(
                ((r.source, r.tree_id), r.task_id)
                for r in self._conn.execute(q)
                if (r.source, r.tree_id) in keys
            )
        rows: dict[int, Any] = {}
        cols = (t.id, t.content_hash, t.source, t.from_stdin)
        for chunk in _chunks(list(dict.fromkeys(r.content_hash for r in batch))):
            rows.update((r.id, r) for r in self._conn.execute(
                sa.select(*cols).where(_in(self._conn, t.content_hash, chunk))
            ))
        for chunk in _chunks(sorted(set(owner_of.values()) - set(rows))):
            rows.update((r.id, r) for r in self._conn.execute(
                sa.select(*cols).where(_in(self._conn, t.id, chunk))
            ))
        slots = {
            i: _Slot(i, r.content_hash, r.source, set(), bool(r.from_stdin))
            for i, r in rows.items()
        }
        for chunk in _chunks(sorted(slots)):
            q = sa.select(o.task_id, o.source, o.tree_id).where(_in(self._conn, o.task_id, chunk))
            for r in self._conn.execute(q):
                slots[r.task_id].occs.add((r.source, r.tree_id))
        by_hash = {slot.hash: slot for slot in slots.values()}
        return by_hash, {k: slots[i] for k, i in owner_of.items()}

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
        if updated:
            self._update_in_place(updated)
        for slot in live:
            assert slot.values is not None
            slot.values["from_stdin"], slot.stdin_changed = slot.stdin, False
        if live:
            # A plain executemany, then the ids by content hash (unique): much faster than
            # INSERT ... RETURNING in parameter order, which SQLite runs one row at a time.
            _insert_rows(self._conn, tasks, [slot.values or {} for slot in live])
            new_ids: dict[str, int] = {}
            for chunk in _chunks([slot.hash for slot in live]):
                q = sa.select(t.content_hash, t.id).where(_in(self._conn, t.content_hash, chunk))
                new_ids.update((h, int(i)) for h, i in self._conn.execute(q))
            for slot in live:
                slot.id = new_ids[slot.hash]
        if moved:
            _insert_rows(
                self._conn,
                task_sources,
                [{"source": k[0], "tree_id": k[1], "task_id": key_owner[k].id} for k in moved],
            )
        live_slots = {id(slot): slot for _, slot, _ in plan if not slot.dropped}
        stdin_ids = [slot.id for slot in live_slots.values() if slot.stdin_changed]
        for chunk in _chunks(stdin_ids):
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
        # Park the rows' hashes first: one batch may move a hash from one row to another.
        self._conn.execute(
            sa.update(tasks).where(t.id == bindparam("b_id")).values(
                content_hash=bindparam("b_park")
            ),
            [{"b_id": i, "b_park": f"~{i}"} for i in ids],
        )
        cols = [c for c in updated[ids[0]].values or {} if c not in ("created_at", "from_stdin")]
        upd = sa.update(tasks).where(t.id == bindparam("b_id"))
        self._conn.execute(
            upd.values({c: bindparam(f"b_{c}") for c in cols}),
            [{"b_id": i, **{f"b_{c}": (updated[i].values or {})[c] for c in cols}} for i in ids],
        )
        for chunk in _chunks(ids):
            self._conn.execute(
                sa.delete(embeddings).where(_in(self._conn, embeddings.c.task_id, chunk)))
            self._conn.execute(
                sa.delete(subtree_refs).where(_in(self._conn, subtree_refs.c.task_id, chunk)))
        self._log_removals(ids)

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
            .values(canonical_json=canonical_json, content_hash=content_hash,
                    updated_at=_utcnow())
        )
        self._conn.execute(sa.delete(embeddings).where(embeddings.c.task_id == task_id))
        self._conn.execute(sa.delete(subtree_refs).where(subtree_refs.c.task_id == task_id))
        self._log_removals([task_id])
        self.dirty = True
        return AddOutcome("updated", task_id)

    def _log_removals(self, task_ids: Sequence[int]) -> None:
        if task_ids:
            self._conn.execute(
                sa.insert(removals), [{"task_id": int(i), "seq": self.seq} for i in task_ids]
            )

    def remove_tasks(self, task_ids: Sequence[int]) -> list[int]:
        """Delete tasks (their vectors, references and file keys go with them); returns the
        ids that were there."""
        gone: list[int] = []
        unique = list(dict.fromkeys(int(i) for i in task_ids))
        for chunk in _chunks(unique):
            q = sa.delete(tasks).where(_in(self._conn, tasks.c.id, chunk)).returning(tasks.c.id)
            gone.extend(int(i) for i in self._conn.execute(q).scalars())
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
        o = task_sources.c
        wanted = {source: set(ids) for source, ids in keep.items()}
        stale: list[tuple[str, str, int]] = []
        for chunk in _chunks(list(wanted)):
            q = sa.select(o.source, o.tree_id, o.task_id).where(_in(self._conn, o.source, chunk))
            stale.extend(
                (r.source, r.tree_id, r.task_id)
                for r in self._conn.execute(q)
                if r.tree_id not in wanted[r.source]
            )
        if not stale:
            return []
        return self._forget(stale)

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
        for chunk in _chunks(ids):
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

    def put_vectors(
        self, method: str, model_id: int, task_ids: Sequence[int], vectors: np.ndarray
    ) -> int:
        """Store one (method, model)'s vectors for some tasks, replacing theirs; returns n.

        ``vectors`` is ``(n, d)``; stored as float32 little-endian bytes with their norm.
        """
        import numpy as np

        x = np.asarray(vectors)
        if x.ndim == 1:
            x = x[None, :]
        if x.ndim != 2 or x.shape[0] != len(task_ids):
            raise ValueError(f"{len(task_ids)} task ids for vectors of shape {x.shape}")
        if not len(task_ids):
            return 0
        x = np.ascontiguousarray(x, dtype="<f4")
        if not np.isfinite(x).all():
            raise ValueError("vectors must be finite")
        dim = int(x.shape[1])
        model_dim = self._model_dim(model_id)
        if model_dim is not None and model_dim != dim:
            raise ValueError(f"vectors of dim {dim} for model {model_id} of dim {model_dim}")
        ids = [int(i) for i in task_ids]
        last = {tid: row for row, tid in enumerate(ids)}  # one row per task: the last wins
        order = list(last)
        norms = np.linalg.norm(x.astype(np.float64), axis=1)
        e = embeddings.c
        for chunk in _chunks(order):
            self._conn.execute(
                sa.delete(embeddings).where(
                    e.method == method, e.model_id == model_id, _in(self._conn, e.task_id, chunk)
                )
            )
        rows = [
            {
                "task_id": tid,
                "method": method,
                "model_id": model_id,
                "dim": dim,
                "vector": x[last[tid]].tobytes(),
                "norm": float(norms[last[tid]]),
                "seq": self.seq,
            }
            for tid in order
        ]
        _insert_rows(self._conn, embeddings, rows)
        self.dirty = True
        return len(rows)

    def put_embeddings(self, rows: Iterable[EmbeddingRow]) -> int:
        """Store vectors row by row (grouped into one bulk write per method and model)."""
        import numpy as np

        groups: dict[tuple[str, int], list[EmbeddingRow]] = {}
        for row in rows:
            groups.setdefault((row.method, row.model_id), []).append(row)
        n = 0
        for (method, model_id), group in groups.items():
            dims = {np.asarray(r.vector).shape for r in group}
            if len(dims) != 1:
                raise ValueError(f"vectors of several shapes for {method}/{model_id}: {dims}")
            matrix = np.stack([np.asarray(r.vector, dtype=np.float32) for r in group])
            n += self.put_vectors(method, model_id, [r.task_id for r in group], matrix)
        return n

    def _model_dim(self, model_id: int) -> int | None:
        if model_id not in self._model_dims:
            dim = self._conn.execute(
                sa.select(models.c.dim).where(models.c.id == model_id)
            ).scalar_one_or_none()
            if dim is None:
                return None  # unknown: the foreign key refuses the rows
            self._model_dims[model_id] = int(dim)
        return self._model_dims[model_id]

    def set_refs(self, task_id: int, refs: Mapping[str, bool] | Iterable[str]) -> None:
        """Replace the sub-tree IDs a task refers to (``{ref_id: resolved}``; a plain
        iterable of IDs means all unresolved)."""
        self.set_refs_many({task_id: refs})

    def set_refs_many(self, refs: Mapping[int, Mapping[str, bool] | Iterable[str]]) -> None:
        """:meth:`set_refs` for many tasks in one bulk write."""
        if not refs:
            return
        ids = [int(i) for i in refs]
        for chunk in _chunks(ids):
            self._conn.execute(
                sa.delete(subtree_refs).where(_in(self._conn, subtree_refs.c.task_id, chunk)))
        rows = []
        for task_id, given in refs.items():
            pairs = given.items() if isinstance(given, Mapping) else ((r, False) for r in given)
            for ref_id, resolved in dict(pairs).items():
                rows.append({"task_id": int(task_id), "ref_id": ref_id, "resolved": bool(resolved)})
        if rows:
            self._conn.execute(sa.insert(subtree_refs), rows)
        self.dirty = True


# -- the store ----------------------------------------------------------------------------


class Store:
    """The database behind a knowledge base. Use :func:`open_store` to get one.

    Reads go through :meth:`snapshot` (or the shortcuts below, one snapshot each); writes go
    through :meth:`transaction`, all or nothing. The shortcut write methods each run in a
    transaction of their own.
    """

    def __init__(self, engine: Engine, url: str) -> None:
        self._engine = engine
        self._writer = engine.execution_options(**{_WRITE: True})
        self.url = url

    @property
    def dialect(self) -> str:
        """``"sqlite"``, ``"postgresql"``, ..."""
        return self._engine.dialect.name

    @property
    def engine(self) -> Engine:
        """The SQLAlchemy engine (for tests and tools)."""
        return self._engine

    def close(self) -> None:
        """Release every pooled connection."""
        self._engine.dispose()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({display_url(self.url)!r})"

    @contextmanager
    def snapshot(self) -> Iterator[Reader]:
        """A consistent read view (one read transaction) for several queries."""
        conn = self._engine.connect()
        if self.dialect == "postgresql":
            conn = conn.execution_options(isolation_level="REPEATABLE READ")
        try:
            with conn.begin():
                yield Reader(conn)
        finally:
            conn.close()

    @contextmanager
    def transaction(self) -> Iterator[Transaction]:
        """One write, all or nothing: commits when the block ends, rolls back on an error.

        Takes the store's writer lock and the next revision first; a block that changed
        nothing is rolled back, leaving the revision as it was.
        """
        with self._writer.connect() as conn:
            trans = conn.begin()
            try:
                seq = conn.execute(
                    sa.update(meta)
                    .where(meta.c.id == 1)
                    .values(revision=meta.c.revision + 1)
                    .returning(meta.c.revision)
                ).scalar_one()
                tx = Transaction(conn, int(seq))
                yield tx
            except BaseException:
                trans.rollback()
                raise
            if tx.dirty:
                trans.commit()
            else:
                trans.rollback()

    # -- shortcuts: reads --

    def revision(self) -> int:
        """See :meth:`Reader.revision`."""
        with self.snapshot() as r:
            return r.revision()

    def count(self) -> int:
        """See :meth:`Reader.count`."""
        with self.snapshot() as r:
            return r.count()

    def get_task(self, task_id: int) -> StoredTask | None:
        """See :meth:`Reader.get_task`."""
        with self.snapshot() as r:
            return r.get_task(task_id)

    def get_tasks(self, task_ids: Sequence[int]) -> list[StoredTask]:
        """See :meth:`Reader.get_tasks`."""
        with self.snapshot() as r:
            return r.get_tasks(task_ids)

    def get_task_summaries(self, task_ids: Sequence[int]) -> list[TaskSummary]:
        """See :meth:`Reader.get_task_summaries`."""
        with self.snapshot() as r:
            return r.get_task_summaries(task_ids)

    def find_tasks(
        self,
        *,
        tree_id: str | None = None,
        category: str | None = None,
        source: str | None = None,
        limit: int | None = None,
    ) -> list[StoredTask]:
        """See :meth:`Reader.find_tasks`."""
        with self.snapshot() as r:
            return r.find_tasks(tree_id=tree_id, category=category, source=source, limit=limit)

    def tasks_by_tree_id(self, tree_id: str) -> list[StoredTask]:
        """See :meth:`Reader.tasks_by_tree_id`."""
        with self.snapshot() as r:
            return r.tasks_by_tree_id(tree_id)

    def ids_by_content_hash(self, hashes: Sequence[str]) -> dict[str, int]:
        """See :meth:`Reader.ids_by_content_hash`."""
        with self.snapshot() as r:
            return r.ids_by_content_hash(hashes)

    def sources_of(self, task_id: int) -> list[str]:
        """See :meth:`Reader.sources_of`."""
        with self.snapshot() as r:
            return r.sources_of(task_id)

    def models(self) -> list[StoredModel]:
        """See :meth:`Reader.models`."""
        with self.snapshot() as r:
            return r.models()

    def embedding_stats(self, method: str, model_id: int) -> EmbeddingStats:
        """See :meth:`Reader.embedding_stats`."""
        with self.snapshot() as r:
            return r.embedding_stats(method, model_id)

    def max_embedding_id(self, method: str, model_id: int) -> int:
        """See :meth:`Reader.max_embedding_id`."""
        with self.snapshot() as r:
            return r.max_embedding_id(method, model_id)

    def iter_embeddings(
        self,
        method: str,
        model_id: int,
        *,
        after_id: int = 0,
        since: int = 0,
        batch: int = 10_000,
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """See :meth:`Reader.iter_embeddings`; all chunks come from one snapshot."""
        with self.snapshot() as r:
            yield from r.iter_embeddings(
                method, model_id, after_id=after_id, since=since, batch=batch
            )

    def get_embeddings(
        self, method: str, model_id: int, task_ids: Sequence[int]
    ) -> tuple[np.ndarray, np.ndarray]:
        """See :meth:`Reader.get_embeddings`."""
        with self.snapshot() as r:
            return r.get_embeddings(method, model_id, task_ids)

    def removed_since(self, revision: int) -> np.ndarray:
        """See :meth:`Reader.removed_since`."""
        with self.snapshot() as r:
            return r.removed_since(revision)

    def refs_of(self, task_id: int) -> dict[str, bool]:
        """See :meth:`Reader.refs_of`."""
        with self.snapshot() as r:
            return r.refs_of(task_id)

    def tasks_referring_to(self, ref_id: str, *, unresolved_only: bool = False) -> list[int]:
        """See :meth:`Reader.tasks_referring_to`."""
        with self.snapshot() as r:
            return r.tasks_referring_to(ref_id, unresolved_only=unresolved_only)

    def unresolved_refs(self) -> list[str]:
        """See :meth:`Reader.unresolved_refs`."""
        with self.snapshot() as r:
            return r.unresolved_refs()

    # -- shortcuts: writes (one transaction each) --

    def get_or_create_model(self, identity: ModelLike) -> StoredModel:
        """See :meth:`Transaction.get_or_create_model` (no lock when it is known)."""
        with self.snapshot() as r:
            found = r.find_model(identity)
        if found is not None:
            return found
        with self.transaction() as tx:
            return tx.get_or_create_model(identity)

    def add_tasks(self, batch: Sequence[TaskRecord]) -> list[AddOutcome]:
        """See :meth:`Transaction.add_tasks`."""
        with self.transaction() as tx:
            return tx.add_tasks(batch)

    def put_embeddings(self, rows: Iterable[EmbeddingRow]) -> int:
        """See :meth:`Transaction.put_embeddings`."""
        with self.transaction() as tx:
            return tx.put_embeddings(rows)

    def put_vectors(
        self, method: str, model_id: int, task_ids: Sequence[int], vectors: np.ndarray
    ) -> int:
        """See :meth:`Transaction.put_vectors`."""
        with self.transaction() as tx:
            return tx.put_vectors(method, model_id, task_ids, vectors)

    def remove_task(self, task_id: int) -> bool:
        """See :meth:`Transaction.remove_task`."""
        with self.transaction() as tx:
            return tx.remove_task(task_id)

    def remove_tasks(self, task_ids: Sequence[int]) -> list[int]:
        """See :meth:`Transaction.remove_tasks`."""
        with self.transaction() as tx:
            return tx.remove_tasks(task_ids)

    def prune_source(self, source: str, keep: Collection[str] = ()) -> list[int]:
        """See :meth:`Transaction.prune_source`."""
        with self.transaction() as tx:
            return tx.prune_source(source, keep)

    def set_refs(self, task_id: int, refs: Mapping[str, bool] | Iterable[str]) -> None:
        """See :meth:`Transaction.set_refs`."""
        with self.transaction() as tx:
            tx.set_refs(task_id, refs)
