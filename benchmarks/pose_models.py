"""Every map-free pose model on the same held-out worlds and training budget, in one table.

Models (`--models`, all by default):
  apr         APR-BiCA, PointNet++ point branch (`cpu` preset), direct regression
  apr-randla  APR-BiCA with RandLALoc's point branch (random sampling, LocSE, attentive pooling)
  scr         scene-coordinate regression, PELoc's pose path without KP-CL (the default pose model); with a
              row for its window of earlier scans, the product's form of STCLoc's temporal aggregation
  scr-kpcl    scene-coordinate regression with PELoc's key-point contrastive learning (eq. 8, weight 2);
              with its window row

Each model is trained on session 00 of each world with the same wall-time budget (`--minutes` of training,
each model's own epoch count), its epoch chosen and its confidence fitted on session 01, and measured on every
frame of session 02, as `benchmarks/apr.py` does for one model (its docstring says what each column is). A
model's run folder (OUT/MODEL/WORLD) holds its training, its plots and `rows.json`, the measured rows: a folder
with `rows.json` is read, not trained or measured again (delete the file to measure again), so runs on
different worlds can go on in separate processes, one per core, and a last call prints the whole table.

    .venv/bin/python benchmarks/pose_models.py --worlds var/apr/urban-9701 var/apr/campus-9702 \\
        var/apr/forest-9703 --out var/pose-models [--models scr-kpcl apr] [--minutes 35] [--threads 1]

The table is printed and written to OUT/pose_models.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from apr import world_rows

MODELS = {
    "apr": {"method": "apr", "apr_config": {}, "kp_cl": 0.0},
    "apr-randla": {"method": "apr", "apr_config": {"point_backbone": "randla"}, "kp_cl": 0.0},
    "scr": {"method": "scene-coordinates", "apr_config": {}, "kp_cl": 0.0},
    "scr-kpcl": {"method": "scene-coordinates", "apr_config": {}, "kp_cl": 2.0},
}
HEADER = ("| model | map | pose from | training min (epochs, best) | position median / p90 | "
          "orientation median / p90 | within 2 m and 5 deg | confidence >= 0.9: answers, right | ms a query |")


def model_rows(model: str, world: Path, args) -> list[dict]:
    out = args.out / model
    measured = out / world.name / "rows.json"
    if measured.is_file():
        return json.loads(measured.read_text())
    run = argparse.Namespace(**MODELS[model], out=out, preset="cpu", scr_config={}, epochs=None,
                             minutes=args.minutes, window=args.window, window_spacing=args.window_spacing,
                             cache=args.cache)
    rows = [{"model": model, **row} for row in world_rows(world, run)]
    measured.write_text(json.dumps(rows, indent=2))
    return rows


def markdown_row(row: dict) -> str:
    world, _, window = row["world"].partition(" window ")
    confident = "-" if row.get("confident") is None else \
        f"{row['confident']}, {row['confident_within']:.0%}" if row["confident"] else "none"
    return (f"| {row['model']} | {world} | {'window ' + window if window else 'one scan'} | "
            f"{row['training_minutes']:.1f} ({row['epochs']}, {row['best_epoch']}) | "
            f"{row['position_median_m']:.2f} / {row['position_p90_m']:.1f} m | "
            f"{row['orientation_median_deg']:.2f} / {row['orientation_p90_deg']:.1f} deg | "
            f"{row['within_2m_5deg']:.0%} | {confident} | {row['ms_per_query']:.0f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worlds", type=Path, nargs="+", required=True,
                        help="`lidarplace simulate` outputs of 3 sessions")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--models", nargs="+", choices=sorted(MODELS), default=list(MODELS))
    parser.add_argument("--minutes", type=float, default=35.0, help="training wall-time budget of every model")
    parser.add_argument("--window", type=int, default=5, help="scene-coordinate models: scans of the window row")
    parser.add_argument("--window-spacing", type=float, default=15.0, help="metres of path between window scans")
    parser.add_argument("--cache", type=Path, default=None, help="prepared frames (default: each model's)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    for world in args.worlds:
        if not all((world / session / "poses.txt").is_file() for session in ("00", "01", "02")):
            parser.error(f"{world}: expected a simulated world with sessions 00, 01 and 02 (lidarplace simulate "
                         f"--sessions 3)")
    torch.set_num_threads(args.threads)
    rows = [row for world in args.worlds for model in args.models for row in model_rows(model, world, args)]
    table = "\n".join([HEADER, "|" + "---|" * HEADER.count(" | ") + "---|", *map(markdown_row, rows)])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "pose_models.md").write_text(
        f"Training budget {args.minutes:g} min per model and world; `{' '.join(args.models)}`\n\n{table}\n")
    print(table)
    print(f"table: {args.out / 'pose_models.md'}")


if __name__ == "__main__":
    main()
