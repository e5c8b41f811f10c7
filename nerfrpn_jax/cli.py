"""The `nerfrpn` command line, and its one error boundary.

Each command group lives in its own module that defines `register(subparsers)`; this file
only collects the groups that exist in the installed package. Group modules keep their heavy
imports (jax, trimesh, ...) inside the functions they run, so `nerfrpn --help` stays fast.

Errors and exit statuses (the README's "Errors and exit codes"):
  0    success;
  1    a bug: an unexpected exception, shown with its traceback;
  2    an error the user can fix (`nerfrpn_jax.errors.NerfRpnError`, an OS error on a named
       file, or a bad option): one line ``nerfrpn <command>: <message>`` on stderr;
  3    training diverged (`nerfrpn_jax.errors.DivergedError`);
  130  interrupted (Ctrl-C): one line, outputs left as they were before the command or whole.
``--debug`` (before the command) or ``NERFRPN_DEBUG=1`` shows the traceback of a user error.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import os
import signal
import sys
import threading

from nerfrpn_jax.errors import EXIT_INTERRUPTED, EXIT_USER_ERROR, NerfRpnError

# (module, what it provides); a group is listed only if its module is installed.
COMMAND_MODULES = (
    "nerfrpn_jax.data.cli",
    "nerfrpn_jax.nerf.cli",
    "nerfrpn_jax.train.cli",
    "nerfrpn_jax.detect.cli",
    "nerfrpn_jax.view.cli",
    "nerfrpn_jax.pipeline.cli",
    "nerfrpn_jax.demo",
)


# One example per command, shown at the end of its --help (a command's own epilog wins).
EXAMPLES = {
    "nerfrpn nerf fit-many": "nerfrpn nerf fit-many --data data/synth/nerf --out runs/nerf --scenes-per-step 4",
    "nerfrpn nerf render": "nerfrpn nerf render --run runs/nerf_00000 --out view.png --frame 3",
    "nerfrpn nerf sample": "nerfrpn nerf sample --run runs/nerf_00000 --out sampled/features/synth_00000.npz "
                           "--bbox-from data/synth/features/synth_00000.npz",
    "nerfrpn nerf import-ngp": "nerfrpn nerf import-ngp --ngp room.ingp --out room_features.npz --max-res 160",
    "nerfrpn nerf export-ngp": "nerfrpn nerf export-ngp --run runs/nerf_00000 --out room.ingp",
    "nerfrpn data build": "nerfrpn data build --out data/built --num-scenes 36 --seed 1 --max-res 64",
    "nerfrpn view": "nerfrpn view --features data/synth/features/synth_00000.npz --gt --proposals det/proposals.json",
    "nerfrpn edit": "nerfrpn edit --nerf-run runs/nerf_00000 --proposals det/proposals.json --remove 0 "
                    "--out runs/nerf_00000_edited",
    "nerfrpn demo": "nerfrpn demo --out demo_out --seed 0",
}


def _add_examples(parser: argparse.ArgumentParser) -> None:
    """Puts `EXAMPLES` into the epilogs of the commands that have none (recursively)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                if not sub.epilog and sub.prog in EXAMPLES:
                    sub.epilog = f"example:\n  {EXAMPLES[sub.prog]}"
                _add_examples(sub)


def _available_modules():
    for name in COMMAND_MODULES:
        try:
            spec = importlib.util.find_spec(name)
        except ModuleNotFoundError:
            spec = None
        if spec is not None:
            yield importlib.import_module(name)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps descriptions and epilogs (examples) as written; adds "(default: X)" to options
    with a meaningful default whose help does not state it already."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if ("default" in text or default in (None, False, argparse.SUPPRESS) or not action.option_strings
                or isinstance(action, argparse._HelpAction)):
            return text
        return f"{text} (default: %(default)s)"


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose help shows defaults and whose errors are one line (exit 2).

    Sub-command parsers made by ``add_subparsers().add_parser`` are of this class too.
    """

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        self.exit(EXIT_USER_ERROR, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="nerfrpn",
        description="NeRF-RPN in JAX: 3D object proposals directly in radiance fields.",
    )
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of user errors (also NERFRPN_DEBUG=1)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    subparsers.required = True
    for module in _available_modules():
        module.register(subparsers)
    _add_examples(parser)
    return parser


def _command_name(parser: argparse.ArgumentParser, argv: list[str]) -> str:
    """``nerfrpn nerf fit`` for ``argv = ["nerf", "fit", ...]``: the sub-command parsers' prog."""
    for token in argv:
        actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not actions or token not in actions[0].choices:
            if token.startswith("-"):
                continue
            break
        parser = actions[0].choices[token]
    return parser.prog


def _leading_words(argv: list[str], n: int = 2) -> list[str]:
    """The first ``n`` words of ``argv`` before any option (the likely sub-command names)."""
    words = []
    for token in argv[:n]:
        if token.startswith("-"):
            break
        words.append(token)
    return words


def _os_error_message(error: OSError) -> str:
    where = " -> ".join(str(f) for f in (error.filename, error.filename2) if f is not None)
    reason = error.strerror or str(error)
    return f"{where}: {reason}" if where else reason


# After Ctrl-C, the process exits within this many seconds even if the KeyboardInterrupt is
# swallowed (Python drops exceptions raised inside garbage-collector callbacks, which XLA's
# compilation triggers) or the main thread is busy in native code.
INTERRUPT_GRACE_S = 5.0


def _exit_interrupted(command: str) -> None:
    print(f"{command}: interrupted", file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    # No interpreter teardown: XLA's threads may still be compiling, and tearing the
    # runtime down under them crashed (exit 139). Outputs are atomic, so nothing is lost.
    os._exit(EXIT_INTERRUPTED)


@contextlib.contextmanager
def _interruptible(command: list[str]):
    """SIGINT raises KeyboardInterrupt as usual and also arms a timer that ends the process
    (exit 130, one line) if the interrupt has not ended it within `INTERRUPT_GRACE_S`.

    A KeyboardInterrupt raised where Python can only report it as "Exception ignored" (a gc
    callback, such as the one XLA runs while compiling, or a ``__del__``) is not printed: the
    interrupt is delivered again a moment later, to the main thread's usual path."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def on_sigint(signum, frame):
        timer = threading.Timer(INTERRUPT_GRACE_S, _exit_interrupted, args=(command[0],))
        timer.daemon = True
        timer.start()
        raise KeyboardInterrupt

    def on_unraisable(unraisable):
        if not isinstance(unraisable.exc_value, KeyboardInterrupt):
            previous_hook(unraisable)
            return
        again = threading.Timer(0.01, os.kill, args=(os.getpid(), signal.SIGINT))
        again.daemon = True
        again.start()

    previous = signal.signal(signal.SIGINT, on_sigint)
    previous_hook, sys.unraisablehook = sys.unraisablehook, on_unraisable
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        sys.unraisablehook = previous_hook


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = os.environ.get("NERFRPN_DEBUG", "") not in ("", "0")
    # A list, so that the interrupt timer sees the name; refined once the parser is built.
    command = [" ".join(["nerfrpn", *_leading_words(argv)])]
    try:
        with _interruptible(command):
            parser = build_parser()
            command[0] = _command_name(parser, argv)
            args = parser.parse_args(argv)
            debug = debug or args.debug
            return int(args.func(args) or 0)
    except NerfRpnError as e:
        if debug:
            raise
        print(f"{command[0]}: {e}", file=sys.stderr)
        return e.exit_code
    except OSError as e:  # a named file that cannot be read or written: the user can fix it
        if debug or e.filename is None:
            raise
        print(f"{command[0]}: {_os_error_message(e)}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        _exit_interrupted(command[0])


if __name__ == "__main__":
    sys.exit(main())
