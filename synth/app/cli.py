"""The ``basecal`` command line: the application layer above every library module.

Layers: ``cameras <- pipeline <- synth <- synth.diagnosis <- synth.app``.
Each command is a module of its own here (``*_cmd.py``, ``demo.py``) with an
``add_*_parser(subparsers)`` function; this module only assembles them.
Heavy third-party libraries (pyrender, torch, matplotlib, dask) are imported
inside the functions that need them, so ``basecal run`` starts fast.

Every command exits 0 on success and non-zero with a one-line reason on
failure (``basecal: error: ...`` on stderr); no traceback reaches the user
unless ``BASECAL_DEBUG=1`` is set.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import sys

import importlib

from synth.app.common import DEMO_DATASET, CLIError
from synth.app.runtime import retain_freed_memory

__all__ = ["main", "build_parser", "DEMO_DATASET", "CLIError", "COMMANDS"]

#: The sub-commands, in the order ``basecal --help`` lists them: ``(name, module, parser function)``.
#: A command's module (and what it imports) is loaded only when the command is built: ``basecal run``
#: does not import the replanner, the diagnosis or the exporters (0.15 s of its start-up).
COMMANDS = (("generate", "synth.app.generate_cmd", "add_generate_parser"),
            ("run", "synth.app.run_cmd", "add_run_parser"),
            ("replan", "synth.app.replan_cmd", "add_replan_parser"),
            ("report", "synth.app.report_cmd", "add_report_parser"),
            ("demo", "synth.app.demo", "add_demo_parser"),
            ("import", "synth.app.import_cmd", "add_import_parser"),
            ("validate", "synth.app.validate_cmd", "add_validate_parser"),
            ("export", "synth.app.export_cmd", "add_export_parser"),
            ("diagnose", "synth.app.diagnose_cmd", "add_diagnose_parser"),
            ("diagnose-suite", "synth.app.diagnose_cmd", "add_suite_parser"),
            ("dotgrid", "synth.app.dotgrid_cmd", "add_dotgrid_parser"))


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``basecal: error: run: ...``), exit status 2."""

    def error(self, message: str):
        cmd = self.prog.split(" ", 1)[1] + ": " if " " in self.prog else ""
        self.exit(2, f"basecal: error: {cmd}{message} (see {self.prog} --help)\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of ``basecal``: every command, or ``command``'s alone (one of :data:`COMMANDS`)."""
    p = _Parser(prog="basecal", description="Calibrate a manipulator's base displacement T_planned_actual.")
    sub = p.add_subparsers(dest="command", required=True)
    for name, module, function in COMMANDS:
        if command is None or name == command:
            getattr(importlib.import_module(module), function)(sub)
    return p


def _command_of(argv: list[str]) -> str | None:
    """The command a command line names (its first word, when it is one of :data:`COMMANDS`), else None:
    ``basecal --help``, a mistyped command and the like get the parser of every command."""
    first = argv[0] if argv else None
    return first if first in {name for name, _, _ in COMMANDS} else None


#: Exceptions whose message is written for the user (the rest are internal and say so).
_USER_ERRORS = (ValueError, OSError, RuntimeError, LookupError)


def user_message(exc: BaseException) -> str:
    """One line for the user: the exception's first line, object reprs (``<... at 0x...>``) removed;
    an exception of an unexpected type is named as an internal error to report."""
    text = re.sub(r"<[^<>]* at 0x[0-9a-fA-F]+>", "<object>", str(exc)).strip()
    line = text.splitlines()[0] if text else type(exc).__name__
    if not isinstance(exc, _USER_ERRORS):
        line = (f"internal error ({type(exc).__name__}: {line}); please report it with the command line "
                "(BASECAL_DEBUG=1 shows the traceback)")
    return line


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``basecal`` console script."""
    retain_freed_memory()  # freed image buffers stay for the next image (synth.app.runtime)
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command_of(argv))
    args = parser.parse_args(argv)
    try:
        rc = int(args.func(args) or 0)
        sys.stdout.flush()  # a closed pipe shows here, not at exit
        return rc
    except BrokenPipeError:
        return _stdout_closed()
    except KeyboardInterrupt:
        print("basecal: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # one line for the user; BASECAL_DEBUG=1 shows the traceback
        if os.environ.get("BASECAL_DEBUG"):
            raise
        msg = user_message(exc)
        print(f"basecal: error: {msg}", file=sys.stderr)
        if getattr(args, "json", False):  # scripts get an object on stdout too
            try:
                print(json.dumps({"ok": False, "error": msg}))
                sys.stdout.flush()
            except BrokenPipeError:
                _stdout_closed()
        return 2


#: Exit status when the reader of stdout went away (``basecal run --json | head -c 5``): 128 + SIGPIPE,
#: what a shell reports for a command that a closed pipe stopped.
EXIT_BROKEN_PIPE = 141


def _stdout_closed() -> int:
    """The reader closed stdout: nothing more is printed, and Python's flush at exit must not
    complain either, so stdout is pointed at devnull (the recipe of Python's ``signal`` docs)."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError, io.UnsupportedOperation):  # stdout is not a file (tests)
        pass
    return EXIT_BROKEN_PIPE


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
