"""Model cards (local, no Hub call) and the push path, tested without the network."""

import hashlib
import json

import pytest

from lerobot_curveflow import hub


def _checkpoint(tmp_path):
    d = tmp_path / "pretrained_model"
    d.mkdir()
    (d / "config.json").write_text(
        json.dumps({"type": "curveflow", "horizon": 16, "flow_schedule": "curved"})
    )
    (d / "model.safetensors").write_bytes(b"\x00weights")
    (d / "policy_preprocessor.json").write_text("{}")
    return d


def _digest(d):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in d.iterdir() if p.name != "README.md"}


class FakeApi:
    def __init__(self):
        self.calls = []

    def create_repo(self, **kwargs):
        self.calls.append(("create_repo", kwargs))
        return type("Repo", (), {"repo_id": kwargs["repo_id"]})()

    def upload_folder(self, **kwargs):
        self.calls.append(("upload_folder", kwargs))
        return type("Info", (), {"repo_url": f"https://hub.example/{kwargs['repo_id']}"})()


def test_card_has_method_config_and_eval_results(tmp_path):
    d = _checkpoint(tmp_path)
    hub.write_model_card(d, dataset={"repo_id": "local/fetch_push", "episodes": 100})
    text = (d / "README.md").read_text()
    assert "library_name: lerobot" in text and "- local/fetch_push" in text
    assert '`flow_schedule` | `"curved"`' in text and "No evaluation results" in text
    info = tmp_path / "eval_info.json"
    info.write_text(json.dumps({"overall": {"pc_success": 42.0, "n_episodes": 10}}))
    hub.card_main(["--checkpoint", str(d), "--eval-info", str(info)])
    text = (d / "README.md").read_text()
    assert "| overall | 10 | 42.0 |" in text and "- local/fetch_push" in text  # dataset kept


def test_push_offline_fails_at_once_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    d = _checkpoint(tmp_path)
    before = _digest(d)
    api = FakeApi()
    with pytest.raises(
        hub.HubUnavailableError, match=r"offline.*kept unchanged.*curveflow-push --checkpoint"
    ):
        hub.push_checkpoint(d, "user/policy", api=api)
    assert api.calls == [] and _digest(d) == before
    with pytest.raises(SystemExit, match="curveflow-push: The Hugging Face Hub is offline"):
        hub.push_main(["--checkpoint", str(d), "--repo-id", "user/policy"])


def test_push_rejects_non_checkpoints(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing"):
        hub.push_checkpoint(tmp_path, "user/policy", api=FakeApi())
    with pytest.raises(ValueError, match="user/name"):
        hub.push_checkpoint(_checkpoint(tmp_path), "policy", api=FakeApi())


def test_push_online_uploads_the_folder_with_its_card(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "0")
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_OFFLINE", False)
    d = _checkpoint(tmp_path)
    before = _digest(d)
    api = FakeApi()
    url = hub.push_checkpoint(d, "user/policy", private=True, api=api)
    assert url == "https://hub.example/user/policy"
    (name0, create), (name1, upload) = api.calls
    assert name0 == "create_repo" and create == {"repo_id": "user/policy", "private": True, "exist_ok": True}
    assert name1 == "upload_folder" and upload["folder_path"] == str(d) and upload["repo_type"] == "model"
    assert "*.safetensors" in upload["allow_patterns"] and "*.md" in upload["allow_patterns"]
    assert "user/policy" in (d / "README.md").read_text() and _digest(d) == before | {
        "curveflow_card.json": _digest(d)["curveflow_card.json"]
    }


def test_card_says_a_checkpoint_without_rotation_is_equivariant_to_translations_at_most():
    turned = hub.render_model_card({"type": "curveflow", "use_canonical": True, "canonical_origin": "state"})
    plain = hub.render_model_card({"type": "curveflow", "use_canonical": False, "canonical_origin": "state"})
    assert "at most translations" in plain and "no rotation" in plain
    assert "at most translations" not in turned
