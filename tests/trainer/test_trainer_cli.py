"""``python -m trainer``: train, evaluate, optimize, retrain and bad input, on a 5-cutter site."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tbmsim.checkpoint import load_checkpoint
from tbmsim.config import SiteConfig
from tbmsim.env import CutterChangingEnv
from trainer.__main__ import main
from trainer.agents import rebuild_sb3_model
from trainer.presets import load_preset
from trainer.training import VALIDATION_COLUMNS

REPO = Path(__file__).resolve().parents[2]

TINY = {
    "TD3": ["--preset", "cpu-td3", "--set", "critic_arch=[16]", "--set", "learning_starts=50"],
    "DDPG": ["--preset", "cpu-ddpg", "--set", "learning_starts=50"],
    "SAC": ["--preset", "cpu-sac", "--set", "learning_starts=50"],
    "PPO": ["--preset", "cpu-ppo", "--set", "n_steps=40", "--set", "batch_size=20"],
    "A2C": ["--preset", "cpu-a2c"],
}


def _train_args(algorithm: str, site_file: str, out: Path, model_id: str, *extra: str):
    return [
        "train", *TINY[algorithm], "--set", "net_arch=[16]", "--site", site_file,
        "--timesteps", "200", "--eval-every", "100", "--eval-episodes", "2",
        "--test-episodes", "0", "--out", str(out), "--model-id", model_id, "--quiet", *extra,
    ]


@pytest.fixture(scope="module")
def td3_model(tmp_path_factory, small_site_file) -> Path:
    out = tmp_path_factory.mktemp("cli-models")
    assert main(_train_args("TD3", small_site_file, out, "cli-td3", "--test-episodes", "2")) == 0
    return out / "cli-td3"


@pytest.mark.parametrize("algorithm", ["DDPG", "SAC", "PPO", "A2C"])
def test_train_each_algorithm_writes_a_loadable_run_folder(algorithm, small_site_file, tmp_path):
    assert main(_train_args(algorithm, small_site_file, tmp_path, "m")) == 0
    _check_run_folder(tmp_path / "m", algorithm, small_site_file)


def test_train_td3_run_folder(td3_model, small_site_file):
    _check_run_folder(td3_model, "TD3", small_site_file)
    manifest = load_checkpoint(td3_model).manifest
    # --test-episodes 2: the held-out comparison is in the manifest.
    assert manifest.evaluation.episodes == 2
    assert manifest.evaluation.seed == 2_000_000
    assert manifest.evaluation.paired_difference.n == 2
    assert manifest.preset["timesteps"] == 200 and manifest.preset["net_arch"] == [16]


def _check_run_folder(folder: Path, algorithm: str, site_file: str) -> None:
    for name in ("manifest.json", "policy.pt", "config.yaml", "command.txt", "validation.csv",
                 "validation.json"):
        assert (folder / name).is_file(), name
    assert any((folder / "tensorboard").rglob("events.out.tfevents.*"))
    checkpoint = load_checkpoint(folder)
    manifest = checkpoint.manifest
    assert manifest.algorithm == algorithm
    assert manifest.model_id == folder.name
    assert manifest.net_arch == [16]
    assert manifest.observation_shape == [5] and manifest.action_shape == [25]
    assert manifest.site_config["cutterhead_diameter"] == 1.0
    assert manifest.seeds == [0]
    assert manifest.command[:4] == ["python", "-m", "trainer", "train"]
    assert site_file in manifest.command
    assert "stable-baselines3" in manifest.library_versions
    assert (folder / "command.txt").read_text().strip() == " ".join(manifest.command)
    with (folder / "validation.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert tuple(rows[0]) == VALIDATION_COLUMNS
    assert [int(r["timesteps"]) for r in rows] == [100, 200]
    best = max(rows, key=lambda r: float(r["mean_reward"]))
    assert manifest.validation.mean_reward == pytest.approx(float(best["mean_reward"]))
    assert manifest.validation.seed == 1_000_000
    # Reload: the plain-torch policy and the rebuilt SB3 agent act identically.
    rebuilt = rebuild_sb3_model(checkpoint, CutterChangingEnv(config=checkpoint.site_config))
    rng = np.random.default_rng(1)
    for obs in rng.random((10, 5)).astype(np.float32):
        np.testing.assert_allclose(
            checkpoint.predict(obs), rebuilt.predict(obs, deterministic=True)[0], atol=1e-6
        )


def test_seeds_trains_several_agents_and_keeps_the_best(small_site_file, tmp_path):
    args = _train_args("A2C", small_site_file, tmp_path, "multi", "--seeds", "2", "--seed", "5")
    assert main(args) == 0
    folder = tmp_path / "multi"
    manifest = load_checkpoint(folder).manifest
    assert manifest.seeds == [5, 6]
    agents = manifest.validation.agents
    assert [a.seed for a in agents] == [5, 6]
    kept = manifest.validation.kept_seed
    assert max(agents, key=lambda a: a.best_validation_reward).seed == kept
    assert (folder / "policy.pt").read_bytes() == (
        folder / "seeds" / f"seed-{kept}" / "policy.pt"
    ).read_bytes()


def test_evaluate_prints_the_table(td3_model, capsys, tmp_path):
    assert main(["evaluate", str(td3_model), "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    header = out.splitlines()[0].split()
    assert header[:4] == ["policy", "mean", "std", "min"]
    for name in ("cli-td3 (TD3)", "never_act", "replace_broken", "threshold(", "wear_forecast"):
        assert name in out
    assert "held-out seeds 2000000..2000001" in out
    from tbmsim.policies import best_rule

    assert f"agent - {best_rule().name}: mean" in out


def test_evaluate_json_plot_and_manifest(td3_model, capsys, tmp_path):
    import shutil

    folder = tmp_path / "copy"
    shutil.copytree(td3_model, folder)
    args = ["evaluate", str(folder), "--episodes", "3", "--seed", "7", "--json",
            "--plot", str(tmp_path / "plots"), "--write-manifest"]
    assert main(args) == 0
    comparison = json.loads(capsys.readouterr().out)
    assert comparison["seed"] == 7 and comparison["episodes"] == 3
    model_rewards = comparison["model"]["mean_reward"]
    best = next(r for r in comparison["rules"] if r["policy"] == comparison["best_rule"])
    per_seed = comparison["paired_difference"]["per_seed"]
    assert len(per_seed) == 3
    assert np.mean(per_seed) == pytest.approx(model_rewards - best["mean_reward"])
    assert list((tmp_path / "plots").glob("*.png"))
    stored = load_checkpoint(folder).manifest.evaluation
    assert stored.seed == 7 and stored.command[3] == "evaluate"


def test_evaluate_against_a_sites_own_rule_settings(td3_model, capsys, tmp_path):
    settings = tmp_path / "site_rules.yaml"
    settings.write_text(
        "best: threshold\nrules:\n  threshold:\n    params: {x: 0.0, k: 0, y: 0.8}\n",
        encoding="utf-8",
    )
    args = ["evaluate", str(td3_model), "--episodes", "2", "--json", "--rule-settings",
            str(settings)]
    assert main(args) == 0
    comparison = json.loads(capsys.readouterr().out)
    assert comparison["best_rule"] == "threshold(x=0, k=0, y=0.8)"
    assert comparison["paired_difference"]["versus"] == comparison["best_rule"]
    assert comparison["rule_settings"] == str(settings)
    threshold = next(r for r in comparison["rules"] if r["policy"].startswith("threshold("))
    assert threshold["policy"] == "threshold(x=0, k=0, y=0.8)"


def test_evaluate_refuses_a_bad_rule_settings_file_in_one_line(td3_model, capsys, tmp_path):
    settings = tmp_path / "site_rules.yaml"
    settings.write_text("best: oracle\nrules: {}\n", encoding="utf-8")
    assert main(["evaluate", str(td3_model), "--rule-settings", str(settings)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--rule-settings" in err and "'oracle' is not one of" in err


def test_optimize_runs_two_trials_on_sqlite(small_site_file, tmp_path, capsys):
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    output = tmp_path / "tuned.yaml"
    args = ["optimize", "--preset", "cpu-td3", "--set", "net_arch=[16]", "--set",
            "critic_arch=[16]", "--site", small_site_file, "--timesteps", "200",
            "--eval-every", "100", "--eval-episodes", "1", "--trials", "2", "--storage", storage,
            "--study", "tiny", "--output", str(output), "--quiet"]
    assert main(args) == 0
    name, preset = load_preset(output)
    assert preset.algorithm == "TD3" and preset.net_arch == [16]
    assert "study 'tiny'" in preset.description
    assert main(["optimize", "--report", "--storage", storage, "--study", "tiny"]) == 0
    report = capsys.readouterr().out
    assert "2 trials" in report and report.count("\ntrial ") == 2
    # The preset file is never overwritten.
    assert main(args) == 2
    assert "already exists" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["train", "--preset", "no-such-preset"], "unknown preset 'no-such-preset'"),
        (["train", "--set", "no_such_key=1"], "--set no_such_key: unknown preset field"),
        (["train", "--set", "net_arch=[16"], "--set net_arch: '[16' is not a valid YAML value"),
        (["train", "--preset", "cpu-td3", "--set", "gamma=2"],
         "gamma: Input should be less than or equal to 1"),
        # The default preset, the site recipe: its gamma must be below 1 (a discounted value).
        (["train", "--set", "gamma=1"], "gamma: Input should be less than 1"),
        (["train", "--set", "futures=0"], "futures: Input should be greater than or equal to 1"),
        (["train", "--set", "timesteps"], "expected key=value"),
        (["train", "--preset", "cpu-ppo", "--set", "tau=0.1"], "tau does not apply to PPO"),
        (["train", "--site", "/no/such/site.yaml"], "cannot read site config"),
        (["train", "--timesteps", "0"], "argument --timesteps: '0' must be at least 1"),
        (["evaluate", "no-such-model"], "MODEL: 'no-such-model' is neither a folder"),
        (["frobnicate"], "invalid choice: 'frobnicate'"),
    ],
)
def test_bad_input_exits_non_zero_with_one_line(args, message, capsys):
    try:
        code = main(args)
    except SystemExit as exit_:
        code = exit_.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert message in err
    assert len(err.splitlines()) == 1


def test_existing_run_folder_is_never_overwritten(td3_model, small_site_file, capsys):
    before = (td3_model / "policy.pt").read_bytes()
    args = _train_args("TD3", small_site_file, td3_model.parent, td3_model.name)
    assert main(args) == 2
    assert "already exists" in capsys.readouterr().err
    assert (td3_model / "policy.pt").read_bytes() == before


def test_entry_point_help_and_error_line():
    run = subprocess.run([sys.executable, "-m", "trainer", "--help"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0
    for command in ("train", "evaluate", "optimize", "retrain"):
        assert f"    {command}" in run.stdout
    run = subprocess.run([sys.executable, "-m", "trainer", "train", "--preset", "nope"], cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith("python -m trainer train: error: preset: unknown preset 'nope'")


def test_results_writes_the_table_3_comparison(td3_model, capsys, tmp_path):
    from tbmsim.policies import best_rule

    out = tmp_path / "results.md"
    section = "<!-- begin oracle-gap -->\n## The ceiling\n<!-- end oracle-gap -->\n"
    out.write_text("<!-- written by: an older table -->\n| old |\n\n" + section)
    assert main(["results", str(td3_model), "--episodes", "2", "--out", str(out)]) == 0
    table = capsys.readouterr().out
    assert table.startswith("## A 1 m cutterhead: 5 cutters, 400,000 m cutter life, 1.8 m strokes")
    assert "| policy | mean reward |" in table and "| downtime h / km |" in table
    site = load_checkpoint(td3_model).site_config
    assert "cli-td3 (TD3)" in table and f"{best_rule(config=site).name} (best rule)" in table
    # The paper's Table 3 is quoted on the paper's own machine only.
    assert "paper's TD3" not in table
    written = out.read_text()
    assert written.startswith("<!-- written by: python -m trainer results ")
    assert table.strip() in written
    assert "| old |" not in written and written.endswith(section), "other sections are kept"


def test_results_reads_manifests_and_quotes_the_paper_on_its_machine(td3_model, small_site_file,
                                                                    tmp_path, capsys):
    """--from-manifests tables the stored evaluation, which is what playing the same seeds
    again gives; a model without one is refused in one line."""
    from trainer.results import site_section

    assert main(["results", str(td3_model), "--episodes", "2"]) == 0
    played = capsys.readouterr().out
    assert main(["results", str(td3_model), "--from-manifests"]) == 0
    assert capsys.readouterr().out == played
    assert main(_train_args("TD3", small_site_file, tmp_path, "unevaluated")) == 0
    capsys.readouterr()
    assert main(["results", str(tmp_path / "unevaluated"), "--from-manifests"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unevaluated: its manifest has no held-out evaluation" in err[0]
    checkpoint = load_checkpoint(td3_model)
    table = site_section(SiteConfig(), [checkpoint], [checkpoint.manifest.evaluation])
    assert table.startswith("## The default site (the paper's machine): 41 cutters")
    assert "paper's TD3 (Table 3, its own code) | 945 |" in table


def test_validation_curve_is_on_disk_after_every_evaluation(small_site, tmp_path):
    """A run that dies mid-training keeps the evaluations it made."""
    from trainer.presets import apply_overrides, load_preset
    from trainer.training import ValidationCallback, build_model

    _, preset = load_preset("cpu-td3")
    preset = apply_overrides(
        preset, ["net_arch=[16]", "critic_arch=[16]", "learning_starts=50", "buffer_size=1000"]
    )
    model = build_model(preset, small_site, seed=0)

    def crash_on_second(timesteps: int, reward: float) -> bool:
        if timesteps > 100:
            raise RuntimeError("simulated crash")
        return True

    callback = ValidationCallback(
        small_site, eval_every=100, eval_episodes=1, on_evaluation=crash_on_second,
        history_folder=tmp_path,
    )
    with pytest.raises(RuntimeError, match="simulated crash"):
        model.learn(total_timesteps=400, callback=callback)
    with (tmp_path / "validation.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["timesteps"]) for r in rows] == [100, 200]


def test_a_rewritten_doc_section_keeps_the_text_around_it(tmp_path):
    from trainer.results import write_doc_section

    doc = tmp_path / "results.md"
    doc.write_text("intro\n\n<!-- begin a -->\nold\n<!-- end a -->\n\n<!-- begin b -->\nb\n")
    write_doc_section(doc, "<!-- begin a -->\nnew\n<!-- end a -->\n", "a")
    assert doc.read_text() == (
        "intro\n\n<!-- begin a -->\nnew\n<!-- end a -->\n\n<!-- begin b -->\nb\n"
    )
    write_doc_section(doc, "<!-- begin c -->\nc\n<!-- end c -->\n", "c")
    assert doc.read_text().endswith("b\n\n<!-- begin c -->\nc\n<!-- end c -->\n")
