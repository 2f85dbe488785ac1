"""The `dynflowdrive` command. Each subcommand parses arguments, loads and validates the config and
calls one library function. Heavy imports happen inside the subcommands so that `--help` is instant.

Errors in the user's input (config, data, checkpoint) print one line and exit with status 2; `--debug`
shows the traceback instead.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dynflowdrive import __version__


def _config(args: argparse.Namespace):
    from dynflowdrive.config import default_config_path, load_config

    path = args.config if args.config is not None else default_config_path()
    return load_config(path, getattr(args, "overrides", []) or [])


def cmd_generate(args: argparse.Namespace) -> int:
    """Generate the synthetic world."""
    import dataclasses

    from dynflowdrive.data.synthetic import generate_dataset, is_generated

    config = _config(args)
    world = config.world
    changes = {k: v for k, v in (("train_scenes", args.train_scenes), ("val_scenes", args.val_scenes),
                                 ("workers", args.workers)) if v is not None}
    world = dataclasses.replace(world, **changes)
    seed = config.seed if args.seed is None else args.seed
    out = Path(args.out) if args.out is not None else Path(config.data.path)
    if not args.force and is_generated(out, world, seed):
        print(f"{out}: already holds this dataset (same config and seed); use --force to regenerate")
        return 0
    manifest = generate_dataset(out, world, seed, progress=not args.quiet)
    counts = ", ".join(f"{s}: {v['scenes']} scenes / {v['keyframes']} key frames" for s, v in
                       manifest["splits"].items())
    print(f"wrote {out.resolve()} ({counts}; {manifest['generate_seconds']:.0f} s, "
          f"{manifest['redrawn_scenes']} scenes redrawn)")
    return 0


def cmd_inspect(args: argparse.Namespace) -> int:
    """Print dataset statistics and write a contact sheet."""
    from dynflowdrive.data.inspect import inspect_dataset

    text, _ = inspect_dataset(args.data, args.png, args.sample, _config(args).data)
    print(text)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(prog="dynflowdrive", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"dynflowdrive {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def config_args(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", type=Path, default=None,
                       help="YAML config (default: configs/synthetic.yaml if present, else built-in defaults)")

    p = sub.add_parser("generate", help="generate the synthetic driving world")
    p.add_argument("--out", type=Path, default=None, help="dataset folder (default: data.path of the config)")
    config_args(p)
    p.add_argument("--seed", type=int, default=None, help="dataset seed (default: the config's seed)")
    p.add_argument("--train-scenes", type=int, default=None)
    p.add_argument("--val-scenes", type=int, default=None)
    p.add_argument("--workers", type=int, default=None, help="parallel processes")
    p.add_argument("--force", action="store_true", help="regenerate even if the folder holds this dataset")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("inspect", help="statistics and a contact sheet of a dataset")
    p.add_argument("data", type=Path, help="dataset folder")
    config_args(p)
    p.add_argument("--png", type=Path, default=None, help="contact sheet path (default: DATA/inspect.png)")
    p.add_argument("--sample", type=int, default=None, help="index of the train sample to show")
    p.set_defaults(func=cmd_inspect)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        if args.debug:
            raise
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
