"""One figure of the report: its PNG, the CSV of the numbers behind it, and its caption."""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

__all__ = ["Artifact", "safe_name", "save"]

DPI = 100


@dataclass
class Artifact:
    section: str
    """Heading on the index page (the paper's figure it stands for)."""
    png: str
    """File name in the output folder."""
    csv: str
    title: str
    caption: str
    source: str
    """What it was made from (run folder, study, model and seeds)."""

    def as_dict(self) -> dict[str, str]:
        return asdict(self)


def safe_name(text: str) -> str:
    """A file-name stem from a run, study or algorithm name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("._") or "unnamed"


def save(
    fig: plt.Figure, table: pd.DataFrame, out: Path, stem: str, *, section: str, title: str,
    caption: str, source: str,
) -> Artifact:
    png, csv = f"{stem}.png", f"{stem}.csv"
    # "tight" keeps rotated tick labels (parallel coordinates) inside the picture.
    fig.savefig(out / png, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    table.to_csv(out / csv, index=False)
    return Artifact(section, png, csv, title, caption, source)
