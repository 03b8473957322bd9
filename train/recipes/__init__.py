"""The packaged training recipes: TOML files, read by ``train/options.py`` (``--recipe NAME``).

A package only so that setuptools ships the folder as one (its files are package data)."""
