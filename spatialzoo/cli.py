"""The ``spatialzoo`` command line: list, fit, compare, demo, plus chapter-specific subcommands.

Every input is validated before any sampling starts; a ValueError becomes ``error: ...`` on stderr and exit
status 2. ``--help`` and ``list`` answer from ``zoo.REGISTRY`` without importing any adapter (nor jax, numpyro,
arviz, matplotlib); a chapter subcommand imports the one adapter that registers it, ``fit``, ``compare`` and
``demo`` the adapters of the models they run.
"""

import argparse
import sys
from pathlib import Path

from spatialzoo import enable_x64, zoo


def _add_run_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", help="model name (see `spatialzoo list`)")
    parser.add_argument("--data", default=None, help="data file; default: the model's embedded data set")
    parser.add_argument("--config", default=None, help="JSON file of hyperparameters (every key optional)")
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    _add_workers_flag(parser)
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="hide progress bars")
    parser.add_argument("--out", required=True, type=Path, help="output folder")


def _add_workers_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--workers", type=int, default=None,
                        help="processes running the chains (default: one per chain, at most one per core); "
                             "used by the scene model's exact sampler, ignored by the others")


def _settings(args) -> zoo.RunSettings:
    return zoo.RunSettings(chains=args.chains, draws=args.draws, warmup=args.warmup, seed=args.seed,
                           progress=args.progress, workers=args.workers)


def _cmd_list(args, models) -> int:
    for name, entry in zoo.REGISTRY.items():
        print(f"{name:10s} samplers: {', '.join(entry.samplers):20s} {entry.summary}")
    return 0


def _cmd_fit(args, models) -> int:
    from spatialzoo import runner

    model = zoo.get(args.model)
    idata = runner.fit(model, args.sampler, _settings(args), args.out, args.data, args.config)
    print(f"wrote {args.out / (args.sampler + '.nc')} ({', '.join(idata.posterior.data_vars)}) and "
          f"{args.out / 'run.json'}")
    return 0


def _cmd_compare(args, models) -> int:
    from spatialzoo import runner

    model = zoo.get(args.model)
    table = runner.compare(model, _settings(args), args.out, args.data, args.config)
    print(table.to_string(index=False))
    print(f"wrote {args.out / 'summary.csv'} and figures in {args.out}")
    return 0


def _cmd_demo(args, models) -> int:
    from spatialzoo import runner

    chosen = {name: models[name] for name in (args.models or models)}
    index = runner.demo(args.out, chosen, args.workers)
    print(f"report: {index.resolve()}")
    return 0


def _command_of(argv: list[str]) -> str | None:
    """The top-level subcommand in ``argv`` (its first word that is not an option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser for ``argv``: the chapter subcommands of the adapter that owns ``argv``'s subcommand are
    registered by its ``add_commands``; the others appear (in ``--help``) from ``zoo.REGISTRY`` alone."""
    owner = zoo.command_owner(_command_of(sys.argv[1:] if argv is None else argv))
    parser = argparse.ArgumentParser(prog="spatialzoo", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="the models and their samplers").set_defaults(func=_cmd_list)

    fit = sub.add_parser("fit", help="run one sampler, write DIR/<sampler>.nc and DIR/run.json")
    _add_run_flags(fit)
    fit.add_argument("--sampler", required=True, help="e.g. exact or numpyro (see `spatialzoo list`)")
    fit.set_defaults(func=_cmd_fit)

    compare = sub.add_parser("compare", help="run every sampler on the same data and compare them with arviz")
    _add_run_flags(compare)
    compare.set_defaults(func=_cmd_compare)

    demo = sub.add_parser("demo", help="compare every model on its embedded data and write a report")
    demo.add_argument("--out", type=Path, default=Path("report"))
    demo.add_argument("--models", nargs="*", choices=list(zoo.REGISTRY), help="only these models")
    _add_workers_flag(demo)
    demo.set_defaults(func=_cmd_demo)

    for name, entry in zoo.REGISTRY.items():
        if name == owner:
            zoo.get(name).add_commands(sub)
        else:
            for command, helptext in entry.commands:
                sub.add_parser(command, help=helptext, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    models = zoo.Models()
    args = build_parser(argv).parse_args(argv)
    if args.func is not _cmd_list:
        enable_x64()  # the CLI is the application: its samplers run in 64-bit floats (spatialzoo's docstring)
    try:
        return args.func(args, models)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
