"""The ``monobev-data`` command: one Typer app per command group, mounted here."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from . import __version__
from . import cli_convert, cli_eval, cli_shards, cli_synth, cli_train, cli_viz

app = typer.Typer(help="monobev-data: KITTI and SAV into streamable shards, synthetic scenes, training, evaluation.",
                  no_args_is_help=True, pretty_exceptions_enable=False)
app.add_typer(cli_convert.app, name="convert")
app.add_typer(cli_synth.app, name="synth")
app.add_typer(cli_train.app, name="train")
app.command("predict")(cli_train.predict_cmd)
app.command("verify")(cli_shards.verify_cmd)
app.command("head")(cli_shards.head_cmd)
app.command("eval-kitti")(cli_eval.eval_kitti)
app.command("eval")(cli_eval.eval_cmd)
app.command("show")(cli_viz.show_cmd)
app.command("stats")(cli_viz.stats_cmd)


@app.command("demo")
def demo_cmd(
    out: Annotated[Path, typer.Option(file_okay=False, help="Folder for the synthetic sets, shards and pictures.")] = Path("demo_out"),
    kitti_frames: Annotated[int, typer.Option(min=2, help="Synthetic KITTI-format frames.")] = 80,
    sav_frames: Annotated[int, typer.Option(min=1, help="Synthetic SAV-format frame pairs (and a quarter as many held out).")] = 60,
    workers: Annotated[int, typer.Option(min=1, help="Worker processes.")] = 2,
    epochs: Annotated[int, typer.Option(min=1, help="Epochs of each training stage.")] = 60,
    train: Annotated[bool, typer.Option(help="Also train both stages briefly and evaluate.")] = True,
):
    """The main job on the embedded synthetic default: synthesize, convert, summarise, draw."""
    from . import demo
    from .clitools import fail

    with fail():
        demo.run(out, kitti_frames, sav_frames, workers, epochs=epochs, train=train, echo=typer.echo)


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
