"""The shard format, which is the product's API: the folder layout and manifest
(:mod:`.manifest`), the writer (:mod:`.shards`), the streaming reader (:mod:`.stream`),
the tables (:mod:`.tables`) and the checker (:mod:`.verify`). The contract itself is
``schemas/README.md``."""
