"""`rws run router`: a Zenoh router in a Python session, so a pipeline needs no zenohd binary.

It routes between the clients that connect to it (the services of `rws up`,
or a robot's services connecting to the workstation) and shows up in
`rws status` like any service. Default: listen on tcp/0.0.0.0:7447.
"""
from __future__ import annotations

import argparse
import sys

from common.runtime import Service, add_service_arguments

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rws run router", description="Run a Zenoh router.")
    add_service_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.mode = args.mode or "router"
    if not args.listen and not args.config:
        args.listen = [DEFAULT_LISTEN]
    Service("router", args).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
