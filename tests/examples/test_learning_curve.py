"""Which checkpoints of a run the learning-curve script evaluates, and the minutes it reads from the log."""

import importlib.util
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[2] / "examples" / "learning_curve.py"


def _load():
    spec = importlib.util.spec_from_file_location("learning_curve", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


lc = _load()
SAVED = [1000, 2000, 3000, 4000]
MINUTES = {1000: 4.0, 2000: 8.5, 3000: 12.0, 4000: 16.2}


def test_every_checkpoint_by_default():
    assert lc.choose_checkpoints(SAVED, MINUTES) == SAVED


def test_minute_marks_take_the_last_checkpoint_at_or_before_each():
    assert lc.choose_checkpoints(SAVED, MINUTES, at_minutes=[5, 10, 12, 60]) == [1000, 2000, 3000, 4000]
    assert lc.choose_checkpoints(SAVED, MINUTES, at_minutes=[3.9, 9, 11]) == [2000]


def test_steps_are_taken_exactly_and_a_missing_one_is_named():
    assert lc.choose_checkpoints(SAVED, MINUTES, at_steps=[4000, 1000]) == [1000, 4000]
    with pytest.raises(ValueError, match=r"\[2500\]"):
        lc.choose_checkpoints(SAVED, MINUTES, at_steps=[1000, 2500])
    with pytest.raises(ValueError, match="not both"):
        lc.choose_checkpoints(SAVED, MINUTES, at_minutes=[5], at_steps=[1000])


def test_minutes_from_the_training_log(tmp_path):
    log = tmp_path / "train.log"
    log.write_text(
        "INFO 2026-12-16 10:00:00 ot_train.py:1 Start offline training on a fixed dataset\n"
        "INFO 2026-12-16 10:04:30 ot_train.py:2 Checkpoint policy after step 1000\n"
        "INFO 2026-12-16 10:09:00 ot_train.py:2 Checkpoint policy after step 2000\n"
    )
    assert lc.minutes_at_steps(log) == {1000: 4.5, 2000: 9.0}
    log.write_text("nothing here\n")
    with pytest.raises(ValueError, match="Start offline training"):
        lc.minutes_at_steps(log)


def test_a_resumed_run_continues_from_its_latest_checkpoint_minutes(tmp_path):
    first, resumed = tmp_path / "train.log", tmp_path / "train_resume.log"
    first.write_text(
        "INFO 2026-12-16 10:00:00 ot_train.py:1 Start offline training on a fixed dataset\n"
        "INFO 2026-12-16 10:06:00 ot_train.py:2 Checkpoint policy after step 1000\n"
        "INFO 2026-12-16 10:12:00 ot_train.py:2 Checkpoint policy after step 2000\n"
        "INFO 2026-12-16 10:14:00 ot_train.py:3 step:2K smpl:70K loss:0.1\n"  # then stopped, lost
    )
    resumed.write_text(  # an hour later, from the 2000-step checkpoint
        "INFO 2026-12-16 11:15:00 ot_train.py:1 Start offline training on a fixed dataset\n"
        "INFO 2026-12-16 11:18:00 ot_train.py:2 Checkpoint policy after step 3000\n"
    )
    assert lc.minutes_at_steps(first, resumed) == {1000: 6.0, 2000: 12.0, 3000: 15.0}
    assert lc.minutes_at_steps(resumed) == {3000: 3.0}  # alone, it does not know what came before


def test_an_evaluation_made_by_the_same_command_is_read_not_run_again(tmp_path, monkeypatch):
    runs = []

    def fake_run(cmd, **kw):
        runs.append(cmd)
        out = Path(next(c.split("=", 1)[1] for c in cmd if c.startswith("--output_dir=")))
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval_info.json").write_text('{"overall": {"pc_success": 42.0}}')

    monkeypatch.setattr(lc.subprocess, "run", fake_run)
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "config.json").write_text("{}")
    where = dict(task="push", episodes=50, seed=1000, out=tmp_path / "eval" / "001000")
    assert lc.evaluate(ck, **where, extra=[]) == 42.0
    assert lc.evaluate(ck, **where, extra=[]) == 42.0 and len(runs) == 1
    assert lc.evaluate(ck, **where, extra=["--policy.n_action_steps=4"]) == 42.0 and len(runs) == 2
    assert lc.evaluate(ck, **{**where, "episodes": 20}, extra=["--policy.n_action_steps=4"]) == 42.0
    assert len(runs) == 3
    (ck / "model.safetensors").write_bytes(b"retrained")  # the same folder trained again: evaluated again
    assert lc.evaluate(ck, **{**where, "episodes": 20}, extra=["--policy.n_action_steps=4"]) == 42.0
    assert len(runs) == 4
    assert lc.evaluate(ck, **{**where, "episodes": 20}, extra=["--policy.n_action_steps=4"]) == 42.0
    assert len(runs) == 4
