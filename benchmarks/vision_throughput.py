"""CPU throughput of the SigLIP embedding path, beside the offline HOG encoder, in frames/s.

    .venv/bin/python benchmarks/vision_throughput.py [--profile paper] [--frames 64] [--batch 32]

No download: the SigLIP here is ``SiglipVisionModel(SiglipVisionConfig())`` -- the default
config *is* the siglip-base-patch16-224 vision tower (768 wide, 12 layers, 12 heads, 16-px patches,
224 px), randomly initialised, so the arithmetic per frame equals the real checkpoint's. It is
saved to a temporary folder and loaded through :class:`rugbot.vision.siglip.SiglipEncoder`, the
code the notebook uses (processor resize + normalise, ``inference_mode`` forward, pooled output).
Frames are 640x480 RGB (the surrogate clips' size). The reference in the same run is the HOG
encoder of the offline appearance baseline on the same frames. The last line is
``RESULT siglip_embed_throughput <fps> frames/s hog_fps=... paper_minutes=...`` where
``paper_minutes`` is the time the profile's sampled frames (probe/fusion plus test, estimated)
would take to embed once at the measured rate (later runs read the cache); ``cpu_s_per_frame``
(process CPU time over all threads) does not depend on how busy the machine is.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from rugbot import params as P  # noqa: E402
from rugbot.vision.appearance import HogEncoder  # noqa: E402
from rugbot.vision.siglip import SiglipEncoder  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--frames", type=int, default=64)
    ap.add_argument("--batch", type=int, default=None, help="default: vision.batch_size of the profile")
    a = ap.parse_args()
    p = P.load(a.profile)
    batch = a.batch or p.vision.batch_size
    import torch
    from transformers import SiglipImageProcessorPil, SiglipVisionConfig, SiglipVisionModel

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in range(a.frames)]
    with tempfile.TemporaryDirectory() as d:
        torch.manual_seed(0)
        SiglipVisionModel(SiglipVisionConfig()).save_pretrained(d)
        SiglipImageProcessorPil(size={"height": 224, "width": 224}).save_pretrained(d)
        enc = SiglipEncoder(d)
        enc(frames[:2])                                            # warm-up
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(0, len(frames), batch):
            out = enc(frames[i:i + batch])
        sig_fps = len(frames) / (time.perf_counter() - t0)
        cpu_per_frame = (time.process_time() - c0) / len(frames)   # all threads: robust to a busy machine
    assert out.shape[1] == 768
    hog = HogEncoder(p.vision.hog_size)
    hog(frames[:2])
    t0 = time.perf_counter()
    for i in range(0, len(frames), 64):
        hog(frames[i:i + 64])
    hog_fps = len(frames) / (time.perf_counter() - t0)
    # frames embedded once per profile: the train+val sample plus test frames at the same rate
    # (test clips are split.test / (split.train + split.val) of the pool)
    s = p.recordings.split
    n = max(p.vision.probe_frames, p.vision.fusion_frames) * (1 + s.test / (s.train + s.val))
    print(f"torch threads {torch.get_num_threads()}, batch {batch}, {a.frames} frames of 640x480")
    print(f"SigLIP base (random init, real architecture): {sig_fps:.2f} frames/s, {cpu_per_frame:.3f} CPU-s/frame "
          f"(load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)")
    print(f"HOG {p.vision.hog_size[0]}x{p.vision.hog_size[1]} (reference): {hog_fps:.1f} frames/s")
    print(f"profile {a.profile}: ~{n:.0f} frames to embed -> {n / sig_fps / 60:.1f} min SigLIP, {n / hog_fps / 60:.2f} min HOG")
    print(f"RESULT siglip_embed_throughput {sig_fps:.2f} frames/s hog_fps={hog_fps:.1f} "
          f"paper_minutes={n / sig_fps / 60:.1f} cpu_s_per_frame={cpu_per_frame:.3f} "
          f"load={os.getloadavg()[0]:.1f} profile={a.profile} batch={batch}")


if __name__ == "__main__":
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    main()
