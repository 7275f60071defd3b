"""Draw an ``ogm-predict`` forecast bag from above, from its messages alone: one forecast placed
by its OccupancyGrid origin in the odometry frame beside the grid observed at the time it
predicts, with the car's path from /tf (``ogm_evaluation.forecast_bag.top_view``).

    python -m ogm_evaluation.render_bag OUT/forecast_bag --out docs/img/bag_forecast.png
                                        [--forecast I] [--step K] [--scale PX_PER_CELL]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ogm_datasets.bags import BagError
from ogm_evaluation.forecast_bag import top_view
from ogm_evaluation.forecast_images import write_png


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ogm_evaluation.render_bag", description=__doc__.split("\n\n")[0])
    ap.add_argument("bag", type=Path, help="the forecast bag (folder or .mcap)")
    ap.add_argument("--out", type=Path, required=True, help="PNG to write")
    ap.add_argument("--forecast", type=int, help="which forecast (index; default the middle one)")
    ap.add_argument("--step", type=int, help="horizon in steps (default the last)")
    ap.add_argument("--scale", type=int, help="pixels per cell (default: panels >= 320 px)")
    a = ap.parse_args(argv)
    try:
        img = top_view(a.bag, forecast=a.forecast, step=a.step, scale=a.scale)
    except BagError as e:
        print(f"render_bag: error: {e}", file=sys.stderr)
        return 2
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_png(a.out, img)
    print(f"{a.out}: {img.shape[1]} x {img.shape[0]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
