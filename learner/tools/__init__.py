"""The command line (``mmgail``), ``mmgail bench`` and ``mmgail reproduce``."""
