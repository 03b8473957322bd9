"""The ``monobev-data`` command: one Typer app per command group, mounted here.

Command modules import the torch-backed layers (``train``, the streaming reader) inside the
command body: ``monobev-data --help`` and ``convert`` then start without loading torch. The
``train`` and ``predict`` commands' module itself is imported only when one of them runs
(:data:`DEFERRED`).
"""

from __future__ import annotations

import importlib
import sys
from importlib.util import find_spec

try:  # the imports are most of a start-up: Ctrl-C there is one line too, not a traceback
    import typer
    from typer.core import TyperCommand, TyperGroup

    from monobev_data import __version__

    from . import convert, demo, evaluate, shards, synth, viz
    from .common import new_app, tidy_help
except KeyboardInterrupt:
    sys.stderr.write("interrupted while starting: nothing was done\n")
    raise SystemExit(130) from None

# Commands whose module is imported when one of them runs or shows its help, not at every
# start: building the train commands' options (every TrainConfig field, the recipes'
# values in their help) is most of the command modules' import. name -> (module, its Typer app).
DEFERRED = {"train": ("train", "app"), "predict": ("train", "predict_app")}


class _Deferred(TyperCommand):
    """A :data:`DEFERRED` command as the command lists show it (its short help); from its
    first parse on, its module's command, tidied as :func:`command` tidies the others."""

    def __init__(self, name: str):
        super().__init__(name, short_help=SHORT_HELP[name])
        self._loaded = None

    def loaded(self):
        if self._loaded is None:
            module, attr = DEFERRED[self.name]
            cmd = typer.main.get_command(getattr(importlib.import_module(f".{module}", __name__), attr))
            _short(tidy_help(cmd), f"{self.name} ")
            self._loaded = cmd
        return self._loaded

    def make_context(self, info_name, args, parent=None, **extra):
        return self.loaded().make_context(info_name, args, parent=parent, **extra)


class _Commands(TyperGroup):
    """The top-level group: every command, the :data:`DEFERRED` ones as placeholders."""

    def __init__(self, **kw):
        super().__init__(**kw)
        for name in DEFERRED:
            self.commands.setdefault(name, _Deferred(name))


app = new_app("monobev-data: KITTI and SAV into streamable shards, synthetic scenes, training, evaluation.",
              add_completion=False, cls=_Commands)
app.add_typer(synth.app, name="synth")
app.add_typer(convert.app, name="convert")
app.command("verify")(shards.verify_cmd)
app.command("head")(shards.head_cmd)
app.command("log")(shards.log_cmd)
app.command("stats")(viz.stats_cmd)
app.command("show")(viz.show_cmd)
app.command("eval")(evaluate.eval_cmd)
app.command("eval-kitti")(evaluate.eval_kitti)
app.command("vacuum")(shards.vacuum_cmd)
app.command("demo")(demo.demo_cmd)

# One line per command in the command lists (click would cut each docstring's first
# sentence), in the order a user works.
SHORT_HELP = {
    "synth": "Synthetic scenes in the KITTI or SAV layout.", "synth kitti": "KITTI object layout.",
    "synth sav": "SAV frontal/bird's-eye pairs.",
    "convert": "KITTI or SAV into shards (a new version).", "convert kitti": "A KITTI object tree into shards.",
    "convert sav": "SAV annotations into shards.",
    "verify": "Check a dataset against its manifest.", "head": "Print the first samples' JSON.",
    "log": "A dataset's versions, newest first.", "stats": "Distributions and out-of-range shares.",
    "show": "A frame's boxes beside its bird's-eye view.", "train": "Train the paper's model on shards.",
    "train backbone": "BR-1 pretraining (stage 0).", "train stage1": "Stage 1: BR-2 and BR-3, top-view boxes.",
    "train stage2": "Stage 2: BR-4, the 8 targets.", "predict": "Predictions of a checkpoint.",
    "eval": "Predict, then the paper's metrics.", "eval-kitti": "KITTI result files, devkit semantics.",
    "vacuum": "Delete files of versions no longer kept.", "demo": "The main job on the synthetic default.",
}


def decoders() -> str:
    """The image decoders in use, as :mod:`..sources.decode` picks them (a fast decoder where
    it is installed, OpenCV for the rest), read without importing any of them."""
    from importlib.metadata import PackageNotFoundError, version  # only -V pays its import

    def ver(module: str, *dists: str) -> str | None:
        if find_spec(module) is None:
            return None
        for dist in dists:
            try:
                return version(dist)
            except PackageNotFoundError:
                pass
        return "?"

    cv = ver("cv2", "opencv-python-headless", "opencv-python", "opencv-contrib-python-headless", "opencv-contrib-python")
    fast = [f"{fmt} {dist} {v}" for fmt, dist in (("JPEG", "simplejpeg"), ("PNG", "pyspng")) if (v := ver(dist, dist))]
    return f"decoders: {', '.join(fast + [f'the rest OpenCV {cv}'])}"


def _version(value: bool):
    if value:
        typer.echo(__version__)
        typer.echo(decoders())
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", "-V", callback=_version, is_eager=True, help="Print the version.")):
    pass


def _short(group, prefix: str = ""):
    """``group`` with the short help of SHORT_HELP on each of its commands, theirs too."""
    for name, sub in getattr(group, "commands", {}).items():
        sub.short_help = SHORT_HELP.get(f"{prefix}{name}", sub.short_help)
        _short(sub, f"{prefix}{name} ")
    return group


def command():
    """The ``monobev-data`` command as click runs it: help placeholders tidied
    (:func:`.common.tidy_help`), one short line per command in the lists."""
    cmd = _short(tidy_help(typer.main.get_command(app)))
    order = [n for n in SHORT_HELP if " " not in n]  # the lists in the order a user works
    cmd.commands = {n: cmd.commands[n] for n in sorted(cmd.commands, key=lambda n: order.index(n) if n in order else 99)}
    return cmd


def main() -> None:
    try:
        cmd = command()
    except KeyboardInterrupt:
        sys.stderr.write("interrupted while starting: nothing was done\n")
        raise SystemExit(130) from None
    cmd(prog_name="monobev-data")  # click: Ctrl-C in a command is one line ("Aborted!") or the command's own
