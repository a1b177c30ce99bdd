"""Which code a measurement ran: the git commit of a checkout, for results files."""

from __future__ import annotations

import subprocess
from pathlib import Path


def git_commit(checkout: str | Path) -> str:
    """The short commit of the git checkout holding ``checkout``, with "+dirty" when a file other than its
    ``results/`` differs (benchmarks write their own tables there while they run, which says nothing about the
    code measured); "unknown" outside a checkout (an installed wheel) or without git."""
    here = Path(checkout)
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", ":(top)", ":(top,exclude)results"],
            cwd=here,
            capture_output=True,
            text=True,
        )
    except OSError:  # no git, or no such folder
        return "unknown"
    if head.returncode != 0:
        return "unknown"
    return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
