"""The top layer of viscobal: the ``viscobal`` command line and the benchmarks.

This package is glue and the only one allowed to import every layer (``viscobal_env``,
``controllers``, ``agents``, ``eval``, ``train``). Each subcommand lives in its own module of
``viscobal.commands`` and declares its arguments and its run together.
"""
