"""monobev-data: KITTI and SAV annotations into one streamable shard format.

Pure parsing and geometry live in ``kitti``, ``sav``, ``targets`` and ``crops``;
``shards`` writes the format and ``convert`` plans and runs the shard tasks.
"""

__version__ = "0.1.0"
