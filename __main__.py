"""``python -m monobev_data``: the ``monobev-data`` command."""

from monobev_data.pipeline.cli import main

main()
