"""What made a run: the git revision of the code, whether it had uncommitted changes, and the command.

Light on purpose (no torch, no rclpy): the `flame` command line imports it on every call.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

# Set by `./flame` for the processes it starts, so a run records the command a person typed.
COMMAND_ENV = "FLAME_COMMAND"
NOT_CODE = "docs"  # the design and the results: a change there is not a change of the code


def _git(root: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def provenance() -> dict:
    """The code a run is made by: the git revision of the checkout this process runs from, whether its
    tracked files had changes, and the command line (`./flame`'s, else this process's). docs/ holds no
    code, and a grid run from a checkout rewrites its tracked results there: changes under it do not count."""
    root = Path(os.environ.get("FLAME_ROOT") or Path(__file__).resolve().parent)
    revision = _git(root, "rev-parse", "HEAD")
    dirty = None if revision is None else bool(
        _git(root, "status", "--porcelain", "--untracked-files=no", "--", ":(top)", f":(exclude,top){NOT_CODE}"))
    command = os.environ.get(COMMAND_ENV) or " ".join(shlex.quote(a) for a in sys.argv)
    return {"revision": revision, "dirty": dirty, "command": command}


def describe_code(code: dict) -> str:
    """One line for a report: the revision (short, '+ changes' when dirty) and the command."""
    revision = code.get("revision")
    text = "unknown revision (not a git checkout)" if not revision else \
        revision[:12] + (" + uncommitted changes" if code.get("dirty") else "")
    return f"{text}; command `{code.get('command', '?')}`"
