"""Source notebooks: valid, without outputs, with a papermill `parameters` cell; the runner runs them."""
import json
import re

import numpy as np
import pandas as pd
import pytest

from rugbot import params, runner

SOURCES = sorted(runner.NOTEBOOKS_DIR.glob("*.ipynb"))


@pytest.mark.parametrize("nb", SOURCES, ids=lambda p: p.name)
def test_source_notebook_is_clean(nb):
    data = json.loads(nb.read_text())
    code = [c for c in data["cells"] if c["cell_type"] == "code"]
    assert not any(c.get("outputs") or c.get("execution_count") for c in code), f"{nb.name} carries outputs"
    ids = [c.get("id") for c in data["cells"]]
    assert all(ids) and len(set(ids)) == len(ids), f"{nb.name}: every cell needs a unique id (nbformat 4.5)"
    if nb.name[:2].isdigit():
        tagged = [c for c in code if "parameters" in c.get("metadata", {}).get("tags", [])]
        assert len(tagged) == 1 and code[0] is tagged[0], f"{nb.name}: the first code cell must be the one tagged 'parameters'"
        assert 'profile = "quick"' in "".join(tagged[0]["source"])


def test_expected_sections_exist():
    names = [p.stem for p in runner.section_notebooks()]
    assert names[0] == "01_taxonomy"
    assert names == sorted(names)


def test_runner_executes_section_01_and_writes_the_manifest(tmp_out):
    m = runner.run_paper("quick", only=["01"], progress=False)
    assert m["profile"] == "quick" and m["notebooks"]["01_taxonomy"]["status"] == "ok"
    for f in ("table1_features.csv", "table1_features.md", "fig3_fsm.png", "fig3_fsm.pdf", "MANIFEST.json"):
        assert (tmp_out / f).stat().st_size > 200, f
    table = (tmp_out / "table1_features.md").read_text()
    assert "Hook velocity" in table and table.count("\n") == 8
    import numpy as np
    from PIL import Image
    im = np.asarray(Image.open(tmp_out / "fig3_fsm.png").convert("RGB"))
    assert im.shape[1] > 600 and len(np.unique(im.reshape(-1, 3), axis=0)) > 50   # a drawing, not a blank
    manifest = json.loads((tmp_out / "MANIFEST.json").read_text())
    assert manifest["params_hash"] and manifest["packages"]["torch"].startswith("2.13")
    assert (tmp_out / "executed" / "01_taxonomy.ipynb").exists()


def test_a_failing_section_stops_the_run_naming_notebook_and_cell(tmp_out, tmp_path):
    import nbformat as nbf
    d = tmp_path / "nbs"
    d.mkdir()
    for name, src in (("01_ok.ipynb", "x = 1"), ("02_broken.ipynb", "raise RuntimeError('warp snapped')"), ("03_never.ipynb", "y = 2")):
        nb = nbf.v4.new_notebook()
        p = nbf.v4.new_code_cell('profile = "quick"')
        p.metadata["tags"] = ["parameters"]
        nb.cells = [p, nbf.v4.new_code_cell("import math"), nbf.v4.new_code_cell(src)]
        nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
        nbf.write(nb, d / name)
    with pytest.raises(runner.SectionFailed, match=r"section 02_broken.ipynb failed in cell \[\d+\]: RuntimeError: warp snapped"):
        runner.run_paper("quick", progress=False, notebooks_dir=d)
    m = json.loads((tmp_out / "MANIFEST.json").read_text())
    assert m["notebooks"]["01_ok"]["status"] == "ok" and m["notebooks"]["02_broken"]["status"] == "failed"
    assert "03_never" not in m["notebooks"]


SECTIONS = ("01_taxonomy", "02_tracking", "03_sim", "04_model_comparison", "05_ablation", "06_sim_to_real",
            "07_seeds", "08_confusion_matrix", "09_beyond", "10_sensitivity", "11_closed_loop", "12_data_volume")


def test_every_claim_that_does_not_hold_says_why(quick_paper, quick_cache, monkeypatch):
    """REPRODUCTION.md's why column: a diagnostic and its number (notebook 10's tables, or 06's and
    07's), or "unexplained", for each claim that fails; nothing for one that holds."""
    from rugbot import data, reproduction
    monkeypatch.setenv("RUGBOT_CACHE", str(quick_cache))
    p = params.load("quick")
    c = reproduction.claims(p, data.frame_table(p, progress=False), quick_paper)
    fails = c[~c["holds"].isin(["yes", "not run", "not judged"])]
    assert len(fails) > 5 and (c.loc[~c.index.isin(fails.index), "why"] == "").all()
    quoted = [w for w in fails["why"] if w != "unexplained"]
    assert len(quoted) > len(fails) / 2 and all(re.search(r"`(why_\w+|domain_classifier|seeds_epochs)`", w) for w in quoted)
    assert all(re.search(r"\d\.\d", w) for w in quoted)                      # each quotes its number
    for name in ("why_pairs", "why_position", "why_bound", "why_channels", "why_zero_columns", "why_lstm"):
        assert (quick_paper / f"{name}.csv").stat().st_size > 50, name
    report = (quick_paper / "REPRODUCTION.md").read_text()
    assert "## What this report can and cannot tell" in report and "| criterion | why |" in report


def test_notebook_10_judges_every_variant_and_the_report_closes_with_the_summary(quick_paper):
    """The sensitivity grid at quick scale: the baseline and each variant judged, a category per claim,
    the flips written, and REPRODUCTION.md's closing robust / assumption-dependent / fails-everywhere summary."""
    from rugbot import sensitivity
    p = params.load("quick")
    long = pd.read_csv(quick_paper / "sensitivity_long.csv")
    assert list(dict.fromkeys(long["variant"])) == ["baseline", *p.sensitivity.variants]
    assert long.groupby("variant").size().nunique() == 1                 # every variant judged the same claims
    table = pd.read_csv(quick_paper / "sensitivity.csv")
    assert set(table["category"]) <= {sensitivity.ROBUST, sensitivity.DEPENDENT, sensitivity.FAILS, "not judged"}
    assert len(table) == len(long.drop_duplicates(["section", "claim"])) and (quick_paper / "sensitivity.png").stat().st_size > 10_000
    assert (quick_paper / "sensitivity_flips.csv").exists()
    report = (quick_paper / "REPRODUCTION.md").read_text()
    tail = report[report.index("## Robust, assumption-dependent, or failing everywhere (notebook 10)"):]
    assert all(f"- **{c}** (" in tail for c in (sensitivity.ROBUST, sensitivity.DEPENDENT, sensitivity.FAILS))
    assert all(f"**{v}** (" in tail for v in p.sensitivity.variants)


def test_notebook_12_draws_every_curve_on_the_same_test_frames(quick_paper):
    """Each kinematic model and the HOG row at every size in both regimes, SigLIP marked, the domain
    classifier, the figures, and the report's paragraph."""
    from rugbot import data_volume as DV
    p = params.load("quick")
    t = pd.read_csv(quick_paper / "data_volume.csv", keep_default_na=False, na_values=[""])
    ran = t[t["Status"].str.startswith("run")]
    for model in ran["Model"].unique():
        for regime in DV.REGIMES:
            assert sorted(ran[(ran["Model"] == model) & (ran["Regime"] == regime)]["Size"]) == list(p.data_volume.sizes), (model, regime)
    assert set(ran["kind"]) == {"kinematic", "appearance"} and "HOG + Linear" in set(ran["Model"])
    assert (t[t["Model"] == "SigLIP + Linear"]["Status"] == "not run (weights)").all()
    assert ((ran["CI low"] <= ran["Test macro-F1"]) & (ran["Test macro-F1"] <= ran["CI high"])).all()
    mixed = ran[ran["Regime"] == "mixed"]
    assert (mixed["Sim frames"] == (mixed["Size"] * p.data_volume.sim_share).round().astype(int)).all()
    gap = pd.read_csv(quick_paper / "data_volume_domain.csv")
    assert 0 <= gap["auc"].iloc[0] <= 1
    for fig in ("data_volume", "data_volume_frames"):
        assert (quick_paper / f"{fig}.png").stat().st_size > 20_000
    report = (quick_paper / "REPRODUCTION.md").read_text()
    assert "## Kinematics against appearance on equal data (notebook 12)" in report and "**At equal data, real frames only:**" in report


def test_notebook_11_scores_every_supervisor_and_writes_its_episode(quick_paper):
    """The closed loop at quick scale: open loop, oracle and every classifier in both sensor settings,
    every fault kind seen, the thresholds from the validation episodes, the timeline and a playable video."""
    import cv2

    from rugbot import closed_loop as C
    p = params.load("quick")
    t = pd.read_csv(quick_paper / "closed_loop.csv")
    want = {"open loop", "oracle"} | {f"{m} {f} ({s})" for m in p.closed_loop.models for s in p.closed_loop.sensors
                                      for f in ("raw", "FSM")}
    assert set(t["Supervisor"]) == want and (t["episodes"] == p.closed_loop.test_episodes).all()
    row = t.set_index("Supervisor")
    assert row.loc["oracle", "tied"] >= row.loc["open loop", "tied"] and row.loc["oracle", "recall"] == 1.0
    assert row.loc["open loop", "recall"] == 0.0
    faults = pd.read_csv(quick_paper / "closed_loop_faults.csv", keep_default_na=False)
    assert set(C.FAULT_KINDS) <= set(faults.columns)
    th = pd.read_csv(quick_paper / "closed_loop_thresholds.csv")
    assert len(th) == len(want) - 2 and th["threshold"].between(0, 1).all()
    assert (th["val failed"] > 0).all(), th      # each threshold chosen against failed instances, not by default
    assert (quick_paper / "closed_loop.png").stat().st_size > 20_000
    cap = cv2.VideoCapture(str(quick_paper / "closed_loop_episode.mp4"))
    n, ok = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), cap.read()[0]
    cap.release()
    assert ok and n == p.closed_loop.video_frames
    report = (quick_paper / "REPRODUCTION.md").read_text()
    tail = report[report.index("## Closed loop in simulation (notebook 11)"):]
    assert "open loop ties" in tail and "the oracle" in tail and "of the 12 classifier supervisors" in tail


def test_master_notebook_runs_every_section_in_the_quick_profile(quick_paper):
    m = json.loads((quick_paper / "MANIFEST.json").read_text())
    assert m["profile"] == "quick" and list(m["notebooks"]) == list(SECTIONS)
    # every data stage says whether this run generated it or read it back, and how long it took
    assert m["data"]["sim"] in ("generated", "cached") and m["data"]["recordings"] in ("generated", "cached")
    assert set(m["data_seconds"]) == set(m["data"]) and all(v >= 0 for v in m["data_seconds"].values())
    assert m["machine"]["cpus"] >= 1 and "cpu_flags" in m["machine"]
    assert all(v["status"] == "ok" and v["seconds"] > 0 for v in m["notebooks"].values())
    # where the core-seconds went: every section's kernel and workers are counted, none above the cores
    cores = m["machine"]["cpus"]
    assert all(0 < v["cpu_seconds"] <= cores * v["seconds"] * 1.05 + 1 for v in m["notebooks"].values())
    assert sum(v["cpu_seconds"] for v in m["notebooks"].values()) <= m["cpu_seconds"] <= cores * m["total_seconds"] * 1.05
    u = runner.utilisation(m)["sections"]
    assert set(u) == set(SECTIONS) | {"total"} and 0 < u["total"]["busy"] <= cores * 1.05
    for name in SECTIONS + ("00_paper",):
        nb = json.loads((quick_paper / "executed" / f"{name}.ipynb").read_text())
        errors = [o for c in nb["cells"] for o in c.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, name
    report = (quick_paper / "REPRODUCTION.md").read_text()
    assert "The real split here is the surrogate demonstrator" in report
    assert report.splitlines()[2].startswith("> **quick scale: the verdicts below are not evidence.**")
    n_claims, not_run = map(int, re.search(r"Claims: (\d+);.*not run: (\d+);", report).groups())
    assert report.count("\n| ") == n_claims + 1 and n_claims > 40
    # only the pretrained vision rows whose weights are not present here are not run (0 to 4)
    from rugbot.params import load
    from rugbot.vision.frames import resolve
    from rugbot.vision.weights import HUB_REPOS, locate
    v = load("quick").vision
    absent = {k: not locate(resolve(d), HUB_REPOS[k]).is_dir() for k, d in (("siglip", v.siglip_dir), ("smolvlm", v.smolvlm_dir))}
    assert not_run == 3 * absent["siglip"] + absent["smolvlm"]
    assert "| 87.2% (43.6% ArUco" in report and "median clip" in report


@pytest.mark.parametrize("name,rows", [("table3_ablation", 7), ("table4_regimes", 5), ("table4_real_only_models", 5), ("seeds", 4),
                                       ("fig6_per_class", 7), ("domain_gap", 35), ("domain_classifier", 5),
                                       ("domain_durations", 7)])
def test_experiment_tables_are_written(quick_paper, name, rows):
    import pandas as pd
    t = pd.read_csv(quick_paper / f"{name}.csv")
    assert len(t) == rows
    md = (quick_paper / f"{name}.md").read_text()
    assert md.count("\n") == rows + 2


def test_notebook_09_goes_beyond_the_paper(quick_paper):
    import pandas as pd
    seg = pd.read_csv(quick_paper / "segments.csv")
    pooled = seg[seg["Clip"] == "all (pooled)"]
    assert len(pooled) == 5 and {"Edit", "f1@10", "f1@25", "f1@50", "Edit 95% CI"} <= set(seg.columns)
    t2 = pd.read_csv(quick_paper / "table2_models.csv").dropna(subset=["Test macro-F1"])
    assert sorted(pooled["macro-F1"].round(6)) == sorted(t2[t2["Group"] == "Kinematic (Group A)"]["Test macro-F1"].round(6))
    dec = pd.read_csv(quick_paper / "temporal_decoding.csv")
    assert len(dec) == 15 and dec["Latency median (frames)"].notna().any()
    ann = pd.read_csv(quick_paper / "annotators.csv").set_index("Measure")["Value"]
    assert -1 <= float(ann["Cohen's kappa (frames)"]) <= 1
    assert float(ann["boundary offset B − A, frames: mean / median"].split("/")[1]) > 0       # B marks late
    demo = pd.read_csv(quick_paper / "demonstrators.csv")
    assert set(demo["Demonstrator"]) == {"A", "B"}
    report = (quick_paper / "REPRODUCTION.md").read_text()
    assert "## Beyond the paper (notebook 09)" in report and "- Second demonstrator (A → B)" in report
    seeds = pd.read_csv(quick_paper / "seeds_weights.csv")
    assert list(seeds["option"]) == ["last", "best_val", "swa", "ema"]


def test_ablation_table_deltas_are_against_the_regime_baseline(quick_paper):
    import pandas as pd
    t = pd.read_csv(quick_paper / "table3_ablation.csv")
    for tag in ("Mixed", "Real-only"):
        base = t.loc[t["Ablation"] == "Full baseline", f"{tag} F1"].iloc[0]
        rest = t[t["Ablation"] != "Full baseline"]
        assert np.allclose(rest[f"{tag} Δ"], rest[f"{tag} F1"] - base)
    # zeroing columns that are already zero in every real row changes nothing: the same run
    real = t.set_index("Ablation")["Real-only Δ"]
    assert real["No hook orient."] == 0 and real["No arm joints"] == 0


def test_figure6_is_a_real_confusion_matrix(quick_paper):
    from PIL import Image
    im = np.asarray(Image.open(quick_paper / "fig6_confusion.png").convert("RGB"))
    assert im.shape[1] > 1000 and len(np.unique(im.reshape(-1, 3), axis=0)) > 200
    import pandas as pd
    off = pd.read_csv(quick_paper / "fig6_confusions.csv")
    assert len(off) == 42 and off["fraction of true row"].is_monotonic_decreasing


def test_notebook_06_measures_the_domain_gap(quick_paper):
    import pandas as pd
    from PIL import Image
    gap = pd.read_csv(quick_paper / "domain_gap.csv")
    assert list(gap.columns) == ["class", "feature", "sim_mean", "sim_sd", "real_mean", "real_sd"]
    assert set(gap["feature"]) == {"hook_x", "hook_y", "hook_vx", "hook_vy", "hook_engaged"}
    clf = pd.read_csv(quick_paper / "domain_classifier.csv")
    assert list(clf.columns[:4]) == ["features", "auc", "auc_ci_low", "auc_ci_high"]
    assert ((clf["auc_ci_low"] <= clf["auc"]) & (clf["auc"] <= clf["auc_ci_high"])).all()
    im = np.asarray(Image.open(quick_paper / "domain_gap.png").convert("RGB"))
    assert im.shape[1] > 1500 and len(np.unique(im.reshape(-1, 3), axis=0)) > 200
    t4 = pd.read_csv(quick_paper / "table4_regimes.csv")
    shared = t4[t4["Regime"].str.contains("shared features only")]
    assert len(shared) == 2 and shared["Test F1 (paper)"].isna().all()
    assert sorted(shared["Paper, same regime, all 13 features"]) == [0.112, 0.88]


def test_runner_takes_a_relative_or_absolute_profile_path_and_overrides(tmp_out, tmp_path, monkeypatch):
    from rugbot.params import PARAMS_DIR
    monkeypatch.chdir(tmp_path)                               # sections run in notebooks/: the path must be resolved once
    m = runner.run_paper("params/quick.yaml", only="01", progress=False, overrides={"windows.width": 7})
    assert m["notebooks"]["01_taxonomy"]["status"] == "ok" and m["overrides"] == {"windows.width": 7}
    assert m["params_file"] == "params/quick.yaml"            # repository-relative in the record
    nb = json.loads((tmp_out / "executed" / "01_taxonomy.ipynb").read_text())
    injected = "".join("".join(c["source"]) for c in nb["cells"] if "injected-parameters" in c["metadata"].get("tags", []))
    assert 'overrides = {"windows.width": 7}' in injected and 'profile = "params/quick.yaml"' in injected  # no machine path
    m2 = runner.run_paper(str(PARAMS_DIR / "quick.yaml"), only=[1], progress=False)
    assert m2["notebooks"]["01_taxonomy"]["status"] == "ok" and m2["params_hash"] != m["params_hash"]
    with pytest.raises(Exception, match="overrides: windows.widht: unknown key"):
        runner.run_paper("quick", only="01", progress=False, overrides={"windows.widht": 7})


def test_data_stages_are_logged_and_summarised(tmp_path, monkeypatch):
    from rugbot.cache import STAGE_LOG_ENV, data_stage, stage_summary
    log = tmp_path / "stages.jsonl"
    with data_stage("sim"):                       # no log named: only times, writes nothing
        pass
    assert not log.exists()
    monkeypatch.setenv(STAGE_LOG_ENV, str(log))
    with data_stage("sim") as st:
        st["generated"] = True
    with data_stage("sim"):
        pass
    with data_stage("recordings"):
        pass
    with pytest.raises(RuntimeError):             # a stage that fails is not logged as done
        with data_stage("vision embeddings") as st:
            st["generated"] = True
            raise RuntimeError("decoder died")
    log.write_text(log.read_text() + "not json\n{\"stage\": \"sim\"}\n")   # malformed lines are skipped
    status, secs = stage_summary(log)
    assert status == {"sim": "generated", "recordings": "cached", "vision embeddings": "not run"}
    assert set(secs) == set(status) and secs["vision embeddings"] == 0
    assert stage_summary(tmp_path / "missing.jsonl")[0]["sim"] == "not run"


def test_a_quick_run_leaves_no_absolute_path_and_shows_its_progress(quick_paper):
    """MANIFEST.json and every executed notebook are free of this machine's paths; the master's
    output carries a line per section start and end and per finished run (what --log-output shows)."""
    from rugbot.params import REPO_ROOT
    root = str(REPO_ROOT)
    texts = {"MANIFEST.json": (quick_paper / "MANIFEST.json").read_text()}
    texts |= {p.name: p.read_text() for p in (quick_paper / "executed").glob("*.ipynb")}
    absolute = re.compile(rf"(?<![\w.])({re.escape(root)}|{re.escape(str(quick_paper))})")   # ../../tmp/... is fine
    for name, text in texts.items():
        assert not absolute.search(text), (name, absolute.search(text))
    master = json.loads((quick_paper / "executed" / "00_paper.ipynb").read_text())
    out = "".join(o.get("text", "") if isinstance(o.get("text", ""), str) else "".join(o["text"])
                  for c in master["cells"] for o in c.get("outputs", []) if o.get("output_type") == "stream")
    for s in SECTIONS:
        assert f"{s} started" in out and re.search(rf"{s} done in \d+ s", out), s
    assert re.search(r"run \d+/\d+ done: \w+/\w+/\w+/seed\d+: test macro-F1 0\.\d{3}", out)
    assert "before this run:" in out and "after this run: " in out and "current" in out.split("after this run:")[1]
    assert "without encryption" not in out and "Warning" not in out, "the master's output holds a warning"
    # each worker's epoch line once, with the runner's timestamp: never also raw, through the kernels' captured stdout
    epoch_lines = [ln for ln in out.splitlines() if re.search(r"seed\d+: \d+/\d+ batch", ln)]
    assert epoch_lines and all(re.match(r"\[\d\d:\d\d:\d\d\] ", ln) for ln in epoch_lines), epoch_lines[:3]
    # saved section outputs hold finished lines, never a bar frozen at 0 %
    for name in SECTIONS:
        nb = json.loads((quick_paper / "executed" / f"{name}.ipynb").read_text())
        text = "".join("".join(o.get("text", [])) for c in nb["cells"] for o in c.get("outputs", []))
        assert " 0%|" not in text, name


def test_status_names_the_files_changed_since_the_outputs_were_made(tmp_path):
    import subprocess
    from rugbot.params import REPO_ROOT
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", "--depth", "1", f"file://{REPO_ROOT}", str(clone)], check=True)
    out = clone / "figures"
    out.mkdir(exist_ok=True)
    files = runner.code_files(clone)
    assert "rugbot/train.py" in files and "params/paper.yaml" in files and "notebooks/04_model_comparison.ipynb" in files
    assert not any("executed" in f for f in files)
    manifest = {"git_commit": "abc", "finished": "now", "total_seconds": 1.0, "code_files": files,
                "code_hash": runner.code_hash(files)}
    (out / "MANIFEST.json").write_text(json.dumps(manifest))
    current, msg = runner.status(out, root=clone)
    assert current is True and "current" in msg
    (clone / "rugbot" / "taxonomy.py").write_text((clone / "rugbot" / "taxonomy.py").read_text() + "\n# touched\n")
    (clone / "params" / "mine.yaml").write_text("profile: mine\n")
    current, msg = runner.status(out, root=clone)
    assert current is False and "2 file(s) changed" in msg and "rugbot/taxonomy.py" in msg and "params/mine.yaml" in msg
    # a manifest that names its params file: only that file and its bases count among the params
    quick = clone / "out" / "quick"
    quick.mkdir(parents=True)
    for where, params_file in ((out, "params/paper.yaml"), (quick, "params/quick.yaml")):
        (where / "MANIFEST.json").write_text(json.dumps({**manifest, "params_file": params_file, "code_files": runner.code_files(clone)}))
    (clone / "params" / "quick.yaml").write_text((clone / "params" / "quick.yaml").read_text() + "\n# touched\n")
    assert runner.status(out, root=clone)[0] is True                        # the paper run never read quick.yaml
    current, msg = runner.status(quick, root=clone)
    assert current is False and "1 file(s) changed" in msg and "params/quick.yaml" in msg
    (clone / "params" / "paper.yaml").write_text((clone / "params" / "paper.yaml").read_text() + "\n# touched\n")
    current, msg = runner.status(quick, root=clone)                         # quick.yaml's base
    assert current is False and "2 file(s) changed" in msg and "params/paper.yaml" in msg
    current, msg = runner.status(out, root=clone)
    assert current is False and "1 file(s) changed" in msg and "params/paper.yaml" in msg
    # a base file that is gone since: which files the run read is not known, so every one counts
    (clone / "params" / "b.yaml").write_text("base: paper\n")
    (clone / "params" / "mine.yaml").write_text("base: b.yaml\nprofile: mine\n")
    mine = clone / "out" / "mine"
    mine.mkdir()
    (mine / "MANIFEST.json").write_text(json.dumps({**manifest, "params_file": "params/mine.yaml", "code_files": runner.code_files(clone)}))
    (clone / "params" / "quick.yaml").write_text((clone / "params" / "quick.yaml").read_text() + "# again\n")
    assert runner.status(mine, root=clone)[0] is True                       # mine.yaml, b.yaml, paper.yaml
    (clone / "params" / "b.yaml").unlink()
    current, msg = runner.status(mine, root=clone)
    assert current is False and "2 file(s) changed" in msg and "params/b.yaml" in msg and "params/quick.yaml" in msg
    del manifest["total_seconds"]
    (out / "MANIFEST.json").write_text(json.dumps(manifest))
    assert runner.status(out, root=clone)[0] is False and "incomplete" in runner.status(out, root=clone)[1]
    (out / "MANIFEST.json").write_text("{not json")
    assert runner.status(out, root=clone)[0] is None
    from rugbot import cli
    assert cli.main(["status", str(tmp_path / "nowhere")]) == 1


def test_progress_lines_in_a_paper_run(tmp_path, monkeypatch, capsys):
    from rugbot import progress
    log = tmp_path / "progress.log"
    assert not progress.headless()
    got = []
    tail = progress.Tail(log, got.append, interval_s=0.05)
    log.touch()
    tail.start()
    monkeypatch.setenv(progress.PROGRESS_ENV, str(log))
    b = progress.bar(total=4, desc="demo", unit="step", quiet_below_s=0)
    assert isinstance(b, progress.LineBar)
    for _ in range(4):
        b.update()
    b.set_postfix(epoch="1/1", loss="0.1")
    b.close()                                           # the postfix line said it all: no repeat
    b.close()
    for x in progress.bar(range(3), desc="iter", quiet_below_s=0):
        pass
    for x in progress.bar(range(3), desc="instant"):    # done in no time (a cache read): no line
        pass
    tail.stop()
    assert got == [line for line in log.read_text().splitlines()]
    assert got[0].startswith("demo: 4/4 step (100%)") and "epoch=1/1 loss=0.1" in got[0]
    assert len(got) == 2 and got[1].startswith("iter: done, 3/3")
    # outside a kernel (a pool worker) a paper run's line goes to the log only: the runner's echo is its one copy
    assert capsys.readouterr().out == ""
    monkeypatch.setattr(progress, "in_kernel", lambda: True)
    progress.note("in a kernel")
    assert capsys.readouterr().out == "in a kernel\n"     # a section kernel prints too (its notebook keeps it)
    monkeypatch.delenv(progress.PROGRESS_ENV)
    progress.note("no paper run")
    assert capsys.readouterr().out == "no paper run\n" and "no paper run" not in log.read_text()
    assert progress.bar(range(2), disable=True).disable  # disabled: a silent tqdm


def test_cache_and_output_folders_follow_one_rule_and_refuse_a_file(tmp_path, monkeypatch):
    from rugbot.cache import PlaceError, cache_dir, out_dir
    from rugbot.params import REPO_ROOT
    monkeypatch.chdir(tmp_path)                       # relative paths: from the repository, not the cwd
    rel_cache = f"out/test-rel-cache-{tmp_path.name}"
    monkeypatch.setenv("RUGBOT_CACHE", rel_cache)
    monkeypatch.setenv("RUGBOT_OUT", rel_cache + "-out")
    try:
        assert cache_dir("runs") == REPO_ROOT / rel_cache / "runs" and out_dir("quick") == REPO_ROOT / (rel_cache + "-out")
    finally:
        import shutil
        shutil.rmtree(REPO_ROOT / rel_cache, ignore_errors=True)
        shutil.rmtree(REPO_ROOT / (rel_cache + "-out"), ignore_errors=True)
    f = tmp_path / "a-file"
    f.write_text("x")
    monkeypatch.setenv("RUGBOT_CACHE", str(f))
    with pytest.raises(PlaceError, match=r"^cache \(RUGBOT_CACHE\): .*a-file exists and is not a folder$"):
        cache_dir("runs")
    monkeypatch.setenv("RUGBOT_OUT", str(f))
    with pytest.raises(PlaceError, match=r"^output folder \(RUGBOT_OUT\): .*a-file exists and is not a folder$"):
        out_dir("quick")


def test_git_commit_is_dirty_only_when_the_code_differs(tmp_path):
    """The run's own outputs (papermill writes the master's executed notebook before its first cell)
    do not make the recorded commit dirty; an edited module, source notebook or params file does."""
    import subprocess
    from rugbot.params import REPO_ROOT
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", "--depth", "1", f"file://{REPO_ROOT}", str(clone)], check=True)
    sha = runner.git_commit(clone)
    assert len(sha) == 40 and not sha.endswith("-dirty")
    executed = clone / "notebooks" / "executed" / "00_paper.ipynb"
    executed.parent.mkdir(parents=True, exist_ok=True)
    executed.write_text("{}")
    (clone / "README.md").write_text("edited\n")
    assert runner.git_commit(clone) == sha
    for f in ("rugbot/sim/__init__.py", "notebooks/04_model_comparison.ipynb", "params/quick.yaml"):
        p = clone / f
        old = p.read_bytes()
        p.write_bytes(old + b"\n")
        assert runner.git_commit(clone) == sha + "-dirty", f
        p.write_bytes(old)


def test_utilisation_counts_idle_core_seconds_and_skips_records_without_cpu(tmp_path):
    m = {"machine": {"cpus": 2}, "total_seconds": 100.0, "cpu_seconds": 150.0,
         "notebooks": {"02_tracking": {"seconds": 40.0, "cpu_seconds": 78.0, "status": "ok"},
                       "05_ablation": {"seconds": 10.0, "cpu_seconds": 9.5, "status": "ok"},
                       "01_taxonomy": {"seconds": 2.0, "status": "ok"}}}      # an older record: no cpu_seconds
    u = runner.utilisation(m)
    assert u["cores"] == 2 and set(u["sections"]) == {"02_tracking", "05_ablation", "total"}
    assert u["sections"]["05_ablation"] == {"seconds": 10.0, "cpu_seconds": 9.5, "idle_core_seconds": 10.5, "busy": 0.95}
    assert u["sections"]["total"]["idle_core_seconds"] == 50.0 and u["sections"]["total"]["busy"] == 1.5
    # a manifest written before CPU seconds were recorded (the committed run's) has none to show
    assert runner.utilisation({"machine": {"cpus": 2}, "total_seconds": 5.0, "notebooks": {"01": {"seconds": 5.0}}}) == \
        {"cores": 2, "sections": {}}


def test_a_section_kernels_workers_are_counted_in_its_cpu_seconds(tmp_out, tmp_path):
    """papermill reaps the section's kernel, the kernel the package's fork server (rugbot.workers,
    when the kernel is asked to shut down) and the server the workers it forked, before the next
    section starts, so RUSAGE_CHILDREN's delta around one execution is that section's CPU time. (The
    lightest kind of server: what is reaped does not depend on what the server preloaded.)"""
    import nbformat as nbf
    d = tmp_path / "nbs"
    d.mkdir()
    (d / "burnmod.py").write_text("import time\n\ndef burn(s):\n    t = time.process_time()\n"
                                  "    while time.process_time() - t < s:\n        pass\n    return s\n")
    nb = nbf.v4.new_notebook()
    p = nbf.v4.new_code_cell('profile = "quick"')
    p.metadata["tags"] = ["parameters"]
    burn = ("from concurrent.futures import ProcessPoolExecutor\nfrom burnmod import burn\nfrom rugbot.workers import pool_options\n"
            "with ProcessPoolExecutor(2, **pool_options(kind=\"clips\")) as ex:\n    print(sum(ex.map(burn, [1.5, 1.5])))")
    nb.cells = [p, nbf.v4.new_code_cell(burn)]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbf.write(nb, d / "01_burn.ipynb")
    m = runner.run_paper("quick", progress=False, notebooks_dir=d)
    rec = m["notebooks"]["01_burn"]
    assert rec["cpu_seconds"] >= 3.0 and m["cpu_seconds"] >= rec["cpu_seconds"]


def test_section_setup_and_figure_helper(tmp_out, capsys):
    """report.section does a section notebook's setup and prints its one line; report.show writes
    exactly what report.savefig writes, shows it and closes the figure."""
    import matplotlib
    import matplotlib.pyplot as plt
    import pandas as pd

    from rugbot import report
    from rugbot.cache import out_dir, rel
    sec = report.section("quick", {"windows.width": 7})
    assert matplotlib.get_backend().lower() == "agg" and pd.get_option("display.precision") == 3
    assert sec.p.windows.width == 7 and sec.out == out_dir(sec.p) and sec._frame_table is None   # loaded on first use only
    assert capsys.readouterr().out == f"profile quick: output {rel(sec.out)}/\n"
    report.section("quick", what=lambda s: f"W = {s.p.windows.width} frames")
    assert capsys.readouterr().out.startswith("profile quick: W = 11 frames; output ")
    report.section("quick", what=None).say("later")
    assert capsys.readouterr().out.startswith("profile quick: later; output ")
    sec.out.mkdir(parents=True, exist_ok=True)
    plt.close("all")
    figs = {}
    for name in ("saved", "shown"):
        figs[name], ax = plt.subplots()
        ax.plot([0, 1], [1, 0])
    report.savefig(figs["saved"], "saved", sec.out)
    report.show(figs["shown"], "shown", sec.out)
    assert plt.get_fignums() == [figs["saved"].number]          # shown and closed; savefig leaves it open
    assert (sec.out / "saved.png").read_bytes() == (sec.out / "shown.png").read_bytes()
    assert (sec.out / "shown.pdf").stat().st_size > 500
    plt.close("all")
    fig = plt.figure()
    report.show(fig)                                   # no name: shown only, nothing written
    assert fig.number not in plt.get_fignums() and not (sec.out / "None.png").exists()


# ------------------------------------------------------------------------------------------
# Errors a notebook user can read; a master that refuses to do nothing (issue 35)
# ------------------------------------------------------------------------------------------
def _execute(nb, out_nb, **parameters):
    """Execute ``nb`` with papermill; returns (the executed notebook, the error papermill raised or None)."""
    import nbformat
    import papermill as pm
    err = None
    try:
        pm.execute_notebook(str(nb), str(out_nb), parameters=parameters, kernel_name="python3", progress_bar=False,
                            cwd=str(runner.NOTEBOOKS_DIR))
    except pm.PapermillExecutionError as e:
        err = e
    return nbformat.read(out_nb, as_version=4), err


def _error_outputs(nb):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []) if o.output_type == "error"]


def _snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_master_whose_only_selects_no_section_refuses_and_writes_nothing(tmp_out, tmp_path):
    """``-p only 99`` (no notebook 99): the master stops with one line naming the sections there are,
    and the output folder of an earlier run is left byte for byte as it was."""
    tmp_out.mkdir(parents=True)
    (tmp_out / "MANIFEST.json").write_text('{"profile": "quick", "notebooks": {"01_taxonomy": {"status": "ok"}}}\n')
    (tmp_out / "REPRODUCTION.md").write_text("# Reproduction report\n\nan earlier run's\n")
    (tmp_out / "table1_features.csv").write_text("a,b\n1,2\n")
    before = _snapshot(tmp_out)
    nb, err = _execute(runner.NOTEBOOKS_DIR / "00_paper.ipynb", tmp_path / "master.ipynb", profile="quick", only="99")
    assert err is not None and err.ename == "ParamsError"
    (shown,) = _error_outputs(nb)
    assert len(shown.traceback) == 1 and "only: no section 99 (sections: 01_taxonomy" in shown.traceback[0]
    assert _snapshot(tmp_out) == before
    with pytest.raises(params.ParamsError, match="only: no section 99"):
        runner.run_paper("quick", only=[1, 99], progress=False)         # one typo among good numbers: refused too
    assert _snapshot(tmp_out) == before


def test_a_params_error_in_a_notebook_is_one_line_and_a_bug_keeps_its_traceback(tmp_out, tmp_path, monkeypatch):
    nb, err = _execute(runner.NOTEBOOKS_DIR / "01_taxonomy.ipynb", tmp_path / "01.ipynb", profile="quick",
                       overrides={"train.epochz": 3})
    (shown,) = _error_outputs(nb)
    assert err.ename == "ParamsError" and shown.traceback == [
        "ParamsError: overrides: train.epochz: unknown key (allowed: " + ", ".join(params.TrainParams.model_fields) + ")"]
    import nbformat as nbf
    bug = nbf.v4.new_notebook()
    p = nbf.v4.new_code_cell('profile = "quick"')
    p.metadata["tags"] = ["parameters"]
    bug.cells = [p, nbf.v4.new_code_cell("def ratio(a, b):\n    return a / b\n\nratio(1, 0)")]
    bug.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbf.write(bug, tmp_path / "bug.ipynb")
    nb, err = _execute(tmp_path / "bug.ipynb", tmp_path / "bug-out.ipynb")
    (shown,) = _error_outputs(nb)
    assert err.ename == "ZeroDivisionError" and len(shown.traceback) > 3 and "ratio" in "".join(shown.traceback)
    monkeypatch.setenv("RUGBOT_TRACEBACK", "1")                 # the project's errors' full traceback, on request
    nb, _ = _execute(runner.NOTEBOOKS_DIR / "01_taxonomy.ipynb", tmp_path / "01-full.ipynb", profile="quick",
                     overrides={"train.epochz": 3})
    (shown,) = _error_outputs(nb)
    assert len(shown.traceback) > 3 and "rugbot/params/" in "".join(shown.traceback)   # the package's own frames


def test_only_a_complete_run_replaces_a_complete_runs_record(tmp_out, tmp_path):
    """A run of some sections, or a failed one, keeps its record beside a complete run's, which it
    leaves as it was."""
    import nbformat as nbf
    d = tmp_path / "nbs"
    d.mkdir()
    for name, src in (("01_ok.ipynb", "x = 1"), ("02_ok.ipynb", "y = 2")):
        nb = nbf.v4.new_notebook()
        p = nbf.v4.new_code_cell('profile = "quick"')
        p.metadata["tags"] = ["parameters"]
        nb.cells = [p, nbf.v4.new_code_cell(src)]
        nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
        nbf.write(nb, d / name)
    full = runner.run_paper("quick", progress=False, notebooks_dir=d)
    record = (tmp_out / "MANIFEST.json").read_bytes()
    assert runner.complete_record(tmp_out / "MANIFEST.json") and full["only"] is None
    some = runner.run_paper("quick", only="02", progress=False, notebooks_dir=d)
    assert (tmp_out / "MANIFEST.json").read_bytes() == record
    assert json.loads((tmp_out / runner.PARTIAL).read_text())["notebooks"].keys() == {"02_ok"} == some["notebooks"].keys()
    nbf.write(nbf.v4.new_notebook(cells=[nbf.v4.new_code_cell("1 / 0")], metadata=nb.metadata), d / "03_broken.ipynb")
    with pytest.raises(runner.SectionFailed, match="03_broken"):
        runner.run_paper("quick", progress=False, notebooks_dir=d)
    assert (tmp_out / "MANIFEST.json").read_bytes() == record
    assert "03_broken" in json.loads((tmp_out / runner.PARTIAL).read_text())["failed"]
    (d / "03_broken.ipynb").unlink()
    runner.run_paper("quick", progress=False, notebooks_dir=d)          # complete again: it is the record now
    assert (tmp_out / "MANIFEST.json").read_bytes() != record and not (tmp_out / runner.PARTIAL).exists()
