"""The library and the command line, one concern per subpackage; layers import downwards only.

* ``storage`` - where bytes live (local or fsspec URLs), atomic writes, hashing, JSON documents
* ``sources`` - KITTI and SAV parsers, image decoding, crop windows, source-tree walking
* ``geometry`` - Eq. 1 targets, front/top boxes, angles and flips, devkit box overlaps
* ``format`` - the shard format: layout and manifest, writer, streaming reader, tables, verify
* ``convert`` - plan, shard tasks, sample dicts, local and Ray executors, the committed run
* ``eval`` - KITTI devkit AP/AOS and the paper's top-view metrics (pure)
* ``synth`` - synthetic scenes, rendering, native-layout writers
* ``viz`` - pictures: boxes, bird's-eye maps, histograms, loss curves
* ``cli`` - the Typer app on top; the only part of ``pipeline`` that imports ``train``
"""
