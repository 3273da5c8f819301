"""``trainer retrain``: operator feedback from the service's tables into the replay buffer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tbmsim.actions import Plan, apply_plan, encode
from tbmsim.checkpoint import load_checkpoint
from tbmsim.config import SiteConfig
from tbmsim.reward import bearing_failure, reward
from trainer import retrain as retrain_module
from trainer.__main__ import main

models = pytest.importorskip("app.db.models", reason="the service's tables (app/db/models.py)")


def _make_database(path: Path, rows: list[tuple[dict, list[dict]]]) -> str:
    from sqlalchemy import create_engine
    from sqlalchemy.orm import Session

    url = f"sqlite:///{path}"
    engine = create_engine(url)
    models.Base.metadata.create_all(engine)
    with Session(engine) as session:
        for recommendation, feedback_rows in rows:
            rec = models.Recommendation(
                model_id="parent", algorithm="TD3", estimated_reward=0.5, do_nothing_reward=0.8,
                q_value=None, baseline={}, warnings=[], request={}, tbm_id="tbm-1",
                **recommendation,
            )
            session.add(rec)
            session.flush()
            # Several decisions on one recommendation are a chain of corrections (issue 15).
            corrects = None
            for feedback in feedback_rows:
                row = models.Feedback(recommendation_id=rec.id, corrects=corrects, **feedback)
                session.add(row)
                session.flush()
                corrects = row.id
        session.commit()
    engine.dispose()
    return url


ACCEPTED = (
    {"stroke": 3, "cutter_life": [0.5, 0.0, 0.3, 0.2, 0.9], "blocky_broken": [1],
     "replace": [1], "move": [{"from": 4, "to": 2}]},
    [{"decision": "accepted", "performed": None, "operator": "op"}],
)
MODIFIED = (
    {"stroke": 4, "cutter_life": [0.5, 0.4, 0.3, 0.2, 0.0], "blocky_broken": [],
     "replace": [4], "move": []},
    [{"decision": "modified", "performed": {"replace": [4, 3], "move": []}}],
)
# One decision per recommendation (issue 15): the rows that are skipped, each on its own stroke.
SKIPPED = [
    ({**MODIFIED[0], "stroke": 10 + k}, [decision])
    for k, decision in enumerate([
        {"decision": "rejected", "performed": None},
        {"decision": "modified", "performed": {"replace": [9], "move": []}},
        {"decision": "modified", "performed": None},
    ])
]
ROWS = [ACCEPTED, MODIFIED, *SKIPPED]


@pytest.fixture(scope="module")
def parent(tmp_path_factory, small_site_file) -> Path:
    out = tmp_path_factory.mktemp("retrain-models")
    args = ["train", "--preset", "cpu-td3", "--set", "net_arch=[16]", "--set", "critic_arch=[16]",
            "--set", "learning_starts=50", "--site", small_site_file, "--timesteps", "200",
            "--eval-every", "100", "--eval-episodes", "1", "--test-episodes", "0",
            "--out", str(out), "--model-id", "parent", "--quiet"]
    assert main(args) == 0
    return out / "parent"


def test_transitions_follow_the_simulation(parent, tmp_path, small_site):
    url = _make_database(tmp_path / "feedback.sqlite", ROWS)
    checkpoint = load_checkpoint(parent)
    transitions, skipped = retrain_module.load_feedback_transitions(checkpoint, url, seed=4)
    assert [t.decision for t in transitions] == ["accepted", "modified"]
    assert dict(skipped) == {
        "rejected": 1,
        "invalid plan (replace: cutter index 9 is outside 0..4)": 1,
        "modified without a performed plan": 1,
    }
    accepted, modified = transitions
    plan = Plan.build([1], [(4, 2)])
    life = np.array(ACCEPTED[0]["cutter_life"])
    outcome = apply_plan(life, plan)
    expected = reward(outcome.state, outcome.replaced, outcome.moved,
                      bearing_failure(outcome.state, [1]), small_site)
    assert accepted.reward == pytest.approx(expected) == pytest.approx(0.58)
    np.testing.assert_array_equal(accepted.action, encode(plan, 5))
    np.testing.assert_array_equal(modified.action, encode(Plan.build([3, 4]), 5))
    np.testing.assert_allclose(accepted.observation, life.astype(np.float32))
    # Stroke 3's next stroke (4) is stored: its reported lives are the next state. Stroke 4
    # has none stored after it: one simulated stroke of wear, never more life than after the
    # plan, and seeded.
    assert accepted.measured_next and not modified.measured_next
    np.testing.assert_allclose(accepted.next_observation, np.float32(MODIFIED[0]["cutter_life"]))
    after_modified = apply_plan(np.array(MODIFIED[0]["cutter_life"]), Plan.build([3, 4])).state
    assert np.all(modified.next_observation <= after_modified.astype(np.float32) + 1e-7)
    again, _ = retrain_module.load_feedback_transitions(checkpoint, url, seed=4)
    np.testing.assert_array_equal(again[1].next_observation, modified.next_observation)
    own, _ = retrain_module.load_feedback_transitions(checkpoint, url, only_model=True)
    assert len(own) == 2  # the rows were recommended by "parent"
    checkpoint.manifest.model_id = "someone-else"
    others, _ = retrain_module.load_feedback_transitions(checkpoint, url, only_model=True)
    assert others == []


def test_only_the_decision_in_force_is_used(parent, tmp_path):
    """A decision that a correction supersedes (issue 15) is not learned from: here the
    operator first said 'accepted', then corrected it to 'rejected', and the other way round."""
    corrected = [
        (ACCEPTED[0], [{"decision": "accepted", "performed": None},
                       {"decision": "rejected", "performed": None}]),
        (MODIFIED[0], [{"decision": "rejected", "performed": None},
                       {"decision": "modified", "performed": {"replace": [4, 3], "move": []}}]),
    ]
    url = _make_database(tmp_path / "feedback.sqlite", corrected)
    rows = retrain_module.feedback_rows(url)
    assert [(r["decision"], r["corrects"]) for r in rows] == [
        ("accepted", None), ("rejected", rows[0]["feedback_id"]),
        ("rejected", None), ("modified", rows[2]["feedback_id"]),
    ]
    transitions, skipped = retrain_module.load_feedback_transitions(load_checkpoint(parent), url)
    assert [(t.feedback_id, t.decision) for t in transitions] == [
        (rows[3]["feedback_id"], "modified")
    ]
    assert dict(skipped) == {"superseded by a correction": 2, "rejected": 1}


def test_retrain_puts_feedback_in_the_buffer_and_writes_a_child_model(
    parent, tmp_path, monkeypatch
):
    url = _make_database(tmp_path / "feedback.sqlite", ROWS)
    seen = {}
    real_train_agent = retrain_module.train_agent

    def spy(request, seed, folder, model=None, on_evaluation=None):
        buffer = model.replay_buffer
        seen["size"] = buffer.size()
        seen["actions"] = buffer.actions[: buffer.size(), 0].copy()
        seen["rewards"] = buffer.rewards[: buffer.size(), 0].copy()
        return real_train_agent(request, seed, folder, model=model, on_evaluation=on_evaluation)

    monkeypatch.setattr(retrain_module, "train_agent", spy)
    out = tmp_path / "models"
    args = ["retrain", str(parent), "--feedback", url, "--timesteps", "100", "--eval-every",
            "100", "--eval-episodes", "1", "--test-episodes", "0", "--out", str(out), "--quiet"]
    assert main(args) == 0
    assert seen["size"] == 2
    np.testing.assert_array_equal(seen["actions"][0], encode(Plan.build([1], [(4, 2)]), 5))
    assert seen["rewards"][0] == pytest.approx(0.58)
    child = load_checkpoint(out / "parent-r1")
    assert child.manifest.parent_model_id == "parent"
    assert child.manifest.feedback_rows == 2
    assert child.manifest.preset["learning_starts"] == 0
    assert child.manifest.command[3] == "retrain"
    used = json.loads((out / "parent-r1" / "feedback.json").read_text())
    assert [row["decision"] for row in used["used"]] == ["accepted", "modified"]
    assert [row["next_state"] for row in used["used"]] == ["measured", "simulated"]


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        ([], "no usable feedback .* \\(no rows\\)"),
        ([(ACCEPTED[0], [{"decision": "rejected", "performed": None}])],
         "no usable feedback .* \\(1 rejected\\)"),
    ],
)
def test_retrain_refuses_a_database_without_usable_feedback(parent, tmp_path, capsys, rows,
                                                            message):
    import re

    url = _make_database(tmp_path / "feedback.sqlite", rows)
    out = tmp_path / "models"
    assert main(["retrain", str(parent), "--feedback", url, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert re.search(message, err) and len(err.splitlines()) == 1
    assert not out.exists()


def test_retrain_refuses_missing_database_and_bad_url(parent, tmp_path, capsys):
    missing = tmp_path / "absent.sqlite"
    assert main(["retrain", str(parent), "--feedback", f"sqlite:///{missing}"]) == 2
    assert f"no SQLite database at {missing}" in capsys.readouterr().err
    assert not missing.exists()
    assert main(["retrain", str(parent), "--feedback", "not a url"]) == 2
    assert "'not a url' is not a database URL" in capsys.readouterr().err
    empty = tmp_path / "empty.sqlite"
    empty.write_bytes(b"")
    assert main(["retrain", str(parent), "--feedback", f"sqlite:///{empty}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "cannot read feedback" in err and len(err.splitlines()) == 1


def test_the_database_reader_gives_the_services_export_rows(tmp_path):
    """``--feedback URL`` reads, without the service's ORM, exactly the rows that
    ``GET /feedback/export`` writes for the same database."""
    from sqlalchemy import create_engine
    from sqlalchemy.orm import Session

    from app.db import crud

    url = _make_database(tmp_path / "feedback.sqlite", ROWS)
    engine = create_engine(url)
    with Session(engine) as session:
        exported = [
            json.loads(json.dumps(crud.export_row(f, r)))
            for f, r in crud.iter_feedback(session, crud.FeedbackFilter())
        ]
    engine.dispose()
    assert len(exported) == 5
    assert retrain_module.feedback_rows(url) == exported
    assert [list(row) for row in exported] == [list(crud.EXPORT_COLUMNS)] * 5


def test_retrain_reads_the_jsonl_of_feedback_export(parent, tmp_path):
    """The service's own export, saved to a file, is what ``trainer retrain`` learns from: the
    same transitions as from the database behind it."""
    from service_fixtures import app_clients

    url = f"sqlite:///{tmp_path / 'service.sqlite'}"
    with app_clients(parent.parent, url) as start:
        client = start(active_model="parent")
        ids = []
        for life in (ACCEPTED[0]["cutter_life"], MODIFIED[0]["cutter_life"], [1.0] * 5):
            answer = client.post("/recommend", json={"cutter_life": life, "tbm_id": "tbm-1"})
            assert answer.status_code == 200, answer.text
            ids.append(answer.json()["recommendation_id"])
        for rec_id, feedback in zip(ids, [
            {"decision": "accepted"},
            {"decision": "modified", "performed": {"replace": [3, 4], "move": []}},
            {"decision": "rejected"},
        ], strict=True):
            stored = client.post("/feedback", json={"recommendation_id": rec_id, **feedback})
            assert stored.status_code == 201, stored.text
        export = client.get("/feedback/export", params={"format": "jsonl"})
        assert export.status_code == 200
    path = tmp_path / "feedback.jsonl"
    path.write_bytes(export.content)
    checkpoint = load_checkpoint(parent)
    from_file, skipped = retrain_module.load_feedback_transitions(checkpoint, str(path), seed=2)
    from_database, _ = retrain_module.load_feedback_transitions(checkpoint, url, seed=2)
    assert [t.decision for t in from_file] == ["accepted", "modified"]
    assert dict(skipped) == {"rejected": 1}
    for ours, theirs in zip(from_file, from_database, strict=True):
        np.testing.assert_array_equal(ours.observation, theirs.observation)
        np.testing.assert_array_equal(ours.action, theirs.action)
        np.testing.assert_array_equal(ours.next_observation, theirs.next_observation)
        assert ours.reward == theirs.reward
    np.testing.assert_array_equal(from_file[1].action, encode(Plan.build([3, 4]), 5))
    out = tmp_path / "models"
    args = ["retrain", str(parent), "--feedback", str(path), "--timesteps", "100",
            "--eval-every", "100", "--eval-episodes", "1", "--test-episodes", "0",
            "--out", str(out), "--quiet"]
    assert main(args) == 0
    child = load_checkpoint(out / "parent-r1")
    assert child.manifest.feedback_rows == 2
    used = json.loads((out / "parent-r1" / "feedback.json").read_text())
    assert used["source"] == str(path)


def test_a_file_that_is_not_a_feedback_export_is_refused_in_one_line(parent, tmp_path, capsys):
    path = tmp_path / "other.jsonl"
    path.write_text('{"decision": "accepted"}\n', encoding="utf-8")
    assert main(["retrain", str(parent), "--feedback", str(path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{path} line 1: not a feedback export row (no feedback_id" in err
    assert len(err.splitlines()) == 1
    path.write_text("not json\n", encoding="utf-8")
    assert main(["retrain", str(parent), "--feedback", str(path), "--quiet"]) == 2
    assert f"{path} line 1: not JSON" in capsys.readouterr().err


def test_retrain_continues_on_the_site_it_is_given(parent, tmp_path, small_site, capsys):
    """``--site`` (a calibrated site, say): the new model trains and is named on it; a site
    with another cutterhead is refused in one line."""
    from tbmsim.config import save_config

    url = _make_database(tmp_path / "feedback.sqlite", ROWS)
    faster = small_site.with_overrides(cutter_life=20_000.0, blocky_rate_scale=2.0)
    save_config(faster, tmp_path / "calibrated.yaml")
    out = tmp_path / "models"
    args = ["retrain", str(parent), "--feedback", url, "--site", str(tmp_path / "calibrated.yaml"),
            "--timesteps", "100", "--eval-every", "100", "--eval-episodes", "1",
            "--test-episodes", "0", "--out", str(out), "--quiet"]
    assert main(args) == 0
    child = load_checkpoint(out / "parent-r1")
    assert child.site_config == faster and child.manifest.parent_model_id == "parent"
    # The simulated next stroke (stroke 4 has none stored after it) wears as the new site.
    on_parent, _ = retrain_module.load_feedback_transitions(load_checkpoint(parent), url, seed=4)
    on_site, _ = retrain_module.load_feedback_transitions(load_checkpoint(parent), url, seed=4,
                                                          site=faster)
    assert np.all(on_site[1].next_observation <= on_parent[1].next_observation)
    assert not np.array_equal(on_site[1].next_observation, on_parent[1].next_observation)
    np.testing.assert_array_equal(on_site[0].next_observation, on_parent[0].next_observation)

    save_config(SiteConfig(), tmp_path / "big.yaml")
    args[args.index(str(tmp_path / "calibrated.yaml"))] = str(tmp_path / "big.yaml")
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert "--site: the site has 41 cutters, model parent 5" in err
    assert len(err.splitlines()) == 1
