"""Native datasets at the input edge: line parsers that return typed records (:mod:`.kitti`,
:mod:`.sav`, with the number grammar of :mod:`.fields`), image decoding (:mod:`.images`),
crop windows (:mod:`.crops`) and source-tree walking (:mod:`.discover`)."""
