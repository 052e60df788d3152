"""Alembic environment for taskkb, configured in code by :mod:`taskkb.store`.

:func:`taskkb.store.upgrade` hands over an open connection, already inside the transaction
that holds the writer lock (``config.attributes["connection"]``); the migrations then run in
that transaction. Without one (a developer running Alembic by hand) the URL comes from the
``sqlalchemy.url`` option or, failing that, from ``--db``'s rules (``TASKKB_DB``, default file).
"""

from __future__ import annotations

from alembic import context
from sqlalchemy.engine import Connection

from taskkb.store import make_engine, metadata, resolve_url

config = context.config


def _configure(connection: Connection) -> None:
    context.configure(
        connection=connection,
        target_metadata=metadata,
        render_as_batch=connection.dialect.name == "sqlite",  # ALTER via table copies
        compare_type=True,
    )


def run_offline() -> None:
    """Emit SQL instead of running it (``alembic upgrade --sql``)."""
    url = config.get_main_option("sqlalchemy.url") or resolve_url(None)
    context.configure(
        url=url,
        target_metadata=metadata,
        literal_binds=True,
        render_as_batch=url.startswith("sqlite"),
    )
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    """Run the migrations on the given connection, or on a connection of our own."""
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        with context.begin_transaction():
            context.run_migrations()
        return
    engine = make_engine(config.get_main_option("sqlalchemy.url") or resolve_url(None))
    try:
        with engine.connect() as conn:
            sqlite = conn.dialect.name == "sqlite"
            if sqlite:  # batch migrations copy tables: a cascade would empty their children
                conn.connection.driver_connection.execute("PRAGMA foreign_keys = OFF")
            _configure(conn)
            with context.begin_transaction():
                context.run_migrations()
                if sqlite and conn.exec_driver_sql("PRAGMA foreign_key_check").first():
                    raise RuntimeError("the migration left rows breaking foreign keys")
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
