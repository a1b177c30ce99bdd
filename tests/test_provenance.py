"""Which code a measurement ran: the commit mark ignores the results a benchmark writes."""

import subprocess

from lerobot_curveflow.provenance import git_commit


def test_commit_mark_ignores_the_results_the_benchmark_writes(tmp_path):
    def git(*args):
        subprocess.run(["git", *args], cwd=tmp_path, check=True, capture_output=True)

    git("init", "-q")
    git("config", "user.email", "t@example.com")
    git("config", "user.name", "t")
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "table.md").write_text("old\n")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", ".")
    git("commit", "-q", "-m", "init")
    clean = git_commit(tmp_path)
    assert clean and not clean.endswith("+dirty") and clean != "unknown"
    (tmp_path / "results" / "table.md").write_text("new\n")  # what a run writes
    (tmp_path / "results" / "new.json").write_text("{}\n")
    assert git_commit(tmp_path) == clean
    (tmp_path / "code.py").write_text("x = 2\n")  # the code measured changed
    assert git_commit(tmp_path) == clean + "+dirty"
    git("checkout", "code.py")
    (tmp_path / "examples").mkdir()
    (tmp_path / "examples" / "new.py").write_text("y = 1\n")  # an untracked file counts too
    assert git_commit(tmp_path / "examples") == clean + "+dirty"
    assert git_commit(tmp_path.parent / "no-such-dir") == "unknown"
