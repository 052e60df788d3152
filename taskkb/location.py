"""Where a knowledge base and its index files live, without importing SQLAlchemy.

Kept apart from :mod:`taskkb.store` so that the fast read-only query path
(:mod:`taskkb.quick`) can find a SQLite file and its index in a few milliseconds.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from urllib.parse import unquote

DB_ENV = "TASKKB_DB"
"""Environment variable naming the database (a path or a SQLAlchemy URL)."""


_XDG = {"cache": ("XDG_CACHE_HOME", "~/.cache"), "data": ("XDG_DATA_HOME", "~/.local/share")}


def user_dir(kind: str) -> Path:
    """``platformdirs.user_cache_dir("taskkb")`` (``kind`` "cache") or ``user_data_dir``
    ("data"). On Linux computed here by the same XDG rules, to spare a short command the
    import of platformdirs (20-30 ms); elsewhere (and on Android) platformdirs itself."""
    if sys.platform.startswith("linux") and "ANDROID_DATA" not in os.environ:
        var, default = _XDG[kind]
        base = os.environ.get(var, "")
        if not base.strip():
            base = os.path.expanduser(default)
        return Path(base) / "taskkb"
    import platformdirs

    where = platformdirs.user_cache_dir if kind == "cache" else platformdirs.user_data_dir
    return Path(where("taskkb"))


def default_db_path() -> Path:
    """``platformdirs.user_data_dir("taskkb")/taskkb.sqlite``."""
    return user_dir("data") / "taskkb.sqlite"


def db_spec(db: str | os.PathLike[str] | None) -> str:
    """``db``, else ``$TASKKB_DB``, else "" (the default file)."""
    value = os.fspath(db).strip() if db is not None else ""
    return value or os.environ.get(DB_ENV, "").strip()


def sqlite_file(db: str | os.PathLike[str] | None) -> Path | None:
    """The SQLite file a database spec names (a plain path or ``sqlite:///``), else None."""
    value = db_spec(db)
    if not value:
        return default_db_path()
    if value.startswith("sqlite:///"):
        rest = value[len("sqlite:///"):]
        if not rest or rest.startswith(":memory:") or "?" in rest:
            return None
        rest = unquote(rest)  # as SQLAlchemy reads the URL's database part
        return Path("/" + rest.lstrip("/")) if value.startswith("sqlite:////") else Path(rest)
    if "://" in value:
        return None
    return Path(value).expanduser().resolve()


def index_file(base: Path, method: str, model_name: str, checksum: str, kind: str) -> Path:
    """The index file of one (method, model, kind) in the directory ``base``."""
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in model_name)
    return base / f"{method}-{safe}-{checksum[:12]}-{kind}.faiss"


def lexical_file(base: Path, profile: str, fields_version: int) -> Path:
    """The lexical index file of one profile (``text``, ``tree``) in the directory ``base``."""
    return base / f"lexical-{profile}-v{fields_version}.idx"


def index_dir_of(db_file: Path) -> Path:
    """The directory beside a SQLite file where its index files live."""
    return db_file.with_name(db_file.name + ".index")


def server_index_dir(url: str) -> Path:
    """Where the index files of a database on a server (a PostgreSQL URL, as the store
    resolved it) live: the user's cache directory, in a folder named by the URL's hash."""
    import hashlib

    digest = hashlib.sha256(url.encode()).hexdigest()[:16]
    return user_dir("cache") / "indexes" / digest
