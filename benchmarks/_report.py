"""What every benchmark records about the code it measured (shared by the scripts in this folder)."""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any


def code_state() -> dict[str, Any]:
    """The commit and the files changed on top of it (a benchmark may measure work in progress)."""
    root = Path(__file__).resolve().parents[1]

    def git(*words: str) -> str:
        try:
            done = subprocess.run(["git", *words], cwd=root, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return ""
        return done.stdout.strip() if done.returncode == 0 else ""

    return {"commit": git("rev-parse", "HEAD"), "changed_files": git("status", "--porcelain").splitlines()}
