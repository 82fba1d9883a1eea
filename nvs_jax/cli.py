"""The ``nvs-jax`` command.

    nvs-jax generate FAMILY OUT [--size N] [--seed N] [--scenes N] [--views N] [--object NAME] [--val-views N]
                                [--pair-azimuth DEG] [--orbit N] [--orbit-azimuths N] [--orbit-elevations N]
    nvs-jax inspect DATASET [--split S] [--out SHEET.png] [--object NAME]

and, from `nvs_jax.commands` when present, train / evaluate / render / report. Errors a user can act on
(bad arguments, a corrupt dataset file) print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path


# `generate`'s parameter names -> the command line's names for them
_GENERATE_FLAGS = {"family": "FAMILY", "out": "OUT", "object_name": "--object", "val_views": "--val-views"}


def _generate(args) -> int:
    from nvs_jax.data import ArgumentError, generate

    try:
        out = generate(args.family, args.out, size=args.size, seed=args.seed, scenes=args.scenes,
                       views=args.views, object_name=args.object, val_views=args.val_views,
                       pair_azimuth=args.pair_azimuth, orbit=args.orbit, orbit_azimuths=args.orbit_azimuths,
                       orbit_elevations=args.orbit_elevations, progress=not args.quiet)
    except ArgumentError as e:  # name the flag the user typed, not the Python parameter
        flag = _GENERATE_FLAGS.get(e.argument, "--" + e.argument.replace("_", "-"))
        raise ValueError(f"argument {flag}: {e.reason}") from None
    print(f"dataset ready: {out}")
    return 0


def _inspect(args) -> int:
    from nvs_jax.data import list_splits, load_dataset
    from nvs_jax.data.sheets import contact_sheet, summary

    root = Path(args.dataset)
    splits = [args.split] if args.split is not None else list_splits(root, object_name=args.object)
    report = {}
    first = None
    for split in splits:
        ds = load_dataset(root, split, object_name=args.object)
        report[split] = summary(ds)
        first = ds if first is None else first
    print(json.dumps(report, indent=1))
    sheet = Path(args.out) if args.out else root / f"contact_sheet_{splits[0]}.png"
    if not sheet.parent.is_dir():
        raise ValueError(f"argument --out: {sheet.parent} is not a directory")
    contact_sheet(first, sheet)
    print(f"contact sheet: {sheet}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nvs-jax", description="Novel-view synthesis in JAX: data, training, "
                                     "evaluation and reports for DeepVoxels, SynSin and RGBD-GAN.")
    sub = parser.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="render a synthetic dataset (object, room or category)")
    g.add_argument("family", choices=["object", "room", "category"])
    g.add_argument("out", help="output directory (created; an interrupted run resumes)")
    g.add_argument("--size", type=int, default=64, help="image side in pixels, 8 to 4096 (default 64)")
    g.add_argument("--seed", type=int, default=0, help="non-negative integer (default 0)")
    g.add_argument("--scenes", type=int, default=None,
                   help="rooms (room, at least 3) or train + test instances (category, at least 2; val holds "
                   "out 10 %% more)")
    g.add_argument("--views", type=int, default=None,
                   help="object: training views; room: image pairs per room; category: views per train, val "
                   "and test instance (default 1; more write same-instance pairs.json)")
    g.add_argument("--object", default=None, help="object family: which object (cube, sphere, vase, chair, "
                   "pedestal, mug)")
    g.add_argument("--val-views", type=int, default=None,
                   help="object family: held-out val views (default: as many as test, at most 8)")
    g.add_argument("--pair-azimuth", type=float, default=None, metavar="DEG",
                   help="category with --views > 1: largest relative azimuth of a pair, in (0, 180] (default 45)")
    g.add_argument("--orbit", type=int, default=None, metavar="N",
                   help="category: N unseen instances in a held-out multi-view split 'orbit' (default none)")
    g.add_argument("--orbit-azimuths", type=int, default=None, metavar="N",
                   help="category orbit: equally spaced azimuths per elevation (default 12)")
    g.add_argument("--orbit-elevations", type=int, default=None, metavar="N",
                   help="category orbit: elevations inside the training prior's ±17.5 degrees (default 2)")
    g.add_argument("--quiet", action="store_true", help="no progress bar")
    g.set_defaults(func=_generate)

    i = sub.add_parser("inspect", help="summarise a dataset and write a contact sheet")
    i.add_argument("dataset")
    i.add_argument("--split", default=None, help="one split (default: all, sheet of the first)")
    i.add_argument("--out", default=None, help="contact sheet path (default DATASET/contact_sheet_SPLIT.png)")
    i.add_argument("--object", default=None, help="DeepVoxels {train,validation,test}/<object>/ tree: which object")
    i.set_defaults(func=_inspect)

    if importlib.util.find_spec("nvs_jax.commands") is not None:
        from nvs_jax import commands

        commands.register(sub)
    return parser


def main(argv=None) -> int:
    from nvs_jax.data.dataset import DatasetError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (DatasetError, ValueError, FileNotFoundError) as e:
        print(f"nvs-jax {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"nvs-jax {args.command}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
