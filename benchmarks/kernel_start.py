"""What a section's kernel spends before its first line of work: a fresh Jupyter kernel started by
papermill, as ``rugbot.runner`` starts one per section, running only that section's import lines,
against a bare kernel running ``pass``.

    .venv/bin/python benchmarks/kernel_start.py [--repeat 3] [--only 07 08]

For each section notebook (``rugbot.runner.section_notebooks``: ``01_*`` to ``12_*``) the
lines of its code cells that start with ``import`` or ``from`` are put in a one-cell notebook,
and that notebook is executed through papermill ``--repeat`` times. The kernel's CPU seconds are
this process's ``RUSAGE_CHILDREN`` delta around each execution (papermill reaps the kernel), the
same reading ``rugbot.runner`` records as a section's ``cpu_seconds``. It is a lower bound of
what each kernel spends on imports: modules a section imports inside a function it calls (torch
when notebook 08 builds a model, scipy's interpolation when the frame table is read) are not
counted. A kernel that inherited these modules already imported (a warm process forked once per
section) would not pay them; this benchmark measures what there is to gain, not a way of gaining
it.

The last line is ``RESULT kernel_start <sum over the sections of the median kernel CPU> cpu_s
bare_cpu_s=<median of a bare kernel> sections=<n> imports_cpu_s=<the sum less n bare kernels>
vs_bare=<the sum over n bare kernels>x``.
"""
import argparse
import ast
import json
import re
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def import_lines(notebook: Path) -> list[str]:
    """The top-level import statements of a notebook's code cells, in order, each whole (one in
    parentheses over several lines too). A cell Python cannot parse (an IPython magic) gives its
    lines that start with ``import`` or ``from``."""
    nb = json.loads(notebook.read_text())
    out = []
    for c in nb["cells"]:
        if c["cell_type"] != "code":
            continue
        src = "".join(c["source"])
        try:
            body = ast.parse(src).body
        except SyntaxError:
            out += [line for line in src.splitlines() if re.match(r"(import|from)\s", line)]
            continue
        out += [ast.get_source_segment(src, n) for n in body if isinstance(n, (ast.Import, ast.ImportFrom))]
    return out


def kernel_cpu(source: str, folder: Path, repeat: int) -> list[tuple[float, float]]:
    """(wall, kernel CPU seconds) of ``repeat`` papermill executions of a one-cell notebook."""
    import nbformat
    import papermill as pm

    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell(source)]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    src, dst = folder / "cell.ipynb", folder / "cell.out.ipynb"
    nbformat.write(nb, src)
    out = []
    for _ in range(repeat):
        t, c = time.perf_counter(), _children_cpu()
        pm.execute_notebook(str(src), str(dst), kernel_name="python3", cwd=str(ROOT / "notebooks"),
                            progress_bar=False, log_output=False)
        out.append((time.perf_counter() - t, _children_cpu() - c))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--only", nargs="*", default=None, help="section numbers, e.g. 07 08 (default: every section)")
    a = ap.parse_args()
    from rugbot.gl import headless
    from rugbot.runner import section_notebooks
    headless()                                   # as the runner's kernels render
    sections = section_notebooks()
    if a.only:
        sections = [s for s in sections if s.name[:2] in a.only]
        if not sections:
            ap.error(f"--only {' '.join(a.only)}: no such section (two digits, e.g. 07)")
    with tempfile.TemporaryDirectory(prefix="kernel-start-") as d:
        d = Path(d)
        bare = kernel_cpu("pass", d, a.repeat)
        bare_cpu = statistics.median(c for _, c in bare)
        print(f"{'bare kernel':<24} wall {statistics.median(w for w, _ in bare):5.2f} s  kernel CPU {bare_cpu:5.2f} s "
              f"(runs: {', '.join(f'{c:.2f}' for _, c in bare)})")
        total = 0.0
        for nb in sections:
            runs = kernel_cpu("\n".join(import_lines(nb)) or "pass", d, a.repeat)
            cpu = statistics.median(c for _, c in runs)
            total += cpu
            print(f"{nb.stem:<24} wall {statistics.median(w for w, _ in runs):5.2f} s  kernel CPU {cpu:5.2f} s "
                  f"(runs: {', '.join(f'{c:.2f}' for _, c in runs)})")
    n = len(sections)
    print(f"RESULT kernel_start {total:.1f} cpu_s bare_cpu_s={bare_cpu:.2f} sections={n} "
          f"imports_cpu_s={total - n * bare_cpu:.1f} vs_bare={total / (n * bare_cpu) if bare_cpu else float('nan'):.1f}x")


if __name__ == "__main__":
    main()
