"""Source notebooks: valid, without outputs, with a papermill `parameters` cell; the runner runs them."""
import json
import re

import numpy as np
import pytest

from rugbot import runner

SOURCES = sorted(runner.NOTEBOOKS_DIR.glob("*.ipynb"))


@pytest.mark.parametrize("nb", SOURCES, ids=lambda p: p.name)
def test_source_notebook_is_clean(nb):
    data = json.loads(nb.read_text())
    code = [c for c in data["cells"] if c["cell_type"] == "code"]
    assert not any(c.get("outputs") or c.get("execution_count") for c in code), f"{nb.name} carries outputs"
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
            "07_seeds", "08_confusion_matrix")


def test_master_notebook_runs_every_section_in_the_quick_profile(quick_paper):
    m = json.loads((quick_paper / "MANIFEST.json").read_text())
    assert m["profile"] == "quick" and list(m["notebooks"]) == list(SECTIONS)
    # every data stage says whether this run generated it or read it back, and how long it took
    assert m["data"]["sim"] in ("generated", "cached") and m["data"]["recordings"] in ("generated", "cached")
    assert set(m["data_seconds"]) == set(m["data"]) and all(v >= 0 for v in m["data_seconds"].values())
    assert m["machine"]["cpus"] >= 1 and "cpu_flags" in m["machine"]
    assert all(v["status"] == "ok" and v["seconds"] > 0 for v in m["notebooks"].values())
    for name in SECTIONS + ("00_paper",):
        nb = json.loads((quick_paper / "executed" / f"{name}.ipynb").read_text())
        errors = [o for c in nb["cells"] for o in c.get("outputs", []) if o.get("output_type") == "error"]
        assert not errors, name
    report = (quick_paper / "REPRODUCTION.md").read_text()
    assert "The real split here is the surrogate demonstrator" in report
    n_claims, not_run = map(int, re.search(r"Claims: (\d+);.*not run: (\d+);", report).groups())
    assert report.count("\n| ") == n_claims + 1 and n_claims > 40
    # without local weights only the four pretrained vision rows are not run
    assert not_run == 4 and "| 87.2% (43.6% ArUco" in report and "median clip" in report


@pytest.mark.parametrize("name,rows", [("table3_ablation", 7), ("table4_regimes", 5), ("table4_real_only_models", 5), ("seeds", 4),
                                       ("fig6_per_class", 7), ("domain_gap", 35), ("domain_classifier", 5),
                                       ("domain_durations", 7)])
def test_experiment_tables_are_written(quick_paper, name, rows):
    import pandas as pd
    t = pd.read_csv(quick_paper / f"{name}.csv")
    assert len(t) == rows
    md = (quick_paper / f"{name}.md").read_text()
    assert md.count("\n") == rows + 2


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
