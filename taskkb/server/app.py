"""The HTTP API of ``taskkb serve``: thin FastAPI endpoints over one
:class:`~taskkb.kb.KnowledgeBase` (see :mod:`taskkb.server.served` for the threading model).

Every endpoint parses its input, calls the knowledge base or :mod:`taskkb.transfer`, and
answers with the JSON the CLI prints for the same question (:mod:`taskkb.views`), plus a few
fields the web page needs. Errors are ``{"error": "<one line>"}`` with 400 (bad input),
401/403 (token), 404 (unknown id or route), 413 (upload too large), 500 (a bug: a generic
message; the traceback goes to the server's log only). docs/server.md describes it all.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from fastapi import Depends, FastAPI, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from taskkb import __version__, views
from taskkb.errors import TaskKBError
from taskkb.server.metrics import Metrics
from taskkb.server.security import Access, AuthError
from taskkb.server.served import ServedKB, needs
from taskkb.server.uploads import TooLarge, UploadLimits, is_archive, read_form, unpack
from taskkb.store.summary import MAX_TASK_ID

if TYPE_CHECKING:
    from taskkb.kb import KnowledgeBase
    from taskkb.tree import Tree

log = logging.getLogger("taskkb.server")

HERE = Path(__file__).resolve().parent
STATIC_DIR = HERE / "static"
SWAGGER_DIR = HERE / "swagger"
MAP_POINTS = 5000
MAX_LIST = 1000
MAX_K = 1000
MAX_COMPARE = 64
DenseName = Literal["word", "sentence", "typed"]
SearchName = Literal["hybrid", "lexical", "word", "sentence", "typed"]
MeasureName = Literal["angular", "magnitude"]


class NotFound(Exception):
    """An unknown task id (404)."""


@dataclass(frozen=True)
class ServerConfig:
    """What ``taskkb serve`` was started with."""

    db: str | None = None
    index_kind: str = "flat"
    index_dir: str | None = None
    token: str | None = None
    token_reads: bool = False
    cors_origins: tuple[str, ...] = ()
    limits: UploadLimits = field(default_factory=UploadLimits)
    warm_up: bool = True


# -- request bodies ------------------------------------------------------------------------


TaskId = Annotated[int, Field(ge=1, le=MAX_TASK_ID, description="A stored task's id.")]
TaskIdPath = Annotated[int, PathParam(ge=1, le=MAX_TASK_ID, description="A stored task's id.")]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class TreeSource(_Body):
    """A tree given as text: BehaviorTree.CPP XML or canonical JSON."""

    source: str = Field(description="The file's text (XML or JSON).")
    filename: str | None = Field(None, description="A label; its suffix picks the format.")
    tree: str | None = Field(None, description="Which <BehaviorTree> of the text.")


class SimilarBody(_Body):
    """One query (exactly one of ``text``, ``id``, ``source``) and its options, as
    ``taskkb similar``."""

    text: str | None = None
    id: TaskId | None = None
    source: str | None = None
    filename: str | None = None
    tree: str | None = None
    k: int = Field(10, ge=1, le=MAX_K)
    method: SearchName = "hybrid"
    measure: MeasureName = "angular"
    category: str | None = None
    explain: bool = False
    dense: DenseName = "word"


class TransferBody(_Body):
    """``taskkb transfer``: a source (id or tree), where, and the new sub-tree."""

    source: TaskId | TreeSource
    where: str = Field(description="A path of child indices (1/0) or a <SubTree> ID.")
    new: TaskId | TreeSource
    method: DenseName = "word"
    k: int = Field(10, ge=1, le=MAX_K)
    factor: float | None = Field(None, gt=0)


class EmbedBody(TreeSource):
    """``taskkb embed``: one tree's vector."""

    method: DenseName = "word"


class CompareBody(_Body):
    """``taskkb compare``: stored ids or trees (at least two in all)."""

    ids: list[TaskId] = Field(default_factory=list)
    sources: list[str | TreeSource] = Field(default_factory=list)
    method: DenseName = "word"


# -- helpers -----------------------------------------------------------------------------

_JSON = TypeAdapter(dict[str, Any])


def json_response(content: dict[str, Any]) -> Response:
    """``content`` as FastAPI answers a ``dict`` it is given (the same bytes: pydantic's JSON
    serialiser), without its response validation, which a plain ``def`` endpoint runs in
    the thread pool: one thread hop less for the hot endpoints."""
    return Response(_JSON.dump_json(content), media_type="application/json")


INLINE_MAX_K = 50
"""The most answers a ``similar`` query may ask for and still run on the event loop."""


def runs_inline(body: SimilarBody) -> bool:
    """Whether a ``similar`` query by id or text is cheap enough for the event loop (which
    answers nothing else meanwhile): no explanation, at most :data:`INLINE_MAX_K` answers,
    and word-vector models only (the sentence encoder takes far longer on a text)."""
    dense, _ = needs(body.method, body.dense, explain=body.explain)
    return not body.explain and body.k <= INLINE_MAX_K and dense <= {"word", "typed"}


def tree_of(text: str, filename: str | None = None, tree_id: str | None = None) -> Tree:
    """One tree of a text, as :func:`taskkb.api.pick_tree` picks it from a file (the named
    tree, else the main one, else the first). Read with the CLI's safe readers; without a
    base directory, so an ``<include>`` never reads a server-side file."""
    from taskkb.formats import format_of, read_text

    label = filename or "<upload>"
    doc = read_text(text, source=label, fmt=format_of(filename) if filename else None)
    trees = list(doc.trees)
    if not trees:
        raise TaskKBError(f"{label}: no behavior tree in this text")
    wanted = tree_id or doc.main_tree_id
    if wanted is None:
        return trees[0]
    for tree in trees:
        if tree.id == wanted:
            return tree
    raise TaskKBError(f"{label}: no tree with ID {wanted!r} (the text has: "
                      f"{', '.join(t.id for t in trees)})")


def _result_rows(kb: KnowledgeBase, results: list, explain: bool) -> list[dict[str, Any]]:
    """``taskkb similar --json``'s objects, each with ``tree_id`` and ``source`` added."""
    rows = views.results_json(results, explain)
    for row, r in zip(rows, results, strict=True):
        row["tree_id"] = r.tree
        row["source"] = r.source
    return rows


def _db_bytes(kb: KnowledgeBase) -> int | None:
    """The database's size on disk (SQLite file with its WAL, or PostgreSQL's own count)."""
    from sqlalchemy import text
    from sqlalchemy.engine import make_url

    url = make_url(kb.store.url)
    if url.get_backend_name() == "sqlite":
        if not url.database or url.database == ":memory:":
            return None
        total = 0
        for suffix in ("", "-wal"):
            p = Path(url.database + suffix)
            if p.exists():
                total += p.stat().st_size
        return total
    if url.get_backend_name() == "postgresql":
        with kb.store.engine.connect() as conn:
            return int(conn.execute(text("SELECT pg_database_size(current_database())"))
                       .scalar_one())
    return None


class _Cache:
    """One value per store revision (the task list, the map), computed once."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._values: dict[Any, tuple[int, Any]] = {}

    def get(self, key: Any, revision: int, make: Callable[[], Any]) -> Any:
        with self._lock:
            hit = self._values.get(key)
            if hit is not None and hit[0] == revision:
                return hit[1]
            value = make()
            self._values[key] = (revision, value)
            return value


class _Guard:
    """Pure ASGI middleware: bounds every request body while it streams (413), and counts
    each request's route, status and latency for ``/api/metrics``."""

    def __init__(self, app: ASGIApp, metrics: Metrics, max_body: int) -> None:
        self.app = app
        self.metrics = metrics
        self.max_body = max_body

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500
        seen = 0
        limit = self.max_body

        async def bounded() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise StarletteHTTPException(413, f"the request body is over the "
                                                      f"{limit:,}-byte limit")
            return message

        async def sending(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, bounded, sending)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None)
            if path is not None and path.startswith("/api/"):
                name = f"{scope.get('method', '')} {path}"
                self.metrics.record(name, time.perf_counter() - start, status)


# -- the application -----------------------------------------------------------------------


def create_app(config: ServerConfig | None = None, *, served: ServedKB | None = None
               ) -> FastAPI:
    """The FastAPI application of ``taskkb serve`` over the knowledge base ``config.db``."""
    config = config or ServerConfig()
    access = Access(config.token, config.token_reads)
    served = served or ServedKB(config.db, index_kind=config.index_kind,
                                index_dir=config.index_dir)
    if config.warm_up:
        served.warm_up()
    metrics = Metrics()
    cache = _Cache()
    limits = config.limits

    @asynccontextmanager
    async def lifespan(_app: FastAPI):  # type: ignore[no-untyped-def]
        yield
        served.close()

    app = FastAPI(title="taskkb", version=__version__, docs_url=None, redoc_url=None,
                  lifespan=lifespan,
                  description="A vector-search knowledge base of robot behavior trees. "
                              "Writes need 'Authorization: Bearer <token>'.")
    app.state.served = served
    app.state.metrics = metrics
    app.state.config = config

    # -- errors: always {"error": one line}, never a traceback --

    def error(status: int, message: str) -> JSONResponse:
        return JSONResponse({"error": message}, status_code=status)

    @app.exception_handler(TaskKBError)
    async def _user_error(_r: Request, exc: TaskKBError) -> JSONResponse:
        return error(400, str(exc))

    @app.exception_handler(NotFound)
    async def _not_found(_r: Request, exc: NotFound) -> JSONResponse:
        return error(404, str(exc))

    @app.exception_handler(AuthError)
    async def _auth(_r: Request, exc: AuthError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return JSONResponse({"error": exc.message}, status_code=exc.status, headers=headers)

    @app.exception_handler(TooLarge)
    async def _too_large(_r: Request, exc: TooLarge) -> JSONResponse:
        return error(413, str(exc))

    @app.exception_handler(RequestValidationError)
    async def _invalid(_r: Request, exc: RequestValidationError) -> JSONResponse:
        first = exc.errors()[0] if exc.errors() else {}
        where = ".".join(str(p) for p in first.get("loc", ()) if p != "body")
        message = first.get("msg", "invalid request")
        return error(400, f"{where}: {message}" if where else message)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_r: Request, exc: StarletteHTTPException) -> JSONResponse:
        message = exc.detail if isinstance(exc.detail, str) else "request refused"
        if exc.status_code == 404 and message == "Not Found":
            message = "no such endpoint (see /docs)"
        return JSONResponse({"error": message}, status_code=exc.status_code,
                            headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _bug(request: Request, exc: Exception) -> JSONResponse:
        log.error("internal error on %s %s", request.method, request.url.path, exc_info=exc)
        return error(500, "internal server error (the details are in the server's log)")

    # -- access --

    # ``async``: a header comparison, run on the event loop (a plain ``def`` dependency
    # would cost a hop to the thread pool and back on every request).
    async def reader(request: Request) -> None:
        access.check_read(request.headers)

    async def writer(request: Request) -> None:
        access.check_write(request.headers)

    Read = Depends(reader)
    Write = Depends(writer)

    def known(kb: KnowledgeBase, task_id: int) -> None:
        if not kb.store.get_task_summaries([task_id]):
            raise NotFound(f"no task with id {task_id}")

    # -- pages and docs --

    @app.get("/", include_in_schema=False)
    def page() -> Response:
        index = STATIC_DIR / "index.html"
        if index.is_file():
            return HTMLResponse(index.read_text(encoding="utf-8"))
        return HTMLResponse("<!doctype html><title>taskkb</title><p>taskkb is serving. "
                            "The API is described at <a href='/docs'>/docs</a>.</p>")

    if STATIC_DIR.is_dir():
        from fastapi.staticfiles import StaticFiles

        app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    if SWAGGER_DIR.is_dir():
        from fastapi.staticfiles import StaticFiles

        app.mount("/_swagger", StaticFiles(directory=SWAGGER_DIR), name="swagger")

    @app.get("/docs", include_in_schema=False)
    def docs() -> Response:
        from fastapi.openapi.docs import get_swagger_ui_html

        if (SWAGGER_DIR / "swagger-ui-bundle.js").is_file():
            return get_swagger_ui_html(openapi_url="/openapi.json", title="taskkb API",
                                       swagger_js_url="/_swagger/swagger-ui-bundle.js",
                                       swagger_css_url="/_swagger/swagger-ui.css",
                                       swagger_favicon_url="/_swagger/favicon-32x32.png")
        return HTMLResponse("<!doctype html><title>taskkb API</title><p>The OpenAPI "
                            "description: <a href='/openapi.json'>/openapi.json</a></p>")

    # -- reads --

    @app.get("/api/health", tags=["service"], response_class=JSONResponse)
    def health() -> Response:
        """Liveness and size: open to all (for load balancers), even with --token-reads."""
        kb = served.kb
        with kb.store.snapshot() as r:
            revision = r.revision()
            tasks = cache.get("count", revision, r.count)  # counted once per revision
        return json_response({"status": "ok", "tasks": tasks, "revision": revision,
                              "process": os.getpid()})

    @app.get("/api/metrics", tags=["service"], dependencies=[Read])
    def get_metrics() -> dict[str, Any]:
        """Request counts and latencies per route, the knowledge base's size and revision,
        and the revision each index in memory reflects."""
        kb = served.kb
        with kb.store.snapshot() as r:
            tasks, revision = r.count(), r.revision()
        return {"requests": metrics.snapshot(), "tasks": tasks, "revision": revision,
                "db_bytes": _db_bytes(kb), "index_revision": served.index_revisions()}

    @app.post("/api/similar", tags=["search"], dependencies=[Read],
              response_class=JSONResponse)
    async def similar(body: SimilarBody) -> Response:
        """The stored tasks most like a text, a stored task or a tree (``taskkb similar``);
        ``results`` are the objects ``taskkb similar --json`` prints, with ``tree_id`` and
        ``source`` added."""
        given = [x is not None for x in (body.text, body.id, body.source)]
        if sum(given) != 1:
            raise TaskKBError("give exactly one query: text, id or source")
        if body.source is None and runs_inline(body):
            # A small query by id or text, when the indexes are current, runs here on the
            # event loop: a few milliseconds of CPU under the GIL either way, without the
            # two thread switches. A catch-up, a tree to parse or a costly query (see
            # runs_inline) goes to the thread pool.
            done, answer = _similar(body, None, inline=True)
            if done:
                return json_response(answer)  # type: ignore[arg-type]
        _, answer = await run_in_threadpool(_similar, body, None)
        return json_response(answer)  # type: ignore[arg-type]

    def _similar(body: SimilarBody, tree: Tree | None, inline: bool = False
                 ) -> tuple[bool, dict[str, Any] | None]:
        query: Tree | int | str
        echo: dict[str, Any]
        if tree is not None:
            query, echo = tree, {"kind": "tree", "tree_id": tree.id}
        elif body.source is not None:
            query = tree_of(body.source, body.filename, body.tree)
            echo = {"kind": "tree", "tree_id": query.id}
        elif body.id is not None:
            query, echo = body.id, {"kind": "id", "id": body.id}
        else:
            query, echo = str(body.text), {"kind": "text", "text": body.text}
        echo.update(k=body.k, method=body.method, measure=body.measure,
                    category=body.category, explain=body.explain, dense=body.dense)
        dense, lexical = needs(body.method, body.dense, explain=body.explain)

        def run(kb: KnowledgeBase) -> list:
            try:
                return kb.similar(query, body.k, method=body.method, measure=body.measure,
                                  category=body.category, explain=body.explain,
                                  dense=body.dense)
            except TaskKBError:
                if isinstance(query, int):
                    known(kb, query)  # an unknown id is a 404, checked only on failure
                raise

        if inline:
            done, found = served.read_if_current(run, dense=dense, lexical=lexical)
            if not done:
                return False, None
            results: list = found  # type: ignore[assignment]
        else:
            results = served.read(run, dense=dense, lexical=lexical)
        return True, {"query": echo,
                      "results": _result_rows(served.kb, results, body.explain)}

    @app.post("/api/similar/upload", tags=["search"], dependencies=[Read])
    async def similar_upload(request: Request) -> dict[str, Any]:
        """``similar`` by an uploaded tree file (multipart field ``file``; form fields
        ``tree``, ``k``, ``method``, ``measure``, ``category``, ``explain``, ``dense``)."""
        form = await read_form(request, limits)
        files = [f for f in form.files if f[0] == "file"]
        if len(files) != 1:
            raise TaskKBError("send one tree file in the multipart field 'file'")
        _, label, data = files[0]
        options: dict[str, Any] = {k: v for k, v in form.fields.items()
                                   if k in ("tree", "k", "method", "measure", "category",
                                            "explain", "dense") and v != ""}
        if "explain" in options:
            options["explain"] = options["explain"].lower() in ("1", "true", "yes", "on")
        try:
            body = SimilarBody(source="-", filename=label, **options)
        except ValueError as exc:
            raise TaskKBError(_first_error(exc)) from None

        def run() -> dict[str, Any]:
            _, answer = _similar(body, tree_of(data, label, body.tree))  # type: ignore[arg-type]
            return answer  # type: ignore[return-value]

        return await run_in_threadpool(run)

    @app.post("/api/transfer", tags=["search"], dependencies=[Read])
    def transfer(body: TransferBody) -> dict[str, Any]:
        """``taskkb transfer``: the source with a sub-tree replaced, in the vector space; the
        answer is what ``taskkb transfer --json`` prints, with ``replaced`` (the replaced
        tree as BehaviorTree.CPP XML) added."""
        from taskkb.formats import write_xml
        from taskkb.transfer import transfer as run_transfer

        def ref(x: int | TreeSource) -> Tree | int:
            return x if isinstance(x, int) else tree_of(x.source, x.filename, x.tree)

        src, new = ref(body.source), ref(body.new)

        def run(kb: KnowledgeBase) -> Any:
            for x in (src, new):
                if isinstance(x, int):
                    known(kb, x)
            return run_transfer(kb, src, body.where, new, method=body.method, k=body.k,
                                factor=body.factor)

        result = served.read(run, dense={body.method})
        return {**result.as_dict(), "replaced": write_xml(result.replaced)}

    @app.post("/api/embed", tags=["trees"], dependencies=[Read])
    def embed(body: EmbedBody) -> dict[str, Any]:
        """``taskkb embed --json`` of a tree given as text, with ``tree_id`` added."""
        tree = tree_of(body.source, body.filename, body.tree)
        batch = served.plain(lambda kb: kb.method(body.method).embed([tree]))
        return {**views.embed_json(tree, batch), "tree_id": tree.id}

    @app.post("/api/compare", tags=["trees"], dependencies=[Read])
    def compare(body: CompareBody) -> dict[str, Any]:
        """``taskkb compare --json`` of stored ids and trees (ids first), with ``ids`` and
        ``matrix`` (the angular one) added."""
        import numpy as np

        from taskkb.similarity import angular_matrix, magnitude_matrix

        trees = [tree_of(s) if isinstance(s, str) else tree_of(s.source, s.filename, s.tree)
                 for s in body.sources]
        if len(body.ids) + len(trees) < 2:
            raise TaskKBError("compare needs at least two trees")
        if len(body.ids) + len(trees) > MAX_COMPARE:
            raise TaskKBError(f"compare takes at most {MAX_COMPARE} trees")

        def run(kb: KnowledgeBase) -> list:
            for task_id in body.ids:
                known(kb, task_id)
            if body.ids:
                return [kb.query_vector(x, body.method)[0] for x in [*body.ids, *trees]]
            return list(kb.method(body.method).embed(trees).vectors)

        x = np.vstack(served.plain(run))
        labels = [f"id:{i}" for i in body.ids] + [t.id for t in trees]
        ang, mag = angular_matrix(x), magnitude_matrix(x)
        return {**views.compare_json(labels, body.method, ang, mag), "ids": body.ids,
                "matrix": ang.tolist()}

    def summaries(kb: KnowledgeBase) -> list:
        return cache.get("summaries", kb.store.revision(), kb.store.find_summaries)

    @app.get("/api/tasks", tags=["tasks"], dependencies=[Read])
    def list_tasks(offset: Annotated[int, Query(ge=0)] = 0,
                   limit: Annotated[int, Query(ge=1, le=MAX_LIST)] = 50,
                   category: str | None = None, q: str | None = None) -> dict[str, Any]:
        """A page of stored tasks by id (``category``: only that one; ``q``: tree ID or
        source containing it, any case). Each is what ``taskkb list --json`` prints, with
        ``tree_id`` added."""
        rows = served.plain(summaries)
        if category:
            rows = [t for t in rows if t.category == category]
        if q:
            needle = q.lower()
            rows = [t for t in rows if needle in t.tree_id.lower() or needle in t.source.lower()]
        page = rows[offset : offset + limit]
        return {"total": len(rows), "offset": offset,
                "tasks": [{**views.summary_json(t), "tree_id": t.tree_id} for t in page]}

    @app.get("/api/tasks/{task_id}", tags=["tasks"], dependencies=[Read])
    def show(task_id: TaskIdPath) -> dict[str, Any]:
        """``taskkb show --json`` of a task, except that ``tree`` is the canonical tree
        (``{"format", "id", "root"}``: kind, id, name, ports, children) and its ID is
        ``tree_id``."""
        task = served.plain(lambda kb: kb.store.get_task(task_id))
        if task is None:
            raise NotFound(f"no task with id {task_id}")
        tree = task.tree()
        return {**views.task_json(task, tree), "tree_id": task.tree_id,
                "tree": tree.to_dict()}

    @app.get("/api/tasks/{task_id}/source", tags=["tasks"], dependencies=[Read],
             response_class=Response)
    def source(task_id: TaskIdPath) -> Response:
        """The task as BehaviorTree.CPP XML (``taskkb show --xml``)."""
        from taskkb.formats import write_xml

        task = served.plain(lambda kb: kb.store.get_task(task_id))
        if task is None:
            raise NotFound(f"no task with id {task_id}")
        return Response(write_xml(task.tree()), media_type="text/xml")

    @app.get("/api/map", tags=["tasks"], dependencies=[Read])
    def pca_map(method: DenseName = "word") -> dict[str, Any]:
        """The stored vectors in two dimensions (PCA, as ``taskkb plot pca``), at most
        5,000 points, chosen evenly over the ids (the same points for the same store)."""
        def make(kb: KnowledgeBase) -> dict[str, Any]:
            import numpy as np

            from taskkb.plots import pca_2d

            ids, vectors = kb.vectors(method)
            if len(ids) > MAP_POINTS:
                pick = np.unique(np.linspace(0, len(ids) - 1, MAP_POINTS).round().astype(int))
                ids, vectors = ids[pick], vectors[pick]
            points, ratio = pca_2d(vectors)
            rows = {t.id: t for t in kb.store.get_task_summaries(ids.tolist())}
            out = [{"id": int(i), "x": float(p[0]), "y": float(p[1]),
                    "category": rows[int(i)].category, "tree_id": rows[int(i)].tree_id}
                   for i, p in zip(ids.tolist(), points, strict=True) if int(i) in rows]
            return {"method": method, "points": out, "explained": ratio.tolist()}

        kb = served.kb
        return cache.get(("map", method), kb.store.revision(), lambda: served.plain(make))

    # -- writes --

    @app.post("/api/ingest", tags=["writes"], dependencies=[Write])
    async def ingest(request: Request) -> dict[str, Any]:
        """Store the trees of uploaded files (multipart field ``files``, repeatable: .xml,
        .json, or .tar/.tar.gz/.zip libraries; form fields ``category``, ``tags``
        (comma-separated), ``method`` (word, typed, sentence, all)). The answer has
        ``taskkb ingest --json``'s fields and ``added``, ``unchanged``, ``refused``,
        ``revision``. Acknowledged means stored: every tree is committed before the
        answer."""
        form = await read_form(request, limits)
        files = [(label, data) for name, label, data in form.files if name in ("files", "file")]
        if not files:
            raise TaskKBError("no file: send them in the multipart field 'files'")
        category = form.fields.get("category") or None
        tags = tuple(t.strip() for t in form.fields.get("tags", "").split(",") if t.strip())
        method = form.fields.get("method") or "word"
        if method not in ("word", "typed", "sentence", "all"):
            raise TaskKBError(f"unknown method {method!r}: word, typed, sentence or all")
        methods = ("word", "sentence", "typed") if method == "all" else (method,)

        def run() -> dict[str, Any]:
            inputs: list[tuple[str, bytes]] = []
            for label, data in files:
                inputs.extend(unpack(label, data, limits) if is_archive(label)
                              else [(label, data)])
            return served.write(lambda kb: _ingest(kb, inputs, category, tags, methods))

        return await run_in_threadpool(run)

    @app.delete("/api/tasks/{task_id}", tags=["writes"], dependencies=[Write])
    def remove(task_id: TaskIdPath) -> dict[str, Any]:
        """Delete a task and its vectors (``taskkb remove``)."""
        removed = served.write(lambda kb: kb.remove(task_id))
        if not removed:
            raise NotFound(f"no task with id {task_id}")
        return {"removed": True, "id": task_id}

    if config.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=list(config.cors_origins),
                           allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["Authorization", "X-Taskkb-Token", "Content-Type"])
    app.add_middleware(_Guard, metrics=metrics, max_body=limits.max_total)
    return app


def _first_error(exc: Exception) -> str:
    errors = getattr(exc, "errors", None)
    if callable(errors):
        first = errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        return f"{where}: {first.get('msg', 'invalid')}"
    return str(exc)


def _ingest(kb: KnowledgeBase, inputs: list[tuple[str, bytes]], category: str | None,
            tags: tuple[str, ...], methods: tuple[str, ...]) -> dict[str, Any]:
    """Read and store uploaded files; the report as ``taskkb ingest --json`` gives it."""
    from taskkb.formats import format_of, read_text
    from taskkb.kb import IngestReport

    report = IngestReport()
    items: list[tuple[Any, str, str | None]] = []
    metas: list[dict[str, Any]] = []
    for label, data in inputs:
        report.files += 1
        try:
            doc = read_text(data, source=label, fmt=format_of(label))
        except TaskKBError as exc:
            report.rejected.append({"file": label, "reason": str(exc)})
            continue
        try:
            text: str | None = data.decode("utf-8")
        except UnicodeDecodeError:
            text = None
        for tree in doc.trees:
            items.append((tree, label, text))
            metas.append({"main": tree.id == doc.main_tree_id, "format": doc.format})
    # One transaction (and one revision) for the whole upload, embedded in one batch.
    for outcome in kb.add_many(items, category=category, tags=tags, metas=metas,
                               methods=methods):
        if outcome.status == "duplicate":
            report.duplicates += 1
        elif outcome.status == "updated":
            report.updated += 1
        else:
            report.stored += 1
    report.unresolved = kb.store.unresolved_refs()
    out = views.ingest_json(report)
    return {**out, "added": report.stored, "unchanged": report.duplicates,
            "refused": report.rejected, "revision": kb.store.revision()}


def configure_logging() -> None:
    """One line per log record on standard error (uvicorn's access log stays its own)."""
    level = os.environ.get("TASKKB_LOG_LEVEL", "INFO").upper()
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
