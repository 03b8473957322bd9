"""monobev-data: KITTI and SAV annotations into one streamable shard format, synthetic
scenes in both native layouts, and the paper's two-stage model trained from the shards.

The package is this repository's root: ``pipeline/`` (the library and the CLI),
``schemas/`` (the format contract) and ``train/`` (the trainer). See README.md, "Layout".
"""

__version__ = "0.2.0"

# Every public name, loaded on first use (PEP 562): importing monobev_data, and the CLI,
# then starts without torch. name -> module under monobev_data.
_LAZY = {
    "open_dataset": "pipeline.format.stream", "register_webdataset_fsspec": "pipeline.format.stream",
    "to_tensors": "pipeline.format.tensors", "collate": "pipeline.format.tensors",
    "normalize_images": "pipeline.format.tensors",
    "read_table": "pipeline.format.tables", "verify": "pipeline.format.verify", "read_version": "pipeline.format.versions",
    "hf_features": "pipeline.format.interop", "sample_of_row": "schemas",
    "denormalize_box": "pipeline.geometry.targets", "normalize_box": "pipeline.geometry.targets",
    "Options": "pipeline.convert.plan", "convert_kitti": "pipeline.convert.run", "convert_sav": "pipeline.convert.run",
    "writer": "pipeline.convert.writer", "DatasetWriter": "pipeline.convert.writer",
    "crop_sample": "pipeline.convert.writer", "crop": "pipeline.convert.writer",
    "InputError": "pipeline.errors",
}
__all__ = ["__version__", *sorted(_LAZY)]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
