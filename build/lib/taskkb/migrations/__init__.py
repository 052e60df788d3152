"""taskkb's Alembic migrations (shipped in the wheel as ``taskkb.migrations``).

Run by :func:`taskkb.store.open_store` on first use and by :func:`taskkb.store.upgrade`
(``taskkb db upgrade``); Alembic is configured in code, there is no alembic.ini. To write a
new revision from a checkout::

    python -c "from alembic import command; from taskkb.store import alembic_config; \\
        command.revision(alembic_config(), 'what changed', autogenerate=True)"

with ``TASKKB_DB`` naming a database at the current head; then give the file a ``000N_``
name, review it (SQLite needs batch operations, which env.py turns on) and bump
``taskkb.store.SCHEMA_HEAD``.
"""
