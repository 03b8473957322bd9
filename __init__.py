"""monobev-data: KITTI and SAV annotations into one streamable shard format, synthetic
scenes in both native layouts, and the paper's two-stage model trained from the shards.

The package is this repository's root: ``pipeline/`` (the library and the CLI),
``schemas/`` (the format contract) and ``train/`` (the trainer). See README.md, "Layout".
"""

__version__ = "0.1.0"
