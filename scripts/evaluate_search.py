"""The Chapter 4 evaluation as a script: the same as ``spatialzoo search evaluate``.

    .venv/bin/python scripts/evaluate_search.py --out DIR [--full] [--data PATH] [--seed N] [--no-nuts] [--held-out]
"""

import argparse
import sys

import spatialzoo
from spatialzoo.zoo import search as zs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    zs.add_commands(sub)
    args = parser.parse_args(["search", *(argv if argv is not None else sys.argv[1:])])
    try:
        return args.func(args, {})
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    spatialzoo.enable_x64()  # 64-bit floats for the samplers (spatialzoo's docstring)
    sys.exit(main(["evaluate", *sys.argv[1:]]))
