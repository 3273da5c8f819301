"""The report's index.html: every figure with its caption, source and the CSV behind it."""

from __future__ import annotations

import json
from html import escape
from pathlib import Path

from trainer.report.artifacts import Artifact

__all__ = ["write_index"]

STYLE = """
body { font-family: sans-serif; max-width: 1200px; margin: 1em auto; padding: 0 1em; }
figure { margin: 1.5em 0; border-top: 1px solid #ccc; padding-top: 0.8em; }
img { max-width: 100%; }
figcaption { color: #333; }
.source { color: #666; font-size: 0.85em; }
"""


def write_index(out: Path, artifacts: list[Artifact], command: list[str],
                notes: list[str]) -> Path:
    sections: dict[str, list[Artifact]] = {}
    for artifact in artifacts:
        sections.setdefault(artifact.section, []).append(artifact)
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        "<title>TunnRL-CC training report</title>",
        f"<style>{STYLE}</style></head><body>",
        "<h1>TunnRL-CC training report</h1>",
        f"<p>Made by <code>{escape(' '.join(command))}</code>. Each figure's numbers are in "
        "the CSV linked below it.</p>",
    ]
    if notes:
        parts.append("<ul>" + "".join(f"<li>{escape(n)}</li>" for n in notes) + "</ul>")
    parts.append("<ul>" + "".join(
        f'<li><a href="#s{k}">{escape(name)}</a> ({len(items)})</li>'
        for k, (name, items) in enumerate(sections.items())) + "</ul>")
    for k, (name, items) in enumerate(sections.items()):
        parts.append(f'<h2 id="s{k}">{escape(name)}</h2>')
        for artifact in items:
            parts.append(
                "<figure>"
                f'<img src="{escape(artifact.png)}" alt="{escape(artifact.title)}">'
                f"<figcaption><strong>{escape(artifact.title)}.</strong> "
                f"{escape(artifact.caption)} "
                f'Data: <a href="{escape(artifact.csv)}">{escape(artifact.csv)}</a>.'
                f'<div class="source">From {escape(artifact.source)}</div></figcaption>'
                "</figure>"
            )
    parts.append("</body></html>")
    path = out / "index.html"
    path.write_text("\n".join(parts) + "\n", encoding="utf-8")
    (out / "report.json").write_text(
        json.dumps({"command": command, "notes": notes,
                    "figures": [a.as_dict() for a in artifacts]}, indent=1) + "\n",
        encoding="utf-8")
    return path
