"""Why the mixed Transformer's F1 moves between runs, and what holds it still (paper §4.4; notebook 07).

Read from the run store only (nothing is trained here):

* :func:`epoch_curves` -- per seed and epoch: training loss, validation and test macro-F1 (the
  test curve is recorded for this report; no option is chosen on it);
* :func:`epoch_spread` -- across seeds, per epoch: mean, std and range of both curves, and how
  much the score moves from one epoch to the next (is the last epoch a noisy point of a still-
  moving trajectory?);
* :func:`weights_options` -- every ``train.weights`` option (last, best_val, swa, ema) at every
  seed, from one training each (:class:`rugbot.engine.averaging.Candidates` follows the trajectory from the
  side); :func:`choose_on_validation` picks one on validation macro-F1 only;
* :func:`weight_sensitivity` -- the trained model's test F1 when its weights are rounded to
  bf16 or jittered at bf16's relative precision: how far a rounding-sized difference, such as
  two machines' kernels make, moves the number at the end point.

Which kernels make machines diverge is measured by ``benchmarks/kernel_divergence.py``.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from rugbot import metrics
from rugbot.runs import RunResult, datasets, RunSpec
from rugbot.params import WEIGHTS
from rugbot.train import predict_logits

OPTION_LABELS = {"last": "last epoch (paper)", "best_val": "best validation epoch",
                 "swa": "mean of the last epochs' weights (SWA)", "ema": "exponential moving average (EMA)"}


def epoch_curves(results: dict[tuple, RunResult]) -> pd.DataFrame:
    """One row per (seed, epoch): loss, val_f1, test_f1 (NaN where a run did not record it)."""
    rows = []
    for (s,), r in results.items():
        h = r.history
        n = len(h.get("loss", []))
        for e in range(n):
            get = lambda k: h[k][e] if len(h.get(k, [])) > e else np.nan   # noqa: E731
            rows.append({"seed": s, "epoch": e + 1, "loss": get("loss"), "val_f1": get("val_f1"), "test_f1": get("test_f1"),
                         "ema_val_f1": get("ema_val_f1"), "ema_test_f1": get("ema_test_f1")})
    if not rows:
        raise ValueError("epoch_curves: no run recorded per-epoch history (logistic regression has no epochs)")
    return pd.DataFrame(rows)


def epoch_spread(curves: pd.DataFrame) -> pd.DataFrame:
    """Per epoch, across seeds: mean, std and range of val and test F1, and the mean absolute change
    of each from the previous epoch (the epoch-to-epoch swing of one run)."""
    c = curves.sort_values(["seed", "epoch"]).copy()
    for k in ("val_f1", "test_f1", "ema_test_f1"):
        c[f"{k}_step"] = c.groupby("seed")[k].diff().abs()
    g = c.groupby("epoch")
    out = pd.DataFrame({
        "val mean": g["val_f1"].mean(), "val std": g["val_f1"].std(ddof=1), "val range": g["val_f1"].max() - g["val_f1"].min(),
        "test mean": g["test_f1"].mean(), "test std": g["test_f1"].std(ddof=1),
        "test range": g["test_f1"].max() - g["test_f1"].min(),
        "|Δ val| from previous epoch": g["val_f1_step"].mean(), "|Δ test| from previous epoch": g["test_f1_step"].mean(),
        "EMA test mean": g["ema_test_f1"].mean(), "EMA test range": g["ema_test_f1"].max() - g["ema_test_f1"].min(),
        "EMA |Δ test| from previous epoch": g["ema_test_f1_step"].mean(),
    })
    return out.reset_index()


def weights_options(results: dict[tuple, RunResult]) -> pd.DataFrame:
    """One row per ``train.weights`` option: validation and test macro-F1 mean, std and range over
    seeds, and each seed's test F1. Raises naming the run when a run predates the candidates."""
    per: dict[str, dict[str, list]] = {o: {"val": [], "test": [], "epoch": []} for o in WEIGHTS}
    seeds = []
    for (s,), r in results.items():
        cand = r.history.get("candidates")
        if not cand:
            raise ValueError(f"run {r.spec['model']}/{r.spec['regime']}/seed{s} ({r.key}) has no weights candidates "
                             "in its history: it was stored before they were recorded; retrain it")
        seeds.append(s)
        for o in WEIGHTS:
            per[o]["val"].append(cand[o]["val_f1"])
            per[o]["test"].append(cand[o]["test_f1"])
            per[o]["epoch"].append(cand[o]["epoch"])
    rows = []
    for o in WEIGHTS:
        v, t = np.array(per[o]["val"], float), np.array(per[o]["test"], float)
        sd = (lambda a: float(a.std(ddof=1)) if len(a) > 1 else 0.0)   # noqa: E731
        rows.append({"option": o, "weights": OPTION_LABELS[o], "val mean": v.mean(), "val std": sd(v),
                     "test mean": t.mean(), "test std": sd(t), "test range": float(t.max() - t.min()),
                     **{f"test seed {s}": x for s, x in zip(seeds, t)},
                     **({"epoch picked": ", ".join(str(e) for e in per[o]["epoch"])} if o == "best_val" else {})})
    return pd.DataFrame(rows)


def choose_on_validation(table: pd.DataFrame) -> str:
    """The option with the highest mean validation macro-F1 over seeds; ties go to the smaller
    validation std, then to the paper's ``last``. The test columns are never read."""
    t = table[["option", "val mean", "val std"]].copy()
    t["paper_last"] = t["option"] != "last"
    return str(t.sort_values(["val mean", "val std", "paper_last"], ascending=[False, True, True]).iloc[0]["option"])


def weight_sensitivity(result: RunResult, frame_table: pd.DataFrame, n_jitter: int = 5, seed: int = 0) -> pd.DataFrame:
    """Test macro-F1 of ``result``'s model as stored, with every weight rounded to bf16, and with
    every weight multiplied by (1 + e), e ~ N(0, 2^-9) -- bf16's relative rounding error -- over
    ``n_jitter`` draws. Inference only."""
    spec = RunSpec(**result.spec)
    _, _, (xte, yte, _) = datasets(spec, frame_table)
    model = result.model()
    net = model.module
    base = {k: v.clone() for k, v in net.state_dict().items()}

    def f1() -> float:
        return metrics.macro_f1(yte, predict_logits(net, xte).argmax(1))

    rows = [{"weights": "as stored", "test macro-F1": f1()}]
    net.load_state_dict({k: v.to(torch.bfloat16).to(v.dtype) if v.is_floating_point() else v for k, v in base.items()})
    rows.append({"weights": "rounded to bf16", "test macro-F1": f1()})
    g = torch.Generator().manual_seed(seed)
    for i in range(n_jitter):
        net.load_state_dict({k: v * (1 + torch.randn(v.shape, generator=g) * 2.0 ** -9) if v.is_floating_point() else v
                             for k, v in base.items()})
        rows.append({"weights": f"jittered at bf16 precision, draw {i + 1}", "test macro-F1": f1()})
    net.load_state_dict(base)
    out = pd.DataFrame(rows)
    out["Δ vs stored"] = out["test macro-F1"] - out["test macro-F1"].iloc[0]
    return out


def plot_stability(results: dict[tuple, RunResult], options: pd.DataFrame | None = None):
    """Three panels: training loss, validation and test macro-F1 per epoch, one line per seed,
    with the seed range shaded; the right panel marks each weights option's mean test F1."""
    import matplotlib.pyplot as plt

    c = epoch_curves(results)
    fig, axes = plt.subplots(1, 3, figsize=(15.5, 3.8))
    for ax, k, title in zip(axes, ("loss", "val_f1", "test_f1"),
                            ("training loss (eq. 2)", "validation macro-F1 (real val clips)",
                             "test macro-F1 (real test clips; report only)")):
        for i, (s, g) in enumerate(c.groupby("seed")):
            ax.plot(g["epoch"], g[k], marker="o", ms=3, lw=1.2, color=f"C{i}", label=f"seed {s}")
            if k != "loss" and g[f"ema_{k}"].notna().any():
                ax.plot(g["epoch"], g[f"ema_{k}"], ls="--", lw=1.0, color=f"C{i}", alpha=0.8,
                        label=f"seed {s}, EMA weights" if i == 0 else None)
        if k != "loss":
            band = c.groupby("epoch")[k].agg(["min", "max"])
            ax.fill_between(band.index, band["min"], band["max"], color="grey", alpha=0.2, label="seed range")
            ax.set_ylim(0, 1)
        ax.set(xlabel="epoch", title=title)
        ax.xaxis.get_major_locator().set_params(integer=True)
    if options is not None:                       # each option's kept weights, at a "kept" tick after the last epoch
        n = int(c["epoch"].max())
        for (o, m), mk in zip(options[["option", "test mean"]].itertuples(index=False), "s^Dv"):
            axes[2].plot([n + 1], [m], marker=mk, ls="none", ms=7, label=f"kept, {o}: mean {m:.3f}")
        ticks = list(range(1, n + 1, max(n // 6, 1)))
        axes[2].set_xticks(ticks + [n + 1], [str(t) for t in ticks] + ["kept"])
        axes[2].set_xlim(0.5, n + 1.5)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[1].legend(fontsize=7, loc="lower right")
    axes[2].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    fig.tight_layout()
    return fig


def describe(spread: pd.DataFrame, options: pd.DataFrame, chosen: str, profile_option: str) -> str:
    """The notebook's plain-words summary of the tables above it."""
    last = spread.iloc[-1]
    tail = spread.tail(max(len(spread) // 3, 1))
    o = options.set_index("option")
    ema = tail["EMA |Δ test| from previous epoch"].mean()
    lines = [
        f"- Over the last {len(tail)} epochs a run's test macro-F1 moves by {tail['|Δ test| from previous epoch'].mean():.3f} "
        f"a step on average (validation: {tail['|Δ val| from previous epoch'].mean():.3f}); at the last epoch the seeds span "
        f"{last['test range']:.3f} in test F1 and {last['val range']:.3f} in validation F1." + (
            f" The moving average of the weights moves by {ema:.3f} a step over the same epochs." if pd.notna(ema) else ""),
        "- Kept weights, test F1 over seeds (mean ± std): " + "; ".join(
            f"{k} {o.loc[k, 'test mean']:.3f} ± {o.loc[k, 'test std']:.3f}" for k in o.index) + ".",
        f"- Chosen on validation F1 alone: **{chosen}** (validation {o.loc[chosen, 'val mean']:.3f} ± "
        f"{o.loc[chosen, 'val std']:.3f}, against last epoch {o.loc['last', 'val mean']:.3f} ± {o.loc['last', 'val std']:.3f}).",
        f"- This profile keeps `train.weights: {profile_option}`" + (
            "." if profile_option == chosen else
            f"; validation in this run prefers `{chosen}` (set `train.weights` in the profile or in `overrides` to follow it)."),
    ]
    return "\n".join(lines)
