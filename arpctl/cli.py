"""The `arpctl` entry point: builds argparse from arpctl.commands and maps errors to exit codes."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from arpctl import __version__
from arpctl.commands import COMMANDS
from arpctl.util.errors import EXIT_FAILURE, EXIT_INTERRUPTED, ArpctlError

log = logging.getLogger("arpctl")

EPILOG = """exit codes: 0 ok, 1 bad input or failed check, 2 usage error, 130 interrupted.
Results go to stdout, logs and progress bars to stderr."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="arpctl",
        description="Train, evaluate and ablate ARP (Aligned Refinement Policy) discrete-skill policies.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"arpctl {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logs and full tracebacks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module_name in COMMANDS.items():
        module = importlib.import_module(module_name)
        cmd = sub.add_parser(name, help=module.HELP, description=module.__doc__,
                             formatter_class=argparse.RawDescriptionHelpFormatter)
        cmd.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                         help="debug logs and full tracebacks")
        module.add_arguments(cmd)
        cmd.set_defaults(_run=module.run)
    return parser


def _setup_logging(verbose: bool) -> None:
    """stderr carries arpctl's own lines; other libraries' only from warnings up."""
    logging.basicConfig(level=logging.WARNING, format="%(message)s", stream=sys.stderr)
    log.setLevel(logging.DEBUG if verbose else logging.INFO)
    # PyOpenGL logs "No OpenGL_accelerate module loaded" when metaworld/mujoco import it
    logging.getLogger("OpenGL").setLevel(logging.ERROR)


def main(argv: list[str] | None = None) -> int:
    # MuJoCo picks its GL backend at import: headless EGL unless the user chose otherwise.
    os.environ.setdefault("MUJOCO_GL", "egl")
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # `train --nproc` relaunches itself with it
    verbose = getattr(args, "verbose", False)
    _setup_logging(verbose)
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print("arpctl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except ArpctlError as err:
        if verbose:
            log.exception("arpctl: error")
        print(f"arpctl: error: {err}", file=sys.stderr)
        return err.exit_code
    except BrokenPipeError:
        # `arpctl ... | head`: the reader left; not an error of ours.
        return 0
    except OSError as err:
        # disk full, a read-only folder, a path through a file: the system's reason, in one line
        if verbose:
            log.exception("arpctl: error")
        where = f"{err.filename}: " if err.filename else ""
        print(f"arpctl: error: {where}{err.strerror or err}", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
