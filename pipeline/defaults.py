"""Defaults that the command-line help shows, kept apart from the modules that use them.

``monobev-data --help`` (and ``-V``) build every command's options, defaults included;
here these values need none of the libraries their modules import (OpenCV, fsspec,
NumPy). The modules re-export them under the same names.
"""

DEFAULT_SHARD_SIZE = 4096  # ~100-200 MB of 224x224 JPEG crops: the range object stores and readers like
DEFAULT_SPLIT = "train"  # the split of a KITTI conversion without split lists, and of an SAV one
# Larger than any camera frame in use (8K UHD is 33 MP; KITTI 0.47 MP, SAV 2.1 MP): a
# bigger header is a hostile or broken file. 100 MP decodes to 300 MB of BGR.
DEFAULT_MAX_PIXELS = 100_000_000
DEFAULT_PROTOCOL = "devkit"  # KITTI evaluation: the official devkit's semantics
# How long a command may wait on storage without progress (--io-timeout); the storage
# layer, which imports nothing of the package, holds the same value (a test compares them).
DEFAULT_IO_TIMEOUT_S = 10.0
IO_TIMEOUT_HELP = ("Seconds the command may wait on storage without progress (retries of refused connections, "
                   "timeouts, a stalled server), over all its operations, before it fails.")
