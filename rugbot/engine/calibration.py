"""``attention: auto`` and ``lstm_kernel: auto``: which of the kernels that compute the same function
to train with on this machine: the paper's kernel, unless the fastest is more than 25 % faster than
it; then the fastest. Measured once and cached (issue 31 item 3).

Why: the best kernel depends on the host. On the 2-core AMD host without AMX the fused C cores are
the fast ones (``docs/performance.md``); on a host with AMX, oneDNN's bf16 products may beat the C
attention kernel, which computes in fp32. ``precision: auto`` picks per host from the CPU's flags;
these two options pick from a short timing instead, since no flag says which kernel wins.

:func:`choose` times each valid candidate's forward and backward pass at the run's shapes (the
Transformer's attention cores at batch x W x d_model / heads, through one encoder layer of
:mod:`rugbot.models.transformer`, as many calls a step as the model makes; the LSTM network of
:mod:`rugbot.models.lstm`), in the precision the run resolves to, on one torch thread (as each run
of the pool trains), interleaved round by round, and :func:`pick` chooses from the medians.

Why the margin, and why 25 %: the kernels' roundings differ, and training amplifies them. At
``be60b0e`` a 1.3 % tie chose the LSTM's other kernel on the same host as at ``5c117bf``, and Table
2's LSTM F1 moved from 0.702 to 0.582 (``CHANGELOG.md``). A choice is stable only where the
threshold lies outside the range over which the ratio of the kernels' times moves from one
calibration of a host to the next; inside it, a fresh clone draws its kernel by the hour. On the
AVX-512 AMD host the nine committed paper runs' calibrations (``python
benchmarks/calibration_spread.py --history``; five LSTM rounds each) put the LSTM's torch/fused
ratio at 0.99-1.19, and the first-within-5 % rule this replaces would have picked fused in five and
torch in four. Attention's sdpa/fused was 2.1-2.6 and matmul/fused 1.10-1.44: fused every time, by
the fastest. So the paper's kernel keeps its place unless the fastest beats it by more than MARGIN
= 25 %, the others go by the fastest, and the LSTM is timed over 20 rounds, not 5. That settles
attention on this host, but not the LSTM: six calibrations of 20 rounds in a row gave 1.00-1.26,
and one of the six picked fused. So ``params/paper.yaml`` names ``lstm_kernel: torch``; ``auto``
stays an option where the fused LSTM is far ahead (it trained at 1.45-1.55x torch's rate on the
host without AMX, fp32, ``benchmarks/lstm_throughput.py``; no calibration has run there yet).

It takes a few seconds, once: the result is a JSON file under ``cache_dir("calibration")``, named
by a hash of everything the choice depends on (CPU model and flags, torch's version, the C
kernels' build key, the candidates, the margin, the shapes, the precision), written atomically and
sealed; a missing, altered (its choice not the one its times give), cut-short or unreadable entry
is moved aside (:func:`rugbot.cache.check_sealed`) and measured again.

What it never does: change a run's function. Every candidate computes the same function of the
same weights (``tests/test_engine.py``); :func:`rugbot.engine.config.resolve` puts the chosen
kernel, never ``auto``, into the :class:`~rugbot.engine.config.EngineConfig`, so the run's key names
what it trained with. The timing runs under ``torch.random.fork_rng``, so it draws nothing from the
generator a run then seeds and uses. An explicit ``fused``/``matmul``/``sdpa``/``torch`` is never
measured or overridden. :func:`manifest_record` is what ``MANIFEST.json`` records.
"""
from __future__ import annotations

import contextlib
import functools
import json
import platform
import statistics
import time
from dataclasses import asdict, dataclass

from rugbot import native
from rugbot.params import ATTENTIONS, FUSED_MAX_FRAMES, FUSED_MAX_HEAD_DIM, LSTM_KERNELS, ModelParams, WindowParams

VERSION = 3                                  # of the measurement and its rule; a new one measures again
MARGIN = 0.25                                # pick: the paper's kernel unless the fastest is more than this faster
OPTIONS = {"attention": "transformer", "lstm_kernel": "lstm"}
CANDIDATES = {"attention": ATTENTIONS, "lstm_kernel": LSTM_KERNELS}   # every kernel; candidates() keeps those valid here
REPS = {"attention": 10, "lstm_kernel": 20}  # timed rounds per candidate, after WARMUP ... (the LSTM's steps vary most)
WARMUP = 1
BUDGET_S, MIN_REPS = 10.0, 3                 # ... fewer (at least MIN_REPS) once the rounds take BUDGET_S
_MEMO: dict[str, dict] = {}                  # this process's choices, by cache file name


@dataclass(frozen=True)
class Shapes:
    """The shapes a calibration times: the run's batch and window, the model's sizes."""

    batch: int = 512
    width: int = WindowParams().width
    n_features: int = 13
    d_model: int = ModelParams().transformer.d_model
    heads: int = ModelParams().transformer.heads
    layers: int = ModelParams().transformer.layers
    dropout: float = ModelParams().transformer.dropout
    center_token_only: bool = False
    dropout_masks: str = "torch"
    hidden: int = ModelParams().lstm.hidden
    lstm_layers: int = ModelParams().lstm.layers

    @classmethod
    def of(cls, train, models: ModelParams | None = None, width: int | None = None, dropout_masks: str | None = None,
           n_features: int | None = None) -> "Shapes":
        from rugbot.features import N_FEATURES
        m = models or ModelParams()
        return cls(batch=train.batch_size, width=WindowParams().width if width is None else width,
                   n_features=N_FEATURES if n_features is None else n_features, d_model=m.transformer.d_model,
                   heads=m.transformer.heads, layers=m.transformer.layers, dropout=m.transformer.dropout,
                   center_token_only=train.center_token_only, dropout_masks=dropout_masks or "torch",
                   hidden=m.lstm.hidden, lstm_layers=m.lstm.layers)

    def of_option(self, option: str) -> dict:
        """Only the sizes ``option``'s timing reads (so an LSTM's size does not re-time attention)."""
        d = asdict(self)
        keep = (("batch", "width", "d_model", "heads", "layers", "dropout", "center_token_only", "dropout_masks")
                if option == "attention" else ("batch", "width", "n_features", "hidden", "lstm_layers"))
        return {k: d[k] for k in keep}


def pick(seconds: dict[str, float | None], cands: tuple[str, ...], margin: float | None = None) -> str:
    """The first of ``cands`` (the paper's kernel) if its median is within ``margin`` (a fraction;
    default MARGIN) of the fastest's, else the fastest (the earlier of equals). A candidate without
    a time (it raised) is never picked; when none has one, the first."""
    margin = MARGIN if margin is None else margin
    timed = {c: seconds[c] for c in cands if seconds.get(c) is not None}
    if not timed:
        return cands[0]
    fastest = min(timed, key=timed.get)
    return cands[0] if cands[0] in timed and timed[cands[0]] <= timed[fastest] * (1 + margin) else fastest


def candidates(option: str, shapes: Shapes) -> tuple[str, ...]:
    """The values of ``option`` that can run here at ``shapes`` (on the CPU)."""
    out = []
    for c in CANDIDATES[option]:
        if c == "fused":
            if not native.available():
                continue
            if option == "attention" and (shapes.width > FUSED_MAX_FRAMES or
                                          shapes.d_model // shapes.heads > FUSED_MAX_HEAD_DIM):
                continue
        out.append(c)
    return tuple(out)


@functools.lru_cache(maxsize=1)
def _cpu() -> tuple[str, str]:
    """(CPU model name, a hash of its flags): from /proc/cpuinfo, else platform (read once: every
    ``auto`` run spec's resolution names its cache entry with it)."""
    from rugbot.params.base import stable_hash
    model = flags = None
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name") and model is None:
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and flags is None:
                flags = " ".join(sorted(line.split(":", 1)[1].split()))
    except OSError:
        pass
    return model or platform.processor() or platform.machine(), stable_hash(flags or platform.platform())


def cache_key(option: str, precision: str, shapes: Shapes, cands: tuple[str, ...]) -> dict:
    """Everything ``option``'s choice depends on; its hash names the cache file. torch's version is
    its installed distribution's (the string ``torch.__version__`` gives), so reading a cached choice
    does not import torch."""
    from importlib.metadata import version
    model, flags = _cpu()
    return {"version": VERSION, "option": option, "candidates": list(cands), "margin": MARGIN, "precision": precision,
            "shapes": shapes.of_option(option), "threads": 1, "cpu_model": model, "cpu_flags": flags,
            "machine": platform.machine(), "torch": version("torch"),
            "native": native.build_key() if "fused" in cands else None}


def choose(option: str, precision: str, shapes: Shapes, reps: int | None = None, warmup: int = WARMUP) -> dict:
    """The calibration record of ``option`` (``attention`` | ``lstm_kernel``) here: ``chosen``, the
    median ``seconds`` per candidate, the ``key`` and its ``file`` -- read from the cache, or
    measured (:func:`measure`) and cached. ``cached`` says which."""
    from rugbot.cache import cache_dir, check_sealed, quarantine, seal, write_json
    from rugbot.params.base import stable_hash
    if option not in OPTIONS:
        raise ValueError(f"calibration: {option!r} is not one of {', '.join(OPTIONS)}")
    cands = candidates(option, shapes)
    key = cache_key(option, precision, shapes, cands)
    name = f"{option}-{stable_hash(key)}.json"
    if name in _MEMO:
        return _MEMO[name]
    path = cache_dir("calibration") / name
    rec = None
    if check_sealed(path, "calibration"):
        try:
            rec = json.loads(path.read_text())
            if rec.get("key") != key or set(rec.get("seconds", {})) != set(cands):
                raise ValueError("its key does not match its name")
            if rec.get("chosen") != pick(rec["seconds"], cands):
                raise ValueError("its choice is not the one its times give")
            rec["cached"] = True
        except (OSError, ValueError, AttributeError, TypeError) as e:
            quarantine(path, "calibration", f"unreadable ({type(e).__name__}: {e})"[:160])
            rec = None
    if rec is None:
        t0 = time.perf_counter()
        seconds = measure(option, cands, precision, shapes, REPS[option] if reps is None else reps, warmup) \
            if len(cands) > 1 else {cands[0]: None}
        rec = {"option": option, "chosen": pick(seconds, cands), "seconds": seconds, "key": key, "file": name,
               "measured": time.strftime("%Y-%m-%dT%H:%M:%S"), "measure_seconds": round(time.perf_counter() - t0, 2)}
        write_json(path, rec)
        seal(path)
        rec = dict(rec, cached=False)
    _MEMO[name] = rec
    return rec


def reset() -> None:
    """Forget this process's choices (the next :func:`choose` reads the cache again)."""
    _MEMO.clear()


@contextlib.contextmanager
def _one_thread():
    import torch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=[]):      # the run's generator is left as it was
            torch.manual_seed(0)
            yield
    finally:
        torch.set_num_threads(n)


def measure(option: str, cands: tuple[str, ...], precision: str, shapes: Shapes, reps: int,
            warmup: int = WARMUP) -> dict[str, float | None]:
    """Median seconds of one training step's forward and backward through each candidate, rounds
    interleaved (so a load that comes and goes falls on all), ``reps`` rounds or fewer (at least
    MIN_REPS) once they have taken BUDGET_S; a candidate that raises is None."""
    with _one_thread():
        steps = {}
        for c in cands:
            try:
                steps[c] = _step(option, c, precision, shapes)
                for _ in range(warmup):
                    steps[c]()
            except Exception:                 # e.g. oneDNN without a bf16 primitive: not a candidate here
                steps.pop(c, None)
        times: dict[str, list[float]] = {c: [] for c in steps}
        t_all = time.perf_counter()
        for r in range(reps):
            if r >= MIN_REPS and time.perf_counter() - t_all > BUDGET_S:   # a slow path (emulated bf16): enough
                break
            for c, step in steps.items():
                t0 = time.perf_counter()
                step()
                times[c].append(time.perf_counter() - t0)
    return {c: (round(statistics.median(times[c]), 6) if times.get(c) else None) for c in cands}


def _step(option: str, cand: str, precision: str, s: Shapes):
    """A closure that runs one forward and backward of ``cand`` at the shapes, in ``precision``."""
    import torch
    from torch import nn

    from rugbot.engine.dropout import use_packed_dropout
    from rugbot.engine.precision import forward_fn
    if option == "attention":
        from rugbot.models.transformer import EncoderLayer

        class Attention(nn.Module):           # the attention calls of one model step, through one layer
            def __init__(self):
                super().__init__()
                self.layer = EncoderLayer(s.d_model, s.heads, 2 * s.d_model, s.dropout, cand)

            def forward(self, x):
                out = 0
                for i in range(s.layers):
                    last = i == s.layers - 1
                    a = self.layer.self_attention(x, s.width // 2 if (last and s.center_token_only) else None)
                    out = out + a.float().sum()
                return out
        net = Attention().train()
        if s.dropout_masks in ("packed", "fused"):
            use_packed_dropout(net, fused=s.dropout_masks == "fused")
        x = torch.randn(s.batch, s.width, s.d_model, requires_grad=True)   # as the embedding's output
    else:
        from rugbot.models.lstm import LSTMNet
        net = LSTMNet(s.n_features, 7, s.hidden, s.lstm_layers, cand).train()
        x = torch.randn(s.batch, s.width, s.n_features)
    fwd = forward_fn(net, precision, "cpu")           # bf16 autocast or bf16 master copies, as a run

    def step():
        fwd(x).float().sum().backward()
    return step


def manifest_record(params, cuda_available: bool | None = None) -> dict | None:
    """What ``MANIFEST.json`` records of the calibration: None when no option is ``auto``; else,
    per ``auto`` option, the chosen kernel, the median seconds per candidate, whether it was read
    from the cache, and the cache key and file (measured now if not cached)."""
    from rugbot.engine.config import resolve   # the one resolution: device, precision and masks as the run has them
    t = params.train
    auto = [o for o in OPTIONS if getattr(t, o) == "auto"]
    if not auto:
        return None
    out = {}
    for option in auto:
        cfg = resolve(t, OPTIONS[option], cuda_available, params.models, params.windows.width)
        if cfg.device == "cuda":             # PyTorch's own paths there
            out[option] = {"chosen": getattr(cfg, option), "why": "CUDA: PyTorch's own path"}
            continue
        shapes = Shapes.of(t, params.models, params.windows.width, cfg.dropout_masks)
        rec = choose(option, cfg.precision, shapes)   # the same cached choice resolve() read
        out[option] = {k: rec[k] for k in ("chosen", "seconds", "cached", "file", "key", "measured")}
    return out


def main(argv=None) -> None:
    """``python -m rugbot.engine.calibration [profile]``: what ``auto`` picks here for both options at
    the profile's shapes and precision (read from the cache, or measured now and cached)."""
    import argparse

    from rugbot import params as params_mod
    from rugbot.engine import calibration   # the module resolve() reads (not __main__), so "cached" says whether this run measured
    ap = argparse.ArgumentParser(description=main.__doc__.splitlines()[0])
    ap.add_argument("profile", nargs="?", default="paper")
    args = ap.parse_args(argv)
    p = params_mod.load(args.profile, overrides={"train.attention": "auto", "train.lstm_kernel": "auto"})
    rec = calibration.manifest_record(p)
    print(json.dumps(rec, indent=1))
    print("RESULT calibration " + " ".join(
        f"{o}={r['chosen']} ({', '.join(f'{c}={s * 1e3:.1f}ms' for c, s in (r.get('seconds') or {}).items() if s)})"
        f"{' cached' if r.get('cached') else ''}" for o, r in rec.items()))


if __name__ == "__main__":
    main()
