"""The stabilising weights options (train.weights) and the seed-aware verdict rule (issue 17)."""
import dataclasses

import numpy as np
import pytest
import torch

from rugbot.models.conv1d import Conv1DNet
from rugbot.engine.config import resolve
from rugbot.params import TrainParams
from rugbot.train import fit


def engine(**train):
    """The Conv1D's engine config for these ``params.train`` values."""
    return resolve(TrainParams(**train), "conv1d")


def _train(problem, epochs, weights="last", **kw):
    """A small Conv1D (it has BatchNorm, so running statistics are averaged too) trained for
    ``epochs``; returns (state dict, history)."""
    xtr, ytr, xte, yte = problem
    torch.manual_seed(0)
    net = Conv1DNet(13, channels=(8, 8), kernel=3)
    cfg = engine(batch_size=kw.pop("batch_size", 256), epochs=epochs, weights=weights, **kw)
    h = fit(net, xtr, ytr, cfg, seed=0, val=(xte, yte), test=(xte, yte), progress=False)
    return {k: v.clone() for k, v in net.state_dict().items()}, h


def _close(a, b, atol=1e-6):
    for k in a:
        if a[k].is_floating_point():
            torch.testing.assert_close(a[k], b[k], atol=atol, rtol=1e-5, msg=k)


def test_the_options_never_change_the_trajectory_and_swa_is_the_mean_of_epoch_ends(problem):
    # the weights at the end of epoch e of a longer run are the last weights of an e-epoch run
    w2, _ = _train(problem, 2)
    w3, h3 = _train(problem, 3)
    swa, hs = _train(problem, 3, weights="swa", swa_epochs=2)
    assert hs.loss == h3.loss and hs.val_f1 == h3.val_f1      # same trajectory
    _close(swa, {k: (w2[k] + w3[k]) / 2 if w2[k].is_floating_point() else w3[k] for k in w2})
    assert int(swa["body.1.num_batches_tracked"]) == int(w3["body.1.num_batches_tracked"])   # counters: the last epoch's
    # more averaging epochs than epochs: all of them
    swa_all, _ = _train(problem, 2, weights="swa", swa_epochs=10)
    w1, _ = _train(problem, 1)
    _close(swa_all, {k: (w1[k] + w2[k]) / 2 for k in w1})


def test_scoring_the_options_each_epoch_leaves_the_training_as_it_was(problem):
    xtr, ytr, xte, yte = problem
    torch.manual_seed(0)
    a = Conv1DNet(13, channels=(8, 8), kernel=3)
    torch.manual_seed(0)
    b = Conv1DNet(13, channels=(8, 8), kernel=3)
    cfg = engine(batch_size=256, epochs=3)
    ha = fit(a, xtr, ytr, cfg, seed=0, progress=False)                                   # nothing scored
    hb = fit(b, xtr, ytr, cfg, seed=0, val=(xte, yte), test=(xte, yte), progress=False)  # every option scored
    assert ha.loss == hb.loss
    _close(a.state_dict(), b.state_dict(), atol=0)
    assert len(hb.ema_test_f1) == 3 and hb.ema_test_f1[-1] == pytest.approx(hb.candidates["ema"]["test_f1"])


def test_best_val_keeps_the_first_epoch_with_the_highest_validation_f1(problem):
    best, h = _train(problem, 4, weights="best_val")
    e = int(np.argmax(h.val_f1)) + 1
    assert h.candidates["best_val"]["epoch"] == e
    assert h.candidates["best_val"]["val_f1"] == pytest.approx(max(h.val_f1))
    we, _ = _train(problem, e)
    _close(best, we, atol=0)
    assert h.weights == "best_val"


def test_ema_is_the_hand_computed_moving_average(problem):
    # one batch an epoch and a 2-epoch horizon: decay 1/2 a step, from the initial weights
    n = len(problem[1])
    ema, h = _train(problem, 3, weights="ema", ema_epochs=2.0, batch_size=n)
    torch.manual_seed(0)
    w0 = {k: v.clone() for k, v in Conv1DNet(13, channels=(8, 8), kernel=3).state_dict().items()}
    ws = [w0] + [_train(problem, e, batch_size=n)[0] for e in (1, 2, 3)]
    want = {k: v.clone() for k, v in w0.items() if v.is_floating_point()}
    for w in ws[1:]:
        want = {k: 0.5 * want[k] + 0.5 * w[k] for k in want}
    _close(ema, want, atol=1e-6)


def test_every_run_records_each_option_and_the_test_curve(problem):
    _, h = _train(problem, 3)
    assert len(h.test_f1) == len(h.val_f1) == 3
    assert set(h.candidates) == {"last", "best_val", "swa", "ema"}
    assert h.candidates["last"]["test_f1"] == pytest.approx(h.test_f1[-1])
    assert h.candidates["last"]["val_f1"] == pytest.approx(h.val_f1[-1])


def test_best_val_without_validation_data_is_refused(problem):
    xtr, ytr, _, _ = problem
    with pytest.raises(ValueError, match="best_val needs validation"):
        fit(Conv1DNet(13, channels=(8, 8), kernel=3), xtr, ytr, engine(epochs=1, weights="best_val"),
            progress=False)
    with pytest.raises(ValueError, match="train.weights"):
        dataclasses.replace(engine(), weights="median")


def test_the_verdict_rule_on_made_up_numbers():
    from rugbot.reproduction import SOME_SEEDS, _category
    from rugbot.tables.claims import NO, YES, holds_over, seed_verdict, widened

    # holds: inside the clip interval at every seed
    assert seed_verdict(0.88, [(0.85, 0.90), (0.86, 0.91), (0.80, 0.89)]) == YES
    # fails: inside at none
    assert seed_verdict(0.88, [(0.70, 0.80), (0.72, 0.85), (0.60, 0.87)]) == NO
    # holds at one seed only
    v = seed_verdict(0.88, [(0.70, 0.80), (0.85, 0.90), (0.60, 0.87)])
    assert v == "at 1 of 3 seeds" and _category(v) == SOME_SEEDS
    # a one-seed interval widened by half the seed range: 0.72 / 0.79 / 0.76 -> +-0.035
    lo, hi = widened(0.80, 0.84, [0.72, 0.79, 0.76])
    assert (lo, hi) == pytest.approx((0.765, 0.875))
    assert seed_verdict(0.87, [(lo, hi)]) == YES and seed_verdict(0.87, [(0.80, 0.84)]) == NO
    assert widened(0.8, 0.9, [0.7]) == (0.8, 0.9)
    # statements
    assert holds_over([True, True]) == YES and holds_over([False, False, False]) == NO
    assert holds_over([True, False, False]) == "at 1 of 3 seeds" and holds_over(True) == YES
    with pytest.raises(ValueError):
        holds_over([])


@pytest.mark.parametrize("weights", ["last", "ema"])
def test_the_kept_weights_score_what_their_option_reports(problem, weights):
    """last and ema are read from the last epoch's scores, not rescored: those must be the scores
    of the weights the run keeps, scored afresh here."""
    from rugbot import metrics
    from rugbot.train import predict_logits
    xtr, ytr, xte, yte = problem
    state, h = _train(problem, 3, weights=weights)
    torch.manual_seed(0)
    net = Conv1DNet(13, channels=(8, 8), kernel=3)
    net.load_state_dict(state)
    f1 = metrics.macro_f1(yte, predict_logits(net, xte).argmax(1))
    assert h.candidates[weights]["test_f1"] == pytest.approx(f1, abs=1e-12)
    assert h.candidates[weights]["val_f1"] == pytest.approx(f1, abs=1e-12)    # val is the test split here
