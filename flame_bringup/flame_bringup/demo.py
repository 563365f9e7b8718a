"""`./flame demo`: the FLAME benchmark end to end on this machine, from one command."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from flame_bringup.presets import PRESETS, Preset, knob_overrides


def preset_from_args(args) -> Preset:
    """The named preset with the command line's overrides (a flag per knob, presets.add_knob_options)."""
    try:
        return PRESETS[args.preset].with_overrides(
            task=args.task, strategy=args.strategy, strategy_args=args.strategy_args,
            eval_mode="ros" if args.eval_over_ros else None, **knob_overrides(args))
    except ValueError as err:
        raise SystemExit(f"flame: {err}") from None


def run_demo(args) -> int:
    from flame_bringup.benchmark import run_flame

    preset = preset_from_args(args)
    out = Path(args.out or f"runs/{time.strftime('%Y%m%d-%H%M%S')}")
    try:
        evaluation = run_flame(preset, out, Path(args.bags), seed=args.seed)
    except RuntimeError as err:
        print(f"flame demo: {err}", file=sys.stderr)
        return 1
    s = evaluation.summary
    print(f"best round {evaluation.best_round}: test RMSE {s['test_rmse']:.4f}, test success {s['test_success']:.2f}")
    return 0
