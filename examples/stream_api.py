"""Use zedmap_gis from Python: feed frames one at a time, react to clusters as they close.

    python examples/stream_api.py IMAGES OUT [--stop-after clusters|ba|depth|all]

The same :class:`~zedmap_gis.pipeline.Runner` drives ``zedmap run`` and
``zedmap watch``; here frames are fed by hand, as a drone link would.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from zedmap_gis.config import load_config
from zedmap_gis.pipeline import Runner
from zedmap_gis.plugins import load_registry


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("images", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--stop-after", default="all", choices=("clusters", "ba", "depth", "all"))
    ap.add_argument("--config", type=Path, default=Path(__file__).with_name("run_config.toml"))
    args = ap.parse_args()

    registry = load_registry()  # every installed stage implementation, by name
    config = load_config(registry, args.config, {"input": {"images": str(args.images)}}, stop_after=args.stop_after)
    runner = Runner(config, registry, args.out, stop_after=args.stop_after)
    for path in sorted(args.images.glob("*.[jJ][pP][gG]")):
        for cluster in runner.feed(path):  # clusters closed by this frame, already processed
            print(f"cluster {cluster.id}: frames {cluster.frames}, BA window {cluster.window}")
    summary = runner.finish()  # last cluster, fusion, georeference, products
    print(f"{len(summary.frames)} frames, {len(summary.clusters)} clusters; products: {sorted(summary.products)}")


if __name__ == "__main__":
    main()
