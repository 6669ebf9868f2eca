"""Models, engine and metrics: each family learns a separable toy problem, the loss weights are
1/frequency, metrics equal scikit-learn's, training is deterministic, the speed options are exact."""
import numpy as np
import pytest
import torch
from sklearn.metrics import f1_score, precision_recall_fscore_support

from rugbot import metrics, models
from rugbot.models.transformer import EncoderLayer, TransformerNet
from rugbot.params import MODELS, load
from rugbot.engine.config import resolve
from rugbot.params import TrainParams
from rugbot.train import class_weights, fit

FAST = {"batch_size": 128, "lr": 3e-3, "epochs": 3, "precision": "fp32"}


def engine(model: str, **train):
    """The engine config ``model`` trains with for these ``params.train`` values."""
    return resolve(TrainParams(**train), model)


@pytest.mark.parametrize("name", MODELS)
def test_each_model_learns_a_separable_problem(problem, name):
    xtr, ytr, xte, yte = problem
    p = load("quick")
    hyper = models.hyper_params(name, p) | ({"max_iter": 100} if name.startswith("logreg") else {})
    m = models.build(name, hyper, engine(name, **FAST), seed=0, progress=False)
    m.fit(xtr, ytr)
    proba = m.predict_proba(xte)
    assert proba.shape == (len(xte), 7) and np.allclose(proba.sum(1), 1, atol=1e-5)
    assert (proba.argmax(1) == m.predict(xte)).all()
    f1 = metrics.macro_f1(yte, m.predict(xte))
    assert f1 > 0.6, f"{name}: test macro-F1 {f1:.3f} (chance ~0.14)"


def test_class_weights_inverse_to_frequency():
    y = np.array([0] * 50 + [1] * 10 + [2] * 5 + [3, 3, 4, 5, 6, 6, 6, 6])
    w = class_weights(y)
    counts = np.bincount(y, minlength=7)
    assert np.allclose(w * counts, (w * counts)[0])          # w_c * n_c constant  <=>  w_c ∝ 1/n_c
    assert np.isclose((w[y]).mean(), 1.0)                    # normalised: mean weight per frame 1
    with pytest.raises(ValueError, match="class\\(es\\) RESET missing"):
        class_weights(np.array([0, 1, 2, 3, 4, 5]))


def test_weighted_loss_is_equation_2():
    torch.manual_seed(0)
    logits, y = torch.randn(9, 7), torch.tensor([0, 0, 0, 0, 1, 2, 3, 5, 6])
    w = torch.tensor([0.5, 1, 2, 1, 1, 3, 1.5])
    by_hand = -(w[y] * torch.log_softmax(logits, 1)[torch.arange(9), y]).sum() / 9
    ours = (w[y] * torch.nn.functional.cross_entropy(logits, y, reduction="none")).sum() / 9
    assert torch.isclose(by_hand, ours)


def test_macro_f1_and_per_class_equal_scikit_learn():
    rng = np.random.default_rng(0)
    for trial in range(20):
        yt = rng.integers(0, 7, 300)
        yp = np.where(rng.random(300) < 0.6, yt, rng.integers(0, 7, 300))
        if trial % 3 == 0:                                   # some classes never true / never predicted
            yt = np.where(yt == 6, 5, yt)
            yp = np.where(yp == 2, 1, yp)
        assert np.isclose(metrics.macro_f1(yt, yp), f1_score(yt, yp, average="macro"))
        p, r, f, s = precision_recall_fscore_support(yt, yp, labels=range(7), zero_division=0)
        pc = metrics.per_class(yt, yp)
        assert np.allclose(pc["precision"], p) and np.allclose(pc["recall"], r) and np.allclose(pc["f1"], f)
        assert (pc["support"] == s).all()


def test_bootstrap_over_clips():
    rng = np.random.default_rng(0)
    clips = np.repeat([f"c{i}" for i in range(10)], 50)
    yt = rng.integers(0, 7, 500)
    yp = np.where(rng.random(500) < 0.7, yt, rng.integers(0, 7, 500))
    lo, hi = metrics.bootstrap_ci(yt, yp, clips, n_boot=300, seed=1)
    point = metrics.macro_f1(yt, yp)
    assert lo < point < hi and hi - lo < 0.3
    assert (lo, hi) == metrics.bootstrap_ci(yt, yp, clips, n_boot=300, seed=1)
    # one clip only: every resample is the same clip -> a zero-width interval at the point estimate
    lo1, hi1 = metrics.bootstrap_ci(yt[:50], yp[:50], clips[:50], n_boot=50)
    assert np.isclose(lo1, metrics.macro_f1(yt[:50], yp[:50])) and np.isclose(lo1, hi1)
    # a resample's macro-F1 equals scikit-learn's on the concatenated clips
    m = metrics.confusion(yt[:100], yp[:100]) + metrics.confusion(yt[:50], yp[:50])
    cat_t, cat_p = np.r_[yt[:100], yt[:50]], np.r_[yp[:100], yp[:50]]
    assert np.isclose(metrics.macro_f1_from_confusion(m), f1_score(cat_t, cat_p, average="macro"))


def test_encoder_layer_is_pytorchs_and_centre_token_only_is_exact():
    torch.manual_seed(0)
    ours = EncoderLayer(128, 4, 256, 0.1).eval()
    ref = torch.nn.TransformerEncoderLayer(128, 4, 256, dropout=0.1, batch_first=True).eval()
    with torch.no_grad():
        ref.self_attn.in_proj_weight.copy_(ours.qkv.weight); ref.self_attn.in_proj_bias.copy_(ours.qkv.bias)
        ref.self_attn.out_proj.weight.copy_(ours.proj.weight); ref.self_attn.out_proj.bias.copy_(ours.proj.bias)
    ref.linear1.load_state_dict(ours.ff1.state_dict()); ref.linear2.load_state_dict(ours.ff2.state_dict())
    ref.norm1.load_state_dict(ours.ln1.state_dict()); ref.norm2.load_state_dict(ours.ln2.state_dict())
    x = torch.randn(6, 11, 128)
    with torch.no_grad():
        assert torch.allclose(ours(x), ref(x), atol=1e-5)
        assert torch.allclose(ours(x, center=5)[:, 0], ref(x)[:, 5], atol=1e-5)
        full = TransformerNet(13, 11).eval()
        fast = TransformerNet(13, 11, center_token_only=True).eval()
        fast.load_state_dict(full.state_dict())
        xw = torch.randn(32, 11, 13)
        assert torch.allclose(full(xw), fast(xw), atol=1e-5)


def test_training_is_deterministic_for_a_seed(problem):
    xtr, ytr, xte, _ = problem
    sub = xtr.subset(np.arange(600))

    def train(seed):
        torch.manual_seed(seed)
        net = TransformerNet(13, 11, d_model=32, ff=64)
        h = fit(net, sub, ytr[:600], engine("transformer", batch_size=100, epochs=2), seed=seed, progress=False)
        return h.loss, torch.cat([p.flatten() for p in net.parameters()])

    (l0, p0), (l0b, p0b), (l1, p1) = train(0), train(0), train(1)
    assert l0 == l0b and torch.equal(p0, p0b)
    assert l0 != l1 and not torch.equal(p0, p1)
    assert len(l0) == 2 and l0[1] < l0[0]                    # a loss curve, going down


def test_bf16_option_trains_too(problem):
    xtr, ytr, xte, yte = problem
    p = load("quick")
    m = models.build("transformer", models.hyper_params("transformer", p) | {"center_token_only": True},
                     engine("transformer", **(FAST | {"precision": "bf16", "epochs": 1})), seed=0, progress=False)
    # one epoch: bf16 is emulated where the CPU lacks avx512_bf16 (slow), and one epoch clears the bar
    m.fit(xtr, ytr)
    assert metrics.macro_f1(yte, m.predict(xte)) > 0.6
