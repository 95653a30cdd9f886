"""``crit-trials``: the real-robot trial tools, one subcommand per step.

``crit-trials features``: the 8-D scene features of the first RGB frame of every episode of a
LeRobotDataset (``--dataset ROOT --image-key KEY``), or of every PNG/JPEG file of a folder
(``--images DIR``), into a CSV table (``--out``) with one overlay PNG per frame.

Examples:
    crit-trials features --dataset data/banana --image-key observation.images.front --out features.csv
    crit-trials features --images frames/ --out features.csv --overlays overlays/
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

__all__ = ["main"]


def _write_csv(table, path: Path) -> None:
    """The table as CSV, written to a temp file and renamed (never half-written)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    table.to_csv(tmp, index=False)
    os.replace(tmp, path)


def _features(args: argparse.Namespace) -> int:
    from lerobot_ext.trials.features import (
        FeatureConfig,
        HSVRange,
        dataset_first_frames,
        features_table,
        folder_frames,
    )

    if args.out.exists() and not args.force:
        raise SystemExit(f"crit-trials features: {args.out} exists; pass --force to replace it")
    overrides = {}
    for name in ("plate", "banana"):
        values = getattr(args, f"{name}_hsv")
        if values is not None:
            try:
                overrides[name] = HSVRange(tuple(values[:3]), tuple(values[3:]))
            except ValueError as err:
                raise SystemExit(f"crit-trials features: --{name}-hsv: {err}") from err
    if args.stem_max_value is not None:
        overrides["stem_max_value"] = args.stem_max_value
    config = FeatureConfig(**overrides)
    if args.images is not None:
        frames = folder_frames(args.images)
    else:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        if not (args.dataset / "meta" / "info.json").exists():
            raise SystemExit(f"crit-trials features: {args.dataset} is not a LeRobotDataset root (no meta/info.json)")
        dataset = LeRobotDataset(args.repo_id or f"local/{args.dataset.name}", root=args.dataset)
        try:
            frames = list(dataset_first_frames(dataset, args.image_key))
        except KeyError as err:
            raise SystemExit(f"crit-trials features: {err.args[0]}") from err
    overlays = args.overlays if args.overlays is not None else args.out.with_name(args.out.stem + "_overlays")
    table = features_table(frames, config, overlay_dir=None if args.no_overlays else overlays,
                           progress=not args.no_progress)
    _write_csv(table, args.out)
    missing = table[~table["found"]]
    print(f"{len(table)} frames, {len(missing)} with an object not found -> {args.out}")
    for _, row in missing.iterrows():
        print(f"  {row.iloc[0]}: {row['error']}")
    return 0 if len(missing) < len(table) else 1


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``crit-trials``; returns the exit status."""
    parser = argparse.ArgumentParser(prog="crit-trials", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    feats = sub.add_parser("features", help="scene features of the first frame of every episode (or image file)")
    source = feats.add_mutually_exclusive_group(required=True)
    source.add_argument("--dataset", type=Path, help="LeRobotDataset root")
    source.add_argument("--images", type=Path, help="a folder of PNG/JPEG frames")
    feats.add_argument("--repo-id", default=None, help="the dataset's repo id (default: local/<root name>)")
    feats.add_argument("--image-key", default="observation.images.front", help="the dataset's camera key")
    feats.add_argument("--out", type=Path, required=True, help="the features table (CSV)")
    feats.add_argument("--overlays", type=Path, default=None, help="overlay PNGs (default: <out>_overlays/)")
    feats.add_argument("--no-overlays", action="store_true")
    feats.add_argument("--plate-hsv", type=int, nargs=6, metavar=("H", "S", "V", "H", "S", "V"),
                       help="the plate's HSV box, low then high (default: the paper's 43 28 35 88 185 205)")
    feats.add_argument("--banana-hsv", type=int, nargs=6, metavar=("H", "S", "V", "H", "S", "V"),
                       help="the banana's HSV box (default: 8 65 45 38 255 255)")
    feats.add_argument("--stem-max-value", type=int, default=None, help="V at most this: the stem's dark patch")
    feats.add_argument("--force", action="store_true", help="replace an existing --out")
    feats.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.command == "features":
        return _features(args)
    raise AssertionError(args.command)  # argparse rejects other commands


if __name__ == "__main__":
    sys.exit(main())
