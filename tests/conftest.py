"""Shared pytest fixtures."""

from __future__ import annotations

# -- databases: SQLite files and a real PostgreSQL server ---------------------------------
#
# ``db_url`` runs a test once on a fresh SQLite file and once on a fresh PostgreSQL database.
# The server is $TASKKB_TEST_PG_URL when set (.ci/run starts one with .ci/postgres.sh), else
# a throwaway one started here by the same script for the session. Without PostgreSQL's
# binaries the PostgreSQL runs are skipped, except under CI (env CI set), where they fail.
import os
import shutil
import subprocess
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

PG_URL_ENV = "TASKKB_TEST_PG_URL"
_PG_SCRIPT = Path(__file__).resolve().parents[1] / ".ci" / "postgres.sh"
_PG_NO_BINARIES = 3  # exit code of `.ci/postgres.sh start --no-install` without binaries


@pytest.fixture(scope="session")
def pg_server_url() -> Iterator[str]:
    """A PostgreSQL URL whose user may create databases (session-wide)."""
    given = os.environ.get(PG_URL_ENV, "").strip()
    if given:
        yield given
        return
    proc = subprocess.run(
        ["bash", str(_PG_SCRIPT), "start", "--no-install"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    if proc.returncode == _PG_NO_BINARIES:
        message = f"PostgreSQL is not installed and {PG_URL_ENV} is not set"
        if os.environ.get("CI"):
            pytest.fail(f"{message} (CI: run `eval \"$(bash .ci/postgres.sh start)\"` first)")
        pytest.skip(f"{message}: PostgreSQL store tests skipped")
    if proc.returncode != 0:
        pytest.fail(f"could not start a throwaway PostgreSQL: {proc.stderr.strip()[-2000:]}")
    exported = dict(
        line.removeprefix("export ").split("=", 1)
        for line in proc.stdout.splitlines()
        if line.startswith("export ")
    )
    try:
        yield exported[PG_URL_ENV]
    finally:
        subprocess.run(
            ["bash", str(_PG_SCRIPT), "stop", exported["TASKKB_TEST_PG_DIR"]],
            capture_output=True,
            timeout=60,
            check=False,
        )


@pytest.fixture
def pg_database_url(pg_server_url: str) -> Iterator[str]:
    """A new, empty PostgreSQL database for one test, dropped afterwards with the index
    files a knowledge base on it kept in the user's cache directory."""
    import sqlalchemy as sa

    from taskkb.location import server_index_dir
    from taskkb.store.engine import resolve_url

    server = sa.engine.make_url(pg_server_url)
    if server.drivername == "postgresql":
        server = server.set(drivername="postgresql+psycopg")
    name = f"taskkb_test_{uuid.uuid4().hex[:12]}"
    admin = sa.create_engine(server, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)
    url = server.set(database=name).render_as_string(hide_password=False)
    try:
        with admin.connect() as conn:
            conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
        yield url
        with admin.connect() as conn:
            conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
    finally:
        admin.dispose()
        shutil.rmtree(server_index_dir(resolve_url(url)), ignore_errors=True)


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A fresh database on each backend: a SQLite file in tmp_path, a PostgreSQL database."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'kb.sqlite'}"
    return request.getfixturevalue("pg_database_url")


# -- hypothesis profiles -------------------------------------------------------------------
#
# ``dev`` (default) keeps hypothesis' example database in .hypothesis/, so a failure found
# once is tried first next time. ``ci`` (chosen when env CI is set, or by
# HYPOTHESIS_PROFILE=ci) has no database: every CI run starts clean and explores new random
# examples (not derandomized: a fixed seed would test the same examples forever); a failure
# prints the falsifying example and a @reproduce_failure blob to rerun it exactly.
# ``long`` is for a deliberate soak (HYPOTHESIS_PROFILE=long). No deadline anywhere: the
# first example of a test pays for loading models and opening databases, and the machine is
# shared; timings belong in bench/, not in tests. ci runs 50 examples per property; the
# tests that open a knowledge base per example run a share of max_examples (``scaled`` in
# tests/test_properties.py; a quarter, 14 steps each, in tests/test_stateful.py).
from hypothesis import HealthCheck, settings  # noqa: E402

settings.register_profile("dev", deadline=None)
settings.register_profile("ci", deadline=None, database=None, print_blob=True, max_examples=50,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("long", deadline=None, max_examples=2000,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE") or ("ci" if os.environ.get("CI")
                                                              else "dev"))
