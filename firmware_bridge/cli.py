"""The ``polyslam`` command line: ``polyslam <command> --help`` explains each command.

Exit status, every command: 0 success; 1 it ran but the result failed a check (a replay
mismatch, a stale daemon); 2 a bad input (option value, file, output path), reported as one
line ``polyslam: error: ...`` on standard error; 130 interrupted.  A closed
standard output (``polyslam simulate | head``) ends the command quietly.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from firmware_bridge.cli_args import UsageError, verbosity_options
from slam_core.errors import InputFileError

#: command modules under firmware_bridge.commands, in --help order
COMMAND_MODULES = ("simulate", "replay", "bench", "mock_serial", "mock_world", "run", "status",
                   "stop")

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


class OneLineParser(argparse.ArgumentParser):
    """argparse's usage errors as one line (and exit status 2), like every other error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        command = self.prog.partition(" ")[2]
        where = f"{command}: " if command else ""
        self.exit(EXIT_BAD_INPUT,
                  f"polyslam: error: {where}{message} (see {self.prog} --help)\n")


class _VersionAction(argparse.Action):
    """--version, read from the installed package metadata only when asked."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS,
                 **kwargs) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS,
                         help="print the version and exit", **kwargs)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        from importlib import metadata

        try:
            version = metadata.version("polyslam")
        except metadata.PackageNotFoundError:  # a bare checkout, never installed
            version = "(not installed)"
        print(f"polyslam {version}")
        parser.exit(0)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The command line of every command, or with ``only`` (one of COMMAND_MODULES) of
    that command alone: each command's module is imported to register its options, which
    a robot's ``polyslam run`` does not need before its first step (~5 ms CPU here)."""
    common = verbosity_options()
    parser = OneLineParser(
        prog="polyslam", parents=[common],
        description="Decentralized polynomial-based EKF SLAM for a team of Khepera III robots.",
        epilog="Every command: --json FILE writes JSON (- = standard output); -v/-q before "
               "or after the command; exit status 0 ok, 1 ran but a check failed, 2 bad "
               "input (one line on standard error).  Details: polyslam COMMAND --help.")
    parser.add_argument("--version", action=_VersionAction)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES if only is None else (only,):
        try:
            module = importlib.import_module(f"firmware_bridge.commands.{name}")
        except ModuleNotFoundError as err:
            if err.name != f"firmware_bridge.commands.{name}":
                raise
            continue
        module.register(_SubParsers(sub, common))
    return parser


class _SubParsers:
    """The sub-parser factory handed to each command's ``register``: adds -v/-q."""

    def __init__(self, sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
        self._sub, self._common = sub, common

    def add_parser(self, name: str, **kwargs) -> argparse.ArgumentParser:
        kwargs["parents"] = [*kwargs.get("parents", []), self._common]
        return self._sub.add_parser(name, **kwargs)


def log_level(args: argparse.Namespace) -> int:
    if getattr(args, "quiet", False):
        return logging.WARNING
    return (logging.WARNING, logging.INFO, logging.DEBUG)[min(getattr(args, "verbose", 0), 2)]


def _quiet_broken_pipe() -> int:
    # Whatever is still buffered for the closed pipe would fail again at exit.
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return 141  # as if killed by SIGPIPE, the shell's convention (128 + 13)


def named_command(argv: list[str]) -> str | None:
    """The module of the command the line names (its first word that is not an option),
    or None: no command, help asked before it, or a word that is not a command (the whole
    command line then answers, listing them)."""
    for word in argv:
        if word in ("-h", "--help"):
            return None
        if not word.startswith("-"):
            module = word.replace("-", "_")
            return module if module in COMMAND_MODULES else None
    return None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser(named_command(sys.argv[1:] if argv is None else argv))
    try:
        args = parser.parse_args(argv)
    except BrokenPipeError:  # polyslam --help | head -1
        return _quiet_broken_pipe()
    args.verbose = getattr(args, "verbose", 0)
    args.quiet = getattr(args, "quiet", False)
    logging.basicConfig(level=log_level(args),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        code = int(args.handler(args) or 0)
        sys.stdout.flush()
        return code
    except (InputFileError, UsageError) as err:
        print(f"polyslam: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except BrokenPipeError:
        return _quiet_broken_pipe()
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
