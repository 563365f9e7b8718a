"""The run folder's report: report.md (a Table-II-style table and the per-round figures) and
the per-round RMSE and success plots, from what the aggregator wrote."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from flame_bringup.paper import method_name, paper_cell  # noqa: E402
from flame_learning.evaluation import mean_std  # noqa: E402
from flame_learning.knobs import knob_values  # noqa: E402
from flame_learning.policy import NO_OBJECTS  # noqa: E402
from flame_server import privacy  # noqa: E402
from flame_server.run_records import FinalEvaluation, RoundRecord, RunIdentity, load_rounds  # noqa: E402
from flame_transport.provenance import describe_code  # noqa: E402

BYZANTINE_FILE = "byzantine.json"  # who attacked in a run, and how
TIE_BREAKS = {"lowest_rmse": "ties broken by the lowest validation RMSE",
              "first": "ties broken by the earliest round, as ELSA"}


def byzantine_record(preset) -> dict:
    """Which robots of a run carried out which attack (flame_client.attacks); none for a clean run."""
    byzantine = preset.byzantine
    return {"attack": byzantine.attack, "scale": None if byzantine.spec is None else byzantine.spec.scale,
            "attackers": byzantine.attackers, "robots": [f"robot_{e}" for e in preset.attacker_envs]}


def _object_head_words(preset) -> str:
    """Beyond the paper: the object head and the scenes it learns from, where the policy has one."""
    if preset.policy.aux_objects == NO_OBJECTS:
        return ""
    pretrained = (f", the encoder and head first trained on them alone for {preset.train.aux_pretrain_epochs} "
                  "epochs in round 1" if preset.train.aux_pretrain_epochs else "")
    return (f", object head {preset.policy.aux_objects} on {preset.train.aux_scenes} rendered scenes per robot "
            f"(loss weight {preset.train.aux_weight:g}{pretrained})")


def byzantine_line(preset) -> str:
    spec = preset.byzantine.spec
    if spec is None:
        return "none: every robot trains honestly."
    robots = ", ".join(f"robot_{e}" for e in preset.attacker_envs)
    return (f"{preset.byzantine.attackers} of {preset.fleet.clients} ({robots}) carry out {spec.describe()} "
            "(flame_client.attacks); the others train honestly.")


def privacy_line(preset) -> str:
    dp = preset.privacy
    secure = ("secure aggregation (SecAgg+ around FedAvg, flame_server.secure_aggregation): the aggregator saw only "
              "the sum of each round's updates, never one robot's." if dp.secure_aggregation == "on" else "")
    if not dp.dp_clip:
        return secure or "none."
    epsilon = privacy.epsilon(dp.dp_noise, preset.fleet.rounds)
    return (f"every update clipped to L2 norm {dp.dp_clip:g} on its robot, Gaussian noise of {dp.dp_noise:g} clipping "
            f"norms on their sum each round (Flower's client-side fixed clipping): (ε, δ) = ({epsilon:.3g}, "
            f"{privacy.DEFAULT_DELTA:g}) client-level after {preset.fleet.rounds} rounds (flame_server.privacy).")


def privacy_cells(preset) -> dict:
    """What a run guarantees, for the experiment's Privacy section: `privacy` with the clipping norm, the noise
    multiplier, ε at δ (None: clipping without noise, no guarantee) and secure aggregation; {} for a run with
    neither."""
    dp = preset.privacy
    if not dp.dp_clip and dp.secure_aggregation != "on":
        return {}
    epsilon = privacy.epsilon(dp.dp_noise, preset.fleet.rounds) if dp.dp_clip else math.inf
    return {"privacy": {"dp_clip": dp.dp_clip, "dp_noise": dp.dp_noise, "rounds": preset.fleet.rounds,
                        "epsilon": epsilon if math.isfinite(epsilon) else None,  # JSON has no infinity
                        "delta": privacy.DEFAULT_DELTA if dp.dp_clip else None,
                        "secure_aggregation": dp.secure_aggregation}}


ROUND_COLUMNS = ("round", "updates", "train loss", "clients' val RMSE", "val RMSE", "test RMSE", "test MSE (ELSA)",
                 "val success", "wall s")


def round_cells(record: RoundRecord) -> list[str]:
    """One round's record as the cells of ROUND_COLUMNS (the live table and report.md)."""
    fmt = lambda v: f"{v:.4f}" if isinstance(v, float) else "—"  # noqa: E731
    central = record.central.summary() if record.central is not None else {}
    return [str(record.round), str(record.updates_aggregated) if record.round else "—",
            fmt(record.train_metrics.get("train_loss")), fmt(record.evaluate_metrics.get("val_rmse")),
            fmt(central.get("val_rmse")), fmt(central.get("test_rmse")), fmt(central.get("test_mse_raw")),
            fmt(central.get("val_success")),
            f"{record.wall_s + record.evaluate_s:.1f}"]


# One line each, in every table that shows them.
METRIC_DEFINITIONS = (
    "MSE (ELSA): the paper's \"RMSE\", ELSA's validate_one_epoch — the mean over batches of 32 of the mean squared "
    "error on raw actions (joint velocities in rad/s, gripper 0/1), no square root; mean ± std over test environments.",
    "√MSE (ELSA): its square root, environment by environment; mean ± std over test environments. Which of the two the "
    "paper prints cannot be settled from its text: ELSA's README reports an MSE of 0.0066 for close_box FedAvg "
    "(30 rounds × 50 epochs) where the paper prints 6.24 ×1e−2, nearer √0.0066 = 8.1 ×1e−2 than 0.66 ×1e−2, so "
    "√MSE is the likelier reading; both stand beside the paper's figure.",
    "RMSE (scaled): ours — the root mean squared error on actions scaled to [−1, 1] by the Panda's velocity "
    "limits (gripper ±1); mean ± std over test environments.",
    "success ± episodes: the paper's ± — the std of the outcomes of all test episodes pooled, √(p(1−p)).",
    "success ± envs: the std over test environments of each environment's success rate.",
)


def test_cells(evaluation: FinalEvaluation) -> dict:
    """The figures at the best validation round on test (metrics x1e-2): mean ± std over test
    environments, and success over all test episodes pooled (the paper's ±)."""
    return {**split_cells(evaluation.test), "best_round": evaluation.best_round}


def cost_cells(run_dir: Path) -> dict:
    """What a run cost: `wall_s`, its rounds and evaluations (recording apart: an experiment's cells share their
    bags), and `mb_per_round`, what a round moved (the model out, every reply in), median over the rounds after
    the initial model's; None for runs from before replies' bytes were kept."""
    rounds = load_rounds(run_dir)
    wall = rounds_and_evaluation_s(rounds, FinalEvaluation.load(run_dir))
    trained = [r for r in rounds if r.round > 0]
    measured = trained and all(any(x.bytes_received is not None for x in r.replies) for r in trained)
    moved = [sum(p.bytes_published for p in r.pushes) + sum(x.bytes_received or 0 for x in r.replies)
             for r in trained] if measured else []
    return {"wall_s": wall, "mb_per_round": float(np.median(moved)) / 1e6 if moved else None}


def rounds_and_evaluation_s(rounds: list[RoundRecord], evaluation: FinalEvaluation | None) -> float:
    """Seconds a run folder's rounds and evaluations took, over every run of it (recording apart)."""
    return sum(r.wall_s + r.evaluate_s for r in rounds) + (evaluation.test_rollout_s if evaluation else 0.0)


def split_cells(test) -> dict:
    """A split's figures (evaluation.SplitResult), metrics x1e-2."""
    outcomes = [float(ok) for s in test.success.values() for ok in s]
    return {"rmse": mean_std(100 * v for v in test.rmse.values()),
            "mse_raw": mean_std(100 * v for v in test.mse_raw.values()),
            "rmse_raw": mean_std(100 * v ** 0.5 for v in test.mse_raw.values()),
            "success": mean_std(np.mean(s) for s in test.success.values()),
            "success_episodes": mean_std(outcomes), "episodes": len(outcomes), "envs": len(test.success)}


def other_rule_line(evaluation: FinalEvaluation) -> str:
    """What the other best-round rule picks, and its test figures where that is another round."""
    other = evaluation.other_rule
    if other is None:
        return "The other best-round rule was not applied (a run from before both were kept)."
    rule = f"By the other rule ({TIE_BREAKS[other.tie_break]}) the best round is"
    if other.test is None:
        return f"{rule} the same, {other.best_round}."
    cells = split_cells(other.test)
    return (f"{rule} **{other.best_round}**: test success {fmt_pair(cells['success_episodes'])} over "
            f"{cells['episodes']} episodes, MSE ×1e−2 (ELSA) {fmt_pair(cells['mse_raw'])}, RMSE ×1e−2 (scaled) "
            f"{fmt_pair(cells['rmse'])}.")


def fmt_pair(pair) -> str:
    """A (mean, std) cell; a dash where a run predates the figure (NaN or missing)."""
    if pair is None or any(v != v for v in pair):
        return "—"
    return f"{pair[0]:.2f} ± {pair[1]:.2f}"


def _series_value(record: RoundRecord, source: str, key: str) -> float | None:
    if source == "central":
        return record.central.summary().get(key) if record.central is not None else None
    return getattr(record, source).get(key)


def _plot(rounds: list[RoundRecord], out: Path, series: dict[str, tuple[str, str]], ylabel: str, title: str,
          best: int | None = None, best_value: float | None = None) -> Path:
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=110)
    for label, (source, key) in series.items():
        xs, ys = [], []
        for r in rounds:
            value = _series_value(r, source, key)
            if value is not None:
                xs.append(r.round)
                ys.append(value)
        if xs:
            ax.plot(xs, ys, marker="o", label=label)
    if best is not None and best_value is not None:
        ax.scatter([best], [best_value], marker="*", s=180, color="crimson", zorder=5, label=f"test, round {best}")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("round")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out


def _call(kwargs: dict) -> str:
    return ", ".join(f"{key}={value!r}" for key, value in kwargs.items())


def run_code(run_dir: Path) -> dict:
    """What made the run in `run_dir` (its run.json's provenance; empty for runs before it was kept)."""
    identity = RunIdentity.load(run_dir)
    return identity.code if identity is not None else {}


def _resumed_words(timings: dict, every_run_s: float) -> str:
    """For a run that resumed its folder, what all its runs cost (`every_run_s`, rounds_and_evaluation_s): this
    run's timings count only its own part."""
    before = timings.get("rounds_before", 0)
    if not before:
        return ""
    last = before - 1
    return (f" (resumed after {'the initial model' if last == 0 else f'round {last}'}; the rounds and evaluation of "
            f"every run of this folder: {every_run_s / 60:.1f} min)")


def write_report(run_dir: Path, preset, timings: dict) -> Path:
    rounds = load_rounds(run_dir)
    evaluation = FinalEvaluation.load(run_dir)
    cells = test_cells(evaluation)
    best = cells["best_round"]
    title = f"{preset.task}, {method_name(preset.strategy)}"
    rmse_png = _plot(rounds, run_dir / "rmse_per_round.png", {
        "clients' local validation": ("evaluate_metrics", "val_rmse"),
        "validation environments": ("central", "val_rmse"), "test environments": ("central", "test_rmse")},
        "action RMSE (normalised)", f"Offline: {title}")
    success_png = _plot(rounds, run_dir / "success_per_round.png", {
        "validation environments": ("central", "val_success")},
        "success rate", f"Online: {title}", best, cells["success"][0])
    paper_rmse, paper_success = paper_cell(preset.strategy, preset.task)
    fleet, train, protocol, size = preset.fleet, preset.train, preset.evaluation, preset.policy.image_size
    lines = [
        f"# FLAME on ROS 2 — {title} ({preset.name} preset)", "",
        f"{time.strftime('%Y-%m-%d %H:%M')}; record {timings['record_s']:.0f} s, federation and evaluation "
        f"{timings['federate_s']:.0f} s, total **{timings['total_s'] / 60:.1f} min**"
        f"{_resumed_words(timings, rounds_and_evaluation_s(rounds, evaluation))}.",
        "",
        f"{fleet.clients} robots ({fleet.clients_per_round} per round) × {fleet.demos_per_client} demonstrations, "
        f"{fleet.rounds} rounds × {train.local_epochs} local epochs, {size}×{size} images, "
        f"lr {train.learning_rate:g}, weight decay {train.weight_decay:g}, augmentation {train.augment}, "
        f"state dropout {train.state_dropout:g}{_object_head_words(preset)}. Validation envs "
        f"{protocol.validation_env_ids[0]}–{protocol.validation_env_ids[-1]}, test envs {protocol.test_env_ids[0]}–"
        f"{protocol.test_env_ids[-1]}, {protocol.rollouts_per_env} rollout(s) per environment "
        f"({evaluation.mode}).", "",
        f"Byzantine robots: {byzantine_line(preset)}", "",
        f"Privacy: {privacy_line(preset)}", "",
        f"Code: {describe_code(run_code(run_dir))}.", "",
        "## Result (Table II layout)", "",
        f"Best round on validation ({TIE_BREAKS[protocol.tie_break]}): **{best}**, reported on test "
        f"({cells['envs']} environments, {cells['episodes']} episodes of at most {protocol.eval_max_steps} steps).", "",
        "| method | MSE ×1e−2 (ELSA) | √MSE ×1e−2 (ELSA) | paper \"RMSE\" ×1e−2 | success ± episodes | "
        "paper success | RMSE ×1e−2 (scaled) | success ± envs |",
        "|---|---|---|---|---|---|---|---|",
        f"| {method_name(preset.strategy)} | {fmt_pair(cells['mse_raw'])} | {fmt_pair(cells['rmse_raw'])} | "
        f"{paper_rmse} | "
        f"{fmt_pair(cells['success_episodes'])} | {paper_success} | {fmt_pair(cells['rmse'])} | "
        f"{fmt_pair(cells['success'])} |", "",
        other_rule_line(evaluation), "",
        *[f"- {line}" for line in METRIC_DEFINITIONS], "",
        "The paper's numbers come from 400 clients × 100 demonstrations, 30 rounds × 50 epochs.", "",
        "## Rounds", "",
        "| " + " | ".join(ROUND_COLUMNS) + " |", "|" + "---|" * len(ROUND_COLUMNS),
    ]
    lines += ["| " + " | ".join(round_cells(r)) + " |" for r in rounds]
    per_env = evaluation.test
    lines += ["", "## Test environments at the best round", "",
              "| env | MSE ×1e−2 (ELSA) | √MSE ×1e−2 (ELSA) | RMSE ×1e−2 (scaled) | successes |",
              "|---|---|---|---|---|"]
    for env, rmse in per_env.rmse.items():
        outcomes = per_env.success.get(env, [])
        mse = per_env.mse_raw.get(env)
        raw = "— | —" if mse is None else f"{100 * mse:.2f} | {100 * mse ** 0.5:.2f}"
        lines.append(f"| {env} | {raw} | {100 * rmse:.2f} | {sum(outcomes)}/{len(outcomes)} |")
    lines += ["", f"![offline]({rmse_png.name})", f"![online]({success_png.name})", "",
              f"The best round's policy on test environment {evaluation.gif_episode.env_id} "
              f"({'success' if evaluation.gif_episode.success else 'failure'} after "
              f"{evaluation.gif_episode.steps} steps): ![rollout]({evaluation.gif})", "",
              f"Checkpoints: `round_000.pt` … `round_{len(rounds) - 1:03d}.pt` (torch state_dicts of "
              f"`flame_learning.policy.make_policy({_call(knob_values(preset.policy))})`, as `round_NNN.model.json` "
              "beside each says); metrics per round in "
              "`round_*.json`, the evaluation in `evaluation.json`, the preset in `preset.json`.", "",
              "```", json.dumps(preset.settings()), "```", ""]
    out = run_dir / "report.md"
    out.write_text("\n".join(lines))
    return out
