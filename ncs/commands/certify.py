"""``ncs certify SCENARIO``: the smallest M for which each loop's V is an M-step fs-CLF (§2)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ncs.commands.argtypes import positive_int
from ncs.commands.common import load_scenario
from schemas.errors import EXIT_OK


def register(sub) -> None:
    c = sub.add_parser(
        "certify",
        description="For each loop, the smallest block length M for which its V is an "
        "M-step finite-step control Lyapunov function with rate c (spec section 2): exactly "
        "for a linear model with quadratic V, else by sampled states. Also the horizon "
        "bound of Algorithm 3.",
    )
    c.add_argument("scenario", type=Path, help="scenario TOML file")
    c.add_argument("--max-M", type=positive_int, default=10, help="largest M to try (10)")
    c.add_argument(
        "--samples",
        type=positive_int,
        default=64,
        help="sampled states per M when no exact formula applies (64)",
    )
    c.add_argument("--json", action="store_true", help="print a JSON object")
    c.set_defaults(func=cmd_certify)


def cmd_certify(args: argparse.Namespace) -> int:
    from controller_node.fsclf import certify, is_fsclf

    scenario = load_scenario(args.scenario)
    certs = {
        lp.name: certify(lp, max_M=args.max_M, samples=args.samples, seed=scenario.run.seed)
        for lp in scenario.loops
    }
    if args.json:
        out = {"loops": {}}
        for lp in scenario.loops:
            d = certs[lp.name].to_json()
            d["c"] = lp.c
            d["M"] = lp.M
            d["certified_for_M"] = is_fsclf(lp, lp.M, samples=args.samples, seed=scenario.run.seed)
            out["loops"][lp.name] = d
        print(json.dumps(out, indent=2))
        return EXIT_OK
    print(f"{'loop':<18} {'method':<8} {'smallest M':>10}  {'alg3 N >':>8}  evidence")
    for lp in scenario.loops:
        cert = certs[lp.name]
        sm = "none" if cert.smallest_M is None else str(cert.smallest_M)
        nb = "-" if cert.alg3_N_bound is None else f"{cert.alg3_N_bound:.2f}"
        if cert.method == "exact":
            ev = ", ".join(f"M={k}: {v:.3g}" for k, v in cert.ratios.items())
            ev = f"ratio vs c={lp.c}: {ev}"
        else:
            ev = ", ".join(f"M={k}: {v:.0%}" for k, v in cert.feasible_fraction.items())
            ev = f"feasible of {cert.samples}: {ev}"
        print(f"{lp.name:<18} {cert.method:<8} {sm:>10}  {nb:>8}  {ev}")
    return EXIT_OK
