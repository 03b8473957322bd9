"""`monobev-data convert kitti|sav`: thin commands over :mod:`monobev_data.pipeline.convert`."""

from __future__ import annotations

from typing import Annotated, Optional

import typer

from ..defaults import DEFAULT_IO_TIMEOUT_S, DEFAULT_MAX_PIXELS, DEFAULT_SHARD_SIZE, DEFAULT_SPLIT
from .common import (IoTimeout, Quiet, Workers, choices, default_workers, fail, lazy, new_app, report,
                     terminate_as_interrupt)

C = lazy("..convert", __package__)
R = lazy("..convert.run", __package__)
images = lazy("..sources.images", __package__)
kitti = lazy("..sources.kitti", __package__)

app = new_app("Convert a native dataset (KITTI, SAV) into monobev shards.")


OnErrorChoice = choices("OnErrorChoice", "fail", "skip")
ImageFormatChoice = choices("ImageFormatChoice", "jpg", "png")
ExecutorChoice = choices("ExecutorChoice", "local", "ray")


ShardSize = Annotated[int, typer.Option(min=1, help="Samples (objects) per shard; frames are never split.")]
OnError = Annotated[OnErrorChoice, typer.Option(help="fail: stop at the first bad input, exit 1, commit nothing. skip: convert the rest, list each reject in OUT/rejects/.")]
ImageFormat = Annotated[ImageFormatChoice, typer.Option(help="Encoding of the 224x224 crops.")]
Quality = Annotated[int, typer.Option(min=1, max=100, help="JPEG quality of the crops.")]
Out = Annotated[str, typer.Argument(help="Output folder or URL (s3://bucket/prefix, gs://, file://); created.")]
Resume = Annotated[bool, typer.Option(help="Keep the shards a failed or killed run finished (fingerprint of frames, inputs and options; hashes); redo the rest.")]
Executor = Annotated[ExecutorChoice, typer.Option(help="local: a process pool on this machine. ray: one Ray task per shard.")]
RayAddress = Annotated[Optional[str], typer.Option(help="Ray cluster address (default: RAY_ADDRESS, else a local instance).")]
RayForwardCredentials = Annotated[bool, typer.Option(
    "--ray-forward-credentials",
    help="With --executor ray: also copy this process's AWS credentials (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY, "
         "AWS_SESSION_TOKEN) into the Ray job's runtime_env, where the cluster keeps them with the job's metadata and "
         "shows them to whoever can list its jobs (dashboard, job API). Default: only endpoint, region and timeouts "
         "travel; each node uses its own credentials (instance role, profile, its environment).")]
BreakLock = Annotated[bool, typer.Option(help="Object stores: take OUT's lock even if another run's lock file is there (that run was killed).")]
MaxPixels = Annotated[int, typer.Option(min=1, help="Refuse source frames larger than this (width x height, read from the header before decoding).")]
Append = Annotated[bool, typer.Option(help="Add SRC's frames to OUT's dataset as a new version (the committed files stay untouched) instead of replacing its shard list.")]
OnDuplicateChoice = choices("OnDuplicateChoice", "fail", "skip")
OnDuplicate = Annotated[OnDuplicateChoice, typer.Option(help="--append and a key OUT has committed already: fail (one line naming it and its version) or skip those frames.")]
RetryOnConflict = Annotated[bool, typer.Option(help="Another writer holds OUT, or commits first: wait for it, then commit on top of its version.")]


def _classes(text: Optional[str]):
    names = tuple(c.strip() for c in text.split(",") if c.strip()) if text else None
    bad = [c for c in names or () if c not in kitti.LABELED_CLASSES]
    if bad:
        raise typer.BadParameter(f"unknown class {bad[0]!r} (allowed: {', '.join(kitti.LABELED_CLASSES)})", param_hint="'--classes'")
    return names


def _convert(fn, src, out, opts: dict, run: dict, io_timeout) -> None:
    with fail(), terminate_as_interrupt():
        try:
            rep = fn(src, out, C.Options(**opts), **run, io_timeout=io_timeout)
        except R.Interrupted as e:
            typer.echo(str(e), err=True)
            raise typer.Exit(130) from None
    report(out, rep, resume=run["resume"])


def worker_setup() -> None:
    images.worker_setup()


def _run(workers, executor, ray_address, resume, break_lock, quiet_flag, append, on_duplicate, retry,
         forward_credentials=False) -> dict:
    if forward_credentials and executor.value != "ray":
        raise typer.BadParameter("only with --executor ray", param_hint="'--ray-forward-credentials'")
    workers = workers or default_workers()
    if workers == 1 and executor.value == "local":
        worker_setup()  # this process converts every frame itself: set it up as a pool worker is
    return {"workers": workers, "executor": executor.value, "ray_address": ray_address,
            "ray_forward_credentials": forward_credentials, "resume": resume,
            "break_lock": break_lock, "progress": not quiet_flag, "append": append, "on_duplicate": on_duplicate.value,
            "retry_on_conflict": retry}


@app.command("kitti")
def kitti_cmd(
    src: Annotated[str, typer.Argument(help="KITTI object root, a path or URL (holds training/ and ImageSets/).")],
    out: Out,
    split: Annotated[Optional[str], typer.Option(help="Comma-separated split names read from SRC/ImageSets/NAME.txt (default: every frame under SRC/training, split 'train').")] = None,
    split_file: Annotated[Optional[list[str]], typer.Option(help="A split list file (one frame id a line); split name = file stem. Repeatable.")] = None,
    classes: Annotated[Optional[str], typer.Option(help="Comma-separated classes to keep (default: every labeled class except DontCare).")] = None,
    shard_size: ShardSize = DEFAULT_SHARD_SIZE,
    workers: Workers = None,
    on_error: OnError = OnErrorChoice.fail,
    image_format: ImageFormat = ImageFormatChoice.jpg,
    quality: Quality = 95,
    resume: Resume = False,
    executor: Executor = ExecutorChoice.local,
    ray_address: RayAddress = None,
    ray_forward_credentials: RayForwardCredentials = False,
    break_lock: BreakLock = False,
    io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S,
    max_pixels: MaxPixels = DEFAULT_MAX_PIXELS,
    append: Append = False,
    on_duplicate: OnDuplicate = OnDuplicateChoice.fail,
    retry_on_conflict: RetryOnConflict = False,
    quiet_flag: Quiet = False,
):
    """Convert a KITTI object tree: one 224x224 crop and annotation per labeled object."""
    keep = _classes(classes)
    names = [s.strip() for s in split.split(",") if s.strip()] if split else None
    _convert(lambda s, o, opts, **kw: C.convert_kitti(s, o, opts, splits=names, split_files=split_file, **kw), src, out,
             dict(dataset="kitti", classes=keep, shard_size=shard_size, on_error=on_error.value,
                  image_format=image_format.value, quality=quality, max_pixels=max_pixels),
             _run(workers, executor, ray_address, resume, break_lock, quiet_flag, append, on_duplicate, retry_on_conflict,
                  ray_forward_credentials),
             io_timeout)


@app.command("sav")
def sav_cmd(
    src: Annotated[str, typer.Argument(help="An SAV annotation file, or a folder searched recursively for *.txt annotation files (path or URL).")],
    out: Out,
    split: Annotated[str, typer.Option(help="Split name of the output shards.")] = DEFAULT_SPLIT,
    shard_size: ShardSize = DEFAULT_SHARD_SIZE,
    workers: Workers = None,
    on_error: OnError = OnErrorChoice.fail,
    image_format: ImageFormat = ImageFormatChoice.jpg,
    quality: Quality = 95,
    resume: Resume = False,
    executor: Executor = ExecutorChoice.local,
    ray_address: RayAddress = None,
    ray_forward_credentials: RayForwardCredentials = False,
    break_lock: BreakLock = False,
    io_timeout: IoTimeout = DEFAULT_IO_TIMEOUT_S,
    max_pixels: MaxPixels = DEFAULT_MAX_PIXELS,
    append: Append = False,
    on_duplicate: OnDuplicate = OnDuplicateChoice.fail,
    retry_on_conflict: RetryOnConflict = False,
    quiet_flag: Quiet = False,
):
    """Convert SAV annotations: frontal and bird's-eye 224x224 crops per vehicle line."""
    _convert(lambda s, o, opts, **kw: C.convert_sav(s, o, opts, split=split, **kw), src, out,
             dict(dataset="sav", shard_size=shard_size, on_error=on_error.value, image_format=image_format.value,
                  quality=quality, max_pixels=max_pixels),
             _run(workers, executor, ray_address, resume, break_lock, quiet_flag, append, on_duplicate, retry_on_conflict,
                  ray_forward_credentials),
             io_timeout)
