"""The ``multiflex`` command line.

Each subcommand is a module ``services.cli.<name>`` exposing
``add_arguments(parser: argparse.ArgumentParser) -> None`` and
``run(args: argparse.Namespace) -> int``; :mod:`services.cli.__main__` imports
only the one that is called, so ``multiflex --help`` stays fast.
"""
