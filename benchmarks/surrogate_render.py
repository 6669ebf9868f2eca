"""Surrogate clip rendering: the composited renderer against one pass over every geom, in one run.

    .venv/bin/python benchmarks/surrogate_render.py [--profile paper] [--clips 2]

Renders the same clips (seeds 0..clips-1, the paper profile's 640x480, three renders a frame for
motion blur) both ways, alternating, each on one core (``LP_NUM_THREADS=0``: llvmpipe rasterises
in the calling thread, so the process's CPU seconds are the render's work and not its helper
threads' waiting), and checks that the videos, their truth sidecars and boundary files are byte
for byte the same. The reference is
``render: whole`` (:meth:`rugbot.recordings.surrogate.Stage.render_whole`). The last line is
``RESULT surrogate_render <x> x whole_s=... composite_s=... identical=yes|no ...``.
"""
import argparse
import hashlib
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "0")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rugbot import params  # noqa: E402
from rugbot.recordings import surrogate  # noqa: E402


def digest(r: dict) -> str:
    h = hashlib.sha1()
    for k in ("video", "truth", "labels"):
        h.update(Path(r[k]).read_bytes())
    return h.hexdigest()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--clips", type=int, default=2)
    a = ap.parse_args()
    p = params.load(a.profile)
    pj = p.model_dump(mode="json")
    secs, sums, frames = {"whole": 0.0, "composite": 0.0}, {"whole": [], "composite": []}, 0
    with tempfile.TemporaryDirectory() as d:
        for seed in range(a.clips):
            for how in ("whole", "composite") if seed % 2 == 0 else ("composite", "whole"):
                out = Path(d) / how
                out.mkdir(exist_ok=True)
                t0 = time.process_time()
                r = surrogate.render_clip({"params": pj, "name": f"clip{seed}", "dir": str(out), "seed": seed, "render": how})
                secs[how] += time.process_time() - t0
                sums[how].append(digest(r))
            frames += r["frames"]
            print(f"clip {seed}: {r['frames']} frames; CPU s so far: whole {secs['whole']:.1f}, composite {secs['composite']:.1f}",
                  flush=True)
    same = sums["whole"] == sums["composite"]
    S = p.recordings.surrogate.blur_samples
    print(f"RESULT surrogate_render {secs['whole'] / secs['composite']:.2f} x whole_s={secs['whole']:.1f} "
          f"composite_s={secs['composite']:.1f} identical={'yes' if same else 'no'} clips={a.clips} frames={frames} "
          f"renders_per_frame={S} size={p.recordings.width}x{p.recordings.height}")


if __name__ == "__main__":
    main()
