"""Writing tables and figures: every table as .csv and .md, every figure as .png (and .pdf); and the
two helpers every section notebook uses, :func:`section` (its setup) and :func:`show` (a figure)."""
from __future__ import annotations

import io
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.cache import atomic_path, rel, write_text
from rugbot.params import Params


def _cell(v) -> str:
    if v is None or v is pd.NA or (isinstance(v, float) and np.isnan(v)):
        return ""
    if isinstance(v, (float, np.floating)):
        return f"{v:.3f}"
    return str(v).replace("|", "\\|").replace("\n", " ")


def to_markdown(df: pd.DataFrame) -> str:
    """A GitHub-flavoured Markdown table (floats to 3 decimals), no extra dependency."""
    cols = [str(c) for c in df.columns]
    right = [pd.api.types.is_numeric_dtype(df[c]) for c in df.columns]
    lines = ["| " + " | ".join(cols) + " |",
             "|" + "|".join("---:" if r else "---" for r in right) + "|"]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(_cell(v) for v in row) + " |")
    return "\n".join(lines) + "\n"


def write_table(df: pd.DataFrame, name: str, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``<out_dir>/<name>.csv`` and ``.md`` atomically; return both paths."""
    out_dir = Path(out_dir)
    csv, md = out_dir / f"{name}.csv", out_dir / f"{name}.md"
    with atomic_path(csv) as tmp:
        df.to_csv(tmp, index=False)
    write_text(md, to_markdown(df))
    return csv, md


def savefig(fig, name: str, out_dir: str | Path, pdf: bool = True, dpi: int = 150) -> Path:
    """Save a matplotlib figure as ``<name>.png`` (and ``.pdf``) atomically; return the PNG path."""
    out_dir = Path(out_dir)
    png = out_dir / f"{name}.png"
    with atomic_path(png) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, bbox_inches="tight")
    if pdf:
        with atomic_path(out_dir / f"{name}.pdf") as tmp:
            fig.savefig(tmp, format="pdf", bbox_inches="tight")
    return png


def show(fig, name: str | None = None, out: str | Path | None = None, dpi: int = 150) -> None:
    """Save ``fig`` as ``<out>/<name>.png`` and ``.pdf`` (:func:`savefig`), show the saved PNG in the
    notebook, and close the figure. Without a ``name`` it is shown only, not written."""
    import matplotlib.pyplot as plt
    from IPython.display import Image, display

    try:
        if name is None:
            buf = io.BytesIO()
            fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
            display(Image(data=buf.getvalue()))
        else:
            display(Image(filename=savefig(fig, name, out, dpi=dpi)))
    finally:
        plt.close(fig)


@dataclass
class Section:
    """What a section notebook starts from: its validated params ``p``, its output folder ``out``,
    and the frame table (sim + real, :func:`rugbot.data.frame_table`), loaded on first use."""
    p: Params
    out: Path
    _frame_table: pd.DataFrame | None = field(default=None, repr=False)

    @property
    def frame_table(self) -> pd.DataFrame:
        if self._frame_table is None:
            from rugbot import data

            self._frame_table = data.frame_table(self.p)
        return self._frame_table

    def say(self, what: str = "") -> None:
        """Print the section's line: ``profile quick: <what>; output out/quick/``."""
        print(f"profile {self.p.profile}: " + (f"{what}; " if what else "") + f"output {rel(self.out)}/")


def section(profile, overrides: dict | None = None, frame_table: bool = False,
            what: str | Callable[[Section], str] | None = "") -> Section:
    """The setup of a section notebook: figures drawn off-screen (matplotlib's Agg; :func:`show`
    puts them in the notebook), pandas showing 3 decimals as the .md tables do, the params of
    ``profile`` with ``overrides`` (validated like a params file), and the output folder
    (:func:`rugbot.cache.out_dir`). ``frame_table=True`` loads the frame table now (otherwise on
    first use). Prints one line: the profile, ``what`` (a string, or a function of the section;
    by default the frame table's size when it is loaded) and the output folder; ``what=None``
    prints nothing (call :meth:`Section.say` later)."""
    import matplotlib

    from rugbot import params
    from rugbot.cache import out_dir

    matplotlib.use("Agg")
    pd.set_option("display.precision", 3)
    p = params.load(profile, overrides=overrides)
    s = Section(p, out_dir(p))
    if frame_table:
        n = len(s.frame_table)                          # loaded now
        what = f"{n:,} frames" if what == "" else what
    if what is not None:
        s.say(what(s) if callable(what) else what)
    return s
