"""Conversion of a native dataset into shards: a deterministic plan of shard tasks
(:mod:`.plan`), each task reading, cropping and writing one shard (:mod:`.tasks`, with the
sample dicts of :mod:`.samples`; the local pool's last shards from parts, :mod:`.parts`),
run on a local pool or Ray (:mod:`.executors`) and committed by the manifest (:mod:`.run`).

The library entry points::

    from monobev_data.pipeline.convert import Options, convert_kitti, convert_sav
    manifest = convert_kitti("/data/kitti", "out/kitti", Options("kitti"), splits=["train", "val"])
"""

from .plan import DEFAULT_SHARD_SIZE, Options
from .run import convert_kitti, convert_sav

__all__ = ["DEFAULT_SHARD_SIZE", "Options", "convert_kitti", "convert_sav"]
