"""The ``monobev-data`` command: one Typer app per command group, mounted here.

Command modules import the torch-backed layers (``train``, the streaming reader) inside the
command body: ``monobev-data --help`` and ``convert`` then start without loading torch.
"""

from __future__ import annotations

import typer

from monobev_data import __version__

from . import convert, demo, evaluate, shards, synth, train, viz

app = typer.Typer(help="monobev-data: KITTI and SAV into streamable shards, synthetic scenes, training, evaluation.",
                  no_args_is_help=True, pretty_exceptions_enable=False,
                  context_settings={"help_option_names": ["-h", "--help"]})
app.add_typer(convert.app, name="convert")
app.add_typer(synth.app, name="synth")
app.add_typer(train.app, name="train")
app.command("predict")(train.predict_cmd)
app.command("verify")(shards.verify_cmd)
app.command("head")(shards.head_cmd)
app.command("log")(shards.log_cmd)
app.command("vacuum")(shards.vacuum_cmd)
app.command("eval-kitti")(evaluate.eval_kitti)
app.command("eval")(evaluate.eval_cmd)
app.command("show")(viz.show_cmd)
app.command("stats")(viz.stats_cmd)
app.command("demo")(demo.demo_cmd)


def _version(value: bool):
    if value:
        typer.echo(__version__)
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", "-V", callback=_version, is_eager=True, help="Print the version.")):
    pass


def main() -> None:
    app()
