"""Hostile and broken checkpoints are refused with a log line, and the service keeps answering
with the model it had.

Each case writes a folder into a copy of the models folder and sets the manifest's SHA-256 to
the file's, so the refusal is the loader's (``torch.load(weights_only=True)``, the shape checks),
not the hash check; then ``POST /models/reload`` must report the folder, log it, keep the active
model, and ``POST /recommend`` must still give the same plan.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import shutil
from pathlib import Path

import pytest
import torch
from reliability_support import ACTIVE_ID, API_KEY, DEFAULT_N, SMALL_ID

KEY = {"X-API-Key": API_KEY}
STATE = {"cutter_life": [0.9] * (DEFAULT_N - 1) + [0.02]}


class Payload:
    """Unpickling this runs ``os.system("touch <marker>")``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _set_manifest(folder: Path, **changes) -> None:
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest.update(changes)
    weights = folder / manifest["weights_file"]
    manifest["weights_sha256"] = hashlib.sha256(weights.read_bytes()).hexdigest()
    (folder / "manifest.json").write_text(json.dumps(manifest))


def _copy_model(models: Path, source: str, folder: str, model_id: str) -> Path:
    target = models / folder
    shutil.copytree(models / source, target)
    _set_manifest(target, model_id=model_id)
    return target


def _pickle_raw(folder: Path, marker: Path) -> None:
    (folder / "policy.pt").write_bytes(pickle.dumps({"actor.mu.0.weight": Payload(marker)}))


def _pickle_in_torch_zip(folder: Path, marker: Path) -> None:
    # torch.save's zip format with the payload inside data.pkl, next to real tensors.
    weights = torch.load(folder / "policy.pt", weights_only=True)
    weights["actor.mu.0.weight"] = Payload(marker)
    torch.save(weights, folder / "policy.pt")


def _truncate(folder: Path) -> None:
    data = (folder / "policy.pt").read_bytes()
    (folder / "policy.pt").write_bytes(data[: len(data) // 2])


HOSTILE = {
    "pickle-payload": lambda folder, marker: _pickle_raw(folder, marker),
    "pickle-in-torch-zip": lambda folder, marker: _pickle_in_torch_zip(folder, marker),
    "truncated-weights": lambda folder, marker: _truncate(folder),
}


@pytest.fixture
def models(rel_models: Path, tmp_path: Path) -> Path:
    copy = tmp_path / "models"
    shutil.copytree(rel_models, copy)
    return copy


def _check_still_serving(client, plan_before: dict) -> None:
    listing = client.get("/models").json()
    assert listing["active_model"] == ACTIVE_ID
    answer = client.post("/recommend", json=STATE, headers=KEY)
    assert answer.status_code == 200
    body = answer.json()
    assert body["model"]["id"] == ACTIVE_ID
    assert (body["replace"], body["move"]) == (plan_before["replace"], plan_before["move"])


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_weights_in_a_new_folder_and_in_the_active_one(
    case, models, make_app, log_capture, tmp_path, figures
):
    marker = tmp_path / f"{case}-payload-ran"
    client = make_app(models_dir=models, api_key=API_KEY)
    plan_before = client.post("/recommend", json=STATE, headers=KEY).json()
    assert plan_before["replace"] == [DEFAULT_N - 1]

    # A new folder, named as the next DEFAULT: refused, the active model stays.
    new = _copy_model(models, ACTIVE_ID, f"evil-{case}", f"evil-{case}")
    HOSTILE[case](new, marker)
    _set_manifest(new)
    (models / "DEFAULT").write_text(f"evil-{case}\n")
    # The active model's own folder overwritten the same way: its loaded version stays.
    HOSTILE[case](models / ACTIVE_ID, marker)
    _set_manifest(models / ACTIVE_ID)

    before = len(log_capture.lines)
    reply = client.post("/models/reload", headers=KEY)
    assert reply.status_code == 200
    listing = reply.json()
    assert not marker.exists(), "the pickle payload ran"
    assert f"evil-{case}" in listing["errors"]
    assert ACTIVE_ID in listing["errors"]
    assert "still serving the version loaded before" in listing["errors"][ACTIVE_ID]
    assert f"evil-{case}" not in {m["id"] for m in listing["models"]}
    logged = "\n".join(log_capture.lines[before:])
    assert f"checkpoint evil-{case} refused" in logged
    assert f"checkpoint {ACTIVE_ID} refused" in logged
    assert f"active model 'evil-{case}'" in logged
    _check_still_serving(client, plan_before)
    assert not marker.exists()
    figures(f"hostile_{case}", {"refused": True, "payload_ran": marker.exists()})


def test_the_payload_is_live(tmp_path):
    """The same files do run their payload when unpickled without weights_only: the test above
    would notice if the loader ever stopped refusing them."""
    for name, write in (("raw", _pickle_raw), ("zip", _pickle_in_torch_zip)):
        folder = tmp_path / name
        folder.mkdir()
        torch.save({"actor.mu.0.weight": torch.zeros(1)}, folder / "policy.pt")
        marker = tmp_path / f"{name}-ran"
        write(folder, marker)
        with pytest.raises(pickle.UnpicklingError):
            torch.load(folder / "policy.pt", weights_only=True)
        assert not marker.exists()
        # The payload runs while unpickling; what torch does with the result does not matter.
        with contextlib.suppress(Exception):
            torch.load(folder / "policy.pt", weights_only=False)
        assert marker.exists(), name


BAD_MANIFESTS = {
    "observation-shape": {"observation_shape": [7]},
    "action-shape": {"action_shape": [DEFAULT_N]},
    "net-arch-not-the-weights": {"net_arch": [32]},
    "other-site": {"site_config": {"cutterhead_diameter": 1.0}},
}


def test_wrong_shapes_and_broken_manifests_are_refused(
    models, make_app, log_capture, figures
):
    client = make_app(models_dir=models, api_key=API_KEY)
    plan_before = client.post("/recommend", json=STATE, headers=KEY).json()
    folders = []
    for name, changes in BAD_MANIFESTS.items():
        folder = _copy_model(models, ACTIVE_ID, f"bad-{name}", f"bad-{name}")
        _set_manifest(folder, **changes)
        folders.append(folder.name)
    broken = _copy_model(models, SMALL_ID, "bad-truncated-manifest", "bad-truncated-manifest")
    text = (broken / "manifest.json").read_text()
    (broken / "manifest.json").write_text(text[: len(text) // 2])
    folders.append(broken.name)
    wrong_hash = _copy_model(models, SMALL_ID, "bad-hash", "bad-hash")
    (wrong_hash / "policy.pt").write_bytes((wrong_hash / "policy.pt").read_bytes()[:-10])
    folders.append(wrong_hash.name)
    (models / "DEFAULT").write_text("bad-observation-shape\n")

    before = len(log_capture.lines)
    listing = client.post("/models/reload", headers=KEY).json()
    logged = "\n".join(log_capture.lines[before:])
    for folder in folders:
        assert folder in listing["errors"], folder
        assert f"checkpoint {folder} refused" in logged, folder
    assert {m["id"] for m in listing["models"]} == {ACTIVE_ID, SMALL_ID}
    assert "observation_shape [7]" in listing["errors"]["bad-observation-shape"]
    assert "action_shape" in listing["errors"]["bad-action-shape"]
    assert "net_arch" in listing["errors"]["bad-net-arch-not-the-weights"]
    assert "sha256" in listing["errors"]["bad-hash"]
    assert "not valid JSON" in listing["errors"]["bad-truncated-manifest"]
    _check_still_serving(client, plan_before)
    figures("hostile_manifests", {"cases": folders, "refused": len(folders)})


def test_manifests_that_are_not_plain_files_do_not_hang_the_reload(models, make_app, figures):
    """A FIFO blocked the scan forever and a link to /dev/zero read until memory ran out."""
    client = make_app(models_dir=models, api_key=API_KEY)
    plan_before = client.post("/recommend", json=STATE, headers=KEY).json()
    for name in ("fifo", "dev-zero", "huge"):
        (models / f"odd-{name}").mkdir()
    os.mkfifo(models / "odd-fifo" / "manifest.json")
    (models / "odd-dev-zero" / "manifest.json").symlink_to("/dev/zero")
    with (models / "odd-huge" / "manifest.json").open("wb") as handle:
        handle.truncate(64 << 20)  # sparse: 64 MiB that take no disk
    listing = client.post("/models/reload", headers=KEY).json()
    assert "not a regular file" in listing["errors"]["odd-fifo"]
    assert "not a regular file" in listing["errors"]["odd-dev-zero"]
    assert "more than 1048576" in listing["errors"]["odd-huge"]
    _check_still_serving(client, plan_before)
    figures("hostile_odd_manifests", {"cases": ["fifo", "dev-zero", "huge"], "refused": 3})
