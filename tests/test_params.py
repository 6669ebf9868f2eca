import subprocess
import sys

import pytest

from rugbot import params
from rugbot.params import ParamsError


@pytest.mark.parametrize("profile", params.PROFILES)
def test_profiles_load(profile):
    p = params.load(profile)
    assert p.profile == profile
    assert p.hash() == params.load(profile).hash()


def test_paper_numbers():
    p = params.load("paper")
    assert p.sim.episodes == 299
    assert (p.recordings.n_clips, p.recordings.split.train, p.recordings.split.val, p.recordings.split.test) == (50, 35, 5, 10)
    assert p.windows.width == 11
    assert (p.train.batch_size, p.train.lr, p.train.epochs, p.train.seeds) == (512, 1e-3, 12, (0, 1, 2))
    assert (p.sim.joint_noise_rad, p.sim.feature_noise) == (0.04, 0.003)
    assert (p.tracking.coverage_threshold, p.tracking.max_gap, p.recordings.fps, p.sim.fps) == (0.80, 5, 20, 20)
    assert (p.models.lstm.hidden, p.models.lstm.layers) == (192, 2)
    assert (p.models.transformer.d_model, p.models.transformer.heads, p.models.transformer.ff) == (128, 4, 256)


def test_the_faithful_training_path_is_the_codes_default_and_the_paper_profile_departs_from_it():
    """Every speed option's default is the paper's path (read by REPRODUCTION's training line and
    benchmarks/precision_parity.py), and the paper profile turns each one away from it but the
    LSTM's kernel (auto drew either kernel on one host: tests/test_calibration.py)."""
    want = {"precision": "fp32", "center_token_only": False, "dropout_masks": "torch", "attention": "sdpa",
            "lstm_kernel": "torch"}
    assert params.faithful_train() == want
    assert params.TrainParams().model_dump(include=set(params.SPEED_OPTIONS)) == want
    paper = params.load("paper").train
    assert all(getattr(paper, k) != v for k, v in want.items() if k != "lstm_kernel")
    assert paper.lstm_kernel == want["lstm_kernel"]


def test_quick_states_only_what_differs_from_paper():
    """quick.yaml is paper.yaml plus its differences (base: paper): every key it names exists in
    paper.yaml with another value, and everything else comes from paper.yaml."""
    import yaml

    def leaves(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from leaves(v, prefix + k + ".")
            else:
                yield prefix + k, v
    paper = dict(leaves(yaml.safe_load((params.PARAMS_DIR / "paper.yaml").read_text())))
    quick = dict(leaves(yaml.safe_load((params.PARAMS_DIR / "quick.yaml").read_text())))
    assert quick.pop("base") == "paper"
    for k, v in quick.items():
        assert k in paper and paper[k] != v, k
    q, pp = params.load("quick"), params.load("paper")
    assert q.profile == "quick" and q.sim.episodes == 6 and q.warp == pp.warp and q.tracking == pp.tracking
    same = {"logreg": {"threads"}}    # quick fits its LogReg on one BLAS thread; the models are the paper's
    assert q.models.model_dump(exclude=same) == pp.models.model_dump(exclude=same) and q.models.logreg.threads == 1
    assert q.train.lr == pp.train.lr and q.train.device == pp.train.device


def test_a_params_file_can_state_only_its_differences(tmp_path):
    (tmp_path / "mine.yaml").write_text("base: quick\nprofile: mine\ntrain:\n  epochs: 3\n")
    m = params.load(tmp_path / "mine.yaml")
    assert m.train.epochs == 3 and m.train.batch_size == 128 and m.sim.episodes == 6   # quick over paper
    assert params.load(tmp_path / "mine.yaml", overrides={"sim.episodes": 4}).sim.episodes == 4
    (tmp_path / "child.yaml").write_text("base: mine.yaml\nprofile: child\n")       # relative to the file
    assert params.load(tmp_path / "child.yaml").train.epochs == 3
    (tmp_path / "a.yaml").write_text("base: b.yaml\nprofile: a\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\nprofile: b\n")
    with pytest.raises(params.ParamsError, match="leads back to itself"):
        params.load(tmp_path / "a.yaml")
    (tmp_path / "c.yaml").write_text("base: nowhere.yaml\nprofile: c\n")
    with pytest.raises(params.ParamsError, match="base nowhere.yaml: no such params file"):
        params.load(tmp_path / "c.yaml")
    (tmp_path / "d.yaml").write_text("base: paper\nprofile: d\ntrain:\n  epoch: 3\n")
    with pytest.raises(params.ParamsError, match="train.epoch: unknown key"):
        params.load(tmp_path / "d.yaml")


BAD = [
    ("train:\n  epochs: 0\n", "train.epochs", "greater than or equal to 1"),
    ("train:\n  epoch: 3\n", "train.epoch", "unknown key (allowed: batch_size"),
    ("train:\n  epochs: \"3\"\n", "train.epochs", "valid integer"),
    ("train:\n  lr: -1\n", "train.lr", "greater than 0"),
    ("windows:\n  width: 10\n", "windows.width", "must be odd"),
    ("experiments:\n  models: [tranformer]\n", "experiments.models.0", "'transformer'"),
    ("recordings:\n  split: {train: 3, val: 1, tst: 2}\n", "recordings.split.tst", "unknown key (allowed: train, val, test)"),
    ("recordings:\n  n_clips: 7\n", "recordings", "must equal n_clips"),
    ("tracking:\n  coverage_threshold: 1.5\n", "tracking.coverage_threshold", "less than or equal to 1"),
    ("train:\n  center_token_only: maybe\n", "train.center_token_only", "valid boolean"),
    ("models:\n  transformer: {d_model: 130}\n", "models.transformer", "divisible by heads"),
    ("simm: {}\n", "simm", "unknown key (allowed: profile, seed, warp, sim"),
    ("train: [1\n", "line", "not valid YAML"),
    # values fine one by one, not together, or absurd (issue 14)
    ("sim:\n  knots_per_episode: 9\n", "(top level)", "sim.knots_per_episode (9) exceeds warp.n_pairs (8)"),
    ("experiments:\n  models: []\n", "experiments.models", "at least 1 item"),
    ("experiments:\n  regimes: []\n", "experiments.regimes", "at least 1 item"),
    ("experiments:\n  models: [lstm, lstm]\n", "experiments.models", "listed twice: lstm"),
    ("experiments:\n  ablations: [no_hook_pos]\n", "experiments", "must include 'full'"),
    ("train:\n  seeds: [0, 0]\n", "train.seeds", "listed twice"),
    ("train:\n  seeds: [-1, 2]\n", "train.seeds", "from 0 to 2^31-1"),
    ("models:\n  lstm: {hidden: 1000000000}\n", "models.lstm.hidden", "less than or equal to 8192"),
    ("models:\n  conv1d: {channels: [64, 100000]}\n", "models.conv1d.channels", "between 1 and 8192"),
    ("train:\n  epochs: 3\n  epochs: 4\n", "line 4", "key 'epochs' given twice (lines 3 and 4)"),
    # notebook 11's closed loop (issue 32)
    ("closed_loop:\n  fault_rates: {stall: 1.5}\n", "closed_loop.fault_rates.stall", "less than or equal to 1"),
    ("closed_loop:\n  fault_rates: {loop_miss: -0.1}\n", "closed_loop.fault_rates.loop_miss", "greater than or equal to 0"),
    ("closed_loop:\n  fault_rates: {stal: 0.1}\n", "closed_loop.fault_rates.stal", "unknown key (allowed: loop_miss, yarn_drop, stall)"),
    ("closed_loop:\n  stall_phase: [0.8, 0.2]\n", "closed_loop.stall_phase", "0 < a <= b < 1"),
    ("closed_loop:\n  sensors: [camera]\n", "closed_loop.sensors.0", "'robot' or 'observer'"),
]


@pytest.mark.parametrize("body,key,why", BAD)
def test_bad_values_are_refused_with_one_line(tmp_path, body, key, why):
    f = tmp_path / "bad.yaml"
    f.write_text("profile: test\n" + body)
    with pytest.raises(ParamsError) as e:
        params.load(f)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"{f}: {key}")
    assert why in msg


@pytest.mark.parametrize("profile", ["params/x.yaml", "../up", "a b", "", "."])
def test_a_profile_name_is_a_name_not_a_path(tmp_path, profile):
    f = tmp_path / "p.yaml"
    f.write_text(f"profile: {profile!r}\n")
    with pytest.raises(ParamsError, match=r": profile: "):
        params.load(f)


def test_what_yaml_1_2_and_excel_write_is_read(tmp_path):
    """1e-3 is a float (YAML 1.2; PyYAML's 1.1 rule made it a string) and a UTF-8 byte-order mark
    (Excel's "CSV UTF-8", many Windows editors) is skipped."""
    f = tmp_path / "p.yaml"
    f.write_bytes(b"\xef\xbb\xbfbase: quick\nprofile: mine\ntrain:\n  lr: 1e-3\n  epochs: 3\n")
    p = params.load(f)
    assert p.train.lr == 0.001 and p.train.epochs == 3
    f.write_text("profile: mine\ntrain:\n  lr: 5E-4\n")
    assert params.load(f).train.lr == 0.0005


@pytest.mark.parametrize("content, why", [(b"\x7fELF\x02\x01\x01\x00\xff\xfe\x00", "not a text (UTF-8) params file"),
                                          ("profile: caf\xe9\n".encode("latin-1"), "not a text (UTF-8) params file"),
                                          (None, "is a folder, not a params file")])
def test_unreadable_params_files_give_one_line_and_exit_2(tmp_path, content, why):
    f = tmp_path / "p.yaml"
    if content is None:
        f.mkdir()
    else:
        f.write_bytes(content)
    with pytest.raises(ParamsError) as e:
        params.load(f)
    assert why in str(e.value) and str(f) in str(e.value)
    r = subprocess.run([sys.executable, "-m", "rugbot.cli", "params", "check", str(f)], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and why in r.stderr and "Traceback" not in r.stderr


def test_missing_file():
    with pytest.raises(ParamsError, match="no such params file"):
        params.load("/nonexistent/params.yaml")


def test_cli_check(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "rugbot.cli", "params", "check", str(params.PARAMS_DIR / "quick.yaml")],
                        capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    bad = tmp_path / "bad.yaml"
    bad.write_text("profile: x\ntrain:\n  epochs: 0\n")
    r = subprocess.run([sys.executable, "-m", "rugbot.cli", "params", "check", str(bad)], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "train.epochs" in r.stderr


def test_overrides_are_validated_like_the_file_and_change_the_hash_and_the_output_folder(tmp_path, monkeypatch):
    from rugbot.cache import out_dir
    monkeypatch.delenv("RUGBOT_OUT", raising=False)
    base = params.load("quick")
    tweak = params.load("quick", overrides={"windows.width": 7, "train.epochs": 4})
    assert tweak.windows.width == 7 and tweak.train.epochs == 4 and tweak.overrides == {"windows.width": 7, "train.epochs": 4}
    assert tweak.hash() != base.hash() and out_dir(tweak) != out_dir(base)
    assert out_dir(tweak).name == f"quick-{tweak.hash()[:8]}" and out_dir(base).name == "quick"
    assert out_dir(params.load("paper")).name == "figures"
    assert out_dir(params.load("paper", overrides={"train.epochs": 1})).parent.name == "out"
    copied = tmp_path / "mine.yaml"                   # a copy of paper.yaml keeps "profile: paper" ...
    copied.write_text((params.PARAMS_DIR / "paper.yaml").read_text())
    assert out_dir(params.load(copied)).name.startswith("paper-")       # ... but never writes figures/
    for bad, msg in (({"windows.widht": 7}, r"overrides: windows.widht: unknown key \(allowed: width\)"),
                     ({"train.epochs": "4"}, r"overrides: train.epochs: Input should be a valid integer"),
                     ({"train.epochs.x": 1}, r"overrides: train.epochs.x: train.epochs is a value, not a section"),
                     ({"windows.width": 8}, r"overrides: windows.width: .*odd"),
                     ([("windows.width", 7)], r"overrides: must be a mapping")):
        with pytest.raises(params.ParamsError, match=msg):
            params.load("quick", overrides=bad)


def test_only_accepts_numbers_lists_and_comma_strings_and_refuses_the_rest():
    from rugbot import runner
    assert runner.parse_only(None) is None and runner.parse_only(1) == ["01"] and runner.parse_only("01") == ["01"]
    assert runner.parse_only("1,3") == ["01", "03"] and runner.parse_only([1, "03"]) == ["01", "03"]
    for bad in ('["01"]', "0", "x", [True], 1.5):
        with pytest.raises(ValueError, match="only:"):
            runner.parse_only(bad)


def test_profile_paths_resolve_from_the_working_directory_or_the_repository(tmp_path, monkeypatch):
    from rugbot import runner
    monkeypatch.chdir(tmp_path)
    assert runner.resolve_profile("params/quick.yaml") == "params/quick.yaml"     # found in the repository, named relative to it
    assert params.load("params/quick.yaml").profile == "quick"                   # which load reads from anywhere
    (tmp_path / "params").mkdir()
    (tmp_path / "params" / "quick.yaml").write_text((params.PARAMS_DIR / "quick.yaml").read_text())
    assert runner.resolve_profile("params/quick.yaml") == str(tmp_path / "params" / "quick.yaml")  # the working directory wins
    assert runner.resolve_profile("quick") == "quick"
