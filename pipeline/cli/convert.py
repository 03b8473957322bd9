"""`monobev-data convert kitti|sav`: thin commands over :mod:`monobev_data.pipeline.convert`."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from .. import convert as C
from ..convert.executors import default_workers
from ..sources.kitti import LABELED_CLASSES
from .common import fail, report

app = typer.Typer(help="Convert a native dataset (KITTI, SAV) into monobev shards.", no_args_is_help=True)

ShardSize = Annotated[int, typer.Option(min=1, help="Samples (objects) per shard; frames are never split.")]
Workers = Annotated[Optional[int], typer.Option(min=1, help="Worker processes (default: the CPU count).")]
OnError = Annotated[str, typer.Option(help="fail: stop, exit 1, write no manifest. skip: convert the rest, list rejects in OUT/rejects.jsonl.")]
ImageFormat = Annotated[str, typer.Option(help="Crop encoding: jpg or png.")]
Quality = Annotated[int, typer.Option(min=1, max=100, help="JPEG quality of the crops.")]
Out = Annotated[str, typer.Argument(help="Output folder or URL (s3://bucket/prefix, gs://, file://); created.")]
Resume = Annotated[bool, typer.Option(help="Keep shards already complete and verified (sidecar hash and count); redo the rest.")]
Executor = Annotated[str, typer.Option(help="local: a process pool on this machine. ray: one Ray task per shard.")]
RayAddress = Annotated[Optional[str], typer.Option(help="Ray cluster address (default: RAY_ADDRESS, else a local instance).")]


def _classes(text: Optional[str]):
    names = tuple(c.strip() for c in text.split(",") if c.strip()) if text else None
    bad = [c for c in names or () if c not in LABELED_CLASSES]
    if bad:
        raise typer.BadParameter(f"unknown class {bad[0]!r} (allowed: {', '.join(LABELED_CLASSES)})", param_hint="'--classes'")
    return names


def _run(workers, executor, ray_address, resume) -> dict:
    return {"workers": workers or default_workers(), "executor": executor, "ray_address": ray_address, "resume": resume}


@app.command("kitti")
def kitti_cmd(
    src: Annotated[str, typer.Argument(help="KITTI object root, a path or URL (holds training/ and ImageSets/).")],
    out: Out,
    split: Annotated[Optional[str], typer.Option(help="Comma-separated split names read from SRC/ImageSets/NAME.txt (default: every frame under SRC/training, split 'training').")] = None,
    split_file: Annotated[Optional[list[str]], typer.Option(help="A split list file (one frame id a line); split name = file stem. Repeatable.")] = None,
    classes: Annotated[Optional[str], typer.Option(help="Comma-separated classes to keep (default: every labeled class except DontCare).")] = None,
    shard_size: ShardSize = C.DEFAULT_SHARD_SIZE,
    workers: Workers = None,
    on_error: OnError = "fail",
    image_format: ImageFormat = "jpg",
    quality: Quality = 95,
    resume: Resume = False,
    executor: Executor = "local",
    ray_address: RayAddress = None,
):
    """Convert a KITTI object tree: one 224x224 crop and annotation per labeled object."""
    keep = _classes(classes)
    with fail():
        opts = C.Options("kitti", keep, shard_size, on_error, image_format, quality)
        names = [s.strip() for s in split.split(",") if s.strip()] if split else None
        manifest = C.convert_kitti(src, out, opts, splits=names, split_files=split_file, **_run(workers, executor, ray_address, resume))
    report(out, manifest)


@app.command("sav")
def sav_cmd(
    src: Annotated[str, typer.Argument(help="An SAV annotation file, or a folder searched recursively for *.txt annotation files (path or URL).")],
    out: Out,
    split: Annotated[str, typer.Option(help="Split name of the output shards.")] = "train",
    shard_size: ShardSize = C.DEFAULT_SHARD_SIZE,
    workers: Workers = None,
    on_error: OnError = "fail",
    image_format: ImageFormat = "jpg",
    quality: Quality = 95,
    resume: Resume = False,
    executor: Executor = "local",
    ray_address: RayAddress = None,
):
    """Convert SAV annotations: frontal and bird's-eye 224x224 crops per vehicle line."""
    with fail():
        opts = C.Options("sav", None, shard_size, on_error, image_format, quality)
        manifest = C.convert_sav(src, out, opts, split=split, **_run(workers, executor, ray_address, resume))
    report(out, manifest)
