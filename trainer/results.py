"""``python -m trainer results``: the held-out comparison of the shipped models, one table per
site, regenerated in one run.

Every model and every rule tuned for its site on the same held-out seeds, each model paired
against its site's best rule (the rules its manifest carries, else the repo's, chosen on
training seeds), with a site engineer's figures per km of advance (entries, cutters changed and,
where the site gives minutes, downtime). The default site's table also quotes the paper's own
Table 3 (those numbers come from the paper, on its own code and site).

``from_manifests``: the evaluation each manifest stores (written by ``trainer train`` or
``trainer evaluate --write-manifest`` on the same seeds, with the same deterministic code)
instead of playing the episodes again.
"""

from __future__ import annotations

from pathlib import Path

from tbmsim.checkpoint import Checkpoint, HeldOutEvaluation, PolicyRow
from tbmsim.config import SiteConfig
from tbmsim.evaluation import per_km_figures
from trainer.evaluate import PAPER_TABLE_3, evaluate_checkpoint

# Table 3 of the paper (replaced / moved / broken cutters per stroke where it gives them).
PAPER_ROWS: dict[str, tuple[float, float | None, float | None, float | None]] = {
    "TD3": (PAPER_TABLE_3["TD3"], 0.028, 1.66, 1.348),
    "DDPG": (PAPER_TABLE_3["DDPG"], 0.002, 2.13, 1.346),
    "A2C": (PAPER_TABLE_3["A2C"], 29.8, 11.2, 0.0),
    "PPO": (PAPER_TABLE_3["PPO"], 35.04, 1.23, 0.775),
    "SAC": (PAPER_TABLE_3["SAC"], 0.862, 34.3, 0.14),
}
HEAD = (
    "| policy | mean reward | std | min | replaced / stroke | moved / stroke | broken / stroke "
    "| entries / episode | entries / km | cutters changed / km | downtime h / km "
    "| vs best rule, per episode (95% CI) |"
)
COLUMNS = 12


class ResultsError(ValueError):
    """A model that cannot be tabled (from_manifests and no stored evaluation)."""


def _cell(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def site_title(site: SiteConfig) -> str:
    default = site == SiteConfig()
    name = (
        "the default site (the paper's machine)"
        if default
        else f"a {site.cutterhead_diameter:g} m cutterhead"
    )
    minutes = (
        f", {site.entry_minutes:g} min per entry and {site.cutter_change_minutes:g} min per "
        "cutter changed"
        if site.entry_minutes is not None and site.cutter_change_minutes is not None
        else ""
    )
    return (
        f"## {name[0].upper()}{name[1:]}: {site.n_cutters} cutters, {site.cutter_life:,.0f} m "
        f"cutter life, {site.stroke_length:g} m strokes{minutes}"
    )


def _row(r: PolicyRow, site: SiteConfig, strokes: int, paired: str, marker: str = "") -> str:
    km = per_km_figures(r.entries, r.replaced_per_stroke + r.moved_per_stroke, strokes, site)
    return (
        f"| {r.policy}{marker} | {r.mean_reward:.2f} | {r.std_reward:.2f} "
        f"| {r.min_reward:.1f} | {r.replaced_per_stroke:.3f} "
        f"| {r.moved_per_stroke:.3f} | {r.broken_per_stroke:.3f} "
        f"| {r.entries:.1f} | {km['entries_per_km']:.2f} | {km['cutters_changed_per_km']:.1f} "
        f"| {_cell(km['downtime_hours_per_km'], '.1f')} | {paired} |"
    )


def _model_notes(checkpoint: Checkpoint) -> list[str]:
    """How the model was made and how well its critic knows its own plans."""
    manifest = checkpoint.manifest
    notes = []
    if manifest.stage_seconds:
        stages = ", ".join(f"{k} {v / 60:.1f}" for k, v in manifest.stage_seconds.items())
        total = sum(manifest.stage_seconds.values()) / 60
        notes.append(
            f"- `{checkpoint.model_id}`: trained in {total:.1f} min ({stages} min), "
            f"by `{' '.join(manifest.command)}`."
        )
    calibration = manifest.value_calibration
    if calibration is not None:
        parts = []
        for label, figures in (("all states", calibration.all_states),
                               ("entry states", calibration.entry_states)):
            if figures.correlation is not None and figures.mean_error is not None:
                parts.append(
                    f"{label} ({figures.states}): correlation {figures.correlation:.2f}, mean "
                    f"error {figures.mean_error:+.2f} on a mean return of "
                    f"{_cell(figures.mean_return, '.2f')}"
                )
        if parts:
            notes.append(
                f"- `{checkpoint.model_id}`'s critic against the Monte-Carlo return of "
                f"{calibration.policy} on {calibration.episodes} held-out episodes: "
                + "; ".join(parts) + f". Value margin: {manifest.value_margin:g}."
            )
    return notes


def site_section(
    site: SiteConfig, checkpoints: list[Checkpoint], comparisons: list[HeldOutEvaluation]
) -> str:
    first = comparisons[0]
    strokes = first.strokes_per_episode
    lines = [site_title(site), "", HEAD, "|" + "---|" * COLUMNS]
    for comparison in comparisons:
        p = comparison.paired_difference
        ci = (
            f"{p.mean:+.3f} [{p.ci95_low:+.3f}, {p.ci95_high:+.3f}]"
            if p.ci95_low is not None and p.ci95_high is not None
            else f"{p.mean:+.3f}"
        )
        lines.append(_row(comparison.model, site, strokes, ci))
    best = first.best_rule
    for rule in first.rules:
        lines.append(_row(rule, site, strokes, "-", " (best rule)" if rule.policy == best else ""))
    if site == SiteConfig():
        for algorithm, (reward, replaced, moved, broken) in PAPER_ROWS.items():
            lines.append(
                f"| paper's {algorithm} (Table 3, its own code) | {reward:g} | - | - "
                f"| {_cell(replaced, 'g')} | {_cell(moved, 'g')} | {_cell(broken, 'g')} "
                "| - | - | - | - | - |"
            )
    lines.append("")
    lines.append(
        f"Held-out seeds {first.seeds[0]}..{first.seeds[-1]} "
        f"({first.episodes} episodes of {strokes} strokes); the best rule is `{best}`, tuned "
        "for this site on training seeds."
    )
    notes = [note for checkpoint in checkpoints for note in _model_notes(checkpoint)]
    if notes:
        lines += ["", *notes]
    return "\n".join(lines)


def results_markdown(
    checkpoints: list[Checkpoint], episodes: int, seed: int, from_manifests: bool = False
) -> str:
    """One table per site, the sites in the order their first model is given."""
    by_site: dict[str, list[Checkpoint]] = {}
    for checkpoint in checkpoints:
        by_site.setdefault(checkpoint.site_config.model_dump_json(), []).append(checkpoint)
    sections = []
    for group in by_site.values():
        comparisons = []
        for checkpoint in group:
            if from_manifests:
                stored = checkpoint.manifest.evaluation
                if stored is None:
                    raise ResultsError(
                        f"{checkpoint.model_id}: its manifest has no held-out evaluation "
                        "(python -m trainer evaluate ID --write-manifest)"
                    )
                comparisons.append(stored)
            else:
                comparisons.append(evaluate_checkpoint(checkpoint, episodes=episodes, seed=seed))
        sections.append(site_section(group[0].site_config, group, comparisons))
    return "\n\n".join(sections)


def write_doc_section(path: Path, text: str, section: str) -> None:
    """Replace the section of ``path`` between ``<!-- begin SECTION -->`` and ``<!-- end
    SECTION -->`` with ``text`` (which carries both markers), or append it; the rest of the
    file stays as it is."""
    old = path.read_text(encoding="utf-8") if path.exists() else ""
    begin, end = f"<!-- begin {section} -->", f"<!-- end {section} -->"
    if begin in old and end in old:
        head, rest = old.split(begin, 1)
        tail = rest.split(end, 1)[1]
        # ``text`` ends its end marker's line; the blank lines after the section stay.
        tail = tail[1:] if tail.startswith("\n") else tail
        new = head + text + tail
    else:
        new = old.rstrip("\n") + "\n\n" + text if old else text
    path.write_text(new, encoding="utf-8")
