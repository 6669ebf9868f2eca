"""Frames per second of the FSM decoder (``rugbot.decoding.FsmDecoder``), beside a dense reference.

    .venv/bin/python benchmarks/fsm_decoder_throughput.py [--frames 335] [--min-dur 60] [--repeat 5]

The decoder as notebook 09 and the closed loop use it, at the size of a long paper-scale clip:
seven classes of ``--min-dur`` chained sub-states each (420 expanded states by default), over
``--frames`` frames of random class posteriors. It times ``decode`` (offline Viterbi) and
``filter`` (the causal forward filter), the best of ``--repeat`` calls each, against the simple
reference: the same Viterbi over the dense (S, S) log-transition matrix, built from the decoder's
own predecessor lists, which must give the same class sequence. The last line is
``RESULT fsm_decoder_throughput <decode frames/s> frames/s filter_fps=... vs_dense_reference=...``;
real time is the recordings' 20 frames/s.
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rugbot import decoding, params  # noqa: E402
from rugbot.taxonomy import N_CLASSES  # noqa: E402


def dense_viterbi(d: decoding.FsmDecoder, proba: np.ndarray) -> np.ndarray:
    """Textbook Viterbi over the full (S, S) log-transition matrix: the reference."""
    S = d.n_states
    log_a = np.full((S, S), -np.inf)                       # log_a[i, s]: i -> s
    for s in range(S):
        for i, lw in zip(d._pred[s], d._logw[s]):
            if np.isfinite(lw):
                log_a[i, s] = lw
    loge = np.log(np.maximum(proba, decoding._EPS))[:, d.state_class]
    back = np.empty((len(proba), S), dtype=np.int64)
    delta = d._log_init + loge[0]
    for t in range(1, len(proba)):
        cand = delta[:, None] + log_a                      # (S, S)
        back[t] = cand.argmax(axis=0)
        delta = cand[back[t], np.arange(S)] + loge[t]
    path = np.empty(len(proba), dtype=np.int64)
    path[-1] = int(delta.argmax())
    for t in range(len(proba) - 1, 0, -1):
        path[t - 1] = back[t, path[t]]
    return d.state_class[path]


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=335, help="frames of one clip (paper scale: ~335)")
    ap.add_argument("--min-dur", type=int, default=60, help="sub-states per class")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    d = decoding.FsmDecoder(np.full(N_CLASSES, a.min_dur), np.full(N_CLASSES, a.min_dur + 20.0))
    proba = np.random.default_rng(0).dirichlet(np.ones(N_CLASSES), size=a.frames)
    ref = dense_viterbi(d, proba)
    got = d.decode(proba)
    assert np.array_equal(got, ref), "decode disagrees with the dense reference Viterbi"
    t_dec = best(lambda: d.decode(proba), a.repeat)
    t_fil = best(lambda: d.filter(proba), a.repeat)
    t_ref = best(lambda: dense_viterbi(d, proba), max(1, a.repeat // 2))
    fps = params.load("paper").recordings.fps
    n = a.frames
    print(f"{d.n_states} expanded states, {n} frames; decode agrees with the dense reference frame for frame")
    print(f"decode {t_dec * 1e3:.1f} ms ({n / t_dec:.0f} frames/s), filter {t_fil * 1e3:.1f} ms ({n / t_fil:.0f} frames/s), "
          f"dense reference {t_ref * 1e3:.1f} ms ({n / t_ref:.0f} frames/s); real time {fps} frames/s")
    print(f"RESULT fsm_decoder_throughput {n / t_dec:.0f} frames/s filter_fps={n / t_fil:.0f} "
          f"vs_dense_reference={t_ref / t_dec:.1f}x x_realtime={n / t_dec / fps:.0f} states={d.n_states} frames={n}")


if __name__ == "__main__":
    main()
