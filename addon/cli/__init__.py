"""The command line (``python -m pbvr``, ``blender -c pbvr``): ``common`` (errors, progress, checks,
scene options) at the bottom, the subcommands above it (``render``, ``cycles``, ``distributed``,
``partitioned``; ``main`` parses and dispatches)."""
