"""The README's examples run as printed: every ```bash block of README.md is run here, unless the
line before it says why not (README, "The README's examples are tests": the convention, its markers).

A block's commands start together, each in its own process group, in a scratch folder of the test
(with the checkout's flame_bringup/ beside them, for its params files) and on a DDS domain of its
own. The block ends when its `until` command (default: the last) exits, which must be with 0, or
after its window; whatever still runs then is a node that serves until stopped: SIGINT must stop
it cleanly (exit 0; 130 for a `./flame demo` or `./flame experiment`, which say they stopped their
fleet), and no log may look like a crash.
"""

from __future__ import annotations

import re
import shlex
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from fleet import Fleet, Process

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
WINDOW_S = 30.0
CRASH_SIGNS = ("Traceback", "never retrieved", "Segmentation fault", "terminate called", "Aborted",
               "a callback failed")
FLEET_LAUNCHERS = ("./flame demo", "./flame experiment")  # stopped, they answer 130
NEVER_RUN = ("./flame test",)  # the suite itself
MARKER = re.compile(r"^<!--\s*(not-run|runs|file):\s*(.*?)\s*-->$")


@dataclass
class Block:
    line: int                      # where its fence opens in README.md
    commands: list[str]
    not_run: str = ""              # why it is not run
    window_s: float = WINDOW_S
    until: int = 0                 # 1-based; 0: the last command
    fast: bool = False             # the fast tier's representative
    files: dict[str, str] = field(default_factory=dict)

    @property
    def id(self) -> str:
        return f"README.md:{self.line}"


def _commands(body: list[str]) -> list[str]:
    """The block's commands: continuation lines joined, comments and `&` dropped."""
    commands, current = [], ""
    for raw in body:
        line = raw.rstrip()
        if line.endswith("\\"):
            current += line[:-1] + " "
            continue
        current += line
        command = current.strip()
        current = ""
        if command.startswith("#") or not command:
            continue
        command = re.sub(r"\s+#[^'\"]*$", "", command).strip()  # a trailing comment
        commands.append(command.removesuffix("&").strip())
    return commands


def readme_blocks(text: str) -> tuple[list[Block], dict[str, str]]:
    """The bash blocks, with what their markers say, and the files the `file:` blocks define."""
    lines, blocks, files = text.splitlines(), [], {}
    i = 0
    while i < len(lines):
        fence = re.match(r"^```(\w*)$", lines[i])
        if not fence or not fence.group(1):
            i += 1
            continue
        end = lines.index("```", i + 1)
        body = lines[i + 1:end]
        marker = MARKER.match(lines[i - 1].strip()) if i else None
        kind, value = (marker.group(1), marker.group(2)) if marker else ("", "")
        if kind == "file":
            files[value] = "\n".join(body) + "\n"
        elif fence.group(1) == "bash":
            block = Block(line=i + 1, commands=_commands(body))
            if kind == "not-run":
                assert value, f"README.md:{i}: say why the block is not run"
                block.not_run = value
            elif kind == "runs":
                for option in value.split():
                    key, _, arg = option.partition("=")
                    if key == "window":
                        block.window_s = float(arg.removesuffix("s"))
                    elif key == "until":
                        block.until = int(arg)
                    elif key == "fast":
                        block.fast = True
                    else:
                        raise AssertionError(f"README.md:{i}: unknown runs option '{option}'")
            blocks.append(block)
        i = end + 1
    return blocks, files


BLOCKS, FILES = readme_blocks(README.read_text())


def _params() -> list:
    params = []
    for block in BLOCKS:
        marks = [] if block.fast else [pytest.mark.slow]
        if block.not_run:
            marks.append(pytest.mark.skip(reason=f"not run: {block.not_run}"))
        params.append(pytest.param(block, id=block.id, marks=marks))
    return params


def test_the_readme_has_one_fast_runnable_block_and_says_why_others_do_not_run():
    assert sum(b.fast for b in BLOCKS) == 1
    assert all(b.commands for b in BLOCKS), [b.id for b in BLOCKS if not b.commands]
    assert any(not b.not_run for b in BLOCKS)


@pytest.mark.timeout(900)
@pytest.mark.parametrize("block", _params())
def test_a_readme_block_runs(block: Block, tmp_path):
    (tmp_path / "flame_bringup").symlink_to(ROOT / "flame_bringup")
    for name, text in FILES.items():
        (tmp_path / name).write_text(text)
    fleet = Fleet(tmp_path / "logs")
    commands = [c for c in block.commands if not c.startswith(NEVER_RUN)]
    try:
        processes = [_start(fleet, k, command, tmp_path) for k, command in enumerate(commands)]
        last = processes[(block.until or len(processes)) - 1]
        deadline = time.monotonic() + block.window_s
        while last.popen.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        if block.until:
            assert last.popen.poll() is not None, f"{last.name} did not finish in {block.window_s:g} s:\n" \
                                                  f"{last.log[-3000:]}"
        for process, command in zip(processes, commands):
            _check(process, command)
    finally:
        fleet.close()


def _start(fleet: Fleet, k: int, command: str, cwd: Path) -> Process:
    if command.startswith("./flame "):  # this checkout's, from the scratch folder
        command = shlex.quote(str(ROOT / "flame")) + command[len("./flame"):]
    return fleet.start(f"command_{k}", ["bash", "-c", f"cd {shlex.quote(str(cwd))} && exec {command}"])


def _check(process: Process, command: str) -> None:
    code = process.popen.poll()
    if code is None:  # still serving: it came up and stays up; now it must stop cleanly
        process.kill(signal.SIGINT)
        code = process.wait(timeout=60)
        expected = 130 if command.startswith(FLEET_LAUNCHERS) else 0
    else:
        expected = 0
    log = process.log
    assert code == expected, f"`{command}` exited {code}:\n{log[-3000:]}"
    signs = [sign for sign in CRASH_SIGNS if sign in log]
    assert not signs, f"`{command}`: {signs} in its log:\n{log[-3000:]}"
