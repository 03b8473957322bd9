"""The ``monobev-data`` command: one Typer app per command group, mounted here."""

from __future__ import annotations

import typer

from . import __version__
from . import cli_convert, cli_eval, cli_shards

app = typer.Typer(help="monobev-data: KITTI and SAV into streamable shards, synthetic scenes, training, evaluation.",
                  no_args_is_help=True, pretty_exceptions_enable=False)
app.add_typer(cli_convert.app, name="convert")
app.command("verify")(cli_shards.verify_cmd)
app.command("head")(cli_shards.head_cmd)
app.command("eval-kitti")(cli_eval.eval_kitti)


def _version(value: bool):
    if value:
        typer.echo(__version__)
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version.")):
    pass


def main() -> None:
    app()


if __name__ == "__main__":
    main()
