"""``t3dp bundle info B``: what a deployable bundle holds (task, variant, fingerprint, sizes).

    t3dp bundle info runs/pill/policy_fine/bundle [--json]
"""

from __future__ import annotations

import argparse
import json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bundle", help="inspect deployable bundles")
    bsub = p.add_subparsers(dest="bundle_command", metavar="SUBCOMMAND")
    bsub.required = True
    info = bsub.add_parser("info", help="task, variant, text fingerprint, policy size")
    info.add_argument("path")
    info.add_argument("--json", action="store_true")
    info.set_defaults(func=_info)


def _info(args: argparse.Namespace) -> int:
    from t3dp_core.bundle import PolicyBundle

    info = PolicyBundle.load(args.path).info()
    if args.json:
        print(json.dumps(info))
        return 0
    for k, v in info.items():
        print(f"{k:>16}: {v}")
    return 0
