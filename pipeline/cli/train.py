"""``monobev-data train backbone|stage1|stage2`` and ``monobev-data predict``: thin wrappers over
``monobev_data.train.trainer.train`` and ``monobev_data.train.predict.predict``.

The train commands' options are not written here: each is a field of ``TrainConfig`` or
``ModelConfig`` (``train/config.py``), whose help text, bounds, choices and stages build the
flag (:func:`param`). Options left unset whose default is the recipe's take the value of
``--recipe`` (``train/recipes/*.toml``, or a file); ``--set key=value`` changes any field,
those without a flag too. The trainer is imported inside each command (torch loads only when
a command trains)."""

from __future__ import annotations

import dataclasses
import functools
import inspect
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from monobev_data.train.config import POSITION_HELP, POSITIONS, ModelConfig, TrainConfig
from monobev_data.train.options import kind, options, parse_sets, read_recipe, recipe_names

from ..defaults import DEFAULT_IO_TIMEOUT_S
from .common import IoTimeout, Quiet, choices, default_loader_workers, fail, new_app

app = new_app("Train the paper's model on shards (backbone: BR-1 pretraining; stage 1: top boxes; stage 2: 3D targets).",
              add_completion=False)  # a group of the top-level app (`DEFERRED` there), not a command of its own

STAGES = {0: ("backbone", "Pretrain BR-1 end to end on the crops (alpha, dimensions, class); writes RUN_DIR/backbone.pt."),
          1: ("stage1", "Stage 1: BR-1 frozen; BR-2 and BR-3 learn the top-view box."),
          2: ("stage2", "Stage 2: BR-1..BR-3 frozen (from --init); BR-4 learns the 8 targets. BR-1 and the image "
                        "size come from --init.")}
# A field whose flag's default the command works out when it runs, not the dataclass's.
LATE_DEFAULTS = {"workers": default_loader_workers}
# ModelConfig's fields that TrainConfig does not shadow (its backbone and dropout set the model's).
MODEL_FIELDS = tuple(n for n in options(ModelConfig) if n not in options(TrainConfig))


def _shown(v) -> str:
    return ("on" if v else "off") if isinstance(v, bool) else str(v)


@functools.cache
def _packaged(recipe: str) -> dict[int, dict]:
    return read_recipe(recipe, TrainConfig)


def _recipe_defaults(name: str, stage: int) -> str:
    """`` Default: the recipe's (learn: 60; paper: 400).`` for a recipe field's help."""
    values = "; ".join(f"{r}: {_shown(_packaged(r)[stage][name])}" for r in recipe_names())
    return f" Default: the recipe's ({values})."


def _check_recipe(value: str) -> str:
    """--recipe read at once: a bad name or file is a usage error naming the file and key."""
    try:
        read_recipe(value, TrainConfig)
    except (ValueError, OSError) as e:
        raise typer.BadParameter(str(e)) from None
    return value


def _check_sets(items: list[str] | None) -> list[str] | None:
    try:
        parse_sets(items or [], TrainConfig, ModelConfig)
    except ValueError as e:
        raise typer.BadParameter(str(e)) from None
    return items


def param(cls, name: str, stage: int | None = None) -> inspect.Parameter:
    """The Typer option of field ``name`` of ``cls`` for the ``train`` command of ``stage``
    (None: another command's option of the same meaning): its type, bounds, choices, help and
    default from the field."""
    f = options(cls)[name]
    m = f.metadata
    base, _, is_list = kind(cls, name)
    if m["choices"]:
        base = choices(f"{name}_choice", *m["choices"])
    elif m["path"]:
        base = Path
    late = is_list or name in LATE_DEFAULTS  # the dataclass's list, or a value the command works out
    default = None if late or f.default is dataclasses.MISSING else f.default
    help_text = m["help"]
    if m["recipe"] and stage is not None:
        help_text += _recipe_defaults(name, stage)
    kw = {"help": help_text}
    kw.update({k: m[k] for k in ("min", "max") if m[k] is not None})
    if m["path"] == "dir":
        kw["file_okay"] = False
    if name == "recipe":
        kw.update(metavar="NAME|FILE", callback=_check_recipe)
    decls = (f"--{name.replace('_', '-')}",) if m["flag"] else ()
    tp = list[base] if is_list else base
    if default is None:
        tp = Optional[tp]
    elif isinstance(base, type) and issubclass(base, Enum):
        default = base(default)
    required = stage in m["required"]
    return inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, annotation=Annotated[tp, typer.Option(*decls, **kw)],
                             default=inspect.Parameter.empty if required else default)


HEAD = ("data", "out", "recipe")  # what every command line names first
SET_HELP = ("Set any field of TrainConfig or ModelConfig (train/config.py), those without a flag too, "
            "e.g. --set lr_gamma=0.5 --set top_hidden=512 (repeatable; a flag given too is refused).")


def command_params(stage: int) -> list[inspect.Parameter]:
    """The options of the ``train`` command of ``stage``: --data, --out, --recipe, then the
    fields' order (TrainConfig's, ModelConfig's), then --set and -q."""
    fields = [(TrainConfig, n) for n in HEAD]
    fields += [(TrainConfig, n) for n, f in options(TrainConfig).items() if stage in f.metadata["stages"] and n not in HEAD]
    fields += [(ModelConfig, n) for n in MODEL_FIELDS if stage in options(ModelConfig)[n].metadata["stages"]]
    extra = [inspect.Parameter("set_", inspect.Parameter.KEYWORD_ONLY, default=None, annotation=Annotated[
                 Optional[list[str]], typer.Option("--set", metavar="KEY=VALUE", callback=_check_sets, help=SET_HELP)]),
             inspect.Parameter("quiet_", inspect.Parameter.KEYWORD_ONLY, default=False, annotation=Quiet)]
    return [param(cls, n, stage) for cls, n in fields] + extra


def _run(stage: int, ctx: typer.Context, options_: dict) -> None:
    """Train with a command's options: paths as strings, choices as their values, ``--set``
    over the defaults, the model's fields into ModelConfig, the rest into TrainConfig."""
    from monobev_data.train import distributed, trainer

    kw = {k: (v.value if isinstance(v, Enum) else str(v) if isinstance(v, Path) else v) for k, v in options_.items()}
    q = kw.pop("quiet_")
    sets = parse_sets(kw.pop("set_") or [], TrainConfig, ModelConfig)
    for k in sets:
        source = ctx.get_parameter_source(k) if k in kw else None
        if source is not None and source.name in ("COMMANDLINE", "ENVIRONMENT"):
            raise typer.BadParameter(f"{k} is given twice: --{k.replace('_', '-')} and --set {k}=...",
                                     param_hint="'--set'")
    kw.update(sets)
    for k, v in kw.items():
        if v is None and k in LATE_DEFAULTS:
            kw[k] = LATE_DEFAULTS[k]()
        elif v is None and k in options(TrainConfig) and kind(TrainConfig, k)[2]:
            kw[k] = []
    model = {k: kw.pop(k) for k in MODEL_FIELDS if k in kw}
    with fail():
        cfg = trainer.TrainConfig(stage=stage, model=ModelConfig(**model), **{"progress": not q, **kw})
        try:
            trainer.train(cfg)
        finally:
            distributed.shutdown()


def _command(stage: int):
    name, doc = STAGES[stage]

    def command(ctx: typer.Context, **kw):
        _run(stage, ctx, kw)

    command.__name__, command.__doc__ = name, doc
    ctx = inspect.Parameter("ctx", inspect.Parameter.POSITIONAL_OR_KEYWORD, annotation=typer.Context)
    command.__signature__ = inspect.Signature([ctx, *command_params(stage)])
    return command


for _stage, (_name, _) in STAGES.items():
    app.command(_name)(_command(_stage))


BatchSize = param(TrainConfig, "batch_size").annotation
Workers = param(TrainConfig, "workers").annotation
Split = param(TrainConfig, "split").annotation
PositionChoice = choices("PositionChoice", *POSITIONS)


def predict_cmd(checkpoint: Annotated[Path, typer.Option("--checkpoint", help="A stage-1 or stage-2 checkpoint (last.pt/best.pt).")],
                data: Annotated[list[str], typer.Option("--data", help="Shard dataset URL to predict on (repeatable).")],
                out: Annotated[Path, typer.Option("--out", file_okay=False, help="Writes predictions.parquet (and kitti/<frame>.txt).")],
                batch_size: BatchSize = 64, workers: Workers = None, split: Split = None,
                version: Annotated[Optional[int], typer.Option("--version", min=0, help="Dataset version to read (default: the current one).")] = None,
                position: Annotated[Optional[PositionChoice], typer.Option(help=POSITION_HELP + " Default: the checkpoint's.")] = None,
                io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S, quiet_: Quiet = False):
    """Predict top boxes (and, for stage-2 checkpoints, 3D boxes) for every object in the shards."""
    from monobev_data.train.predict import predict
    from monobev_data.train.provenance import describe

    with fail():
        summary = predict(checkpoint, data, out, batch_size=batch_size, split=split, version=version,
                          position=position.value if position else None,
                          workers=default_loader_workers() if workers is None else workers, io_timeout=io_timeout,
                          progress=not quiet_)
    for line in describe(summary["datasets"]):
        typer.echo(line)
    typer.echo(f"{summary['objects']} objects in {summary['frames']} frames -> {out}")


predict_app = new_app("Predict with a checkpoint.", add_completion=False)  # one command: Typer makes it the command itself
predict_app.command("predict")(predict_cmd)
