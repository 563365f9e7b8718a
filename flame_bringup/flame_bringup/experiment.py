"""`./flame experiment`: the grid methods × tasks (FLAME Table II) and ablation curves (Fig. 5).

Every cell is one full run (`flame_bringup.benchmark`), in its own folder under the
experiment's; demonstrations are recorded once and shared by all cells. Ablation flags that
list several values (`--clients 2 4 8`) add that axis to the grid and draw its curve. A cell
already finished in the experiment's folder is reused, and the folder's table covers every cell
run there with the same axes, so a grid can be run in parts.
`--attacks none sign_flip … --attackers K` adds an axis of Byzantine attacks (`flame_client.attacks`):
the table then puts each attacked cell beside the same method's clean one, with the relative change
in test RMSE, and a bar chart shows them.
"""

from __future__ import annotations

import itertools
import json
import statistics
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from flame_bringup.paper import TASK_ORDER, method_name, paper_cell, paper_figures  # noqa: E402
from flame_bringup.presets import PRESETS, axis_knobs, default_settings, knob_overrides  # noqa: E402
from flame_bringup.report import (  # noqa: E402
    METRIC_DEFINITIONS,
    byzantine_record,
    cost_cells,
    fmt_pair,
    privacy_cells,
    run_code,
    test_cells,
)
from flame_client.attacks import NO_ATTACK, SCALED_ATTACKS  # noqa: E402
from flame_server.run_records import FinalEvaluation, load_rounds  # noqa: E402
from flame_sim.tasks import TASKS  # noqa: E402
from flame_transport.provenance import describe_code  # noqa: E402

ABLATIONS = {axis: k.name for axis, k in axis_knobs().items()}  # axis name -> the preset setting it sweeps
ATTACK_AXIS = "attack"
SEED_AXIS = "seed"
# Student's t, two-sided 95 %, by degrees of freedom (no scipy here); beyond the table, the normal's.
T_975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228,
         15: 2.131, 20: 2.086, 30: 2.042}
SEEDED_FIGURES = ("rmse", "mse_raw", "rmse_raw", "success", "success_episodes")
COST_FIGURES = ("wall_s", "mb_per_round")  # report.cost_cells; over seeds, their mean
# Knobs that leave a cell the paper's experiment (which labels train it, which seed): its bar gets the paper's tick.
BESIDE_THE_PAPER = {"labels", "seed"}
# Knobs whose values span decades: their curves read on a log axis.
LOG_AXES = ("learning_rate", "weight_decay")


def _cell_name(task: str, strategy: str, knobs: dict) -> str:
    return "-".join([task, strategy] + [str(v) if k == ATTACK_AXIS else f"{k}-{v}" if isinstance(v, str)
                                        else f"{k}{v}" for k, v in knobs.items()])


def _attack_overrides(args, attack: str) -> dict:
    """A cell's Byzantine robots: none in a clean cell; otherwise --attackers of them, with
    --attack-scale where the attack takes a scale."""
    if attack == NO_ATTACK:
        return {"attack": NO_ATTACK, "attackers": 0}
    return {"attack": attack, "attackers": args.attackers or 0,
            "attack_scale": args.attack_scale if attack in SCALED_ATTACKS else None}


def run_experiment(args) -> int:
    from flame_bringup.benchmark import run_flame

    unknown = [t for t in args.tasks if t not in TASKS]
    if unknown:
        raise SystemExit(f"flame experiment: unknown task(s) {', '.join(unknown)}; known: {', '.join(TASKS)}")
    base = PRESETS[args.preset]
    if not args.attacks and (args.attackers is not None or args.attack_scale is not None):
        raise SystemExit("flame experiment: --attackers and --attack-scale need --attacks "
                         "(e.g. --attacks none sign_flip)")
    if args.seeds and args.seed:
        raise SystemExit("flame experiment: --seed and --seeds: give the seeds with --seeds alone")
    axes = {ATTACK_AXIS: args.attacks} if args.attacks else {}
    axes.update({axis: values for axis, name in ABLATIONS.items() if (values := getattr(args, name, None))})
    if args.seeds:
        axes[SEED_AXIS] = list(dict.fromkeys(args.seeds))
    grid = list(itertools.product(args.tasks, args.strategies, *axes.values()))
    # Every cell's preset first: a bad combination stops the experiment before its first run, not hours in.
    cells = []
    for task, strategy, *values in grid:
        knobs = dict(zip(axes, values))
        attack = _attack_overrides(args, knobs[ATTACK_AXIS]) if ATTACK_AXIS in knobs else {}
        try:
            preset = base.with_overrides(task=task, strategy=strategy, eval_mode="ros" if args.eval_over_ros else None,
                                         strategy_args=json.dumps(args.strategy_args.get(strategy, {})),
                                         **{**knob_overrides(args, sweep=True),
                                            **{ABLATIONS[k]: v for k, v in knobs.items() if k in ABLATIONS}, **attack})
        except ValueError as err:
            raise SystemExit(f"flame experiment: {_cell_name(task, strategy, knobs)}: {err}") from None
        cells.append((task, strategy, knobs, preset))
    out = Path(args.out or f"runs/experiment-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    if args.table_only and not out.is_dir():
        raise SystemExit(f"flame experiment --table-only: no experiment folder {out}")
    out.mkdir(parents=True, exist_ok=True)
    print(f"FLAME experiment ({args.preset} preset): {len(grid)} run(s) -> {out}")
    names = {_cell_name(task, strategy, knobs) for task, strategy, knobs, _preset in cells}
    earlier = _earlier_results(out)
    others = [r["run"] for r in _same_axes(earlier, axes) if r["run"] not in names]
    if others:
        print(f"the table also covers {len(others)} cell(s) run in {out} before: {', '.join(others)}")
    results, not_run = [], []
    for i, (task, strategy, knobs, preset) in enumerate(cells, 1):
        name = _cell_name(task, strategy, knobs)
        evaluation = _finished_run(out / name, preset)
        if evaluation is not None:
            print(f"\n=== run {i}/{len(grid)}: {name}: finished before in {out / name}, reused ===", flush=True)
        elif args.table_only:
            not_run.append(name)
            continue
        else:
            print(f"\n=== run {i}/{len(grid)}: {name} ===", flush=True)
            try:
                evaluation = run_flame(preset, out / name, Path(args.bags), seed=knobs.get(SEED_AXIS, args.seed))
            except RuntimeError as err:
                print(f"flame experiment: {name} failed: {err}", file=sys.stderr)
                return 1
        results.append({"task": task, "strategy": strategy, "knobs": knobs, "run": name,
                        "clients": preset.fleet.clients, "byzantine": byzantine_record(preset),
                        "code": run_code(out / name), **test_cells(evaluation), **cost_cells(out / name),
                        **privacy_cells(preset)})
        # Written after every cell, so an experiment cut short still has the table of what it ran.
        every_cell = _merged(earlier, results)
        (out / "results.json").write_text(json.dumps(every_cell, indent=1) + "\n")
        table = write_table(out, _same_axes(every_cell, axes), args.preset, axes)
    if not_run:
        print(f"\nnot run yet (--table-only): {', '.join(not_run)}")
    if not results:
        raise SystemExit(f"flame experiment --table-only: none of the grid's {len(grid)} cells has finished in {out}")
    print(f"\ntable: {table}")
    print(table.read_text())
    return 0


def _earlier_results(out: Path) -> list[dict]:
    """The finished cells experiments wrote to this folder before, whatever their axes: an experiment
    folder accumulates, so a grid can be run in parts (e.g. a few methods under more attacks) into one
    table, and a run with other axes in the same folder keeps the cells it does not tabulate."""
    try:
        earlier = json.loads((out / "results.json").read_text())
    except (OSError, ValueError):
        return []
    return [r for r in earlier if isinstance(r, dict) and (out / str(r.get("run", "")) / "report.md").exists()]


def _same_axes(results: list[dict], axes: dict) -> list[dict]:
    """The cells one table holds: those varied along the same axes."""
    return [r for r in results if set(r.get("knobs", {})) == set(axes)]


def _merged(earlier: list[dict], results: list[dict]) -> list[dict]:
    """The folder's cells in the order they were first run, each with its latest result."""
    latest = {r["run"]: r for r in results}
    return [latest.pop(r["run"], r) for r in earlier] + list(latest.values())


def _finished_run(run_dir: Path, preset) -> FinalEvaluation | None:
    """The evaluation of a run of this very preset that finished in `run_dir` before (an experiment
    started again on its folder goes on where it stopped), or None."""
    try:
        recorded = json.loads((run_dir / "preset.json").read_text())
        # A knob newer than the run is the setting the run had when it is at its default.
        same = {**json.loads(json.dumps(default_settings())), **recorded} == json.loads(json.dumps(preset.settings()))
        return FinalEvaluation.load(run_dir) if same and (run_dir / "report.md").exists() else None
    except (OSError, ValueError, TypeError):
        return None


def _code_lines(results: list[dict]) -> list[str]:
    """Which revision made which cells (from each run's run.json; cells run before it was kept: unknown)."""
    by_code: dict[str, list[str]] = {}
    for r in results:
        code = r.get("code") or {}
        by_code.setdefault(describe_code(code) if code else "not recorded (a run before revisions were kept)",
                           []).append(r["run"])
    return [f"- {code}: {', '.join(runs)}" for code, runs in by_code.items()]


def t_interval(values: list[float]) -> tuple[float, float]:
    """The mean and the half-width of its two-sided 95 % Student-t confidence interval (NaN for one value)."""
    n = len(values)
    mean = sum(values) / n
    if n < 2:
        return mean, float("nan")
    sd = (sum((v - mean) ** 2 for v in values) / (n - 1)) ** 0.5
    t = T_975.get(n - 1) or next((T_975[df] for df in sorted(T_975) if df >= n - 1), 1.960)
    return mean, t * sd / n ** 0.5


def over_seeds(results: list[dict]) -> list[dict]:
    """The cells that differ only in their seed, as one: each figure the mean over seeds of the seed's
    figure with its 95 % confidence interval in place of the spread, `seeds` how many."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        rest = {k: v for k, v in r["knobs"].items() if k != SEED_AXIS}
        groups.setdefault((r["task"], r["strategy"], tuple(rest.items())), []).append(r)
    merged = []
    for (task, strategy, rest), cells in groups.items():
        merged.append({**cells[0], "task": task, "strategy": strategy, "knobs": dict(rest), "seeds": len(cells),
                       "run": ", ".join(c["run"] for c in cells),
                       **{key: t_interval([c[key][0] for c in cells]) for key in SEEDED_FIGURES
                          if all(c.get(key) is not None for c in cells)},  # older runs lack newer figures
                       **{key: statistics.mean(c[key] for c in cells) if all(c.get(key) is not None for c in cells)
                          else None for key in COST_FIGURES}})
    return merged


def write_table(out: Path, results: list[dict], preset: str, axes: dict) -> Path:
    """table.md: Table II twice, in the paper's metrics beside the paper's rows, then in ours; and
    the plots of the grid's axes. Over a seed axis, each cell is the mean over its seeds."""
    runs = results
    if SEED_AXIS in axes:
        results, axes = over_seeds(results), {k: v for k, v in axes.items() if k != SEED_AXIS}
    tasks = [t for t in TASK_ORDER if any(r["task"] == t for r in results)]
    attacked = ATTACK_AXIS in axes
    lines = [f"# FLAME experiment — {preset} preset", "",
             "Test environments at the best validation round. Paper: FLAME Table II (400 clients × 100 "
             "demonstrations, 30 rounds × 50 epochs).", "", *[f"- {line}" for line in METRIC_DEFINITIONS], ""]
    if attacked:
        lines += ["Attack: what the attacking robots send (flame_client.attacks); attackers: how many of the robots, "
                  "the last ones. RMSE vs clean: the change in test RMSE against the same method and settings "
                  "without an attack.", ""]
    if runs is not results:
        lines += [f"Seeds: {', '.join(str(s) for s in dict.fromkeys(r['knobs'][SEED_AXIS] for r in runs))}. Our "
                  "figures are the mean over seeds of each seed's figure (a seed's success: over its test episodes) "
                  "± the half-width of its 95 % Student-t confidence interval over seeds; the paper's rows keep "
                  "their ± (the std of the test episodes pooled). A cell run with one seed gives its figure alone "
                  "(\"(one seed)\"): one seed has no interval.", ""]
    lines += ["## The paper's metrics", ""]
    lines += _table(results, tasks, axes, [("MSE ×1e−2 (ELSA)", "mse_raw"), ("√MSE ×1e−2 (ELSA)", "rmse_raw")],
                    ("success ± episodes", "success_episodes"),
                    with_paper=True)
    lines += ["", "## Our metrics", ""]
    lines += _table(results, tasks, axes, [("RMSE ×1e−2 (scaled)", "rmse")], ("success ± envs", "success"),
                    with_paper=False)
    if len(tasks) * len({r["strategy"] for r in results}) > 1:
        lines += ["", f"![Table II]({plot_table(out, results, tasks).name})"]
    for axis, values in axes.items():
        if len(values) > 1:
            plot = plot_attacks(out, results) if axis == ATTACK_AXIS else plot_ablation(out, results, axis)
            lines += ["", f"![{axis}]({plot.name})"]
    if not attacked and any(len(values) > 1 for values in axes.values()):
        plot = plot_validation_per_round(out, runs, axes)
        if plot is not None:
            lines += ["", "Validation success round by round, which the best round is chosen on (each point the mean "
                      "over its seeds, each seed a thin line):", "", f"![validation per round]({plot.name})"]
    lines += ["", "## Cost", "",
              "Wall time of a run's rounds and evaluations (recording apart: the cells share their bags), and "
              "megabytes a round moved (the model out, every reply in; median over the rounds), each the mean over "
              "seeds; — where the run is older than the figure.", ""]
    lines += _cost_table(results, tasks, axes)
    if (not attacked and any(len(values) > 1 for values in axes.values())
            and any(r.get("wall_s") is not None for r in results)):
        lines += ["", f"![success against minutes]({plot_success_against_minutes(out, results, axes).name})"]
    if any("privacy" in r for r in results):
        lines += ["", "## Privacy", "",
                  "What each cell guarantees (flame_server.privacy): every update clipped to the L2 norm C on its "
                  "robot and Gaussian noise of σ·C added to their sum each round give client-level (ε, δ)-DP over "
                  "the run's rounds (Rényi accounting, no amplification by sampling counted: an upper bound); ∞ "
                  "where there is no noise. Secure aggregation: the aggregator saw only each round's sum.", ""]
        lines += _privacy_table(results, axes)
    lines += ["", "## Code", "", *_code_lines(runs)]
    path = out / "table.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _cost_table(results: list[dict], tasks: list[str], axes: dict) -> list[str]:
    lines = _header(axes, [f"{label} {t}" for label in ("minutes", "MB / round") for t in tasks])
    for strategy, knobs, cells in _rows(results):
        row = ([method_name(strategy), *_knob_cells(knobs, next(iter(cells.values())))]
               + [_figure(cells.get(t, {}).get("wall_s"), 60, ".1f") for t in tasks]
               + [_figure(cells.get(t, {}).get("mb_per_round"), 1, ".1f") for t in tasks])
        lines.append("| " + " | ".join(row) + " |")
    return lines


def _privacy_table(results: list[dict], axes: dict) -> list[str]:
    lines = _header(axes, ["task", "clip C", "noise σ", "rounds", "ε", "δ", "secure aggregation"])
    for strategy, knobs, cells in _rows(results):
        for task, cell in cells.items():
            dp = cell.get("privacy") or {"dp_clip": 0.0, "secure_aggregation": "off"}
            clipped = bool(dp["dp_clip"])
            guarantee = ([f"{dp['dp_clip']:g}", f"{dp['dp_noise']:g}", str(dp["rounds"]),
                          "∞" if dp["epsilon"] is None else f"{dp['epsilon']:.3g}", f"{dp['delta']:g}"]
                         if clipped else ["—"] * 5)
            lines.append("| " + " | ".join([method_name(strategy), *_knob_cells(knobs, cell), task, *guarantee,
                                            dp["secure_aggregation"]]) + " |")
    return lines


def _axis_columns(axes: dict) -> list[str]:
    return [c for axis in axes for c in (("attack", "attackers") if axis == ATTACK_AXIS else (axis,))]


def _header(axes: dict, figures: list[str]) -> list[str]:
    header = ["method", *_axis_columns(axes), *figures]
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]


def _rows(results: list[dict], strategy: str | None = None):
    """(strategy, knobs, {task: cell}) for each method (or the one given) and knob setting the results hold."""
    for method in [strategy] if strategy else dict.fromkeys(r["strategy"] for r in results):
        for knobs in [dict(k) for k in dict.fromkeys(tuple(r["knobs"].items()) for r in results)]:
            cells = {r["task"]: r for r in results if r["strategy"] == method and r["knobs"] == knobs}
            if cells:
                yield method, knobs, cells


def _figure(value: float | None, unit: float, spec: str) -> str:
    return "—" if value is None else format(value / unit, spec)


def _table(results: list[dict], tasks: list[str], axes: dict, offline: list[tuple[str, str]], online: tuple[str, str],
           with_paper: bool) -> list[str]:
    """Methods (and knob settings) × tasks, the offline figures and one online figure per task; under each
    method the paper's row where it has one (its one offline figure under each reading)."""
    attacked = ATTACK_AXIS in axes and not with_paper
    lines = _header(axes, [f"{label} {t}" for label, _key in offline for t in tasks]
                    + [f"{online[0]} {t}" for t in tasks] + ([f"RMSE vs clean {t}" for t in tasks] if attacked else []))
    for strategy in dict.fromkeys(r["strategy"] for r in results):
        for _strategy, knobs, cells in _rows(results, strategy):
            row = ([method_name(strategy), *_knob_cells(knobs, next(iter(cells.values())))]
                   + [_seeded_pair(cells[t].get(key)) if t in cells else "—" for _label, key in offline for t in tasks]
                   + [_seeded_pair(cells[t].get(online[1])) if t in cells else "—" for t in tasks])
            if attacked:
                row += [_vs_clean(results, cells[t]) if t in cells else "—" for t in tasks]
            lines.append("| " + " | ".join(row) + " |")
        paper = [paper_cell(strategy, t) for t in tasks]
        if with_paper and any(p[0] != "—" for p in paper):
            lines.append("| " + " | ".join([f"*paper {method_name(strategy)}*", *([""] * len(_axis_columns(axes)))]
                                           + [p[0] for _reading in offline for p in paper] + [p[1] for p in paper])
                         + " |")
    return lines


def _seeded_pair(pair) -> str:
    """A figure ± its spread; over seeds, a cell of one seed has a mean and no interval (NaN)."""
    if pair is not None and pair[0] == pair[0] and pair[1] != pair[1]:
        return f"{pair[0]:.2f} (one seed)"
    return fmt_pair(pair)


def plot_table(out: Path, results: list[dict], tasks: list[str]) -> Path:
    """Table II as bars: per task, each method's MSE (ELSA) and success ± episodes, the paper's
    figure as a black tick on the same method's bar."""
    rows = list(dict.fromkeys((r["strategy"], tuple(r["knobs"].items())) for r in results))
    fig, axes = plt.subplots(2, len(tasks), figsize=(3.2 * len(tasks) + 1, 6.4), dpi=110, squeeze=False)
    for column, task in enumerate(tasks):
        for line, (key, label, paper_index) in enumerate((("mse_raw", "MSE ×1e−2 (ELSA)", 0),
                                                           ("success_episodes", "success", 2))):
            ax = axes[line][column]
            for x, (strategy, knobs) in enumerate(rows):
                cell = next((r for r in results if r["task"] == task and r["strategy"] == strategy
                             and tuple(r["knobs"].items()) == knobs), None)
                figure = cell.get(key) if cell else None
                if figure is not None and figure[0] == figure[0]:
                    ax.bar(x, figure[0], 0.7, yerr=figure[1], capsize=2, color=f"C{x % 10}")
                paper = paper_figures(strategy, task)
                if paper is not None and set(dict(knobs)) <= BESIDE_THE_PAPER:
                    ax.errorbar(x, paper[paper_index], yerr=paper[paper_index + 1], fmt="_", color="black",
                                markersize=18, capsize=3, label="paper" if x == 0 else None)
            ax.set_xticks(range(len(rows)), [", ".join([method_name(s)] + [f"{k} {v}" for k, v in k_])
                                             for s, k_ in rows], rotation=35, ha="right", fontsize=7)
            ax.grid(alpha=0.3, axis="y")
            if line == 0:
                ax.set_title(task, fontsize=9)
            if column == 0:
                ax.set_ylabel(label)
    for ax in axes.flat:  # once, in the first panel that has the paper's figures
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
            break
    return _saved(fig, "Table II: ours (bars) and the paper's (black)", out / "table_ii.png")


def _knob_cells(knobs: dict, result: dict) -> list[str]:
    cells = []
    for axis, value in knobs.items():
        if axis == ATTACK_AXIS:
            byzantine = result["byzantine"]
            scale = "" if byzantine["scale"] is None else f" ×{byzantine['scale']:g}"
            cells += [f"{value}{scale}", f"{byzantine['attackers']} of {result.get('clients', '?')}"
                      if byzantine["attackers"] else "0"]
        else:
            cells.append(str(value))
    return cells


def _clean_twin(results: list[dict], result: dict) -> dict | None:
    """The run with the same task, method and other knobs as `result`, without an attack."""
    clean = {**result["knobs"], ATTACK_AXIS: NO_ATTACK}
    return next((r for r in results if r["task"] == result["task"] and r["strategy"] == result["strategy"]
                 and r["knobs"] == clean), None)


def _vs_clean(results: list[dict], result: dict) -> str:
    clean = _clean_twin(results, result)
    if clean is None or result["knobs"][ATTACK_AXIS] == NO_ATTACK:
        return "—" if clean is None else "(clean)"
    return f"{round(100 * (result['rmse'][0] / clean['rmse'][0] - 1)):+d} %"  # an int: never "-0 %"


def plot_attacks(out: Path, results: list[dict]) -> Path:
    """Test RMSE and success per method, one bar per attack (the attack axis's values, clean first)."""
    attacks = list(dict.fromkeys(r["knobs"][ATTACK_AXIS] for r in results))
    groups = list(dict.fromkeys((r["task"], r["strategy"], tuple((k, v) for k, v in r["knobs"].items()
                                                                 if k != ATTACK_AXIS)) for r in results))
    fig, (left, right) = plt.subplots(1, 2, figsize=(max(9, 1.6 * len(groups)), 3.8), dpi=110)
    width = 0.8 / len(attacks)
    for i, attack in enumerate(attacks):
        rmse, success, xs = [], [], []
        for x, (task, strategy, others) in enumerate(groups):
            match = next((r for r in results if (r["task"], r["strategy"]) == (task, strategy)
                          and r["knobs"] == {**dict(others), ATTACK_AXIS: attack}), None)
            if match is not None:
                xs.append(x + (i - (len(attacks) - 1) / 2) * width)
                rmse.append(match["rmse"])
                success.append(match["success"])
        right.bar(xs, [m for m, _ in rmse], width, yerr=[s for _, s in rmse], capsize=2, label=attack)
        left.bar(xs, [m for m, _ in success], width, yerr=[s for _, s in success], capsize=2, label=attack)
    labels = [", ".join([method_name(strategy)] + ([task] if len({g[0] for g in groups}) > 1 else [])
                        + [f"{k} {v}" for k, v in others]) for task, strategy, others in groups]
    for ax, ylabel in ((left, "test success"), (right, "test RMSE ×1e−2")):
        ax.set_xticks(range(len(groups)), labels, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3, axis="y")
    right.legend(fontsize=7, title="attack", title_fontsize=7)
    attackers = max(r["byzantine"]["attackers"] for r in results)
    title = f"Byzantine robots: {attackers} of {results[0].get('clients', '?')} attacking"
    return _saved(fig, title, out / "attacks.png")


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
    _paper_success_lines(left, results)
    left.set_ylabel("test success")
    right.set_ylabel("test RMSE ×1e−2")
    for ax in (left, right):
        ax.set_xlabel(axis)
        ax.grid(alpha=0.3)
        if axis in LOG_AXES and all(r["knobs"][axis] > 0 for r in results):
            ax.set_xscale("log")
    left.legend(fontsize=7)
    return _saved(fig, f"Ablation: {axis}", out / f"ablation_{axis}.png")


def _saved(fig, title: str, path: Path) -> Path:
    """A figure titled, laid out, written to `path` and closed."""
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _paper_success_lines(ax, results: list[dict]) -> None:
    """The paper's test success of each method and task the results hold, as a dashed line to read
    our points against (its scale: 400 robots × 100 demonstrations, 30 rounds × 50 epochs)."""
    for i, (task, strategy) in enumerate(dict.fromkeys((r["task"], r["strategy"]) for r in results)):
        paper = paper_figures(strategy, task)
        if paper is not None:
            ax.axhline(paper[2], linestyle="--", linewidth=1, color=f"C{(i + 5) % 10}",
                       label=f"paper: {task}, {method_name(strategy)} {paper[2]:.2f}")


def _validation_success(run_dir: Path) -> dict[int, float]:
    """Each evaluated round's validation success in the cell's round records (none where they are not kept)."""
    try:
        rounds = load_rounds(run_dir)
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    summaries = {r.round: r.central.summary() for r in rounds if r.round > 0 and r.central is not None}
    return {server_round: s["val_success"] for server_round, s in summaries.items() if "val_success" in s}


def plot_validation_per_round(out: Path, runs: list[dict], axes: dict) -> Path | None:
    """Each point of an ablation grid's validation success per round: the mean over its seeds (over the rounds
    every seed has), each seed a thin line of the same colour; None where no cell kept its rounds."""
    varied = [axis for axis, values in axes.items() if len(values) > 1]
    points: dict[tuple, list[dict[int, float]]] = {}
    for r in runs:
        curve = _validation_success(out / r["run"])
        if curve:
            point = (r["task"], r["strategy"], *(r["knobs"].get(a) for a in varied))
            points.setdefault(point, []).append(curve)
    if not points:
        return None
    fig, ax = plt.subplots(figsize=(9, 4.2), dpi=110)
    for i, ((task, strategy, *values), curves) in enumerate(points.items()):
        colour = f"C{i % 10}"
        for curve in curves:
            ax.plot(list(curve), list(curve.values()), color=colour, alpha=0.25, linewidth=1)
        shared = sorted(set.intersection(*(set(c) for c in curves)))
        label = ", ".join([task, method_name(strategy)] + [f"{a} {v}" for a, v in zip(varied, values)])
        ax.plot(shared, [statistics.mean(c[k] for c in curves) for k in shared], color=colour, marker="o",
                label=f"{label} ({len(curves)} seed{'s' if len(curves) > 1 else ''})")
    _paper_success_lines(ax, runs)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("round")
    ax.set_ylabel("validation success")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    return _saved(fig, "Validation success per round", out / "validation_per_round.png")


def plot_success_against_minutes(out: Path, results: list[dict], axes: dict) -> Path:
    """What each point of an ablation grid costs: test success (± its interval over seeds) against the
    minutes of its rounds and evaluation on this machine, each point named by the knobs the grid varies."""
    varied = [axis for axis, values in axes.items() if len(values) > 1]
    fig, ax = plt.subplots(figsize=(9, 4.2), dpi=110)
    costed = [r for r in results if r.get("wall_s") is not None]
    for i, r in enumerate(costed):  # a legend entry each: near points' labels would overlap on the plot
        ax.errorbar(r["wall_s"] / 60, r["success"][0], yerr=r["success"][1], marker="os^Dv<>p"[i % 8], capsize=3,
                    linestyle="none", color=f"C{i % 10}", label=", ".join(f"{a} {r['knobs'][a]}" for a in varied))
    _paper_success_lines(ax, results)
    ax.set_xlabel("minutes (rounds and evaluation, this machine)")
    ax.set_ylabel("test success")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))
    return _saved(fig, "Test success against what it cost", out / "success_against_minutes.png")
