"""``python -m bench [SECTION] [options]``: run one benchmark section, print it, save JSON.

Sections are the modules ``bench/<name>.py`` (see ``bench/__init__.py``); the
default is ``solvers``. ``python -m bench --list`` names them.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from bench import DEFAULT_SECTION, RESULTS_DIR, sections


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, object]]:
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    p.add_argument("--list", action="store_true", help="list the sections and exit")
    p.add_argument(
        "--out-dir",
        type=Path,
        default=RESULTS_DIR,
        help=f"where <section>.json goes (default {RESULTS_DIR})",
    )
    p.add_argument("--no-json", action="store_true", help="do not write the JSON file")
    sub = p.add_subparsers(dest="section", metavar="SECTION")
    modules: dict[str, object] = {}
    for name in sections():
        mod = importlib.import_module(f"bench.{name}")
        if not callable(getattr(mod, "run", None)):
            continue
        modules[name] = mod
        doc = (mod.__doc__ or name).strip().splitlines()[0]
        sp = sub.add_parser(
            name,
            help=doc,
            description=mod.__doc__,
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        if hasattr(mod, "add_arguments"):
            mod.add_arguments(sp)
    return p, modules


def with_default_section(argv: list[str], names: Sequence[str]) -> list[str]:
    """Insert the default section after the global flags unless a section is named."""
    if any(a in names for a in argv) or any(a in ("-h", "--help", "--list") for a in argv):
        return argv
    i = 0
    while i < len(argv) and (
        argv[i] in ("--out-dir", "--no-json") or argv[i].startswith("--out-dir=")
    ):
        i += 2 if argv[i] == "--out-dir" else 1
    return [*argv[:i], DEFAULT_SECTION, *argv[i:]]


def main(argv: Sequence[str] | None = None) -> int:
    parser, modules = build_parser()
    args = parser.parse_args(
        with_default_section(list(sys.argv[1:] if argv is None else argv), list(modules))
    )
    if args.list:
        print("\n".join(modules))
        return 0
    mod = modules[args.section]
    started = time.time()
    result = mod.run(args)
    doc = {
        "section": args.section,
        "started_unix_s": round(started, 3),
        "wall_s": round(time.time() - started, 3),
        "machine": {
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
        },
        "result": result,
    }
    report = getattr(mod, "report", None)
    print(report(result) if report else json.dumps(result, indent=2))
    if not args.no_json:
        args.out_dir.mkdir(parents=True, exist_ok=True)
        path = args.out_dir / f"{args.section}.json"
        path.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        print(f"wrote {path} ({doc['wall_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
