"""The ``tpq`` command line: one sub-command per module, each exposing ``register(subparsers)``.

A sub-command module adds its parser with ``set_defaults(func=...)``; ``func(args) -> int`` is the
exit code. Bad values are reported by argparse-style errors naming the value (exit 2).
"""

from __future__ import annotations

import argparse
import os
import sys
from importlib import import_module

# One BLAS thread per process unless the caller sets otherwise. tpq runs in parallel by
# processes (``--jobs``, the service's compute workers), and BLAS threads on top oversubscribe the
# cores: with two experiment workers on two cores, OpenBLAS's second threads spun at ~50 % each.
# A product's rounding may also depend on the thread count, which "same seed, same CSV" must not.
# Set before anything imports numpy; spawned workers inherit the environment.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# each module defines register(subparsers); keep this list sorted
_COMMAND_MODULES = (
    "app.commands.bench",
    "app.commands.calibrate",
    "app.commands.domains",
    "app.commands.experiment",
    "app.commands.policy",
    "app.commands.run",
    "app.commands.secrets",
    "app.commands.serve",
    "app.commands.study",
    "app.commands.worker",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tpq", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in _COMMAND_MODULES:
        import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from app.commands._args import CommandFailed

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ValueError as exc:  # bad values found after parsing: name them, exit 2 like argparse
        parser.exit(2, f"tpq {args.command}: error: {exc}\n")
    except CommandFailed as exc:  # the work itself failed (not the arguments): exit 1
        parser.exit(1, f"tpq {args.command}: error: {exc}\n")



if __name__ == "__main__":
    sys.exit(main())
