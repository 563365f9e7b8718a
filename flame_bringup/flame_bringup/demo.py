"""`./flame demo`: the FLAME benchmark end to end on this machine, from one command."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from flame_bringup.presets import PRESETS, Preset


def preset_from_args(args) -> Preset:
    """The named preset with the command line's overrides (the ablation knobs among them)."""
    try:
        return PRESETS[args.preset].with_overrides(
            task=args.task, strategy=args.strategy, clients=args.clients, demos_per_client=args.demos,
            local_epochs=args.epochs, rounds=args.rounds, eval_mode="ros" if args.eval_over_ros else None,
            strategy_args=args.strategy_args, attack=args.attack, attackers=args.attackers,
            attack_scale=args.attack_scale, robots_per_host=args.robots_per_host, augment=args.augment,
            image_norm=args.image_norm, gripper_input=args.gripper_input, image_pool=args.image_pool,
            learning_rate=args.learning_rate, weight_decay=args.weight_decay, state_dropout=args.state_dropout,
            tie_break=args.tie_break, eval_max_steps=args.eval_max_steps)
    except ValueError as err:
        raise SystemExit(f"flame: {err}")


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
