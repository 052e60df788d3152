"""Database URLs, engines (SQLite pragmas and transaction hooks) and schema migrations."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy import event
from sqlalchemy.engine import Connection, Engine

from taskkb.errors import TaskKBError
from taskkb.location import DB_ENV, default_db_path
from taskkb.store.records import UpgradeResult
from taskkb.store.schema import SCHEMA_HEAD, meta, metadata

SQLITE_BUSY_TIMEOUT_MS = 30_000
"""How long a SQLite writer waits for another process's write to finish."""

SQLITE_CACHE_KIB = 65536  # page cache per connection, at most (SQLite's default is 2 MiB)
SQLITE_CHECKPOINT_PAGES = 16384  # WAL pages (4 KiB) between automatic checkpoints
_WRITE = "taskkb_write"  # execution option marking a writer's connection
_PG_MIGRATION_LOCK = 0x7461736B6B62  # "taskkb": advisory lock held while migrating


# -- URLs and engines ---------------------------------------------------------------------


def resolve_url(db: str | os.PathLike[str] | None = None) -> str:
    """The database URL: ``db`` (a path or a SQLAlchemy URL), else ``$TASKKB_DB``, else the
    default file. A plain path becomes ``sqlite:///<absolute path>``."""
    value = os.fspath(db) if db is not None else ""
    if not value.strip():
        value = os.environ.get(DB_ENV, "")
    if not value.strip():
        return sqlite_url(default_db_path())
    value = value.strip()
    if "://" in value:
        try:
            sa.engine.make_url(value)
        except sa.exc.ArgumentError:
            raise TaskKBError(f"not a database URL: {value!r}") from None
        return value
    return sqlite_url(Path(value).expanduser().resolve())


def sqlite_url(path: Path) -> str:
    """``sqlite:///<path>`` with the path quoted where a URL needs it (a '?', '#' or '%' in a
    directory name is part of the path, not a query or an escape)."""
    return sa.engine.URL.create("sqlite", database=str(path)).render_as_string(
        hide_password=False)


def display_url(url: str) -> str:
    """The URL with any password masked, for messages."""
    return sa.engine.make_url(url).render_as_string(hide_password=True)


def sqlite_file_of(engine: Engine) -> str | None:
    """The absolute path of the file a plain SQLite engine opens (the standard library's
    driver); None for any other (another backend or driver, in memory, or a URL with
    options: a ``file:`` URI, a read-only mode)."""
    url = engine.url
    if (url.get_backend_name() != "sqlite" or url.get_driver_name() != "pysqlite"
            or url.query or _sqlite_is_memory(url)):
        return None
    (path, *_), _ = engine.dialect.create_connect_args(url)
    return os.path.abspath(path)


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
        hint = (" (pip install 'taskkb[postgresql]' installs psycopg)"
                if backend == "postgresql" else "")
        raise TaskKBError(f"no database driver for {display_url(url)}: {exc}{hint}") from None
    if backend == "sqlite":
        event.listen(engine, "connect", _on_sqlite_connect)
        event.listen(engine, "begin", _on_sqlite_begin)
    return engine


# -- schema versions and migrations -------------------------------------------------------


def migrations_dir() -> Path:
    """The Alembic script directory: ``taskkb/migrations`` when installed from a wheel,
    top-level ``migrations/`` in a checkout."""
    here = Path(__file__).resolve().parent.parent  # the taskkb package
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


version_table = sa.Table(
    "alembic_version",
    sa.MetaData(),
    sa.Column("version_num", sa.String(32), nullable=False),
    sa.PrimaryKeyConstraint("version_num", name="alembic_version_pkc"),
)
"""Alembic's version table, as Alembic creates it (for :func:`_create_at_head`)."""


def _create_at_head(conn: Connection) -> None:
    """A database with no tables: the newest schema made from the models at once, and
    stamped with its revision, as the migrations would leave it (a test compares the two).
    Saves importing Alembic and running every migration in turn on each new database."""
    metadata.create_all(conn)
    conn.execute(meta.insert(), {"id": 1, "revision": 0})
    version_table.create(conn)
    conn.execute(version_table.insert(), {"version_num": SCHEMA_HEAD})


def _migrate(engine: Engine, url: str) -> UpgradeResult:
    """Upgrade to head under the writer lock; refuse a schema newer than the code. A
    database without any table is created from the models (:func:`_create_at_head`)."""
    head = SCHEMA_HEAD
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
                if before is None and not sa.inspect(conn).get_table_names():
                    _create_at_head(conn)
                    return UpgradeResult(None, head)
                head = _alembic_upgrade(conn, url, before)
                checked = before != head and sqlite
                if checked and conn.exec_driver_sql("PRAGMA foreign_key_check").first():
                    raise TaskKBError("the migration left rows breaking foreign keys")
        finally:
            if sqlite:
                conn.connection.driver_connection.execute("PRAGMA foreign_keys = ON")
    return UpgradeResult(before, head)


def _alembic_upgrade(conn: Connection, url: str, before: str | None) -> str:
    """Run Alembic's migrations from ``before`` to head on ``conn``; the head's revision."""
    from alembic import command
    from alembic.script import ScriptDirectory
    from alembic.util.exc import CommandError

    cfg = alembic_config()
    script = ScriptDirectory.from_config(cfg)
    head = script.get_current_head() or ""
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
    return head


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
        result = _migrate(engine, url)
        if result.before is not None and result.before != result.after and (
                engine.dialect.name == "sqlite"):
            # A migration that copied tables leaves their old pages free in the file; VACUUM
            # gives them back (atomic: a kill during it leaves the upgraded file as it was).
            import sqlite3

            try:
                with engine.connect() as conn:
                    conn.connection.driver_connection.execute("VACUUM")
            except sqlite3.Error as exc:  # the upgrade is committed; only the space waits
                raise TaskKBError(
                    f"{display_url(url)} is upgraded to {result.after}, but VACUUM failed "
                    f"({exc}): the file keeps the old pages until 'sqlite3 FILE VACUUM'"
                ) from None
        return result
    except sa.exc.SQLAlchemyError as exc:
        raise _wrap_db_error(exc, url) from None
    finally:
        engine.dispose()
