"""`gyrogate demo`: the system on simulated devices with embedded defaults."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("demo", help="run the gateway on simulated devices")
    parser.add_argument("--seconds", type=float, default=5.0, help="how long to read (s)")
    parser.set_defaults(func=_demo)


def _demo(args: argparse.Namespace) -> int:
    print("gyrogate demo: nothing to show yet")
    return 0
