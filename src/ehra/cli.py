"""Command-line interface: ``ehra <command> ...``.

Each subcommand lives in its own module, which provides ``configure_parser(parser)``
and ``main(args) -> int``; this file only dispatches. Subcommands map one-to-one onto
library functions.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# name -> (module, one-line help)
COMMANDS = {
    "run": ("ehra.cli_run", "simulate one closed-loop run and write CSV, metrics, config and plots"),
    "reproduce": ("ehra.studies.reproduce", "redo the paper's study: Table 1, figures, claims, HTML report"),
    "tune": ("ehra.cli_tune", "tune a controller's gains: equal-budget CMA-ES, held-out check, gains.toml"),
    "sweep": ("ehra.studies.sweep_cli", "run a grid sweep study (resumable, parallel or on Dask)"),
    "montecarlo": ("ehra.studies.montecarlo_cli", "run a Monte Carlo study over perturbed plants"),
    "export-fmu": ("ehra.interop.fmu_export", "export the high-fidelity plant as an FMI 2.0 co-simulation FMU"),
    "presets": ("ehra.cli_run", "list the rig presets"),
}


def _load(name):
    module_name, _ = COMMANDS[name]
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name == module_name:
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ehra",
        description="Simulate pump-driven electro-hydraulic rotary actuators and benchmark their controllers.",
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"ehra {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        module = _load(name)
        if module is None:
            continue
        p = sub.add_parser(name, help=help_text, description=help_text)
        configure = getattr(module, f"configure_{name.replace('-', '_')}", None) or module.configure_parser
        configure(p)
        p.set_defaults(_entry=getattr(module, f"main_{name.replace('-', '_')}", None) or module.main)
    return parser


def main(argv=None) -> int:
    from ._cache import enable_compilation_cache
    from .errors import EhraError

    enable_compilation_cache()  # a second invocation loads compiled loops from disk

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    try:
        return int(args._entry(args) or 0)
    except EhraError as exc:
        print(f"ehra {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ehra {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
