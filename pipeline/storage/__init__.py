"""Where bytes live: :mod:`.store` (a folder or an fsspec URL, with retries) and
:mod:`.files` (atomic writes, hashing, canonical and versioned JSON)."""
