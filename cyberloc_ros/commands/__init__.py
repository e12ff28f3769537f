"""Subcommands of the ``cyberloc`` CLI: each module has ``add_arguments(parser)`` and ``run(args) -> int``."""
