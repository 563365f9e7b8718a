"""Draws the localisation probe's tables for scoop_with_spatula (FOLDER/locate_*.txt) as median error
against training scenes, into FOLDER/localisation.png.

    ./flame probe localisation-plot docs/results/beyond_paper/localisation
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402

ROW = re.compile(r"^\| (\d+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \| ([\d.]+) \|$")
GUESS = re.compile(r"^\| 0 \(guess the mean place\) \| ([\d.]+) \| [\d.]+ \| ([\d.]+) \|")
SETTING = re.compile(r"envs? ([\d-]+)(?:, tested on env (\d+))?, (\d+) px")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("folder", type=Path, help="where the probe's locate_*.txt are; the plot is written there")


def table(path: Path) -> tuple[str, list[tuple[int, float, float]], tuple[float, float] | None]:
    """(setting, rows of (scenes, handle, blade) medians, the mean guess's medians) of one probe's output."""
    lines = path.read_text().splitlines()
    found = SETTING.search(lines[0]) if lines else None
    if found is None:
        raise SystemExit(f"flame probe localisation-plot: {path} does not begin as the localisation probe's "
                         "output does (\"… envs 0-7, tested on env 400, 64 px: …\")")
    trained, tested, size = found.groups()
    setting = f"trained on env(s) {trained}, tested on env {tested or trained}, {size} px"
    rows = [(int(m[1]), float(m[2]), float(m[4])) for m in map(ROW.match, lines) if m]
    guess = next(((float(m[1]), float(m[2])) for m in map(GUESS.match, lines) if m), None)
    return setting, rows, guess


def run(args: argparse.Namespace) -> int:
    paths = sorted(args.folder.glob("locate_*.txt"))
    if not paths:
        raise SystemExit(f"flame probe localisation-plot: no locate_*.txt in {args.folder}")
    series: dict[str, list] = {}
    guesses: dict[str, tuple[float, float]] = {}
    for path in paths:
        setting, rows, guess = table(path)
        series.setdefault(setting, []).extend(rows)
        if guess is not None:
            guesses[setting] = guess
    figure, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for setting, rows in series.items():
        rows.sort()
        for ax, column in zip(axes, (1, 2)):
            line, = ax.plot([r[0] for r in rows], [r[column] for r in rows], "o-", label=setting)
            if setting in guesses:
                ax.axhline(guesses[setting][column - 1], color=line.get_color(), linestyle=":", linewidth=1)
    for ax, name in zip(axes, ("handle", "blade")):
        ax.set_xscale("log")
        ax.set_xlabel("training scenes (first frames)")
        ax.set_title(f"scoop_with_spatula {name}: median error on held-out scenes", fontsize=10)
        ax.axhline(1.0, color="grey", linewidth=0.8)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("cm (dotted: guessing the mean place)")
    axes[1].legend(fontsize=7, loc="upper right")
    figure.tight_layout()
    out = args.folder / "localisation.png"
    figure.savefig(out, dpi=120)
    plt.close(figure)
    print(f"wrote {out}")
    return 0
