"""Writing tables and figures: every table as .csv and .md, every figure as .png (and .pdf)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.cache import atomic_path, write_text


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
