"""monobev-data: KITTI and SAV annotations into one streamable shard format, synthetic
scenes in both native layouts, and the paper's two-stage model trained from the shards.

The package is this repository's root: ``pipeline/`` (the library and the CLI),
``schemas/`` (the format contract) and ``train/`` (the trainer). See README.md, "Layout".
"""

__version__ = "0.2.0"

# The reader's public names, loaded on first use (PEP 562): importing monobev_data, and the
# CLI, then starts without torch.
_LAZY = {"open_dataset": "pipeline.format.stream", "to_tensors": "pipeline.format.tensors",
         "collate": "pipeline.format.tensors", "normalize_images": "pipeline.format.tensors"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
