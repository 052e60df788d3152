"""``taskkb serve``: the knowledge base as an HTTP service (FastAPI on uvicorn).

:func:`create_app` builds the application over a knowledge base (:mod:`.app`);
:func:`serve` runs it. The threading model is in :mod:`.served`, the token rules in
:mod:`.security`, the upload and archive limits in :mod:`.uploads`; docs/server.md has the
API, the security model and how to run several replicas over one PostgreSQL.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import TYPE_CHECKING

from taskkb.server.app import ServerConfig, create_app
from taskkb.server.uploads import UploadLimits

if TYPE_CHECKING:
    from fastapi import FastAPI

CONFIG_ENV = "TASKKB_SERVE_CONFIG"
"""How ``serve(workers=N)`` hands its configuration to uvicorn's worker processes."""


def serve(config: ServerConfig, host: str = "127.0.0.1", port: int = 8000,
          log_level: str = "info", access_log: bool = True, workers: int = 1) -> None:
    """Build the application and serve it with uvicorn until interrupted.

    ``workers`` > 1 runs that many server processes on the one socket, each with its own
    knowledge base object over the same store (they catch up by revision, as separate
    servers do), so that queries use every CPU instead of one Python's.
    """
    import uvicorn

    from taskkb.server.app import configure_logging

    configure_logging()
    common = {"host": host, "port": port, "log_level": log_level, "access_log": access_log,
              "timeout_graceful_shutdown": 5}
    if workers <= 1:
        uvicorn.run(create_app(config), **common)
        return
    os.environ[CONFIG_ENV] = json.dumps(dataclasses.asdict(config))
    uvicorn.run("taskkb.server:app_from_environment", factory=True, workers=workers,
                **common)


def app_from_environment() -> FastAPI:
    """The application of one worker process, configured by :data:`CONFIG_ENV`."""
    from taskkb.server.app import configure_logging

    configure_logging()
    data = json.loads(os.environ[CONFIG_ENV])
    data["limits"] = UploadLimits(**data["limits"])
    data["cors_origins"] = tuple(data["cors_origins"])
    return create_app(ServerConfig(**data))


__all__ = ["CONFIG_ENV", "ServerConfig", "UploadLimits", "app_from_environment", "create_app",
           "serve"]
