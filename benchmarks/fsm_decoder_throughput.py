"""Frames per second of the FSM decoder (``rugbot.decoding.FsmDecoder``), beside a dense reference.

    .venv/bin/python benchmarks/fsm_decoder_throughput.py [--frames 335] [--min-dur 60] [--repeat 5]

The decoder as notebook 09 and the closed loop use it, at the size of a long paper-scale clip:
seven classes of ``--min-dur`` chained sub-states each (420 expanded states by default), over
``--frames`` frames of random class posteriors. It times ``decode`` (offline Viterbi) and
``filter`` (the causal forward filter), the best of ``--repeat`` calls each after one untimed call, against the simple
reference: the textbook Viterbi over the dense (S, S) log-transition matrix, written out from the
decoder's model (its chains, stay and leave probabilities), which must give the same class sequence. The last line is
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


def dense_log_transitions(d: decoding.FsmDecoder) -> np.ndarray:
    """(S, S) log-probabilities, ``[i, s]`` for i -> s, written out from the decoder's public model
    (``first``/``last`` sub-states, ``p_leave``, ``exit_prob``), not from its predecessor lists."""
    log_a = np.full((d.n_states, d.n_states), -np.inf)
    with np.errstate(divide="ignore"):
        for c in range(d.n_classes):
            for i in range(d.first[c], d.last[c]):
                log_a[i, i + 1] = 0.0                                  # the chain: probability 1
            log_a[d.last[c], d.last[c]] = np.log1p(-d.p_leave[c])      # stay
            for b in range(d.n_classes):                               # leave to an allowed successor
                if d.exit_prob[c, b] > 0:
                    log_a[d.last[c], d.first[b]] = np.log(d.p_leave[c] * d.exit_prob[c, b])
    return log_a


def dense_viterbi(d: decoding.FsmDecoder, log_a: np.ndarray, proba: np.ndarray) -> np.ndarray:
    """Textbook Viterbi over the full (S, S) log-transition matrix, uniform start: the reference."""
    S = d.n_states
    loge = np.log(np.maximum(proba, 1e-12))[:, d.state_class]   # the decoder's emission floor (module docstring)
    back = np.empty((len(proba), S), dtype=np.int64)
    delta = -np.log(S) + loge[0]
    for t in range(1, len(proba)):
        cand = delta[:, None] + log_a                      # (S, S)
        back[t] = cand.argmax(axis=0)
        delta = cand[back[t], np.arange(S)] + loge[t]
    path = np.empty(len(proba), dtype=np.int64)
    path[-1] = int(delta.argmax())
    for t in range(len(proba) - 1, 0, -1):
        path[t - 1] = back[t, path[t]]
    return d.state_class[path]


def best(fn, repeat: int):
    """(the shortest of ``repeat`` timed calls' seconds, the last call's result), after one untimed call."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=335, help="frames of one clip (paper scale: ~335)")
    ap.add_argument("--min-dur", type=int, default=60, help="sub-states per class")
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()
    d = decoding.FsmDecoder(np.full(N_CLASSES, a.min_dur), np.full(N_CLASSES, a.min_dur + 20.0))
    proba = np.random.default_rng(0).dirichlet(np.ones(N_CLASSES), size=a.frames)
    log_a = dense_log_transitions(d)
    t_dec, got = best(lambda: d.decode(proba), a.repeat)
    t_fil, _ = best(lambda: d.filter(proba), a.repeat)
    t_ref, ref = best(lambda: dense_viterbi(d, log_a, proba), max(1, a.repeat // 2))
    assert np.array_equal(got, ref), "decode disagrees with the dense reference Viterbi"
    fps = params.load("paper").recordings.fps
    n = a.frames
    print(f"{d.n_states} expanded states, {n} frames; decode agrees with the dense reference frame for frame")
    print(f"decode {t_dec * 1e3:.1f} ms ({n / t_dec:.0f} frames/s), filter {t_fil * 1e3:.1f} ms ({n / t_fil:.0f} frames/s), "
          f"dense reference {t_ref * 1e3:.1f} ms ({n / t_ref:.0f} frames/s); real time {fps} frames/s")
    print(f"RESULT fsm_decoder_throughput {n / t_dec:.0f} frames/s filter_fps={n / t_fil:.0f} "
          f"vs_dense_reference={t_ref / t_dec:.1f}x x_realtime={n / t_dec / fps:.0f} states={d.n_states} frames={n}")


if __name__ == "__main__":
    main()
