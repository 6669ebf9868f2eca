"""Source notebooks: valid, without outputs, with a papermill `parameters` cell; the runner runs them."""
import json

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
