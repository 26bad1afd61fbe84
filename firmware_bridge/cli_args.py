"""Options and outputs shared by the ``polyslam`` sub-commands: the argparse value types,
the output checks (``--json FILE`` with ``-`` = standard output, ``--out DIR``), the
progress-bar switch and :class:`UsageError` (one line on stderr, exit status 2).

Outputs are checked when the options are parsed, before any work starts, so a two-minute
Monte Carlo never ends in "cannot write".  Nothing here imports more than the standard
library (``polyslam run`` starts on a small onboard CPU).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path
from typing import Any, TextIO

from slam_core.errors import PolyslamError

#: ``--json -``: write to standard output
STDOUT = "-"


class UsageError(PolyslamError, ValueError):
    """A bad option value or an output that cannot be written: one line, exit status 2."""


# ------------------------------------------------------------------ value types
def _number(text: str, kind: type) -> Any:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected {'an integer' if kind is int else 'a number'}, got {text!r}") from None
    if kind is float and value != value:  # NaN passes every comparison below
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return value


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0 (seeds, counts that may be zero)."""
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = _number(text, float)
    if not 0.0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    value = _number(text, float)
    if not 0.0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return value


def probability(text: str) -> float:
    """argparse type: a number in [0, 1]."""
    value = _number(text, float)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"probability must be in [0, 1], got {text}")
    return value


def clock_file(text: str) -> Path:
    """argparse type of ``--sim-clock FILE`` (made by the emulator): a new file, or an old
    clock file, in an existing directory."""
    from mock_hw.clock import ClockFileError, SharedClock

    path = Path(text)
    if path.exists() or path.is_symlink():
        try:
            SharedClock.open(path).close()
        except ClockFileError:
            raise argparse.ArgumentTypeError(f"{text!r} exists and is not a clock file "
                                             "(refusing to replace it)") from None
    if not path.absolute().parent.is_dir():
        raise argparse.ArgumentTypeError(f"directory {str(path.absolute().parent)!r} "
                                         "does not exist")
    return path


# ------------------------------------------------------------------ outputs
def _nearest_existing(path: Path) -> Path:
    probe = path.absolute()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    return probe


def _check_creatable(path: Path, what: str) -> None:
    """``path`` can be created: its nearest existing ancestor is a writable directory."""
    anchor = _nearest_existing(path.parent)
    if not anchor.is_dir():
        raise argparse.ArgumentTypeError(f"cannot create {what} {str(path)!r}: {anchor} is not "
                                         "a directory")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"cannot create {what} {str(path)!r}: {anchor} is not "
                                         "writable")


def json_output(text: str) -> str | Path:
    """argparse type of ``--json FILE``: ``-`` (standard output) or a writable file path."""
    if text == STDOUT:
        return STDOUT
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory; give a file name "
                                         "(or - for standard output)")
    if path.exists():
        if not os.access(path, os.W_OK):
            raise argparse.ArgumentTypeError(f"{text!r} is not writable")
    else:
        _check_creatable(path, "file")
    return path


def output_dir(text: str) -> Path:
    """argparse type of ``--out DIR``: an existing writable directory or one that can be made."""
    path = Path(text)
    if path.exists():
        if not path.is_dir():
            raise argparse.ArgumentTypeError(f"{text!r} exists and is not a directory")
        if not os.access(path, os.W_OK | os.X_OK):
            raise argparse.ArgumentTypeError(f"directory {text!r} is not writable")
    else:
        _check_creatable(path / "x", "directory")
    return path


def make_output_dir(path: Path) -> Path:
    """Create ``--out DIR`` (and its parents); UsageError when that fails."""
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"cannot create directory {path}: {err.strerror or err}") from None
    return path


def write_json(dest: str | Path, document: Any, indent: int = 2) -> None:
    """Write ``document`` to ``--json`` ``dest`` (``-``: standard output) atomically, and
    say so on the report stream; UsageError when the file cannot be written."""
    text = json.dumps(document, indent=indent) + "\n"
    if dest == STDOUT:
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    path = Path(dest)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except OSError as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise UsageError(f"cannot write {path}: {err.strerror or err}") from None
    print(f"wrote {path}", file=report_stream(dest))


def report_stream(json_dest: str | Path | None) -> TextIO:
    """Where tables and "wrote ..." lines go: standard error when the JSON goes to
    standard output (so ``--json - | jq`` reads JSON only), else standard output."""
    return sys.stderr if json_dest == STDOUT else sys.stdout


def add_json_option(parser: argparse.ArgumentParser | argparse._ArgumentGroup,
                    what: str = "the summary", file_optional: bool = False) -> None:
    """``--json FILE``: the one JSON-output option of every command.  ``file_optional``:
    a bare ``--json`` means ``-`` (``polyslam status --json``, as it always worked)."""
    extra: dict[str, Any] = {"nargs": "?", "const": STDOUT} if file_optional else {}
    where = ("- or no FILE = standard output, instead of the summary" if file_optional
             else "- = standard output; the table then goes to standard error")
    parser.add_argument("--json", metavar="FILE", type=json_output, default=None, **extra,
                        help=f"write {what} as JSON to FILE ({where})")


def format_count(value: float) -> str:
    """A count averaged over runs, as a count: ``1``, ``0.5`` (not ``1.0``)."""
    return f"{value:.0f}" if float(value).is_integer() else f"{value:.2f}"


# ------------------------------------------------------------------ live view
def rerun_target(text: str) -> str:
    """argparse type of ``--rerun``: ``spawn`` (a local viewer), a ``rerun+http://`` URL of
    a viewer elsewhere, or a writable ``FILE.rrd``."""
    if text == "spawn" or text.startswith(("rerun+http://", "rerun+https://", "rerun://")):
        return text
    if not text.endswith(".rrd"):
        raise argparse.ArgumentTypeError(f"expected FILE.rrd, a rerun+http:// URL or nothing "
                                         f"(spawn a viewer), got {text!r}")
    if Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory; give a FILE.rrd")
    return str(json_output(text))  # missing parent directories are made (as for --json)


def add_rerun_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rerun", nargs="?", const="spawn", default=None, type=rerun_target,
                        metavar="FILE.rrd|URL",
                        help="live view in Rerun (needs pip install 'polyslam[view]'): no "
                             "value spawns a viewer, rerun+http://HOST:9876/proxy streams to "
                             "one elsewhere, FILE.rrd records for `rerun FILE.rrd`")


# ------------------------------------------------------------------ verbosity, progress
def verbosity_options() -> argparse.ArgumentParser:
    """-v / -q, accepted before and after the sub-command (``polyslam run -v ...``)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                        help="more log output (-v info, -vv debug)")
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="warnings and errors only")
    return common



def add_progress_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                        help="progress bar on standard error (default: only when it is a "
                             "terminal)")


def progress_enabled(args: argparse.Namespace) -> bool:
    """--progress / --no-progress, else whether standard error is a terminal."""
    choice = getattr(args, "progress", None)
    if choice is not None:
        return bool(choice)
    return sys.stderr.isatty()


__all__ = ["STDOUT", "UsageError", "add_json_option", "add_progress_option",
           "add_rerun_option", "format_count", "json_output", "rerun_target",
           "make_output_dir", "non_negative_float", "non_negative_int", "output_dir",
           "positive_float", "positive_int", "probability", "progress_enabled",
           "report_stream", "verbosity_options", "write_json"]
