"""``zedmap watch``: map frames as they are written into a folder (live flights)."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import Any

from ..pipeline import Runner
from ..plugins import load_registry
from ..progress import Progress
from ..stages import StreamPause
from ._pipeline_args import add_pipeline_args, config_from_args, print_summary


def register(sub: Any, common: argparse.ArgumentParser) -> None:
    p = sub.add_parser(
        "watch",
        parents=[common],
        help="map frames as they appear in a folder, until idle or interrupted (Ctrl-C or SIGTERM)",
        description=(
            "Watch a folder and process each new image once its write has finished. Clusters are "
            "processed as soon as they close; DSM/ortho previews are rewritten every few clusters. "
            "When no new frame has come for a few frame intervals (--pause-intervals), the open "
            "cluster is mapped at once and the previews then show every frame so far; frames that "
            "come later start a new cluster. "
            "Ends after --idle-timeout seconds without a new frame, or on Ctrl-C, and then "
            "finalizes the products."
        ),
        epilog=(
            "examples:\n"
            "  zedmap watch /media/drone/DCIM -o live --idle-timeout 120\n"
            "  zedmap watch incoming -o live --width 768 --progress json\n"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_pipeline_args(p)
    p.add_argument("--idle-timeout", type=float, default=None,
                   help="seconds without a new frame before finishing (0 = until Ctrl-C; default 60)")
    p.add_argument("--pause-intervals", type=float, default=None,
                   help="map the open cluster once no new frame has come for this many frame intervals "
                        "(at least frame_source.pause_min_seconds; 0 = only at the end; default 3)")
    p.add_argument("--poll", type=float, default=None, help="seconds between folder scans")
    p.set_defaults(func=run)


def run(args: argparse.Namespace, progress: Progress) -> int:
    registry = load_registry()
    if args.idle_timeout is not None:
        args.set.append(f"frame_source.idle_timeout={args.idle_timeout}")
    if args.pause_intervals is not None:
        args.set.append(f"frame_source.pause_intervals={args.pause_intervals}")
    if args.poll is not None:
        args.set.append(f"frame_source.poll_seconds={args.poll}")
    cfg = config_from_args(args, registry, source="watch")
    source = registry.create("frame_source", cfg.frame_source.name, cfg.frame_source.params, None)
    runner = Runner(cfg, registry, args.output, progress=progress, stop_after=args.stop_after)
    runner.previews.enabled = True
    runner.prefetch_features = True
    progress.start("frames", None, "frames")
    runner.start_progress()
    previous = _stop_on_sigterm()
    try:
        for path in source.paths(args.images):
            if isinstance(path, StreamPause):
                # No new frame for a while: map the open cluster now (the flight may be over).
                runner.pause()
                continue
            runner.feed(path, arrived=getattr(source, "first_seen", {}).get(Path(path).name))
            progress.update("frames", 1, path.name)
    except KeyboardInterrupt:
        if not args.quiet:
            print("zedmap: interrupted: finalizing the products of the frames so far", file=sys.stderr)
    finally:
        progress.finish("frames")
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    summary = runner.finish()
    print_summary(summary, args.quiet)
    return 0


def _stop_on_sigterm() -> Any:
    """Make SIGTERM (``kill PID``, a service manager's stop) end the watch like Ctrl-C does:
    the products of the frames so far are finalized. Returns the previous handler (None
    when not in the main thread, where Python cannot install one)."""
    def stop(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        return signal.signal(signal.SIGTERM, stop)
    except ValueError:
        return None
