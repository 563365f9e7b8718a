"""`./flame experiment`: the grid methods × tasks (FLAME Table II) and ablation curves (Fig. 5).

Every cell is one full run (`flame_bringup.benchmark`), in its own folder under the
experiment's; demonstrations are recorded once and shared by all cells. Ablation flags that
list several values (`--clients 2 4 8`) add that axis to the grid and draw its curve.
"""

from __future__ import annotations

import itertools
import json
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from flame_bringup.paper import TASK_ORDER, method_name, paper_cell  # noqa: E402
from flame_bringup.presets import PRESETS  # noqa: E402
from flame_bringup.report import test_cells  # noqa: E402
from flame_sim.tasks import TASKS  # noqa: E402

ABLATIONS = {"clients": "clients", "demos": "demos_per_client", "epochs": "local_epochs", "rounds": "rounds"}


def _cell_name(task: str, strategy: str, knobs: dict) -> str:
    return "-".join([task, strategy] + [f"{k}{v}" for k, v in knobs.items()])


def _fmt(pair) -> str:
    return f"{pair[0]:.2f} ± {pair[1]:.2f}"


def run_experiment(args) -> int:
    from flame_bringup.benchmark import run_flame

    unknown = [t for t in args.tasks if t not in TASKS]
    if unknown:
        raise SystemExit(f"flame experiment: unknown task(s) {', '.join(unknown)}; known: {', '.join(TASKS)}")
    base = PRESETS[args.preset]
    axes = {name: values for name in ABLATIONS if (values := getattr(args, name))}
    grid = list(itertools.product(args.tasks, args.strategies, *axes.values()))
    out = Path(args.out or f"runs/experiment-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    out.mkdir(parents=True, exist_ok=True)
    print(f"FLAME experiment ({args.preset} preset): {len(grid)} run(s) -> {out}")
    results = []
    for i, (task, strategy, *values) in enumerate(grid, 1):
        knobs = dict(zip(axes, values))
        try:
            preset = base.with_overrides(task=task, strategy=strategy, eval_mode="ros" if args.eval_over_ros else None,
                                         strategy_args=json.dumps(args.strategy_args.get(strategy, {})),
                                         **{ABLATIONS[k]: v for k, v in knobs.items()})
        except ValueError as err:
            raise SystemExit(f"flame experiment: {err}")
        name = _cell_name(task, strategy, knobs)
        print(f"\n=== run {i}/{len(grid)}: {name} ===", flush=True)
        try:
            evaluation = run_flame(preset, out / name, Path(args.bags), seed=args.seed)
        except RuntimeError as err:
            print(f"flame experiment: {name} failed: {err}", file=sys.stderr)
            return 1
        results.append({"task": task, "strategy": strategy, "knobs": knobs, "run": name,
                        **test_cells(evaluation)})
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    table = write_table(out, results, args.preset, axes)
    print(f"\ntable: {table}")
    print(table.read_text())
    return 0


def write_table(out: Path, results: list[dict], preset: str, axes: dict) -> Path:
    tasks = [t for t in TASK_ORDER if any(r["task"] == t for r in results)]
    lines = [f"# FLAME experiment — {preset} preset", "",
             "Test environments at the best validation round; ± is the standard deviation over test environments.",
             "Paper: FLAME Table II (400 clients × 100 demonstrations, 30 rounds × 50 epochs).", ""]
    header = ["method", *axes] + [f"RMSE ×1e−2 {t}" for t in tasks] + [f"success {t}" for t in tasks]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for strategy in dict.fromkeys(r["strategy"] for r in results):
        for knobs in [dict(k) for k in dict.fromkeys(tuple(r["knobs"].items()) for r in results)]:
            cells = {r["task"]: r for r in results if r["strategy"] == strategy and r["knobs"] == knobs}
            lines.append("| " + " | ".join([method_name(strategy), *map(str, knobs.values())]
                                           + [_fmt(cells[t]["rmse"]) if t in cells else "—" for t in tasks]
                                           + [_fmt(cells[t]["success"]) if t in cells else "—" for t in tasks]) + " |")
        paper = [paper_cell(strategy, t) for t in tasks]
        lines.append("| " + " | ".join([f"*paper {method_name(strategy)}*", *([""] * len(axes))]
                                       + [p[0] for p in paper] + [p[1] for p in paper]) + " |")
    for axis, values in axes.items():
        if len(values) > 1:
            lines += ["", f"![{axis}]({plot_ablation(out, results, axis).name})"]
    path = out / "table.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _curve_key(result: dict, axis: str) -> tuple:
    """What one ablation curve holds fixed: task, method and every other knob."""
    others = tuple((k, v) for k, v in result["knobs"].items() if k != axis)
    return result["task"], result["strategy"], others


def plot_ablation(out: Path, results: list[dict], axis: str) -> Path:
    """Fig. 5 style: test success and RMSE against one knob, one line per task, method and setting
    of the other knobs."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.6), dpi=110)
    for key in dict.fromkeys(_curve_key(r, axis) for r in results):
        task, strategy, others = key
        points = sorted(((r["knobs"][axis], r) for r in results if _curve_key(r, axis) == key), key=lambda p: p[0])
        xs = [x for x, _ in points]
        label = ", ".join([task, method_name(strategy)] + [f"{k} {v}" for k, v in others])
        left.errorbar(xs, [r["success"][0] for _, r in points], yerr=[r["success"][1] for _, r in points],
                      marker="o", capsize=3, label=label)
        right.errorbar(xs, [r["rmse"][0] for _, r in points], yerr=[r["rmse"][1] for _, r in points],
                       marker="o", capsize=3, label=label)
    left.set_ylabel("test success")
    right.set_ylabel("test RMSE ×1e−2")
    for ax in (left, right):
        ax.set_xlabel(axis)
        ax.grid(alpha=0.3)
    left.legend(fontsize=7)
    fig.suptitle(f"Ablation: {axis}")
    fig.tight_layout()
    path = out / f"ablation_{axis}.png"
    fig.savefig(path)
    plt.close(fig)
    return path
