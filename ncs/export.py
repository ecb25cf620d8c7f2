"""``ncs export RUN.mcap --csv PATH|-``: a recording's plant states as the simulate CSV."""

from __future__ import annotations

import argparse
from pathlib import Path

from ncs.mcapio import open_recording
from schemas.errors import ConfigError
from schemas.messages import PlantState, decode


def register(sub) -> None:
    p = sub.add_parser("export", help="export a recorded run (bus or in-process) as CSV")
    p.add_argument("recording", type=Path, help="MCAP file written by ncs run or ncs simulate")
    p.add_argument(
        "--csv",
        required=True,
        metavar="PATH",
        help="CSV file ('-' = stdout), columns as ncs simulate --csv",
    )
    p.set_defaults(func=cmd_export)


def read_states(path: Path) -> tuple[dict[int, str], list[PlantState]]:
    """Loop names by index and every PlantState of a recording."""
    if not Path(path).exists():
        raise ConfigError(f"{path}: no such file")
    rec = open_recording(path)
    names: dict[int, str] = {}
    states: list[PlantState] = []
    topics = [t for t in rec.summary_counts() if t.endswith("/state")]
    for topic, schema, _ns, data in rec.iter(topics, log_time_order=False):
        msg = decode(schema, data)
        names.setdefault(msg.loop, topic.split("/")[-2])
        states.append(msg)
    return names, states


def cmd_export(args: argparse.Namespace) -> int:
    from ncs.cli import write_csv

    names, states = read_states(args.recording)
    write_csv(args.csv, names, states)
    return 0
