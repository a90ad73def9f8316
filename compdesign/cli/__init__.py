"""Command line: ``compdesign <command> …``. One module per command; each only parses
its flags, calls the library and prints.

Every user error prints one line ``compdesign: …`` on stderr and exits with code
2 (bad input) or 3 (infeasible or unsafe result); there is no traceback.
Heavy modules are imported inside the commands, so ``--help`` starts fast.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading

from compdesign.cli import (
    calibrate,
    design,
    evaluate,
    export,
    identify,
    measure,
    regenerate,
    reproduce,
    simulate,
    summarize,
    sweep,
    tradeoff,
    zwidth,
)
from compdesign.cli.common import EPILOG, RAW, Parser
from compdesign.errors import CompdesignError, Interrupted

#: the commands in the order ``--help`` lists them
COMMANDS = (
    evaluate,
    design,
    tradeoff,
    export,
    sweep,
    zwidth,
    simulate,
    measure,
    calibrate,
    identify,
    summarize,
    reproduce,
    regenerate,
)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser of every command or, when ``argv`` starts with a command's name, of that command
    only: setting up a command's flags imports what they need, which the others need not pay."""
    from compdesign import __version__

    parser = Parser(
        prog="compdesign",
        description="Design and verify lead/lag compensators for haptic interfaces: the ±3 dB transparency "
        "band against gain and phase margins, on continuous, Padé and exact sampled-data loops.",
        epilog=EPILOG,
        formatter_class=RAW,
    )
    parser.add_argument("--version", action="version", version=f"compdesign {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=Parser)
    sub.required = True
    named = [c for c in COMMANDS if argv and c.__name__.rpartition(".")[2] == argv[0]]
    for command in named or COMMANDS:
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one command; every failure is one line on stderr and an exit code (module docstring)."""
    try:
        args = build_parser(sys.argv[1:] if argv is None else argv).parse_args(argv)
        return args.func(args)
    except CompdesignError as exc:
        print(f"compdesign: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        _ignore_signals()  # the process is ending: a second Ctrl-C must not interrupt the report
        _REPORTED.set()
        print("compdesign: interrupted", file=sys.stderr)
        return exc.exit_code if isinstance(exc, Interrupted) else 130
    except BrokenPipeError:
        return 0
    except MemoryError:
        return _fatal("out of memory: ask for less (fewer samples or humans, a shorter run, a smaller --chunk-size)")


#: seconds after a SIGINT or SIGTERM by which the process has ended, whatever is still running
INTERRUPT_DEADLINE_S = 4.0
#: set once "interrupted" is printed
_REPORTED = threading.Event()


def _fatal(message: str) -> int:
    print(f"compdesign: {message}", file=sys.stderr)
    return 2


def _ignore_signals() -> None:
    import signal

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)


def _on_signal(signum: int, frame: object) -> None:
    """SIGINT/SIGTERM: ignore further ones, arm the deadline, unwind with :class:`Interrupted`.

    Unwinding runs every clean-up (a sweep's pool terminates its workers, chunks already
    written stay for ``--resume``); the deadline ends the process with the same exit code if
    anything hangs.
    """
    _ignore_signals()

    def deadline() -> None:
        if not _REPORTED.is_set():
            sys.stderr.write("compdesign: interrupted\n")
            sys.stderr.flush()
        os._exit(128 + signum)

    timer = threading.Timer(INTERRUPT_DEADLINE_S, deadline)
    timer.daemon = True
    timer.start()
    raise Interrupted(signum)


def entry() -> None:
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _on_signal)
    # every matrix here is tiny: BLAS threads only contend, with each other and with the
    # sweep's worker processes (set before numpy is first imported)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    code = main()
    try:
        sys.stdout.flush()
    except BrokenPipeError:  # a closed pipe (| head) is not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    sys.exit(code)
