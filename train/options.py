"""A training option, described once: its help, bounds and choices live with its dataclass field.

A field of ``TrainConfig`` or ``ModelConfig`` (``config.py``) declared with :func:`option`
carries what every reader of it needs: the CLI builds each ``train`` command's options from
it (``pipeline/cli/train.py``), a recipe file (``recipes/*.toml``, :func:`load_recipe`) and
``--set key=value`` (:func:`parse_value`) are checked against it, and so is every config
built in Python (:func:`check_bounds` in ``__post_init__``). Adding an option is adding a field.

Nothing here imports torch or NumPy: ``monobev-data train stage1 --help`` reads these.
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as a package (a dependency there)
    try:
        import tomli as tomllib
    except ModuleNotFoundError:
        tomllib = None

RECIPE_DIR = Path(__file__).parent / "recipes"
# A recipe's per-stage tables; stage 0 is `train backbone`.
STAGE_TABLES = {0: "stage0", 1: "stage1", 2: "stage2"}
_WORDS = {int: "an integer", float: "a number", bool: "true or false", str: "text"}


ALL_STAGES = (0, 1, 2)


def option(default=None, help: str = "", *, factory=None, min=None, max=None, choices=None, recipe: bool = False,
           stages: tuple[int, ...] = ALL_STAGES, required: tuple[int, ...] = (), path: str | None = None,
           settable: bool = True, flag: bool = False):
    """A dataclass field that is a training option.

    ``help``: its sentence for ``--help``; ``min``/``max``: inclusive bounds; ``choices``: the
    values allowed; ``recipe``: left None, the run's recipe fills it; ``stages``: the
    ``train`` commands (0 backbone, 1 stage1, 2 stage2) with a flag for it (every other
    reaches it with ``--set``); ``required``: the stages whose command requires it; ``path``:
    "file" or "dir" (the flag takes a path); ``settable``: False for what ``--set`` may not
    change; ``flag``: a bare ``--name`` switch (no ``--no-name``)."""
    meta = {"help": help, "min": min, "max": max, "choices": tuple(choices) if choices else None, "recipe": recipe,
            "stages": stages, "required": required, "path": path, "settable": settable, "flag": flag, "option": True}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def options(cls) -> dict[str, dataclasses.Field]:
    """The option fields of a config class, in declaration order."""
    return {f.name: f for f in dataclasses.fields(cls) if f.metadata.get("option")}


def recipe_keys(cls) -> tuple[str, ...]:
    """The fields a recipe sets: those whose default is the recipe's."""
    return tuple(n for n, f in options(cls).items() if f.metadata["recipe"])


# a class's annotations are strings (``from __future__ import annotations``): evaluated once per class
_hints = functools.cache(typing.get_type_hints)


@functools.cache
def kind(cls, name: str) -> tuple[type, bool, bool]:
    """(base type, None allowed, a list) of field ``name``: ``int | None`` is (int, True, False)."""
    tp = _hints(cls)[name]
    args = typing.get_args(tp)
    optional = type(None) in args
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        tp = next(a for a in args if a is not type(None))
    if typing.get_origin(tp) is list:
        return typing.get_args(tp)[0], optional, True
    return tp, optional, False


def check_bounds(name: str, f: dataclasses.Field, value):
    """Refuse ``value`` outside the field's choices or bounds (None passes: unset)."""
    m = f.metadata
    if value is None or not m.get("option"):
        return
    if m["choices"] is not None and value not in m["choices"]:
        raise ValueError(f"{name} {value!r} is not one of {list(m['choices'])}")
    lo, hi = m["min"], m["max"]
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        allowed = f"{lo}..{hi}" if lo is not None and hi is not None else f">= {lo}" if lo is not None else f"<= {hi}"
        raise ValueError(f"{name} must be {allowed}, got {value}")


def check_fields(config) -> None:
    """:func:`check_bounds` for every option field of a config instance."""
    for name, f in options(type(config)).items():
        check_bounds(name, f, getattr(config, name))


def check_value(cls, name: str, value):
    """``value`` (from a TOML file) as field ``name`` takes it: its type (an int for a float
    field is converted) and bounds; ValueError naming the key and what it takes."""
    base, optional, is_list = kind(cls, name)
    if value is None and optional:
        return None
    items = value if is_list and isinstance(value, list) else [value]
    if is_list and not isinstance(value, list):
        raise ValueError(f"{name} takes a list of {_WORDS.get(base, base.__name__)}, got {value!r}")
    out = []
    for v in items:
        if base is float and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        if not isinstance(v, base) or (base is int and isinstance(v, bool)):
            raise ValueError(f"{name} takes {_WORDS.get(base, base.__name__)}, got {v!r}")
        out.append(v)
    value = out if is_list else out[0]
    check_bounds(name, options(cls)[name], value)
    return value


def parse_value(cls, name: str, text: str):
    """``text`` (from ``--set name=text``) parsed by the field's type, then checked like
    :func:`check_value`. Booleans: true/false, yes/no, on/off, 1/0; ``none``: unset (where
    the field may be None); a list: comma-separated."""
    base, optional, is_list = kind(cls, name)
    if optional and text.strip().lower() in ("none", "null"):
        return None
    parts = [p.strip() for p in text.split(",")] if is_list else [text.strip()]
    values = []
    for p in parts:
        try:
            if base is bool:
                values.append({"true": True, "yes": True, "on": True, "1": True,
                               "false": False, "no": False, "off": False, "0": False}[p.lower()])
            else:
                values.append(base(p) if base in (int, float) else p)
        except (KeyError, ValueError):
            raise ValueError(f"{name} takes {_WORDS.get(base, base.__name__)}, got {p!r}") from None
    return check_value(cls, name, values if is_list else values[0])


def settable(*classes) -> dict[str, type]:
    """What ``--set`` may change: every settable option field of ``classes`` by name, the
    first class that has the name owning it (TrainConfig's backbone and dropout set the model's)."""
    owners: dict[str, type | None] = {}
    for cls in classes:
        for name, f in options(cls).items():
            owners.setdefault(name, cls if f.metadata["settable"] else None)
    return {n: c for n, c in owners.items() if c is not None}


def parse_sets(items: list[str], *classes) -> dict[str, object]:
    """``--set key=value`` items as ``{key: value}``, each parsed by its field's type
    (:func:`parse_value`); ValueError of one line for a malformed item, an unknown key,
    a bad value or a key set twice."""
    owners, out = settable(*classes), {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"{item!r} is not key=value")
        if key not in owners:
            raise ValueError(f"{key!r} is not an option --set can change; one of {', '.join(owners)}")
        if key in out:
            raise ValueError(f"{key} is set twice")
        out[key] = parse_value(owners[key], key, text)
    return out


# --- recipes ---------------------------------------------------------------------------------

@functools.cache  # the packaged folder does not change while a process runs
def recipe_names() -> tuple[str, ...]:
    """The packaged recipes (``recipes/NAME.toml``)."""
    return tuple(sorted(p.stem for p in RECIPE_DIR.glob("*.toml")))


def recipe_path(spec: str) -> Path:
    """The file of ``--recipe NAME|FILE``: a packaged recipe's name, or a path to a .toml file
    (a name with a slash or the suffix). No I/O beyond listing the packaged names."""
    names = list(recipe_names())
    if spec in names:
        return RECIPE_DIR / f"{spec}.toml"
    if spec.endswith(".toml") or "/" in spec or "\\" in spec:
        return Path(spec)
    raise ValueError(f"recipe {spec!r} is not one of {names} (or a .toml file)")


def read_recipe(spec: str, cls) -> dict[int, dict]:
    """``{stage: {field: value}}`` of the recipe ``spec`` for the config class ``cls``.

    The layout: top-level keys hold for every stage, a ``[stage0]`` (``train backbone``),
    ``[stage1]`` or ``[stage2]`` table overrides them for its stage; ``base = "NAME"`` starts
    from a packaged recipe. After that every stage must set every recipe key. Refused with
    one line naming the file, the key and what is allowed: an unknown key, a wrong type, a
    value out of bounds, a key no stage sets."""
    path = recipe_path(spec)
    if tomllib is None:
        raise ValueError(f"reading recipe {path} needs Python 3.11+ or the tomli package (pip install tomli)")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileNotFoundError(f"recipe file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"recipe {path}: not TOML: {e}") from None
    keys = recipe_keys(cls)
    base = doc.pop("base", None)
    if base is not None and base not in recipe_names():
        raise ValueError(f"recipe {path}: base {base!r} is not one of {list(recipe_names())}")
    stages = read_recipe(base, cls) if base is not None else {s: {} for s in STAGE_TABLES}
    tables = {t: doc.pop(t) for t in STAGE_TABLES.values() if isinstance(doc.get(t), dict)}

    def values(table: dict, where: str) -> dict:
        out = {}
        for k, v in table.items():
            if k not in keys:
                raise ValueError(f"recipe {path}: {where}unknown key {k!r}; a recipe sets {', '.join(keys)}"
                                 + ("" if where else f", base and the tables [{'], ['.join(STAGE_TABLES.values())}]"))
            try:
                out[k] = check_value(cls, k, v)
            except ValueError as e:
                raise ValueError(f"recipe {path}: {where}{e}") from None
        return out

    common = values(doc, "")
    for stage, table in STAGE_TABLES.items():
        stages[stage] = {**stages[stage], **common, **values(tables.get(table, {}), f"[{table}] ")}
        missing = [k for k in keys if stages[stage].get(k) is None]
        if missing:
            raise ValueError(f"recipe {path}: [{table}] sets no {', '.join(missing)} (a recipe sets every one of "
                             f"{', '.join(keys)}, at the top level or in [{table}])")
    return stages
