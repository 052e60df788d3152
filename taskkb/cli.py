"""The ``taskkb`` command line: click commands only; the work is done by the library."""

from __future__ import annotations

import json
import sys
from typing import Any

import click

from taskkb import __version__
from taskkb.errors import TaskKBError

METHOD_CHOICE = click.Choice(["word", "sentence"])


class _Group(click.Group):
    """Turns a user's mistake (a TaskKBError) into one line and exit status 1."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except TaskKBError as exc:
            raise click.ClickException(str(exc)) from None
        except OSError as exc:  # unreadable file, full disk: the user's environment
            raise click.ClickException(f"{exc.filename or ''}: {exc.strerror or exc}") from None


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
    kb = KnowledgeBase(root["db"], index_kind=root["index_kind"], **kwargs)
    ctx.call_on_close(kb.close)
    return kb


def _table(rows: list[list[str]], header: list[str]) -> None:
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
    for row in [header, *rows]:
        click.echo("  ".join(str(x).ljust(w) for x, w in zip(row, widths, strict=True)).rstrip())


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

    tree = pick_tree(file, tree_id)
    batch = embed_trees([tree], method, model)
    vector = batch.vectors[0]
    out = {
        "tree": tree.id,
        "method": batch.method,
        "model": batch.model.as_dict(),
        "dim": int(vector.shape[0]),
        "norm": float(np.linalg.norm(vector)),
        "vector": [float(x) for x in vector],
        "oov": list(batch.oov[0]),
    }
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
@click.option("--method", type=click.Choice(["word", "sentence", "all"]), default="word",
              show_default=True, help="Which embeddings to compute and index.")
@click.option("--batch-size", type=click.IntRange(min=1), default=200, show_default=True,
              help="Files per transaction (each batch is all or nothing).")
@click.option("--json", "as_json", is_flag=True, help="One JSON object on stdout.")
@click.pass_context
def ingest(ctx: click.Context, paths: tuple[str, ...], category: str | None,
           tags: tuple[str, ...], method: str, batch_size: int, as_json: bool) -> None:
    """Store every behavior tree of files, directories (recursive), globs or - (stdin).

    Re-running is safe: stored content is recognised as duplicate, changed files replace
    their old version, and an interrupted ingest finishes where it stopped.

    \b
    Example:
      taskkb ingest corpus/train --method all
      taskkb ingest 'robots/**/*.xml' --category navigation --tag nav2
    """
    from taskkb.sources import expand

    methods = ("word", "sentence") if method == "all" else (method,)
    kb = _kb(ctx)
    total = sum(1 for _ in expand(paths))
    show = sys.stderr.isatty() and not as_json
    try:
        with click.progressbar(length=total, label="ingesting", file=sys.stderr) if show \
                else _NullBar() as bar:
            report = kb.ingest(paths, category=category, tags=tags, methods=methods,
                               batch_size=batch_size, progress=bar.update)
    except KeyboardInterrupt:
        raise _Interrupted("interrupted: every batch committed so far is kept; run the same "
                           "command again to finish") from None
    out = report.as_dict()
    if as_json:
        click.echo(json.dumps({k: out[k] for k in
                               ("files", "stored", "duplicates", "updated", "rejected",
                                "unresolved")}))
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
@click.option("--id", "task_id", type=int, help="Query by a stored task's id.")
@click.option("--text", help="Query by free text, e.g. 'pick up the cup and pour water'.")
@click.option("-k", "k", type=click.IntRange(min=1), default=10, show_default=True)
@click.option("--method", type=METHOD_CHOICE, default="word", show_default=True)
@click.option("--measure", type=click.Choice(["angular", "magnitude"]), default="angular",
              show_default=True, help="Rank by Eq. (4), or re-rank by Eq. (5).")
@click.option("--category", help="Only answers of this category.")
@click.option("--json", "as_json", is_flag=True, help="A JSON list on stdout.")
@click.pass_context
def similar(ctx: click.Context, query_file: str | None, tree_id: str | None,
            task_id: int | None, text: str | None, k: int, method: str, measure: str,
            category: str | None, as_json: bool) -> None:
    """The stored tasks most like a tree file, a stored task or a text.

    The query task itself is never among the answers.

    \b
    Example:
      taskkb similar corpus/test/cooking/c11_cut_apple.xml -k 5
      taskkb similar --id 12 --measure magnitude
      taskkb similar --text "pick up the cup and pour water" --category cooking
    """
    from taskkb.api import pick_tree

    given = [x is not None for x in (query_file, task_id, text)]
    if sum(given) != 1:
        raise click.UsageError("give exactly one query: a tree file, --id N or --text TEXT")
    query = pick_tree(query_file, tree_id) if query_file else task_id if task_id is not None \
        else text
    kb = _kb(ctx)
    results = kb.similar(query, k, method=method, measure=measure, category=category)
    if as_json:
        click.echo(json.dumps([{"rank": r.rank, "id": r.id, "tree": r.tree,
                                "category": r.category, "score": r.score,
                                "angular": r.angular, "magnitude": r.magnitude}
                               for r in results]))
        return
    header = ["rank", "id", "tree", "category", "angular"]
    if measure == "magnitude":
        header.append("magnitude")
    rows = []
    for r in results:
        row = [str(r.rank), str(r.id), r.tree, r.category or "-", f"{r.angular:.4f}"]
        if measure == "magnitude":
            row.append(f"{r.magnitude:.4f}")
        rows.append(row)
    _table(rows, header)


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
