"""``attention: auto`` and ``lstm_kernel: auto`` (rugbot.engine.calibration): resolved to a measured
kernel, once per machine, cached and sealed; keyed, recorded in the manifest; an explicit value is
never measured or overridden. Tiny shapes and two timed rounds keep each calibration well under a second."""
import dataclasses
import json
import os
from pathlib import Path

import pytest
import torch

from rugbot import native, runner, runs, toy
from rugbot.engine import calibration
from rugbot.engine.config import EngineConfig, resolve
from rugbot.params import ATTENTIONS, LSTM_KERNELS, REPO_ROOT, load

TINY = {"models.transformer.d_model": 16, "models.transformer.heads": 2, "models.lstm.hidden": 8,
        "train.batch_size": 16, "train.device": "cpu"}


@pytest.fixture
def few_rounds(monkeypatch):
    """Calibrations with few timed rounds, nothing remembered in this process before or after; the
    cache is whichever the test has (the session's, unless it asks for ``tmp_out``)."""
    monkeypatch.setattr(calibration, "REPS", {"attention": 2, "lstm_kernel": 2})
    monkeypatch.setattr(calibration, "WARMUP", 1)
    monkeypatch.setattr(calibration, "MIN_REPS", 2)
    calibration.reset()
    yield
    calibration.reset()


@pytest.fixture
def cal(tmp_out, few_rounds, monkeypatch):
    """A fresh calibration cache with few rounds, and a count of the measurements made."""
    calls = []
    real = calibration.measure

    def counted(option, *a, **kw):
        calls.append(option)
        return real(option, *a, **kw)
    monkeypatch.setattr(calibration, "measure", counted)
    return calls


def tiny(**over):
    return load("quick", overrides=TINY | {f"train.{k}": v for k, v in over.items()})


def engine(p, model):
    return resolve(p.train, model, models=p.models, width=p.windows.width)


def test_the_suite_calibrates_in_a_cache_of_its_own_never_the_users(few_rounds):
    """A test that resolves ``auto`` without a private cache (no ``tmp_out``) measures into the
    session's cache (tests/conftest.py), not the one of the person running the suite -- RUGBOT_CACHE,
    else <repo>/.cache -- whose calibrations their ``make paper`` would then read."""
    from rugbot.cache import cache_dir
    p = tiny(attention="auto", lstm_kernel="auto", batch_size=8)   # shapes no other test measures
    rec = calibration.manifest_record(p, cuda_available=False)
    assert os.environ.get("RUGBOT_TEST_SESSION_CACHE"), "the session has no cache of its own (tests/conftest.py)"
    session = Path(os.environ["RUGBOT_TEST_SESSION_CACHE"]).resolve()
    users = Path(os.environ.get("RUGBOT_TEST_USERS_CACHE") or REPO_ROOT / ".cache").resolve()
    assert cache_dir().resolve() == session != users and not session.is_relative_to(users)
    for option in ("attention", "lstm_kernel"):
        assert (session / "calibration" / rec[option]["file"]).is_file()
        assert not (users / "calibration" / rec[option]["file"]).exists()


def test_auto_resolves_to_a_measured_kernel_and_never_stays_auto(cal):
    p = tiny(attention="auto", lstm_kernel="auto")
    t, lstm = engine(p, "transformer"), engine(p, "lstm")
    assert t.attention in ATTENTIONS and lstm.lstm_kernel in LSTM_KERNELS
    assert "auto" not in t.key().values() and "auto" not in lstm.key().values()
    assert sorted(cal) == ["attention", "lstm_kernel"]
    with pytest.raises(ValueError, match="attention is auto"):
        dataclasses.replace(t, attention="auto")


@pytest.mark.filterwarnings("ignore:train.precision=bf16_master on a CPU without")
def test_the_choice_is_measured_once_then_read_from_the_cache(cal):
    p = tiny(attention="auto")
    first = engine(p, "transformer").attention
    engine(p, "transformer")                       # this process: remembered
    assert cal == ["attention"]
    calibration.reset()                            # a new process: the sealed file
    assert engine(p, "transformer").attention == first and cal == ["attention"]
    rec = calibration.choose("attention", "fp32", calibration.Shapes.of(p.train, p.models, p.windows.width, "torch"))
    assert rec["cached"] and rec["chosen"] == first and set(rec["seconds"]) == set(calibration.candidates(
        "attention", calibration.Shapes.of(p.train, p.models)))
    other = tiny(attention="auto", precision="bf16_master")   # another precision: its own entry, measured
    engine(other, "transformer")
    assert cal == ["attention", "attention"]


@pytest.mark.parametrize("damage", ["cut", "altered", "resealed_nonsense", "resealed_other_choice"])
def test_a_damaged_entry_is_moved_aside_and_measured_again(cal, damage):
    from rugbot.cache import cache_dir, seal
    p = tiny(lstm_kernel="auto")
    engine(p, "lstm")
    (path,) = cache_dir("calibration").glob("lstm_kernel-*.json")
    text = path.read_text()
    if damage == "cut":
        path.write_text(text[: len(text) // 2])
    elif damage == "altered":
        rec = json.loads(text)
        rec["chosen"] = next(c for c in rec["seconds"] if c != rec["chosen"]) if len(rec["seconds"]) > 1 else "x"
        path.write_text(json.dumps(rec))
    elif damage == "resealed_nonsense":            # sealed, but not a record of this key
        path.write_text(json.dumps({"chosen": "nonsense"}))
        seal(path)
    else:                                          # sealed, its key right, its choice not the one its times give
        rec = json.loads(text)
        rec["seconds"] = {c: 0.1 for c in rec["seconds"]}
        rec["chosen"] = rec["key"]["candidates"][-1]      # a tie goes to the first, never the last
        assert calibration.pick(rec["seconds"], tuple(rec["key"]["candidates"])) != rec["chosen"]
        path.write_text(json.dumps(rec))
        seal(path)
    calibration.reset()
    assert engine(p, "lstm").lstm_kernel in LSTM_KERNELS
    assert cal == ["lstm_kernel", "lstm_kernel"]                        # measured again
    assert len(list(path.parent.glob(path.name + ".bad-*"))) == 1        # the broken one kept aside
    calibration.reset()
    engine(p, "lstm")
    assert cal == ["lstm_kernel", "lstm_kernel"]                        # and the new one is read


def test_the_run_key_names_the_kernel_auto_chose(cal):
    p = tiny(attention="auto", lstm_kernel="auto")
    df = toy.frame_table(n_sim=2, n_real=(1, 1, 1), frames=60, noise=0.6, seed=1)
    for model, option in (("transformer", "attention"), ("lstm", "lstm_kernel")):
        chosen = getattr(engine(p, model), option)
        spec = runs.make_spec(p, df, model)
        assert spec.key == runs.make_spec(tiny(**{option: chosen}), df, model).key
        others = [k for k in (ATTENTIONS if option == "attention" else LSTM_KERNELS) if k != chosen]
        for k in others:
            if k != "fused" or native.available():
                assert spec.key != runs.make_spec(tiny(**{option: k}), df, model).key
        t = engine(p, model)
        assert runs.stable_hash(t.key()) != runs.stable_hash(dataclasses.replace(t, **{option: others[0]}).key())


def test_an_explicit_kernel_is_never_measured_or_overridden(cal):
    for a in ATTENTIONS:
        assert engine(tiny(attention=a), "transformer").attention == (a if a != "fused" or native.available() else "matmul")
    for k in LSTM_KERNELS:
        assert engine(tiny(lstm_kernel=k), "lstm").lstm_kernel == (k if k != "fused" or native.available() else "torch")
    assert cal == []
    assert runner.calibration_record(tiny(attention="fused")) is None and cal == []


def test_on_cuda_auto_is_pytorch_s_own_path_unmeasured(cal):
    p = tiny(attention="auto", lstm_kernel="auto", device="auto")
    assert resolve(p.train, "transformer", cuda_available=True, models=p.models).attention == "sdpa"
    assert resolve(p.train, "lstm", cuda_available=True, models=p.models).lstm_kernel == "torch"
    assert calibration.manifest_record(p, cuda_available=True)["attention"]["chosen"] == "sdpa"
    assert cal == []


def test_the_paper_s_kernel_keeps_its_place_unless_another_is_25_percent_faster(monkeypatch):
    """The be60b0e and 5c117bf paper runs timed the LSTM's kernels 1-2 % apart, in opposite orders, on
    the same host; pick keeps the first candidate (the paper's) unless the fastest beats it by more
    than MARGIN, and otherwise takes the fastest (the earlier of equals)."""
    assert calibration.MARGIN == 0.25
    assert calibration.pick({"torch": 0.1168, "fused": 0.1146}, ("torch", "fused")) == "torch"   # 5c117bf's times
    assert calibration.pick({"torch": 0.1143, "fused": 0.1158}, ("torch", "fused")) == "torch"   # be60b0e's
    assert calibration.pick({"torch": 0.3295, "fused": 0.4037}, ("torch", "fused")) == "torch"
    assert calibration.pick({"torch": 0.124, "fused": 0.100}, ("torch", "fused")) == "torch"       # 24 % slower
    assert calibration.pick({"torch": 0.126, "fused": 0.100}, ("torch", "fused")) == "fused"       # 26 %
    assert calibration.pick({"torch": 0.40, "fused": 0.30}, ("torch", "fused")) == "fused"
    assert calibration.pick({"sdpa": 0.1167, "matmul": 0.0953, "fused": 0.0717}, ATTENTIONS) == "fused"
    assert calibration.pick({"sdpa": 0.12, "matmul": 0.074, "fused": 0.0717}, ATTENTIONS) == "fused"   # the fastest
    assert calibration.pick({"sdpa": 0.12, "matmul": 0.07, "fused": 0.07}, ATTENTIONS) == "matmul"    # the earlier of equals
    assert calibration.pick({"sdpa": 0.100, "matmul": 0.097, "fused": 0.094}, ATTENTIONS) == "sdpa"   # within 25 %
    assert calibration.pick({"sdpa": None, "matmul": 0.2, "fused": None}, ATTENTIONS) == "matmul"   # raised: never
    assert calibration.pick({"sdpa": None, "matmul": 0.2, "fused": 0.19}, ATTENTIONS) == "fused"
    assert calibration.pick({"torch": None, "fused": None}, ("torch", "fused")) == "torch"
    assert calibration.pick({"torch": 0.1, "fused": 0.094}, ("torch", "fused"), margin=0.01) == "fused"
    monkeypatch.setattr(calibration, "MARGIN", 0.01)       # the module's margin is read when pick runs
    assert calibration.pick({"torch": 0.1, "fused": 0.094}, ("torch", "fused")) == "fused"


def test_the_rule_keeps_one_kernel_per_option_over_the_history_of_one_host():
    """The nine committed paper runs' calibrations on the AVX-512 AMD host (their MANIFEST.json,
    c4dba46 to 69636d4, bf16_master, five LSTM rounds): the LSTM's torch/fused ratio moved 0.99-1.19,
    where the rule before (the first within 5 % of the fastest) would have picked fused in five and
    torch in four; pick keeps torch in all nine, and takes fused where it is 1.45x (the host without
    AMX, fp32). Attention's matmul/fused moved 1.10-1.44: fused in every one. The rule and the
    margin are in the cache key."""
    lstm = [(98.1, 88.9), (90.5, 91.6), (116.8, 114.6), (115.8, 100.3), (133.8, 130.6), (105.9, 103.1),
            (91.6, 77.2), (112.5, 95.6), (88.3, 78.7)]                    # (torch, fused) ms a step
    attention = [(58.0, 31.0, 25.0), (51.3, 28.5, 24.3), (69.8, 42.1, 31.3), (86.4, 47.1, 39.3),
                 (104.4, 65.3, 45.3), (60.0, 30.9, 25.2), (74.6, 36.5, 29.7), (64.4, 30.4, 27.6),
                 (58.0, 30.9, 22.7)]                                      # (sdpa, matmul, fused)
    cands = ("torch", "fused")
    assert {calibration.pick(dict(zip(cands, t)), cands) for t in lstm} == {"torch"}
    assert calibration.pick({"torch": 1.45, "fused": 1.0}, cands) == "fused"
    assert {calibration.pick(dict(zip(ATTENTIONS, t)), ATTENTIONS) for t in attention} == {"fused"}
    key = calibration.cache_key("lstm_kernel", "fp32", calibration.Shapes(), cands)
    assert (key["margin"], key["version"]) == (0.25, 3)


def test_the_paper_profile_trains_the_lstm_with_torch_s_kernel_unmeasured(cal):
    """Six calibrations of 20 rounds in a row on the AVX-512 AMD host gave the LSTM's torch/fused
    ratio 1.00-1.26, and one picked fused (benchmarks/calibration_spread.py): no rule keeps one
    kernel there, and the kernels' roundings train to different F1s. So the paper profile names
    torch's, and resolving it measures nothing; attention stays auto."""
    p = load("paper")
    assert p.train.lstm_kernel == "torch" and p.train.attention == "auto"
    assert resolve(p.train, "lstm", cuda_available=False, models=p.models).lstm_kernel == "torch"
    assert cal == []


def test_fused_is_a_candidate_only_where_it_can_run(monkeypatch):
    s = calibration.Shapes()
    assert calibration.candidates("attention", dataclasses.replace(s, width=65)) == ("sdpa", "matmul")
    assert calibration.candidates("attention", dataclasses.replace(s, d_model=1032, heads=4)) == ("sdpa", "matmul")
    monkeypatch.setattr(native, "available", lambda: False)
    assert calibration.candidates("lstm_kernel", s) == ("torch",)
    assert calibration.candidates("attention", s) == ("sdpa", "matmul")


def test_measuring_leaves_the_generator_and_the_threads_as_they_were(cal):
    threads = torch.get_num_threads()
    torch.manual_seed(5)
    want = torch.rand(3)
    torch.manual_seed(5)
    engine(tiny(attention="auto"), "transformer")
    assert cal == ["attention"]
    assert torch.equal(torch.rand(3), want) and torch.get_num_threads() == threads


def test_the_manifest_records_the_choice_times_and_key(cal):
    p = tiny(attention="auto", lstm_kernel="auto")
    rec = runner.calibration_record(p)
    assert set(rec) == {"attention", "lstm_kernel"}
    for option, model in (("attention", "transformer"), ("lstm_kernel", "lstm")):
        r = rec[option]
        assert r["chosen"] == getattr(engine(p, model), option)
        assert set(r["seconds"]) == set(r["key"]["candidates"]) and r["key"]["option"] == option
        assert r["key"]["torch"] == torch.__version__ and r["key"]["precision"] == "fp32"
        assert r["file"].startswith(option + "-")
        json.dumps(r)                               # it goes into MANIFEST.json as it is
    assert set(runner.calibration_record(tiny(lstm_kernel="auto"))) == {"lstm_kernel"}
    assert runner.calibration_record(tiny()) is None
    assert isinstance(EngineConfig.from_key(engine(p, "lstm").key()), EngineConfig)


def test_the_report_says_what_auto_chose(cal):
    from rugbot import reproduction
    p = tiny(attention="auto", lstm_kernel="auto")
    line = reproduction._training_line(p)
    assert f"`train.attention: auto` (here {engine(p, 'transformer').attention})" in line
    assert f"`train.lstm_kernel: auto` (here {engine(p, 'lstm').lstm_kernel})" in line
