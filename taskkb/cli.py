"""The ``taskkb`` command line: click commands only; the work is done by the library."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

from taskkb import __version__
from taskkb.errors import TaskKBError

METHOD_CHOICE = click.Choice(["word", "sentence", "typed"])
INDEX_CHOICE = click.Choice(["word", "sentence", "typed", "lexical"])
DEFAULT_SEARCH = "hybrid"  # taskkb.kb.DEFAULT_SEARCH (not imported: the CLI starts fast)
TASK_ID = click.IntRange(1, 2**63 - 1)  # ids: 1 to taskkb.store.summary.MAX_TASK_ID


class _Group(click.Group):
    """Turns a user's mistake (a TaskKBError) into one line and exit status 1."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except TaskKBError as exc:
            raise click.ClickException(str(exc)) from None
        except BrokenPipeError:  # `taskkb similar ... | head -3`: the reader has gone
            _quiet_stdout()
            ctx.exit(1)
        except OSError as exc:  # unreadable file, full disk: the user's environment
            raise click.ClickException(f"{exc.filename or ''}: {exc.strerror or exc}") from None


def _quiet_stdout() -> None:
    """Standard output to /dev/null, so that nothing more is written to a closed pipe (not
    even at exit, when Python flushes it)."""
    import os

    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="taskkb")
@click.option("--db", envvar="TASKKB_DB", metavar="PATH|URL",
              help="The knowledge base: a SQLite file or any SQLAlchemy URL "
                   "(default: $TASKKB_DB, else the user data dir).")
@click.option("--index", "index_kind", envvar="TASKKB_INDEX",
              type=click.Choice(["flat", "hnsw"]), default="flat", show_default=True,
              help="Exact (flat) or approximate (HNSW, for large bases) nearest neighbours.")
@click.pass_context
def cli(ctx: click.Context, db: str | None, index_kind: str) -> None:
    """taskkb: a vector-search knowledge base of robot tasks written as behavior trees.

    \b
    Example:
      taskkb ingest corpus/train
      taskkb similar corpus/test/cooking/c11_cut_apple.xml -k 5
    """
    ctx.obj = {"db": db, "index_kind": index_kind}


def _kb(ctx: click.Context, **kwargs: Any):
    from taskkb.kb import KnowledgeBase

    root = ctx.find_root().obj
    kb = KnowledgeBase(root["db"], index_kind=root["index_kind"], lazy=True, **kwargs)
    ctx.call_on_close(kb.close)
    return kb


def _table(rows: list[list[str]], header: list[str]) -> None:
    from taskkb.views import table_lines

    for line in table_lines(rows, header):
        click.echo(line)


@cli.command()
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--tree", "tree_id", metavar="ID", help="Which <BehaviorTree> of the file.")
@click.option("--method", type=METHOD_CHOICE, default="word", show_default=True)
@click.option("--model", metavar="SPEC", help="Word-vector or sentence-encoder model spec.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
def embed(file: str, tree_id: str | None, method: str, model: str | None, as_json: bool) -> None:
    """Print the embedding of one behavior tree.

    Shows the vector, its norm, the model that made it and the words the model did not know.

    \b
    Example:
      taskkb embed pick_and_place.xml --tree Main --method word --json
    """
    import numpy as np

    from taskkb.api import embed_trees, pick_tree
    from taskkb.views import embed_json

    tree = pick_tree(file, tree_id)
    batch = embed_trees([tree], method, model)
    vector = batch.vectors[0]
    out = embed_json(tree, batch)
    if as_json:
        click.echo(json.dumps(out))
        return
    model_id = batch.model
    click.echo(f"tree    {out['tree']}")
    click.echo(f"method  {out['method']}")
    click.echo(f"model   {model_id.name} (dim {model_id.dim}, sha256 {model_id.checksum[:12]})")
    click.echo(f"norm    {out['norm']:.6f}")
    click.echo(f"oov     {', '.join(out['oov']) if out['oov'] else '(none)'}")
    if batch.empty[0]:
        click.echo("note    no word of this tree is known to the model: the vector is zero")
    click.echo("vector  " + np.array2string(vector, precision=4, max_line_width=92,
                                             threshold=sys.maxsize, separator=" ")[1:-1].strip())


@cli.command()
@click.argument("paths", nargs=-1, required=True)
@click.option("--category", help="Category of every task read (else from a manifest.json).")
@click.option("--tag", "tags", multiple=True, help="A tag for every task read (repeatable).")
@click.option("--method", type=click.Choice(["word", "sentence", "typed", "all"]),
              default="word",
              show_default=True, help="Which embeddings to compute and index.")
@click.option("--batch-size", type=click.IntRange(min=1), default=None,
              help="Files per transaction (each batch is all or nothing) [default: 1,000, "
                   "or fewer large files: about 1.5 MB of input].")
@click.option("--jobs", "-j", type=click.IntRange(min=0), default=None,
              help="Worker processes that read and embed files [default: one per CPU, "
                   "for 1,000 files or more each; 0: none].")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.pass_context
def ingest(ctx: click.Context, paths: tuple[str, ...], category: str | None,
           tags: tuple[str, ...], method: str, batch_size: int | None, jobs: int | None,
           as_json: bool) -> None:
    """Store every behavior tree of files, directories (recursive), globs or - (stdin).

    Re-running is safe: stored content is recognised as duplicate, changed files replace
    their old version, and an interrupted ingest finishes where it stopped.

    \b
    Example:
      taskkb ingest corpus/train --method all
      taskkb ingest 'robots/**/*.xml' --category navigation --tag nav2
    """
    from taskkb.sources import expand

    methods = ("word", "sentence", "typed") if method == "all" else (method,)
    kb = _kb(ctx)
    show = sys.stderr.isatty() and not as_json
    total = sum(1 for _ in expand(paths)) if show else 0
    try:
        with click.progressbar(length=total, label="ingesting", file=sys.stderr) if show \
                else _NullBar() as bar:
            report = kb.ingest(paths, category=category, tags=tags, methods=methods,
                               batch_size=batch_size, jobs=jobs, progress=bar.update)
    except KeyboardInterrupt:
        raise _Interrupted("interrupted: every batch committed so far is kept; run the same "
                           "command again to finish") from None
    if as_json:
        from taskkb.views import ingest_json

        click.echo(json.dumps(ingest_json(report)))
        return
    click.echo(f"files read      {report.files}")
    click.echo(f"tasks stored    {report.stored}")
    click.echo(f"duplicates      {report.duplicates}")
    click.echo(f"updated         {report.updated}")
    if report.reembedded:
        click.echo(f"re-embedded     {report.reembedded} (sub-trees now resolved)")
    click.echo(f"rejected        {len(report.rejected)}")
    for r in report.rejected:
        click.echo(f"  {r['reason']}")
    click.echo(f"unresolved      {len(report.unresolved)}"
               + (f" ({', '.join(report.unresolved)})" if report.unresolved else ""))


class _Interrupted(click.ClickException):
    """Ctrl-C: one line and the shell's conventional status."""

    exit_code = 130


class _NullBar:
    """A progress bar that shows nothing (output to a pipe)."""

    def __enter__(self) -> _NullBar:
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def update(self, n: int) -> None:
        """Ignore progress."""


@cli.command()
@click.argument("query_file", required=False, type=click.Path(dir_okay=False))
@click.option("--tree", "tree_id", metavar="ID", help="Which <BehaviorTree> of QUERY_FILE.")
@click.option("--id", "task_id", type=TASK_ID, help="Query by a stored task's id.")
@click.option("--text", help="Query by free text, e.g. 'pick up the cup and pour water' "
                             "('-': read it from standard input).")
@click.option("-k", "k", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--method", default=DEFAULT_SEARCH, show_default=True, metavar="METHOD",
              help="hybrid, lexical (TF-IDF over every text field), or a dense method "
                   "(the paper's vectors): word, sentence, typed.")
@click.option("--dense", type=METHOD_CHOICE, default="word", show_default=True,
              help="The dense method inside --method hybrid.")
@click.option("--measure", type=click.Choice(["angular", "magnitude"]), default="angular",
              show_default=True, help="Rank by Eq. (4), or re-rank by Eq. (5).")
@click.option("--category", help="Only answers of this category.")
@click.option("--explain", is_flag=True,
              help="Say why each task came back: shared terms, actions, sub-trees, and each "
                   "signal's score and rank.")
@click.option("--json", "as_json", is_flag=True, help="A JSON list on stdout.")
@click.pass_context
def similar(ctx: click.Context, query_file: str | None, tree_id: str | None,
            task_id: int | None, text: str | None, k: int, method: str, dense: str,
            measure: str, category: str | None, explain: bool, as_json: bool) -> None:
    """The stored tasks most like a tree file, a stored task or a text.

    The query task itself is never among the answers.

    \b
    Example:
      taskkb similar corpus/test/cooking/c11_cut_apple.xml -k 5
      taskkb similar --id 12 --measure magnitude
      taskkb similar --text "pick up the cup and pour water" --method hybrid --explain
    """
    from taskkb.api import pick_tree

    given = [x is not None for x in (query_file, task_id, text)]
    if sum(given) != 1:
        raise click.UsageError("give exactly one query: a tree file, --id N or --text TEXT")
    if text == "-":
        text = _stdin_text()
    results = None
    if task_id is not None and category is None and not explain and dense == "word":
        from taskkb.quick import similar_by_id  # no SQLAlchemy when the index is current

        root = ctx.find_root().obj
        results = similar_by_id(root["db"], task_id, k, method=method, measure=measure,
                                index_kind=root["index_kind"])
    if results is None:
        query = pick_tree(query_file, tree_id) if query_file else task_id \
            if task_id is not None else text
        results = _kb(ctx).similar(query, k, method=method, measure=measure,
                                   category=category, explain=explain, dense=dense)
    if as_json:
        from taskkb.views import results_json

        click.echo(json.dumps(results_json(results, explain)))
        return
    from taskkb.views import results_table

    for line in results_table(results, method, measure):
        click.echo(line)
    if explain:
        for r in results:
            click.echo(f"\n{r.rank}. {r.tree} (id {r.id})")
            info = r.explain or {}
            for name, sig in info.get("signals", {}).items():
                click.echo(f"   {name:<9} score {sig['score']:.4f}  rank {sig['rank']}")
            terms = ", ".join(t["term"] for t in info.get("shared_terms", []))
            click.echo(f"   terms     {terms or '-'}")
            click.echo(f"   actions   {', '.join(info.get('shared_actions', [])) or '-'}")
            click.echo(f"   sub-trees {', '.join(info.get('shared_subtrees', [])) or '-'}")


def _stdin_text(limit: int = 1 << 20) -> str:
    """A query text from standard input, read up to a bound: a longer one is refused in one
    line without reading all of it."""
    data = sys.stdin.buffer.read(limit + 1)
    if len(data) > limit:
        raise TaskKBError(f"the query text on standard input is over {limit:,} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise TaskKBError("the query text on standard input is not UTF-8") from None


def _query_tree(ctx: click.Context, ref: str, tree_id: str | None = None):
    """A tree file or ``id:N``: ``(Tree or task id, label)``."""
    from taskkb.api import pick_tree, task_ref

    task_id = task_ref(ref)
    if task_id is not None:
        return task_id, f"id:{task_id}"
    tree = pick_tree(ref, tree_id)
    return tree, tree.id


@cli.command()
@click.pass_context
def init(ctx: click.Context) -> None:
    """Create the knowledge base (or bring its schema up to date) and say where it is.

    \b
    Example:
      taskkb --db kb.sqlite init
    """
    from taskkb.store import display_url

    kb = _kb(ctx)
    click.echo(f"knowledge base {display_url(kb.store.url)}: {kb.count()} tasks")


@cli.command()
@click.argument("task_id", type=TASK_ID)
@click.option("--xml", "as_xml", is_flag=True, help="Print the tree as BehaviorTree.CPP XML.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.option("--source", "as_source", is_flag=True,
              help="Print the task's own <BehaviorTree> element as it was read.")
@click.option("--file", "whole_file", is_flag=True,
              help="Print the whole file the task was read from.")
@click.pass_context
def show(ctx: click.Context, task_id: int, as_xml: bool, as_json: bool, as_source: bool,
         whole_file: bool) -> None:
    """Show one stored task: its labels and its tree.

    \b
    Example:
      taskkb show 12 --xml > task12.xml
    """
    from taskkb.api import outline

    kb = _kb(ctx)
    if as_source or whole_file:
        text = kb.source_of(task_id, whole_file=whole_file)
        if text is None:
            raise TaskKBError(f"task {task_id} was stored without its source text")
        click.echo(text, nl=not text.endswith("\n"))
        return
    task = kb.get(task_id)
    tree = task.tree()
    if as_xml:
        from taskkb.formats import write_xml

        click.echo(write_xml(tree), nl=False)
        return
    if as_json:
        from taskkb.views import task_json

        click.echo(json.dumps(task_json(task, tree)))
        return
    click.echo(f"id        {task.id}")
    click.echo(f"tree      {task.tree_id}")
    click.echo(f"source    {task.source}")
    click.echo(f"category  {task.category or '-'}")
    click.echo(f"tags      {', '.join(task.tags) or '-'}")
    click.echo(f"nodes     {tree.root.size()}")
    click.echo(f"hash      {task.content_hash[:16]}")
    for line in outline(tree.root):
        click.echo("  " + line)


@cli.command("list")
@click.option("--category", help="Only tasks of this category.")
@click.option("--limit", type=click.IntRange(min=1), help="At most this many tasks.")
@click.option("--json", "as_json", is_flag=True, help="A JSON list on stdout.")
@click.pass_context
def list_tasks(ctx: click.Context, category: str | None, limit: int | None,
               as_json: bool) -> None:
    """List the stored tasks.

    \b
    Example:
      taskkb list --category cooking --limit 20
    """
    tasks = _kb(ctx).store.find_summaries(category=category, limit=limit)
    if as_json:
        from taskkb.views import summary_json

        click.echo(json.dumps([summary_json(t) for t in tasks]))
        return
    if not tasks:
        click.echo("no tasks")
        return
    _table([[str(t.id), t.tree_id, t.category or "-", ",".join(t.tags) or "-", t.source]
            for t in tasks], ["id", "tree", "category", "tags", "source"])


@cli.command()
@click.argument("task_ids", type=TASK_ID, nargs=-1, required=True)
@click.pass_context
def remove(ctx: click.Context, task_ids: tuple[int, ...]) -> None:
    """Delete stored tasks and their vectors.

    \b
    Example:
      taskkb remove 12 13
    """
    kb = _kb(ctx)
    for task_id in task_ids:
        kb.get(task_id)  # an unknown id is an error before anything is deleted
    kb.remove_many(task_ids)  # one transaction: a kill in the middle removes none
    click.echo(f"removed {len(task_ids)} task{'s' if len(task_ids) != 1 else ''}")


@cli.command()
@click.argument("source")
@click.option("--tree", "tree_id", metavar="ID", help="Which <BehaviorTree> of SOURCE.")
@click.option("--replace", "where", required=True, metavar="WHERE",
              help="The sub-tree to replace: a path of child indices such as 1/0, or the ID "
                   "of a <SubTree> the source uses.")
@click.option("--with", "new", required=True, metavar="NEW",
              help="The new sub-tree: a tree file or a stored task (id:N).")
@click.option("-k", "k", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--method", type=METHOD_CHOICE, default="word", show_default=True)
@click.option("--factor", type=click.FloatRange(min=0, min_open=True),
              help="Use this plain k (the paper's 6) instead of the derived one.")
@click.option("--apply", "apply_to", type=click.Path(dir_okay=False),
              help="Write the replaced tree as BehaviorTree.CPP XML to this file.")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.pass_context
def transfer(ctx: click.Context, source: str, tree_id: str | None, where: str, new: str,
             k: int, method: str, factor: float | None, apply_to: str | None,
             as_json: bool) -> None:
    """Analogy-based transfer: SOURCE with a sub-tree replaced, found in the knowledge base.

    Computes h = h_src - h_src_sub/k + h_tgt_sub/k (the paper, Sec. IV-D) and lists the stored
    tasks nearest h. k is derived from where the sub-tree sits, so that h is exactly the
    embedding of the replaced tree; --factor gives the paper's plain factor instead.

    \b
    Example:
      taskkb transfer serve_salmon.xml --replace 1/0 --with id:42 -k 5
      taskkb transfer id:7 --replace PickObject --with grasp_cup.xml --apply new.xml
    """
    from taskkb.transfer import transfer as run_transfer

    src, _ = _query_tree(ctx, source, tree_id)
    tgt, _ = _query_tree(ctx, new)
    kb = _kb(ctx)
    result = run_transfer(kb, src, where, tgt, method=method, k=k, factor=factor)
    if apply_to:
        from taskkb.formats import write_xml

        Path(apply_to).write_text(write_xml(result.replaced), encoding="utf-8")
    if as_json:
        click.echo(json.dumps(result.as_dict()))
        return
    if result.note:
        click.echo(f"note: {result.note}")
    if result.factor is not None:
        derived = f" (derived {result.derived_factor:.4f})" if factor is not None else \
            " (derived)"
        click.echo(f"k                   {result.factor:.4f}{derived}")
    click.echo(f"Sim(h, source)      {result.sim_to_source:.4f}")
    click.echo(f"Sim(h, replaced)    {result.sim_to_replaced:.4f}   "
               f"cosine {result.cosine_to_replaced:.6f}")
    if apply_to:
        click.echo(f"replaced tree       written to {apply_to}")
    _table([[str(r.rank), str(r.id), r.tree, r.category or "-", f"{r.score:.4f}"]
            for r in result.answers], ["rank", "id", "tree", "category", "angular"])


@cli.command()
@click.argument("trees", nargs=-1, required=True)
@click.option("--method", type=METHOD_CHOICE, default="word", show_default=True)
@click.option("--plot", "plot_to", type=click.Path(dir_okay=False),
              help="Draw both matrices as a heat map (PNG).")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.pass_context
def compare(ctx: click.Context, trees: tuple[str, ...], method: str, plot_to: str | None,
            as_json: bool) -> None:
    """The similarity matrix of trees (files or id:N) under both measures, Eq. (4) and (5).

    \b
    Example:
      taskkb compare a.xml b.xml id:3 --plot sim.png
    """
    import numpy as np

    from taskkb.similarity import angular_matrix, magnitude_matrix

    if len(trees) < 2:
        raise click.UsageError("compare needs at least two trees")
    refs = [_query_tree(ctx, t) for t in trees]
    vectors = []
    if any(isinstance(r, int) for r, _ in refs):
        kb = _kb(ctx)
        vectors = [kb.query_vector(r, method)[0] for r, _ in refs]
    else:
        from taskkb.api import embed_trees

        vectors = list(embed_trees([r for r, _ in refs], method).vectors)
    x = np.vstack(vectors)
    labels = [label for _, label in refs]
    ang, mag = angular_matrix(x), magnitude_matrix(x)
    if plot_to:
        from taskkb.plots import heatmap

        heatmap({"angular, Eq. (4)": ang, "magnitude, Eq. (5)": mag}, labels, Path(plot_to),
                title=f"{method} method")
    if as_json:
        from taskkb.views import compare_json

        click.echo(json.dumps(compare_json(labels, method, ang, mag)))
        return
    for title, matrix in (("angular similarity, Eq. (4)", ang),
                          ("magnitude similarity, Eq. (5)", mag)):
        click.echo(title)
        _table([[labels[i], *(f"{v:.4f}" for v in row)] for i, row in enumerate(matrix)],
               ["", *labels])
        click.echo("")
    if plot_to:
        click.echo(f"heat map written to {plot_to}")


@cli.group()
def plot() -> None:
    """Pictures of the knowledge base."""


@plot.command("pca")
@click.argument("out", type=click.Path(dir_okay=False))
@click.option("--method", type=METHOD_CHOICE, default="word", show_default=True)
@click.option("--category", "categories", multiple=True, help="Only these categories.")
@click.pass_context
def plot_pca(ctx: click.Context, out: str, method: str, categories: tuple[str, ...]) -> None:
    """Draw the stored tasks in two dimensions (PCA), coloured by category.

    \b
    Example:
      taskkb plot pca tasks.png --method sentence
    """
    from taskkb.plots import pca_scatter

    kb = _kb(ctx)
    ids, vectors = kb.vectors(method)
    tasks = {t.id: t for t in kb.store.get_tasks(ids.tolist())}
    keep = [i for i, task_id in enumerate(ids.tolist())
            if not categories or tasks[task_id].category in categories]
    if len(keep) < 2:
        raise click.ClickException("fewer than two tasks to draw")
    chosen = [tasks[int(ids[i])] for i in keep]
    pca_scatter(vectors[keep], [t.category for t in chosen], Path(out),
                labels=[t.tree_id for t in chosen], title=f"{len(keep)} tasks, {method} method")
    click.echo(f"{len(keep)} tasks drawn to {out}")


@cli.group()
def index() -> None:
    """The FAISS and lexical indexes derived from the database."""


@index.command("rebuild")
@click.option("--method", type=INDEX_CHOICE, default="word", show_default=True)
@click.pass_context
def index_rebuild(ctx: click.Context, method: str) -> None:
    """Build a method's index again from the database.

    \b
    Example:
      taskkb --index hnsw index rebuild --method word
    """
    if method == "lexical":
        lexical = _kb(ctx).rebuild_lexical()
        click.echo(f"lexical index rebuilt: {len(lexical)} tasks, {len(lexical.vocab)} terms")
        return
    built = _kb(ctx).rebuild_index(method)
    click.echo(f"{method} index rebuilt: {len(built)} vectors")


@index.command("check")
@click.option("--method", type=INDEX_CHOICE, default="word", show_default=True)
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.pass_context
def index_check(ctx: click.Context, method: str, as_json: bool) -> None:
    """Compare a method's index file with the database (exit 1 when they disagree).

    The next query catches the index up by itself; this only reports.

    \b
    Example:
      taskkb index check --method word
    """
    kb = _kb(ctx)
    report = kb.check_lexical() if method == "lexical" else kb.check_index(method)
    if as_json:
        click.echo(json.dumps(report))
    else:
        for key, value in report.items():
            if key == "profiles":  # the lexical index: one line per profile
                for profile, one in value.items():
                    click.echo(f"{'  ' + profile:<17} {one['status']}: "
                               f"{one['tasks_in_index']} tasks at revision "
                               f"{one['revision_index']}, {one['path']}")
                continue
            click.echo(f"{key:<17} {value}")
    if report["status"] != "ok":
        ctx.exit(1)


@cli.command()
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="reproduction",
              show_default=True, help="Where the figures and the results table go.")
@click.option("--docs", "docs_path", type=click.Path(dir_okay=False),
              help="Where the comparison with the paper goes (default: docs/results.md when "
                   "run in a taskkb checkout).")
@click.option("--corpus", "corpus_dir", type=click.Path(file_okay=False, exists=True),
              help="The paper-style corpus (default: the bundled corpus/).")
@click.option("--corpora", "corpora_dir", type=click.Path(file_okay=False, exists=True),
              help="Real BehaviorTree.CPP corpora (e.g. ../shared/corpora): also measure "
                   "same-repository retrieval and Nav2/manipulation separation on them.")
@click.option("--quick", is_flag=True, help="A reduced run (fewer training iterations).")
@click.option("--seed", type=int, default=0, show_default=True)
def reproduce(out_dir: str, docs_path: str | None, corpus_dir: str | None,
              corpora_dir: str | None, quick: bool, seed: int) -> None:
    """Run every experiment of the paper's Section IV on the bundled corpus.

    Writes the figures (PNG), results.json and a results table, and the comparison with the
    paper's numbers; seeded and deterministic.

    \b
    Example:
      taskkb reproduce --out reproduction
      taskkb reproduce --corpora ../shared/corpora
    """
    from taskkb.experiments.paper import run_reproduction

    in_checkout = Path("docs").is_dir() and Path("corpus", "manifest.json").is_file()
    docs = Path(docs_path) if docs_path else (Path("docs/results.md") if in_checkout else None)
    run_reproduction(Path(out_dir), quick=quick, seed=seed, docs_path=docs,
                     corpus_dir=Path(corpus_dir) if corpus_dir else None)
    if corpora_dir:
        from taskkb.experiments import retrieval
        from taskkb.experiments.realcorpus import evaluate_real_corpora, write_section

        results = evaluate_real_corpora(Path(corpora_dir))
        (Path(out_dir) / "realcorpus.json").write_text(json.dumps(results, indent=1,
                                                                  default=str))
        searched = retrieval.evaluate(Path(corpora_dir))
        (Path(out_dir) / "retrieval.json").write_text(json.dumps(searched, indent=1,
                                                                 default=str))
        if docs is not None:
            write_section(results, docs)
            retrieval.write_section(searched, docs)
    click.echo(f"results and figures written to {out_dir}"
               + (f"; comparison with the paper in {docs}" if docs else ""))


@cli.command()
@click.option("--host", default="127.0.0.1", show_default=True,
              help="The address to listen on (0.0.0.0: every interface).")
@click.option("--port", type=click.IntRange(0, 65535), default=8000, show_default=True)
@click.option("--token", envvar="TASKKB_TOKEN", metavar="TOKEN",
              help="The token writes need (default: $TASKKB_TOKEN; none: writes refused).")
@click.option("--token-reads", is_flag=True, help="Reads need the token too.")
@click.option("--cors-origin", "cors_origins", multiple=True, metavar="ORIGIN",
              help="Allow cross-origin requests from this origin (repeatable; default: none).")
@click.option("--db", "serve_db", metavar="PATH|URL", help="The knowledge base (as taskkb --db).")
@click.option("--max-upload-mb", type=click.IntRange(min=1), default=64, show_default=True,
              help="Largest upload request, in MiB.")
@click.option("--max-files", type=click.IntRange(min=1), default=2000, show_default=True,
              help="Most files in one upload, and members in one archive.")
@click.option("--log-level", type=click.Choice(["debug", "info", "warning", "error"]),
              default="info", show_default=True)
@click.option("--no-access-log", is_flag=True, help="No line per request on standard error.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Server processes on the one port (each with its own indexes in memory).")
@click.pass_context
def serve(ctx: click.Context, host: str, port: int, token: str | None, token_reads: bool,
          cors_origins: tuple[str, ...], serve_db: str | None, max_upload_mb: int,
          max_files: int, log_level: str, no_access_log: bool, workers: int) -> None:
    """Serve the knowledge base over HTTP: a JSON API, its docs at /docs, and a web page.

    Reads are open (unless --token-reads); writes need the token. Several servers can
    share one PostgreSQL knowledge base (docs/server.md).

    \b
    Example:
      TASKKB_TOKEN=$(python -c 'import secrets; print(secrets.token_urlsafe())') \\
        taskkb --db kb.sqlite serve --port 8000
    """
    from taskkb.server import ServerConfig, UploadLimits
    from taskkb.server import serve as run_server

    root = ctx.find_root().obj
    limits = UploadLimits(max_total=max_upload_mb * 1024 * 1024, max_files=max_files)
    config = ServerConfig(db=serve_db or root["db"], index_kind=root["index_kind"],
                          token=token or None, token_reads=token_reads,
                          cors_origins=cors_origins, limits=limits)
    writes = "need the token" if config.token else "disabled (no --token)"
    click.echo(f"taskkb serving http://{host}:{port} (writes {writes}; API docs at /docs)",
               err=True)
    run_server(config, host=host, port=port, log_level=log_level,
               access_log=not no_access_log, workers=workers)


@cli.group()
def db() -> None:
    """Database housekeeping."""


@db.command("upgrade")
@click.pass_context
def db_upgrade(ctx: click.Context) -> None:
    """Apply the schema migrations to the knowledge base (also done on first use).

    \b
    Example:
      taskkb --db kb.sqlite db upgrade
    """
    from taskkb.store import display_url, resolve_url, upgrade

    db_arg = ctx.find_root().obj["db"]
    result = upgrade(db_arg)
    where = display_url(resolve_url(db_arg))
    if result.before == result.after:
        click.echo(f"{where}: schema already at {result.after}")
    else:
        click.echo(f"{where}: schema {result.before or '(new)'} -> {result.after}")


def main() -> None:
    """Console-script entry point."""
    cli(prog_name="taskkb")


if __name__ == "__main__":
    main()
