"""``taskkb serve``: the knowledge base as an HTTP service (FastAPI on uvicorn).

:func:`create_app` builds the application over a knowledge base (:mod:`.app`);
:func:`serve` runs it. The threading model is in :mod:`.served`, the token rules in
:mod:`.security`, the upload and archive limits in :mod:`.uploads`; docs/server.md has the
API, the security model and how to run several replicas over one PostgreSQL.
"""

from __future__ import annotations

from taskkb.server.app import ServerConfig, create_app
from taskkb.server.uploads import UploadLimits


def serve(config: ServerConfig, host: str = "127.0.0.1", port: int = 8000,
          log_level: str = "info", access_log: bool = True) -> None:
    """Build the application and serve it with uvicorn until interrupted."""
    import uvicorn

    from taskkb.server.app import configure_logging

    configure_logging()
    app = create_app(config)
    uvicorn.run(app, host=host, port=port, log_level=log_level, access_log=access_log,
                timeout_graceful_shutdown=5)


__all__ = ["ServerConfig", "UploadLimits", "create_app", "serve"]
