"""``python -m trainer report``: every figure from tiny runs and a two-trial study, the CSVs
behind them, index.html, and bad input."""

from __future__ import annotations

import json
import re

import matplotlib.image
import numpy as np
import optuna
import pandas as pd
import pytest

from tbmsim.checkpoint import load_checkpoint
from tbmsim.env import CutterChangingEnv
from tbmsim.evaluation import TEST_SEED_BASE, run_episode
from trainer.__main__ import main
from trainer.report.decisions import (
    ACTION_MAP_COLUMNS,
    DECISION_COLUMNS,
    Episodes,
    action_map,
    adapted_perplexity,
    run_episodes,
)
from trainer.report.learning import PATH_COLUMNS, STATUS_COLUMNS
from trainer.report.studies import INTERMEDIATE_COLUMNS, TRIAL_COLUMNS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

EXPECTED = {
    "fig07-learning-paths-TD3": PATH_COLUMNS,
    "fig07-learning-paths-PPO": PATH_COLUMNS,
    "fig08-best-runs": PATH_COLUMNS,
    "fig09-training-status-td3-tiny": STATUS_COLUMNS,
    "fig09-training-status-ppo-tiny": STATUS_COLUMNS,
    "study-tiny-td3-history": TRIAL_COLUMNS,
    "study-tiny-td3-parallel": TRIAL_COLUMNS,
    "study-tiny-td3-learning-paths": INTERMEDIATE_COLUMNS,
    "fig10-episode-decisions-td3-tiny": DECISION_COLUMNS,
    "fig12-action-map-td3-tiny": ACTION_MAP_COLUMNS,
}


def _check_png(path) -> None:
    assert path.read_bytes()[:8] == PNG_MAGIC, path
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100, path
    # A blank canvas would be one colour: a drawn figure varies.
    assert float(image[..., :3].std()) > 0.02, path


def test_every_figure_is_a_png_with_its_csv(report):
    for stem, columns in EXPECTED.items():
        _check_png(report / f"{stem}.png")
        table = pd.read_csv(report / f"{stem}.csv")
        assert set(columns) <= set(table.columns), (stem, list(table.columns))
        assert len(table) > 0, stem
    _check_png(report / "fig11-episode-td3-tiny.png")


def test_index_shows_every_png_and_csv_with_a_caption(report):
    html = (report / "index.html").read_text()
    pngs = sorted(p.name for p in report.glob("*.png"))
    assert len(pngs) == len(EXPECTED) + 1
    images = re.findall(r'<img src="([^"]+)"', html)
    assert sorted(images) == pngs
    for csv in report.glob("*.csv"):
        assert f'href="{csv.name}"' in html
    listed = json.loads((report / "report.json").read_text())["figures"]
    assert sorted(f["png"] for f in listed) == pngs
    assert all(f["caption"] and f["title"] for f in listed)
    assert html.count("<figcaption>") == len(pngs)


def test_learning_paths_hold_every_agents_validation_record(report, sources):
    td3 = pd.read_csv(report / "fig07-learning-paths-TD3.csv")
    assert sorted(td3["path"].unique()) == ["td3-tiny/seed-0", "td3-tiny/seed-1"]
    for seed in (0, 1):
        history = pd.read_csv(sources.td3 / "seeds" / f"seed-{seed}" / "validation.csv")
        path = td3[td3["path"] == f"td3-tiny/seed-{seed}"]
        np.testing.assert_allclose(path["mean_reward"], history["mean_reward"])
        np.testing.assert_allclose(path["episodes"], history["timesteps"] / sources.strokes)
    best = pd.read_csv(report / "fig08-best-runs.csv")
    assert sorted(best["algorithm"].unique()) == ["PPO", "TD3"]
    for algorithm, group in best.groupby("algorithm"):
        paths = pd.read_csv(report / f"fig07-learning-paths-{algorithm}.csv")
        assert group["path"].nunique() == 1
        assert group["mean_reward"].max() == paths["mean_reward"].max()


def test_training_status_has_validation_and_tensorboard_losses(report, sources):
    for name, losses in (("td3-tiny", {"train/actor_loss", "train/critic_loss"}),
                         ("ppo-tiny", {"train/value_loss", "train/policy_gradient_loss"})):
        table = pd.read_csv(report / f"fig09-training-status-{name}.csv")
        series = set(table["series"])
        assert {"validation/mean_reward", "validation/broken_per_stroke",
                "validation/replaced_per_stroke", "validation/moved_per_stroke"} <= series
        assert losses <= series, (name, series)
        assert set(table[table["series"].isin(losses)]["source"]) == {"tensorboard"}
        np.testing.assert_allclose(table["episodes"], table["timesteps"] / sources.strokes)
    # The kept TD3 agent's record: the top folder's validation.csv.
    kept = pd.read_csv(sources.td3 / "validation.csv")
    table = pd.read_csv(report / "fig09-training-status-td3-tiny.csv")
    rewards = table[table["series"] == "validation/mean_reward"]
    np.testing.assert_allclose(rewards["value"], kept["mean_reward"])


def test_study_figures_come_from_both_trials(report, sources):
    study = optuna.load_study(study_name=sources.study, storage=sources.storage)
    history = pd.read_csv(report / "study-tiny-td3-history.csv")
    assert list(history["number"]) == [t.number for t in study.trials] == [0, 1]
    assert any(c.startswith("param_") for c in history.columns)
    np.testing.assert_allclose(history["value"], [t.value for t in study.trials])
    paths = pd.read_csv(report / "study-tiny-td3-learning-paths.csv")
    assert sorted(paths["trial"].unique()) == [0, 1]


def test_action_map_covers_every_stroke_of_the_episodes(report, sources):
    table = pd.read_csv(report / "fig12-action-map-td3-tiny.csv")
    assert len(table) == sources.episodes * sources.strokes
    assert sorted(table["episode_seed"].unique()) == [
        TEST_SEED_BASE + k for k in range(sources.episodes)]
    assert table[["x", "y"]].notna().all().all()
    assert table["mean_life"].between(0, 1).all()
    # The same episode replayed independently gives the same per-stroke figures.
    checkpoint = load_checkpoint(sources.td3)
    from trainer.evaluate import CheckpointPolicy

    record = run_episode(CheckpointPolicy(checkpoint), CutterChangingEnv(
        config=checkpoint.site_config), TEST_SEED_BASE)
    first = table[table["episode_seed"] == TEST_SEED_BASE].sort_values("stroke")
    np.testing.assert_allclose(first["reward"], record.rewards)
    np.testing.assert_allclose(first["mean_life"], record.life[:-1].mean(axis=1), rtol=1e-6)
    assert list(first["replaced"]) == [len(r) for r in record.replaced]
    assert list(first["moved"]) == [len(m) for m in record.moved]


def test_episode_decisions_cover_the_stroke_range(report, sources):
    table = pd.read_csv(report / "fig10-episode-decisions-td3-tiny.csv")
    lo, hi = sources.stroke_range
    assert list(table["stroke"]) == list(range(lo, hi))
    n = load_checkpoint(sources.td3).n_cutters
    assert [f"life_{i}" for i in range(n)] == [c for c in table.columns if c.startswith("life_")]


def test_action_map_subsamples_and_survives_identical_decisions(sources, tmp_path):
    checkpoint = load_checkpoint(sources.ppo)
    data = run_episodes(checkpoint, 1, TEST_SEED_BASE)
    artifact = action_map(data, tmp_path, max_points=30, features="targets")
    table = pd.read_csv(tmp_path / artifact.csv)
    assert len(table) == 30 and table["stroke"].is_unique
    # An agent that always does the same thing: no t-SNE crash, all points together.
    same = Episodes(checkpoint, data.records,
                    [np.full_like(a, -1.0) for a in data.actions])
    artifact = action_map(same, tmp_path, features="raw")
    table = pd.read_csv(tmp_path / artifact.csv)
    assert (table[["x", "y"]] == 0).all().all()
    _check_png(tmp_path / artifact.png)


def test_perplexity_adapts_to_small_samples():
    assert adapted_perplexity(10) == 3.0
    assert adapted_perplexity(91) == 30.0
    assert adapted_perplexity(5000) == 30.0
    assert adapted_perplexity(2) == 1.0


def test_help_says_which_figure_comes_from_what(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["report", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for figure in ("Fig. 7", "Fig. 8", "Fig. 9", "Fig. 10", "Fig. 12", "validation.csv",
                   "TensorBoard", "optuna.visualization.matplotlib", "t-SNE"):
        assert figure in text, figure


@pytest.mark.parametrize(
    ("arguments", "fragment"),
    [
        (["/no/such/run", "--no-model"], "no such folder"),
        (["RUN", "--strokes", "30:5"], "--strokes"),
        (["RUN", "--strokes", "a:b"], "--strokes"),
        (["RUN", "--study", "tiny-td3", "--no-model"], "--study needs --storage"),
        (["--study", "missing", "--storage", "STORAGE"], "no study 'missing'"),
        (["RUN", "--model", "/no/such/run"], "--model"),
        (["RUN", "--episodes", "0"], "--episodes"),
        (["RUN", "--episodes", "1", "--perplexity", "500"], "--perplexity"),
        ([], "RUN_OR_STUDY"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(arguments, fragment, sources, tmp_path, capsys):
    names = {"RUN": str(sources.ppo), "STORAGE": sources.storage}
    argv = ["report", *(names.get(a, a) for a in arguments), "--out", str(tmp_path / "out")]
    try:
        code = main(argv)
    except SystemExit as exit_info:
        code = exit_info.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err, err


def test_umap_without_the_package_is_a_clear_error(sources, tmp_path, capsys):
    try:
        import umap  # noqa: F401
    except ImportError:
        pass
    else:
        pytest.skip("umap-learn is installed: the embedding works instead of failing")
    code = main(["report", str(sources.ppo), "--out", str(tmp_path), "--episodes", "1",
                 "--embedding", "umap"])
    assert code == 2
    assert "umap-learn" in capsys.readouterr().err


def test_a_run_still_training_is_read_from_its_tensorboard_logs(sources, tmp_path):
    import shutil

    run = tmp_path / "runs" / "ppo-live"
    shutil.copytree(sources.ppo, run)
    (run / "validation.csv").unlink()
    out = tmp_path / "out"
    assert main(["report", str(run), "--out", str(out), "--no-model"]) == 0
    table = pd.read_csv(out / "fig09-training-status-ppo-tiny.csv")
    rewards = table[table["series"] == "validation/mean_reward"]
    kept = pd.read_csv(sources.ppo / "validation.csv")
    np.testing.assert_allclose(rewards["value"], kept["mean_reward"], rtol=1e-6)
    assert list(rewards["timesteps"]) == list(kept["timesteps"])
    assert set(rewards["source"]) == {"tensorboard"}
    assert "no validation.csv yet" in (out / "index.html").read_text()


def test_a_storage_url_alone_reports_all_its_studies(sources, tmp_path):
    assert main(["report", sources.storage, "--out", str(tmp_path)]) == 0
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert pngs == ["study-tiny-td3-history.png", "study-tiny-td3-learning-paths.png",
                    "study-tiny-td3-parallel.png"]
    assert "no model figures" in (tmp_path / "index.html").read_text()


def test_two_runs_with_one_model_id_get_separate_figures(sources, tmp_path):
    import shutil

    copy = tmp_path / "copy-of-ppo"
    shutil.copytree(sources.ppo, copy)
    out = tmp_path / "out"
    assert main(["report", str(sources.ppo), str(copy), "--out", str(out), "--no-model"]) == 0
    assert (out / "fig09-training-status-ppo-tiny.png").is_file()
    assert (out / "fig09-training-status-ppo-tiny-2.png").is_file()
    paths = pd.read_csv(out / "fig07-learning-paths-PPO.csv")
    assert sorted(paths["path"].unique()) == ["ppo-tiny", "ppo-tiny-2"]


def test_study_figures_leave_the_matplotlib_style_alone(sources, tmp_path):
    import matplotlib

    from trainer.report.sources import StudySource
    from trainer.report.studies import study_figures

    before = dict(matplotlib.rcParams)
    assert len(study_figures(StudySource(sources.storage, sources.study), tmp_path)) == 3
    assert matplotlib.rcParams["axes.facecolor"] == before["axes.facecolor"]
    assert matplotlib.rcParams["axes.prop_cycle"] == before["axes.prop_cycle"]
