"""The training engine's named speed options (issue 12): each computes the faithful path's
function on fixed weights with dropout off, its gradients are right, packed dropout masks keep
the right fraction and repeat for a seed, fused (C) dropout applies exactly the mask its seed
names, fused (C) attention is the same function with its seed's mask, and the device is chosen and
keyed as documented."""
import os
import shlex
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from rugbot import metrics, models, runs, toy
from rugbot.models.conv1d import Conv1DNet
from rugbot.models.lstm import LSTMNet
from rugbot.models.transformer import TransformerNet
from rugbot.params import TrainParams, load
from rugbot import native
from rugbot.engine import config
from rugbot.engine.attention import _Bmm, _FusedAttention, _SplitHeads
from rugbot.engine.config import resolve, resolve_device
from rugbot.engine.dropout import (FusedDropout, PackedDropout, fused_args, _FusedDropoutAddFn, _FusedDropoutFn,
                                   _FusedReluDropoutFn, _PackedDropoutAddFn, _PackedDropoutFn, _PackedReluDropoutFn,
                                   dropout_add, fused_keep_mask, packed_keep_mask, relu_dropout, use_packed_dropout)
from rugbot.engine.lstm import _FusedLSTMLayer
from rugbot.engine.precision import forward_fn
from rugbot.train import fit, predict_logits


def engine(model: str = "transformer", cuda_available: bool = False, **train):
    """The engine config ``model`` trains with for these ``params.train`` values (one resolution)."""
    return resolve(TrainParams(**train), model, cuda_available=cuda_available)


# ------------------------------------------------------------------------------------------
# Packed-bit masks
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("p", [0.1, 0.5, 0.9])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_packed_masks_keep_one_minus_p_and_hold_only_zero_and_one(p, dtype):
    torch.manual_seed(0)
    m = packed_keep_mask((1000, 1001), p, dtype)
    assert m.shape == (1000, 1001) and m.dtype == dtype
    assert set(torch.unique(m).tolist()) == {0.0, 1.0}
    rate = m.float().mean().item()
    assert abs(rate - (1 - p)) < 4 * np.sqrt(p * (1 - p) / m.numel()) + 2 ** -15   # binomial 4 sigma + resolution


def test_packed_masks_repeat_for_a_seed_and_differ_between_seeds():
    def draw(seed):
        torch.manual_seed(seed)
        return packed_keep_mask((513, 7), 0.1, torch.bfloat16), packed_keep_mask((9,), 0.1)
    (a0, b0), (a0b, b0b), (a1, _) = draw(0), draw(0), draw(1)
    assert torch.equal(a0, a0b) and torch.equal(b0, b0b) and not torch.equal(a0, a1)


def test_packed_masks_are_independent_of_position():
    """No lane of the packed int64 (four decisions) is biased or tied to its neighbours."""
    torch.manual_seed(3)
    m = packed_keep_mask((400_000,), 0.5).view(-1, 4)
    assert torch.allclose(m.mean(0), torch.full((4,), 0.5), atol=0.005)
    both = (m[:, 0] * m[:, 1]).mean().item()
    assert abs(both - 0.25) < 0.005


def _seeded(fn, *args):
    def f(*xs):
        torch.manual_seed(7)                    # the same mask on every call gradcheck makes
        return fn.apply(*xs, *args)
    return f


def test_packed_dropout_functions_have_the_right_gradients():
    x = torch.randn(6, 5, dtype=torch.float64, requires_grad=True)
    f = torch.randn(6, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_seeded(_PackedDropoutFn, 0.3), (x,))
    assert torch.autograd.gradcheck(_seeded(_PackedDropoutAddFn, 0.3), (x, f))
    h = (torch.randn(6, 5, dtype=torch.float64) + 0.05 * torch.sign(torch.randn(6, 5))).requires_grad_()
    h.data[h.data.abs() < 0.02] = 0.5          # away from the kink at 0
    assert torch.autograd.gradcheck(_seeded(_PackedReluDropoutFn, 0.3), (h,))


def test_fused_dropouts_equal_their_unfused_meaning():
    """dropout_add / relu_dropout with a packed mask equal x + m f / (1-p) and relu(h) m / (1-p)
    for the very mask drawn; with torch's Dropout or in eval they are exactly x + drop(f)."""
    x, f = torch.randn(64, 11, 16), torch.randn(64, 11, 16)
    drop = PackedDropout(0.25).train()
    torch.manual_seed(5)
    got = dropout_add(x, f, drop)
    torch.manual_seed(5)
    m = packed_keep_mask(f.shape, 0.25)
    assert torch.allclose(got, x + f * m / 0.75, atol=1e-6)
    torch.manual_seed(5)
    got = relu_dropout(f, drop)
    assert torch.allclose(got, torch.relu(f) * m / 0.75, atol=1e-6)
    drop.eval()
    assert torch.equal(dropout_add(x, f, drop), x + f) and torch.equal(relu_dropout(f, drop), torch.relu(f))
    plain = torch.nn.Dropout(0.25).eval()
    assert torch.equal(dropout_add(x, f, plain), x + f)


def test_use_packed_dropout_swaps_every_dropout_and_keeps_p():
    net = TransformerNet(13, 11, dropout=0.2, attention="matmul")
    n_before = sum(type(m) is torch.nn.Dropout for m in net.modules())
    assert use_packed_dropout(net) == n_before > 0
    assert not any(type(m) is torch.nn.Dropout for m in net.modules())
    assert {m.p for m in net.modules() if isinstance(m, PackedDropout)} == {0.2}
    with pytest.raises(ValueError, match="dropout probability"):
        PackedDropout(1.0)


# ------------------------------------------------------------------------------------------
# Fused masks (rugbot/native/dropout.c): drawn, applied and recomputed in one C pass
# ------------------------------------------------------------------------------------------
# the kernels need a C compiler; without one the fallback test below still runs. Checked when each
# test runs (tests/conftest.py), not here: collecting this module must not build them in every worker
needs_cc = pytest.mark.needs_cc


def _mask_of_next_call(x, p, seed=11):
    """The keep mask the next fused call on ``x`` applies after ``torch.manual_seed(seed)``."""
    torch.manual_seed(seed)
    _, s, _, _ = fused_args(x, p)
    torch.manual_seed(seed)
    return fused_keep_mask(x.numel(), p, s).view(x.shape)


@needs_cc
@pytest.mark.parametrize("p", [0.1, 0.5, 0.9])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_fused_dropout_keeps_one_minus_p_and_scales_the_kept(p, dtype):
    x = torch.ones(1000, 1001, dtype=dtype)
    m = _mask_of_next_call(x, p)
    y = FusedDropout(p).train()(x)
    assert y.dtype == dtype and torch.equal(y != 0, m)
    assert torch.equal(y[m], torch.full((int(m.sum()),), 1 / (1 - p)).to(dtype))
    rate = m.float().mean().item()
    assert abs(rate - (1 - p)) < 4 * np.sqrt(p * (1 - p) / m.numel()) + 2 ** -16   # binomial 4 sigma + resolution


@needs_cc
def test_fused_masks_repeat_for_a_seed_differ_between_seeds_and_calls():
    x = torch.randn(513, 7)
    d = FusedDropout(0.1).train()
    torch.manual_seed(0)
    a, b = d(x), d(x)                       # two calls: two masks
    torch.manual_seed(0)
    a2 = d(x)
    torch.manual_seed(1)
    c = d(x)
    assert torch.equal(a, a2) and not torch.equal(a, b) and not torch.equal(a, c)


@needs_cc
def test_fused_masks_are_independent_of_position():
    """No 16-bit lane of a draw (four decisions) and no block edge is biased or tied to a neighbour."""
    m = fused_keep_mask(800_000, 0.5, seed=3).view(-1, 4).float()
    assert torch.allclose(m.mean(0), torch.full((4,), 0.5), atol=0.005)
    assert abs((m[:, 0] * m[:, 1]).mean().item() - 0.25) < 0.005
    assert abs((m[:-1, 3] * m[1:, 0]).mean().item() - 0.25) < 0.005      # across draws
    flat = m.flatten()
    assert not torch.equal(flat[:2048], flat[2048:4096])                  # across the kernel's blocks
    assert torch.equal(fused_keep_mask(5000, 0.3, 9)[:4999], fused_keep_mask(4999, 0.3, 9))   # a pure f(seed, i)


@needs_cc
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_fused_functions_equal_their_meaning_forward_and_backward(dtype):
    """dropout, x + dropout(f) and dropout(relu(h)) with the kernel's mask m: y = m x / (1-p),
    x + m f / (1-p), relu(h) m / (1-p); gradients m g / (1-p), g and m g / (1-p), and
    m g / (1-p) where h > 0 -- each equal to the formula rounded once to ``dtype``."""
    p, tol = 0.25, (1e-6 if dtype == torch.float32 else 2 ** -7)
    x = torch.randn(64, 11, 40).to(dtype).requires_grad_()
    f = torch.randn(64, 11, 40).to(dtype).requires_grad_()
    g = torch.randn(64, 11, 40).to(dtype)

    def close(a, b):
        return torch.allclose(a.float(), b.float(), rtol=tol, atol=tol)
    m = _mask_of_next_call(f, p).float()
    y = _FusedDropoutFn.apply(f, p)
    y.backward(g)
    assert close(y, f.float() * m / (1 - p)) and close(f.grad, g.float() * m / (1 - p))
    f.grad = None
    m = _mask_of_next_call(f, p).float()
    y = _FusedDropoutAddFn.apply(x, f, p)
    y.backward(g)
    assert close(y, x.float() + f.float() * m / (1 - p))
    assert torch.equal(x.grad, g) and close(f.grad, g.float() * m / (1 - p))
    f.grad = None
    m = _mask_of_next_call(f, p).float()
    y = _FusedReluDropoutFn.apply(f, p)
    y.backward(g)
    assert close(y, torch.relu(f.float()) * m / (1 - p))
    assert close(f.grad, g.float() * m * (f.float() > 0) / (1 - p))
    # through the dispatchers: a broadcast residual is added unfused (with its gradient), and in
    # eval it is exactly x + f / relu(f)
    drop = FusedDropout(p).train()
    bias = torch.randn(40).to(dtype).requires_grad_()
    dropout_add(bias, f, drop).float().sum().backward()
    assert torch.equal(bias.grad, torch.full((40,), 64 * 11.0).to(dtype))
    drop.eval()
    assert torch.equal(dropout_add(x, f, drop), x + f) and torch.equal(relu_dropout(f, drop), torch.relu(f))


@needs_cc
def test_fused_dropout_refuses_what_it_cannot_compute():
    with pytest.raises(ValueError, match="float32/bfloat16"):
        FusedDropout(0.1).train()(torch.randn(4, 4, dtype=torch.float64))


def test_fused_masks_fall_back_to_packed_without_a_compiler(monkeypatch, tmp_path):
    """No C compiler: one warning naming why, and the run uses (and is keyed by) packed masks."""
    native.reset()
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "cache"))
    try:
        assert "no-such-cc" in native.why_unavailable()
        with pytest.warns(UserWarning, match="dropout_masks=fused.*using packed"):
            cfg = engine(precision="bf16_master", dropout_masks="fused", attention="matmul")
        assert cfg.dropout_masks == "packed"
        with pytest.warns(UserWarning, match="attention=fused.*using matmul"):
            assert engine(attention="fused").attention == "matmul"
    finally:
        native.reset()


def test_a_failed_build_is_not_retried(monkeypatch, tmp_path):
    """A broken compiler is asked once per process, not on every dropout call and head split."""
    log = tmp_path / "calls"
    cc = tmp_path / "broken-cc"
    cc.write_text(f"#!/bin/sh\necho called >> {log}\nexit 1\n")
    cc.chmod(0o755)
    native.reset()
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "cache"))
    try:
        for _ in range(5):
            assert "broken-cc" in native.why_unavailable()
        x = torch.randn(3, 11, 8)
        assert torch.equal(native.contiguous_copy(x.transpose(0, 1)), x.transpose(0, 1).contiguous())
        n_calls = len(log.read_text().splitlines())
        assert n_calls <= 2, f"the compiler ran {n_calls} times"       # --version, then the compile
    finally:
        native.reset()


@needs_cc
def test_processes_asking_at_once_compile_the_kernels_once(tmp_path):
    """Two processes with an empty cache ask for the kernels together (as the suite's two workers,
    or two notebooks' kernels, do): one compiles, the other waits for it and loads the same file."""
    log, real = tmp_path / "compiles", os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    cc = tmp_path / "slow-cc"
    cc.write_text(f'#!/bin/sh\ncase "$*" in *-shared*) echo compile >> {shlex.quote(str(log))}; sleep 1;; esac\n'
                  f'exec {shlex.quote(real)} "$@"\n')
    cc.chmod(0o755)
    env = {**os.environ, "CC": str(cc), "RUGBOT_CACHE": str(tmp_path / "cache")}
    code = "from rugbot import native; native.library(); print(native.build_key())"
    procs = [subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, text=True) for _ in range(2)]
    try:
        keys = [p.communicate(timeout=120)[0].strip() for p in procs]
    finally:
        for p in procs:
            p.kill()
            p.wait()
    assert [p.returncode for p in procs] == [0, 0] and keys[0] == keys[1] != "None", keys
    assert log.read_text().splitlines() == ["compile"], "the compiler ran once for each process"
    assert [f.name for f in (tmp_path / "cache" / "native").glob("*.so")] == [f"kernels-{keys[0]}.so"]


@needs_cc
def test_a_kernel_that_does_not_compile_is_named(monkeypatch, tmp_path):
    bad = tmp_path / "dropout.c"
    bad.write_text("void rb_dropout_f32( {\n")
    native.reset()
    monkeypatch.setattr(native, "SOURCES", (bad,))
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "cache"))
    try:
        with pytest.raises(native.NativeUnavailable, match="dropout.c: .* failed: .*error"):
            native.library()
        assert not list((tmp_path / "cache" / "native").glob("*.so"))      # nothing half-built left
    finally:
        native.reset()


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_centre_query_bmm_has_autograd_s_gradients_bitwise(dtype):
    """_Bmm's outer-product gradients (inner dimension 1) are autograd's bmm gradients, bit for bit."""
    g = torch.Generator().manual_seed(0)
    for sa, sb in (((64, 11, 8), (64, 8, 1)), ((64, 1, 11), (64, 11, 8)), ((64, 11, 8), (64, 8, 11))):
        a0 = torch.randn(*sa, generator=g).to(dtype)
        b0 = torch.randn(*sb, generator=g).to(dtype)
        go = torch.randn(sa[0], sa[1], sb[2], generator=g).to(dtype)
        outs = []
        for f in (torch.bmm, _Bmm.apply):
            a, b = a0.clone().requires_grad_(), b0.clone().requires_grad_()
            y = f(a, b)
            y.backward(go)
            outs.append((y, a.grad, b.grad))
        for ref, got in zip(*outs):
            assert torch.equal(ref, got)
    a = torch.randn(6, 5, 3, dtype=torch.float64, requires_grad=True)
    b = torch.randn(6, 3, 1, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_Bmm.apply, (a, b))
    assert torch.autograd.gradcheck(_Bmm.apply, (b.transpose(1, 2).detach().requires_grad_(), a.transpose(1, 2)))


def test_split_heads_is_the_permuted_copy_and_has_its_gradient():
    B, T, h, dh = 2, 5, 4, 8                      # gradcheck perturbs each input: keep them few
    for n in (2, 3):
        x = torch.randn(B, T, n * h * dh, dtype=torch.float64, requires_grad=True)
        ref = x.view(B, T, n, h, dh).permute(2, 0, 3, 1, 4).reshape(n, B * h, T, dh).unbind(0)
        assert all(torch.equal(a, b) for a, b in zip(ref, _SplitHeads.apply(x, n, h)))
        assert torch.autograd.gradcheck(lambda t: _SplitHeads.apply(t, n, h), (x,))
        # a part that does not reach the loss (None gradient) contributes zero
        q = _SplitHeads.apply(x, n, h)[0]
        (g,) = torch.autograd.grad(q.sum(), x)
        assert g.view(B, T, n, h * dh)[:, :, 1:].abs().sum() == 0 and g.view(B, T, n, -1)[:, :, 0].eq(1).all()


# ------------------------------------------------------------------------------------------
# The same function on fixed weights, dropout off
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("attention", ["matmul", pytest.param("fused", marks=needs_cc)])
@pytest.mark.parametrize("center", [False, True])
def test_the_attention_options_are_the_sdpa_function(center, attention):
    torch.manual_seed(0)
    ref = TransformerNet(13, 11, center_token_only=center).eval()
    ours = TransformerNet(13, 11, center_token_only=center, attention=attention).eval()
    ours.load_state_dict(ref.state_dict())
    x = torch.randn(40, 11, 13)
    with torch.no_grad():
        assert torch.allclose(ours(x), ref(x), atol=1e-5)
    # and so are its gradients (dropout off: p = 0), under a loss that weighs every logit
    a, b = TransformerNet(13, 11, dropout=0.0), TransformerNet(13, 11, dropout=0.0, attention=attention)
    b.load_state_dict(a.state_dict())
    r = torch.randn(40, 7)
    (a(x) * r).sum().backward()
    (b(x) * r).sum().backward()
    for (n, pa), pb in zip(a.named_parameters(), b.parameters()):
        assert torch.allclose(pa.grad, pb.grad, atol=1e-5, rtol=1e-4), n


def _attention_reference(q, k, v, heads, keep, p):
    """dropout(softmax(q k^T / sqrt(dh))) v per head in float64, with the keep mask (B, h, Tq, Tk)."""
    B, Tq, d = q.shape
    dh = d // heads
    q, k, v = (t.double().reshape(B, -1, heads, dh).transpose(1, 2) for t in (q, k, v))
    prob = torch.softmax(q @ k.transpose(-1, -2) / dh ** 0.5, -1)
    prob = prob * keep / (1 - p) if p > 0 else prob
    return (prob @ v).transpose(1, 2).reshape(B, Tq, d)


@needs_cc
@pytest.mark.parametrize("shape", [(6, 11, 4, 32), (3, 5, 2, 4), (2, 17, 3, 12), (2, 64, 1, 128), (4, 1, 2, 8)],
                         ids=["paper", "small", "odd", "largest", "one-frame"])
@pytest.mark.parametrize("packed", [True, False], ids=["packed", "centre-query"])
@pytest.mark.parametrize("p", [0.0, 0.3])
def test_fused_attention_applies_its_seeds_mask_and_has_its_gradient(shape, packed, p):
    """The kernel's output and its gradients in q, k, v are the float64 reference's with the dropout
    mask fused_keep_mask names for the call's seed (B, h, Tq, Tk), in either input layout."""
    B, T, h, dh = shape
    d = h * dh
    g = torch.Generator().manual_seed(1)
    if packed:
        x = torch.randn(B, T, 3 * d, generator=g, requires_grad=True)
        inputs, q, k, v, Tq = (x, None), *x.split(d, 2), T
    else:
        xq = torch.randn(B, 1, d, generator=g, requires_grad=True)
        xkv = torch.randn(B, T, 2 * d, generator=g, requires_grad=True)
        inputs, (q, (k, v)), Tq = (xq, xkv), (xq, xkv.split(d, 2)), 1
    keep = torch.ones(B, h, Tq, T)
    if p > 0:
        torch.manual_seed(5)
        seed = fused_args(q, p)[1]
        keep = fused_keep_mask(B * h * Tq * T, p, seed).view(B, h, Tq, T).double()
    torch.manual_seed(5)
    out = _FusedAttention.apply(*inputs, h, p)
    ref = _attention_reference(q, k, v, h, keep, p)
    assert torch.allclose(out.double(), ref, atol=1e-5)
    go = torch.randn(out.shape, generator=g)
    got = torch.autograd.grad(out, [t for t in inputs if t is not None], go)
    want = torch.autograd.grad(ref, [t for t in inputs if t is not None], go.double())
    for a, b in zip(got, want):
        assert torch.allclose(a.double(), b.double(), atol=1e-5)
    if p > 0:     # the same seed draws the same mask; the next call another one
        torch.manual_seed(5)
        assert torch.equal(_FusedAttention.apply(*inputs, h, p), out)
        assert not torch.equal(_FusedAttention.apply(*inputs, h, p), out)


@needs_cc
def test_fused_attention_in_bf16_is_its_fp32_function_within_bf16_precision():
    x = torch.randn(16, 11, 3 * 128).to(torch.bfloat16).requires_grad_()
    x32 = x.detach().float().requires_grad_()
    y, y32 = _FusedAttention.apply(x, None, 4, 0.0), _FusedAttention.apply(x32, None, 4, 0.0)
    assert y.dtype == torch.bfloat16
    assert (y.float() - y32).abs().max() < 0.02 * y32.abs().max()
    go = torch.randn(y.shape)
    (gx,), (gx32,) = torch.autograd.grad(y, x, go.bfloat16()), torch.autograd.grad(y32, x32, go)
    assert gx.dtype == torch.bfloat16 and (gx.float() - gx32).abs().max() < 0.02 * gx32.abs().max()


def test_fused_attention_refuses_what_it_cannot_compute():
    from rugbot.params import ParamsError
    with pytest.raises(ParamsError, match="train.attention: fused takes windows.width <= 64"):
        load("quick", overrides={"train.attention": "fused", "windows.width": 65})
    if native.available():
        with pytest.raises(ValueError, match="65 frames, head size 32: the kernel takes at most 64 frames"):
            TransformerNet(13, 65, attention="fused")(torch.randn(2, 65, 13))    # a net built by hand: its kernel says
        with pytest.raises(ValueError, match="float32/bfloat16"):
            _FusedAttention.apply(torch.randn(2, 3, 12, dtype=torch.float64), None, 2, 0.0)
        with pytest.raises(ValueError, match="at most 64 frames"):
            _FusedAttention.apply(torch.randn(2, 65, 12), None, 2, 0.0)


@pytest.mark.parametrize("net", [lambda: TransformerNet(13, 11, center_token_only=True, attention="matmul"),
                                 pytest.param(lambda: TransformerNet(13, 11, center_token_only=True, attention="fused"),
                                              marks=needs_cc),
                                 lambda: LSTMNet(13), pytest.param(lambda: LSTMNet(13, kernel="fused"), marks=needs_cc),
                                 lambda: Conv1DNet(13)], ids=["transformer", "transformer-fused", "lstm", "lstm-fused",
                                                              "conv1d"])
def test_bf16_master_computes_the_fp32_function_within_bf16_precision(net):
    torch.manual_seed(0)
    m = net().eval()
    x = torch.randn(64, 11, 13)
    with torch.no_grad():
        ref = m(x)
        low = forward_fn(m, "bf16_master", "cpu")(x).float()
        auto = forward_fn(m, "bf16", "cpu")(x).float()
    scale = ref.abs().max().item()
    assert (low - ref).abs().max().item() < 0.05 * scale      # bf16 has an 8-bit mantissa
    assert (low - auto).abs().max().item() < 0.05 * scale
    # gradients reach the fp32 master weights, and only them
    m.train()
    forward_fn(m, "bf16_master", "cpu")(x).float().sum().backward()
    for n, p in m.named_parameters():
        assert p.dtype == torch.float32 and p.grad is not None and p.grad.dtype == torch.float32, n


# ------------------------------------------------------------------------------------------
# Training with the options
# ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("masks,attention", [("packed", "matmul"), pytest.param("fused", "matmul", marks=needs_cc),
                                             pytest.param("fused", "fused", marks=needs_cc)])
def test_the_fast_path_learns_and_is_deterministic(problem, masks, attention):
    xtr, ytr, xte, yte = problem
    # two epochs, so the repeat crosses an epoch boundary (the reshuffle); where bf16 is emulated (no
    # avx512_bf16) an epoch costs several times fp32's, and one epoch already clears the bar
    cfg = engine(batch_size=128, lr=3e-3, epochs=2, precision="bf16_master", dropout_masks=masks, attention=attention)

    def train(seed):
        torch.manual_seed(seed)
        net = TransformerNet(13, 11, center_token_only=True, attention=attention)
        h = fit(net, xtr, ytr, cfg, seed=seed, progress=False)
        return net, h

    (n0, h0), (n0b, h0b), (_, h1) = train(0), train(0), train(1)
    assert h0.loss == h0b.loss and h0.loss != h1.loss
    assert all(torch.equal(a, b) for a, b in zip(n0.parameters(), n0b.parameters()))
    assert metrics.macro_f1(yte, predict_logits(n0, xte).argmax(1)) > 0.6


# ------------------------------------------------------------------------------------------
# The device
# ------------------------------------------------------------------------------------------
def test_device_selection():
    assert resolve_device("auto", cuda_available=False) == "cpu"
    assert resolve_device("auto", cuda_available=True) == "cuda"
    assert resolve_device("cpu", cuda_available=True) == "cpu"
    assert resolve_device("cuda", cuda_available=True) == "cuda"
    with pytest.raises(ValueError, match="no CUDA device"):
        resolve_device("cuda", cuda_available=False)
    with pytest.raises(ValueError, match="not one of"):
        resolve_device("tpu")


def test_whether_torch_sees_a_gpu_is_read_from_its_build_without_importing_it(tmp_path):
    """``torch_gpu_build`` reads the installed ``torch/version.py`` and gives torch's own answer;
    ``gpu_build_in`` calls a file naming CUDA or ROCm a GPU build, and one it cannot read leaves the
    question to torch."""
    from rugbot.engine.config import gpu_build_in, torch_gpu_build, torch_sees_gpu

    assert torch_gpu_build() == (torch.version.cuda is not None or torch.version.hip is not None)
    assert torch_sees_gpu() == torch.cuda.is_available()
    head = "from typing import Optional\n__version__ = '2.13.0'\n"
    for cuda, hip, gpu in (("None", "None", False), ("'12.1'", "None", True), ("None", "'6.2'", True)):
        f = tmp_path / f"version_{gpu}_{len(cuda)}.py"
        f.write_text(f"{head}cuda: Optional[str] = {cuda}\nhip: Optional[str] = {hip}\n")
        assert gpu_build_in(str(f)) is gpu, (cuda, hip)
    (tmp_path / "no_hip.py").write_text(f"{head}cuda = None\n")
    (tmp_path / "computed.py").write_text(f"{head}cuda = None\nhip = get_hip()\n")
    (tmp_path / "broken.py").write_text("cuda = (\n")
    for name in ("no_hip.py", "computed.py", "broken.py", "missing.py"):
        assert gpu_build_in(str(tmp_path / name)) is True, name


def test_on_cuda_the_cpu_tricks_are_left_out():
    fast = dict(device="auto", precision="bf16_master", dropout_masks="packed", attention="matmul", lstm_kernel="fused")
    t = engine("transformer", cuda_available=True, **fast)
    assert (t.device, t.precision, t.dropout_masks, t.attention, t.lstm_kernel) == ("cuda", "bf16", "torch", "sdpa", None)
    assert engine("lstm", cuda_available=True, **fast).lstm_kernel == "torch"
    assert engine("transformer", cuda_available=True, **(fast | {"precision": "fp32"})).precision == "fp32"
    t = engine("transformer", **fast)
    assert (t.device, t.precision, t.dropout_masks, t.attention, t.lstm_kernel) == ("cpu", "bf16_master", "packed",
                                                                                    "matmul", None)
    assert engine("transformer", cuda_available=True, **(fast | {"dropout_masks": "fused"})).dropout_masks == "torch"


def test_auto_precision_is_bf16_only_where_the_machine_computes_it(monkeypatch):
    """auto: bf16 master weights with native bf16, fp32 where the CPU would emulate bf16, CUDA
    autocast on a GPU; the run key holds what it resolved to."""
    p = load("quick", overrides={"train.precision": "auto", "train.device": "cpu"})
    keys = {}
    for native_bf16, want in ((True, "bf16_master"), (False, "fp32")):
        monkeypatch.setattr(config, "cpu_has_bf16", lambda v=native_bf16: v)
        t = resolve(p.train, "transformer")
        assert t.precision == want
        keys[want] = runs.stable_hash(t.key())
        assert engine(precision="auto", device="auto", cuda_available=True).precision == "bf16"
        assert engine(precision="fp32").precision == "fp32"   # explicit stays
    assert keys["bf16_master"] != keys["fp32"]


def test_the_report_says_what_auto_precision_was(monkeypatch):
    from rugbot import reproduction
    # attention and lstm_kernel fused: auto's calibrations at the paper's shapes in emulated bf16 would
    # take half a minute (the lines for both autos are tested in tests/test_calibration.py)
    p = load("paper", overrides={"train.device": "cpu", "train.attention": "fused", "train.lstm_kernel": "fused"})
    assert p.train.precision == "auto"                   # the paper profile's choice
    for native_bf16, want in ((True, "bf16_master"), (False, "fp32")):
        monkeypatch.setattr(config, "cpu_has_bf16", lambda v=native_bf16: v)
        assert f"`train.precision: auto` (here {want})" in reproduction._training_line(p)


def test_runs_are_keyed_by_the_device_and_the_options_a_model_uses():
    p = load("quick")
    df = toy.frame_table(n_sim=4, n_real=(2, 1, 2), frames=120, noise=0.6, seed=1)
    t = resolve(p.train, "transformer").key()
    assert t["device"] == resolve_device("auto") and {"dropout_masks", "attention"} <= set(t)
    assert "dropout_masks" not in resolve(p.train, "lstm").key()     # no dropout there: no split store
    assert resolve(p.train, "logreg_window") is None
    assert runs.make_spec(p, df, "logreg_window").as_dict()["train"] == {}
    fast = p.model_copy(update={"train": p.train.model_copy(update={"dropout_masks": "packed"})})
    assert runs.make_spec(p, df, "transformer").key != runs.make_spec(fast, df, "transformer").key
    assert runs.make_spec(p, df, "lstm").key == runs.make_spec(fast, df, "lstm").key
    lstm = p.model_copy(update={"train": p.train.model_copy(update={"lstm_kernel": "fused"})})
    if native.available():                      # (without the C kernels, fused is torch's and keyed so)
        assert runs.make_spec(p, df, "lstm").key != runs.make_spec(lstm, df, "lstm").key
    assert runs.make_spec(p, df, "transformer").key == runs.make_spec(lstm, df, "transformer").key
    cuda = p.model_copy(update={"train": p.train.model_copy(update={"device": "cpu"})})
    assert resolve(cuda.train, "transformer").device == "cpu"


# ------------------------------------------------------------------------------------------
# The fused LSTM (lstm_kernel: fused)
# ------------------------------------------------------------------------------------------
def _lstm_pair(seed=0, **kw):
    torch.manual_seed(seed)
    a, b = LSTMNet(13, **kw), LSTMNet(13, kernel="fused", **kw)
    b.load_state_dict(a.state_dict())               # the same parameters: nn.LSTM's, so state dicts are shared
    return a, b


@needs_cc
@pytest.mark.parametrize("T,B,H,scale", [(11, 64, 24, 1.0), (1, 5, 24, 1.0), (4, 3, 24, 40.0), (11, 3, 13, 1.0)],
                         ids=["paper", "one-frame", "saturated", "odd-width"])
def test_the_fused_lstm_computes_torchs_function_and_gradients(T, B, H, scale):
    """Forward and every parameter's gradient as nn.LSTM's (oneDNN) to fp32 rounding, also with
    pre-activations far into the sigmoids' and tanh's saturation, and a width the C loops do not
    divide into whole vectors."""
    a, b = _lstm_pair(hidden=H)
    x = torch.randn(B, T, 13)
    with torch.no_grad():                            # large weights: pre-activations of +-100s
        for net in (a, b):
            net.norm.weight.mul_(scale)
    ya, yb = a(x), b(x)
    assert torch.allclose(ya, yb, atol=1e-5, rtol=1e-5), (ya - yb).abs().max()
    g = torch.randn_like(ya)
    (ya * g).sum().backward()
    (yb * g).sum().backward()
    for (n, pa), pb in zip(a.named_parameters(), b.parameters()):
        assert torch.allclose(pa.grad, pb.grad, atol=1e-5, rtol=1e-4), (n, (pa.grad - pb.grad).abs().max())


@needs_cc
def test_the_fused_lstm_cells_match_torchs_activations_over_their_range():
    """The C cell's exp-based sigmoid and tanh against torch's, from -100 to 100 (one layer, one
    frame: h = sigmoid(o) tanh(sigmoid(i) tanh(g)) with the forget gate unused), and NaN stays NaN."""
    H = 1000
    z = torch.linspace(-100, 100, 4 * H)[torch.randperm(4 * H, generator=torch.Generator().manual_seed(0))]
    x, b_ih, zero = torch.zeros(1, 1, 1), z, torch.zeros(4 * H)        # zero input: the gates are the bias
    w_ih, w_hh = torch.zeros(4 * H, 1), torch.zeros(4 * H, H)
    h = _FusedLSTMLayer.apply(x, w_ih, w_hh, b_ih, zero, True)[0, 0]
    i, f, gg, o = z.view(4, H)
    want = torch.sigmoid(o) * torch.tanh(torch.sigmoid(i) * torch.tanh(gg))
    assert (h - want).abs().max().item() < 5e-7
    b_ih = b_ih.clone()
    b_ih[3] = float("nan")
    assert torch.isnan(_FusedLSTMLayer.apply(x, w_ih, w_hh, b_ih, zero, False)[0, 0, 3])


@needs_cc
def test_the_fused_lstm_trains_like_torchs_and_their_weights_are_interchangeable(problem):
    """Same seed, same data: the two kernels end within fp32 rounding of each other (no dropout,
    so no draw differs), and the fused net's weights predict the same in torch's kernel."""
    xtr, ytr, xte, yte = problem
    cfg = dict(batch_size=128, lr=3e-3, epochs=2)
    out = {}
    for kernel in ("torch", "fused"):
        torch.manual_seed(0)
        net = LSTMNet(13, hidden=32, kernel=kernel)
        fit(net, xtr, ytr, engine("lstm", lstm_kernel=kernel, **cfg), seed=0, progress=False)
        out[kernel] = net
    xb = torch.from_numpy(xte.batch(np.arange(len(xte))))
    with torch.no_grad():
        lt, lf = out["torch"].eval()(xb), out["fused"].eval()(xb)
        assert (lt - lf).abs().max().item() < 1e-3 * lt.abs().max().item()
        swapped = LSTMNet(13, hidden=32)
        swapped.load_state_dict(out["fused"].state_dict())
        assert torch.allclose(swapped.eval()(xb), lf, atol=1e-5)


def test_without_the_c_kernels_the_fused_lstm_is_torchs_with_a_warning(monkeypatch):
    monkeypatch.setattr(native, "available", lambda: False)
    monkeypatch.setattr(native, "why_unavailable", lambda: "no C compiler (test)")
    monkeypatch.setattr(config, "_WARNED", set())
    with pytest.warns(UserWarning, match="lstm_kernel=fused: no C compiler"):
        assert engine("lstm", lstm_kernel="fused").lstm_kernel == "torch"
    with pytest.raises(ValueError, match="lstm kernel: 'cudnn' is not one of torch, fused"):
        LSTMNet(13, kernel="cudnn")


@needs_cc
def test_the_fused_lstm_evaluates_without_keeping_its_states_and_gives_the_same_logits(monkeypatch):
    """Under no_grad / inference_mode the layer keeps two cell states instead of one a frame
    (the engine evaluates 8,192 windows at a time); the logits are the training forward's."""
    kept = []
    real = _FusedLSTMLayer.apply
    monkeypatch.setattr(_FusedLSTMLayer, "apply", lambda *args: kept.append(args[-1]) or real(*args))
    a, b = _lstm_pair(hidden=24)
    x = torch.randn(7, 11, 13)
    want = b(x).detach()
    assert torch.allclose(a(x), want, atol=1e-5)
    with torch.no_grad():
        assert torch.equal(b(x), want)
    with torch.inference_mode():
        assert torch.equal(b(x), want)
        assert torch.equal(forward_fn(b, "bf16_master", "cpu")(x), forward_fn(b, "bf16_master", "cpu")(x))
    assert kept == [True, True] + [False] * 8      # two layers: trained once, then evaluated four times


def test_the_paper_and_quick_profiles_build_their_lstms_with_torch_s_kernel():
    """paper names lstm_kernel: torch (auto drew either kernel on the AVX-512 AMD host:
    tests/test_calibration.py), and quick inherits it; lstm_kernel: fused builds the fused kernel."""
    for profile in ("paper", "quick"):
        p = load(profile, overrides={"train.device": "cpu"})
        cfg = resolve(p.train, "lstm", models=p.models, width=p.windows.width)
        assert cfg.lstm_kernel == "torch"
        assert models.build("lstm", models.hyper_params("lstm", p), cfg).build(13).kernel == "torch"
    if native.available():
        f = load("paper", overrides={"train.device": "cpu", "train.lstm_kernel": "fused"})
        cfg = resolve(f.train, "lstm", models=f.models, width=f.windows.width)
        assert models.build("lstm", models.hyper_params("lstm", f), cfg).build(13).kernel == "fused"


# ------------------------------------------------------------------------------------------
# One resolution: params.train -> EngineConfig -> the run's key, the model and fit
# ------------------------------------------------------------------------------------------
def test_run_keys_are_pinned():
    """The keys of stored runs: computing a spec another way must not move them (these are the keys
    the code before the engine config gave, for the same toy table)."""
    df = toy.frame_table(n_sim=4, n_real=(2, 1, 2), frames=120, noise=0.6, seed=1)
    # quick's run cap as it was when these keys were pinned (params/quick.yaml now caps at 2,000)
    # and the LogReg's BLAS threads as they were (quick sets models.logreg.threads: 1, which is keyed)
    p = load("quick", overrides={"train.device": "cpu", "train.max_train_windows": 4000, "models.logreg.threads": None})
    assert {m: runs.make_spec(p, df, m).key for m in ("logreg_frame", "logreg_window", "lstm", "conv1d", "transformer")} == {
        "logreg_frame": "743d4b104fd832f3", "logreg_window": "dca44c775bbdec24", "lstm": "c5cfe547e1c6e35c",
        "conv1d": "b1eb371a1aa335f1", "transformer": "5a4c9a0fefc86986"}
    if native.available():              # the paper's speed options (without the C kernels they resolve otherwise)
        # attention: auto is this machine's calibrated pick, lstm_kernel torch; the pinned keys are fused's
        p = load("paper", overrides={"train.device": "cpu", "train.precision": "fp32", "train.attention": "fused",
                                     "train.lstm_kernel": "fused"})
        assert runs.make_spec(p, df, "lstm").key == "c88c42b05a443aec"
        assert runs.make_spec(p, df, "transformer").key == "ba441262967664de"


def test_the_engine_config_a_run_is_keyed_by_is_the_one_fit_trains_with(tmp_out):
    """The spec holds the resolved config; the model is built from it and fit records what it used."""
    df = toy.frame_table(n_sim=4, n_real=(2, 1, 2), frames=120, noise=0.6, seed=1)
    p = load("quick", overrides={"train.epochs": 1, "train.dropout_masks": "packed", "train.attention": "matmul",
                                 "models.transformer.d_model": 16, "models.transformer.ff": 32})
    spec = runs.make_spec(p, df, "transformer")
    assert spec.train == resolve(p.train, "transformer") and spec.train.attention == "matmul"
    r = runs.run(spec, df, progress=False, threads=1)
    assert r.history["engine"] == r.spec["train"] == spec.train.key()
    assert r.key == runs.stable_hash(r.spec)
    net = r.model().module
    assert {layer.attention for layer in net.layers} == {"matmul"}


def test_eval_batch_size_reaches_evaluation(problem):
    """``train.eval_batch_size`` goes from params to the spec, to fit's per-epoch scoring and to
    predict (it changes no number, only how many windows a forward pass takes)."""
    xtr, ytr, xte, yte = problem
    df = toy.frame_table(n_sim=4, n_real=(2, 1, 2), frames=120, noise=0.6, seed=1)
    p = load("quick", overrides={"train.eval_batch_size": 37, "train.epochs": 1})
    spec = runs.make_spec(p, df, "conv1d")
    assert spec.train.eval_batch_size == 37
    assert spec.key == runs.make_spec(load("quick", overrides={"train.epochs": 1}), df, "conv1d").key
    seen = []
    net = Conv1DNet(13, channels=(8, 8))
    net.register_forward_pre_hook(lambda m, args: None if m.training else seen.append(len(args[0])))
    fit(net, xtr, ytr, spec.train, val=(xte, yte), progress=False)
    assert seen and max(seen) == 37 and len(xte) > 37                 # each epoch's validation, 37 at a time
    clf = models.build("conv1d", spec.hyper, spec.train, progress=False)
    clf.module, seen[:] = net, []
    clf.predict(xte)
    assert max(seen) == 37 and sum(seen) == len(xte)
