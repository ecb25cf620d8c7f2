"""The ``ncs`` command line: one ``main(argv) -> int``, one sub-command per job.

Exit codes (``schemas.errors``): 0 success, 1 a run failed, 2 bad input (scenario, flags,
files), 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence

from schemas.errors import NcsError, exit_code

log = logging.getLogger("ncs")

COMMANDS: dict[str, str] = {
    "simulate": "run a scenario in-process (no bus): the reference",
    "certify": "smallest M for which each loop's V is an M-step fs-CLF",
    "run": "run a scenario as separate processes over Zenoh (MCAP)",
    "export": "export a recorded run (bus or in-process) as CSV",
    "sweep": "sweep periods, access sequences or any scenario value, from many states and seeds",
    "router": "run a Zenoh router (client-mode runs, several hosts)",
    "credentials": "make new logins for a router (runs across hosts)",
    "inspect": "summarise a recording: its loops first, then channel, file, topics (--json)",
    "view": "show a recording in the Rerun viewer, save an .rrd, or render its tabs to PNG",
    "plot": "paper figure of a loop: states, inputs, V and its bound (--compare several)",
}
"""The sub-commands, in the order ``ncs --help`` lists them, with the line it shows for each.
Command ``X`` is the module ``ncs.commands.X`` (its ``register(sub)`` adds its parser), which
is imported only when ``X`` is the command given: ``ncs --help`` and each command load
only what they use."""

EXAMPLES = {
    "simulate": """\
  ncs simulate scenarios/paper.toml                      # the summary table
  ncs simulate scenarios/paper.toml --csv - | head       # loop,t,x0..,u0..,V,status
  ncs simulate scenarios/round-robin.toml --out runs/sim.mcap --ticks 300""",
    "certify": """\
  ncs certify scenarios/paper.toml                       # smallest M per loop
  ncs certify scenarios/three-loops.toml --max-M 12 --json""",
    "run": """\
  ncs run scenarios/paper.toml                           # recorded to runs/paper.mcap
  ncs run scenarios/round-robin.toml --mode realtime --tick-period 0.01 --group
  ncs run scenarios/round-robin.toml --foxglove          # tick 0 waits for Foxglove""",
    "export": """\
  ncs export runs/paper.mcap --csv -                     # as ncs simulate --csv
  ncs export runs/rr.mcap --csv runs/rr.csv""",
    "sweep": """\
  ncs sweep scenarios/single-loop.toml --period 1..6
  ncs sweep scenarios/three-loops.toml --sequences --max-period 8 --jobs 2
  ncs sweep scenarios/three-loops.toml --period 3..6 --bus""",
    "router": """\
  ncs router                                             # tcp/127.0.0.1:7447
  ncs run scenarios/round-robin.toml --connect tcp/127.0.0.1:7447""",
    "credentials": """\
  ncs credentials                                        # config/zenoh/secrets/
  ncs credentials /etc/ncs/logins --force                # new ones, elsewhere""",
    "inspect": """\
  ncs inspect runs/paper.mcap                            # the loops first
  ncs inspect runs/paper.mcap --loop alg1-perturbed      # one loop in full
  ncs inspect runs/paper.mcap --topics --json""",
    "view": """\
  ncs view runs/paper.mcap                               # a Rerun viewer
  ncs view runs/paper.mcap --png runs/png                # every tab to PNG, headless
  ncs view runs/paper.mcap --foxglove                    # for Foxglove's player""",
    "plot": """\
  ncs plot runs/paper.mcap --loop alg1-perturbed -o a.pdf
  ncs plot runs/rr.mcap --compare loop-a,loop-b,loop-c --size page -o rr.png
  ncs plot runs/single.mcap                              # a recording of one loop""",
}
"""Two or three command lines per sub-command, shown at the end of its ``-h``."""


class _Formatter(argparse.HelpFormatter):
    """Descriptions filled to the terminal; an indented paragraph (examples) kept as it is."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out = []
        for para in text.split("\n\n"):
            if para.startswith(" ") or para.startswith("examples:"):
                out.append(para)
            else:
                out.append(super()._fill_text(para, width, indent))
        return "\n\n".join(out)


class _Commands:
    """The sub-parsers action as a command's ``register`` sees it: its one-line help comes
    from :data:`COMMANDS`."""

    def __init__(self, sub: argparse._SubParsersAction) -> None:
        self.sub = sub

    def add_parser(self, name: str, **kw) -> argparse.ArgumentParser:
        return self.sub.add_parser(name, **{"help": COMMANDS[name], **kw})


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with ``command``, only that command's parser in full (its
    module imported) and every other as its name and help line (enough for the list)."""
    p = argparse.ArgumentParser(
        prog="ncs",
        description="Networked-control co-simulator: fs-CLF MPC loops sharing one scheduled "
        "channel over Zenoh, recorded to MCAP. 'ncs COMMAND -h' says more of each command.",
        epilog="examples:\n"
        + "\n".join(EXAMPLES[c].splitlines()[0] for c in ("simulate", "run", "inspect", "view")),
        formatter_class=_Formatter,
        allow_abbrev=False,
    )
    p.add_argument("--version", action=_Version, nargs=0, help="print the versions and exit")
    _verbosity(p, default=0)
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        if command is None or name == command:
            importlib.import_module(f"ncs.commands.{name}").register(_Commands(sub))
        else:
            _Commands(sub).add_parser(name)
    for name, sp in sub.choices.items():
        _verbosity(sp, default=argparse.SUPPRESS)  # -v / -q after the sub-command as well
        sp.epilog = "examples:\n" + EXAMPLES[name]
        if sp.formatter_class is argparse.HelpFormatter:
            sp.formatter_class = _Formatter
    return p


def _verbosity(p: argparse.ArgumentParser, *, default) -> None:
    p.add_argument(
        "-v", "--verbose", action="count", default=default, help="more log output (-vv: debug)"
    )
    p.add_argument(
        "-q",
        "--quiet",
        action="count",
        default=default,
        help="errors only: no warnings, no progress, no summary",
    )


class _Version(argparse.Action):
    """``--version``, printed as one line (argparse's own action wraps it)."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(version_text())
        parser.exit(0)


def version_text() -> str:
    """``ncs-cosim X.Y.Z`` and the versions of what it runs on (as a recording holds them)."""
    from schemas.versions import versions

    v = versions()
    own = v.pop("ncs-cosim", "unknown")
    return f"ncs-cosim {own} ({', '.join(f'{k} {x}' for k, x in sorted(v.items()))})"


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    word = next((a for a in argv if not a.startswith("-")), None)  # as ncs.entry.subcommand
    parser = build_parser(word if word in COMMANDS else "")
    if not [a for a in argv if a not in ("-v", "-vv", "-q", "--verbose", "--quiet")]:
        parser.print_help()  # bare `ncs`: what it can do, not an error
        return 0
    _suggest_command(parser, word)
    args = parser.parse_args(argv)
    level = logging.ERROR if args.quiet else logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if args.quiet and hasattr(args, "no_progress"):
        args.no_progress = True
    try:
        return args.func(args)
    except (NcsError, KeyboardInterrupt) as exc:
        what = "interrupted" if isinstance(exc, KeyboardInterrupt) else str(exc)
        print(f"ncs {args.command}: {what}", file=sys.stderr)
        return exit_code(exc)
    except BrokenPipeError:  # output piped into head & co.: stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def _suggest_command(parser: argparse.ArgumentParser, word: str | None) -> None:
    """A mistyped sub-command: the usage error with the closest one (exit 2)."""
    from schemas.names import did_you_mean

    if word is not None and word not in COMMANDS:
        hint = did_you_mean(word, list(COMMANDS))
        parser.error(f"no command {word!r}{hint} (commands: {', '.join(COMMANDS)})")


def entry() -> None:
    sys.exit(main())


if __name__ == "__main__":
    sys.exit(main())
