"""What a run records of the code that made it (smile.py's config.json in the repository; the results' records):
the git commit of the checkout and the versions of the libraries that compute. Imports no module of the project."""

import hashlib
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent.parent  # the repository


def git_commit() -> str:
    """HEAD of the repository's checkout, "-dirty" with uncommitted changes; "unknown" outside one."""
    try:
        git = lambda *a: subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True, timeout=5)  # noqa: E731
        head, dirty = git("rev-parse", "HEAD"), git("status", "--porcelain", "--untracked-files=no").stdout.strip()
        return head.stdout.strip() + ("-dirty" if dirty else "") if head.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def versions() -> dict:
    import gymnasium
    import numpy
    import torch

    return {"torch": torch.__version__, "gymnasium": gymnasium.__version__, "numpy": numpy.__version__}


def record() -> dict:
    """config.json's provenance keys."""
    return {"git_commit": git_commit(), "versions": versions()}


def file_sha256(path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()
