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
def cli() -> None:
    """taskkb: a vector-search knowledge base of robot tasks written as behavior trees.

    \b
    Example:
      taskkb embed corpus/welding/w01.xml --json
    """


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


def main() -> None:
    """Console-script entry point."""
    cli(prog_name="taskkb")


if __name__ == "__main__":
    main()
