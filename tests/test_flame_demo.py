"""`./flame demo` and `./flame experiment` as a newcomer runs them (the smoke preset)."""

import json
import os
import subprocess
import time
from pathlib import Path

import pytest
import torch
import yaml
from fleet import Fleet
from PIL import Image

from flame_learning.policy import make_policy
from flame_server.run_records import FinalEvaluation, RoundRecord, load_model

ROOT = Path(os.environ.get("FLAME_ROOT", Path(__file__).resolve().parents[1]))


def flame(tmp_path, *args, timeout=600) -> subprocess.CompletedProcess:
    env = Fleet(tmp_path / "fleet").env
    with subprocess.Popen([str(ROOT / "flame"), *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, cwd=ROOT) as process:
        try:
            stdout, stderr = process.communicate(timeout=timeout)
        except BaseException:  # a timeout, here or pytest's: SIGTERM lets flame stop its fleet
            process.terminate()
            process.communicate(timeout=60)
            raise
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


def _domain_processes(domain: str, grace_s: float = 5.0) -> list[str]:
    """The live processes that carry ROS_DOMAIN_ID=`domain` (a fleet's private domain) once `grace_s` has let
    those already killed go: the last of a stopped fleet's process groups is sent SIGKILL and gone a moment
    later, not at once."""
    deadline = time.monotonic() + grace_s
    while (found := _carrying_domain(domain)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return found


def _carrying_domain(domain: str) -> list[str]:
    found = []
    for pid in Path("/proc").glob("[0-9]*"):
        try:
            environ = (pid / "environ").read_bytes()
        except OSError:
            continue
        if f"ROS_DOMAIN_ID={domain}".encode() in environ.split(b"\0") and pid.name != str(os.getpid()):
            found.append(pid.name)
    return found


@pytest.mark.slow
def test_sigterm_stops_the_whole_fleet_and_the_same_command_resumes_the_run(tmp_path):
    from flame_bringup.report import cost_cells

    env = Fleet(tmp_path / "fleet").env
    args = ["demo", "--preset", "smoke", "--rounds", "2", "--out", str(tmp_path / "run"),
            "--bags", str(tmp_path / "bags")]
    process = subprocess.Popen([str(ROOT / "flame"), *args], env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, cwd=ROOT)
    deadline = time.monotonic() + 300
    while not RoundRecord.path(tmp_path / "run", 1).exists():
        assert time.monotonic() < deadline and process.poll() is None, process.communicate()
        time.sleep(0.2)
    process.terminate()
    _out, err = process.communicate(timeout=60)
    assert process.returncode == 130 and "the fleet's processes were stopped" in err
    survivors = _domain_processes(env["ROS_DOMAIN_ID"])
    assert not survivors, f"processes left running after SIGTERM: {survivors}"
    # The report of the resumed run says so, and what every run of the folder cost, not only the last one.
    done = flame(tmp_path, *args)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    report = (tmp_path / "run" / "report.md").read_text()
    every_run_min = cost_cells(tmp_path / "run")["wall_s"] / 60
    assert (f"(resumed after round 1; the rounds and evaluation of every run of this folder: {every_run_min:.1f} "
            "min)") in report, report[:600]


def test_a_resumed_runs_report_names_the_round_it_resumed_after():
    from flame_bringup.report import _resumed_words

    assert _resumed_words({"rounds_before": 0}, 360.0) == "" == _resumed_words({}, 360.0)
    assert _resumed_words({"rounds_before": 1}, 360.0) == (
        " (resumed after the initial model; the rounds and evaluation of every run of this folder: 6.0 min)")
    assert _resumed_words({"rounds_before": 3}, 360.0).startswith(" (resumed after round 2;")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demo")
    done = flame(tmp, "demo", "--preset", "smoke", "--out", str(tmp / "run"), "--bags", str(tmp / "bags"))
    return tmp, done


def test_the_smoke_demo_writes_a_report_plots_a_gif_and_checkpoints(smoke_run):
    tmp, done = smoke_run
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    run = tmp / "run"
    assert "recording 6 expert demonstrations" in done.stdout and "best round" in done.stdout
    report = (run / "report.md").read_text()
    assert ("| method | MSE ×1e−2 (ELSA) | √MSE ×1e−2 (ELSA) | paper \"RMSE\" ×1e−2 | success ± episodes | "
            "paper success | RMSE ×1e−2 (scaled) | success ± envs |") in report
    assert "√MSE is the likelier reading" in report
    assert "| FedAvg |" in report and "6.24 ± 0.79" in report  # the paper's close_box FedAvg beside ours
    assert "of at most 300 steps" in report and "ties broken by the lowest validation RMSE" in report
    for png in ("rmse_per_round.png", "success_per_round.png"):
        assert Image.open(run / png).format == "PNG" and f"({png})" in report
    evaluation = FinalEvaluation.load(run)
    assert evaluation.best_round in (1, 2) and evaluation.mode == "inprocess"
    # ELSA's rule beside ours: the earliest round of the best validation success, rolled out too where it differs.
    other = evaluation.other_rule
    assert other.tie_break == "first" and other.best_round in (1, 2)
    assert (other.test is None) == (other.best_round == evaluation.best_round)
    assert "By the other rule (ties broken by the earliest round, as ELSA) the best round is" in report
    gif = Image.open(run / evaluation.gif)
    assert gif.format == "GIF" and gif.n_frames > 10
    rounds = [RoundRecord.load(RoundRecord.path(run, r)) for r in range(3)]
    assert rounds[2].updates_aggregated == 2
    assert rounds[2].train_metrics["train_loss"] > 0 and rounds[2].evaluate_metrics["val_rmse"] > 0
    assert all(0 < r.central.test.rmse[410] < 1 for r in rounds)
    # The aggregator's checkpoints are the policy's state_dicts; training changed them.
    model = make_policy(64)
    first, last = (load_model(run, r) for r in (0, 2))
    model.load_state_dict(last)
    assert any(not torch.equal(first[k], last[k]) for k in first)


@pytest.mark.slow
def test_a_second_run_reuses_the_demonstrations_and_can_evaluate_over_ros(smoke_run):
    tmp, first = smoke_run
    assert first.returncode == 0
    done = flame(tmp, "demo", "--preset", "smoke", "--rounds", "1", "--eval-over-ros", "--out", str(tmp / "ros"),
                 "--bags", str(tmp / "bags"))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "demonstrations: all 6 found" in done.stdout
    evaluation = FinalEvaluation.load(tmp / "ros")
    assert evaluation.mode == "ros" and evaluation.best_round == 1
    # The same demonstrations and seeds give the same federation, bit for bit.
    first_run, second_run = (load_model(tmp / run, 1) for run in ("run", "ros"))
    assert all(torch.equal(first_run[k], second_run[k]) for k in first_run)


def _one_round_after_the_smoke_run(smoke_run, out: str, *flags: str) -> Path:
    """One more smoke round into `out`, on the smoke run's demonstrations, with `flags`; its tmp folder."""
    tmp, first = smoke_run
    assert first.returncode == 0
    done = flame(tmp, "demo", "--preset", "smoke", "--rounds", "1", *flags, "--out", str(tmp / out),
                 "--bags", str(tmp / "bags"))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return tmp


@pytest.mark.slow
def test_robots_in_a_fleet_host_federate_as_robots_in_processes_of_their_own(smoke_run):
    tmp = _one_round_after_the_smoke_run(smoke_run, "hosted", "--robots-per-host", "2")
    robots = yaml.safe_load((tmp / "hosted" / "fleet" / "fleet_0.yaml").read_text())["robots"]
    assert [r["client_id"] for r in robots] == ["robot_0", "robot_1"]
    assert (tmp / "hosted" / "logs" / "fleet_0.log").is_file()
    assert not (tmp / "hosted" / "logs" / "robot_0.log").exists()
    standalone, hosted = (load_model(tmp / run, 1) for run in ("run", "hosted"))
    assert all(torch.equal(standalone[k], hosted[k]) for k in standalone)


@pytest.mark.slow
@pytest.mark.timeout(900)  # four whole smoke runs: the flame call's own timeout governs
def test_the_experiment_grid_writes_the_table_and_ablation_curve(smoke_run):
    tmp, first = smoke_run
    assert first.returncode == 0
    done = flame(tmp, "experiment", "--preset", "smoke", "--tasks", "close_box", "--strategies", "fedavg",
                 "fedavgm", "--rounds", "1", "2", "--out", str(tmp / "grid"), "--bags", str(tmp / "bags"))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    table = (tmp / "grid" / "table.md").read_text()
    papers, ours = table.split("## Our metrics")
    ours, cost = ours.split("## Cost")
    for section, figures in ((papers, 3), (ours, 2)):  # the paper's: MSE, √MSE and success; ours: RMSE and success
        rows = [line for line in section.splitlines() if line.startswith("| FedAvg")]
        assert len(rows) == 4 and all(line.count("±") == figures for line in rows), section
    assert "*paper FedAvgM*" in papers and "11.90 ± 1.03" in papers and "*paper" not in ours
    # What each cell cost: minutes of rounds and evaluation, and the megabytes a round moved (measured, not —).
    costs = [line.split("|")[3:5] for line in cost.splitlines() if line.startswith("| FedAvg")]
    assert len(costs) == 4 and all(float(minutes) > 0 and float(mb) > 0 for minutes, mb in costs), cost
    assert Image.open(tmp / "grid" / "table_ii.png").format == "PNG" and "(table_ii.png)" in table
    assert Image.open(tmp / "grid" / "ablation_rounds.png").format == "PNG"
    assert Image.open(tmp / "grid" / "validation_per_round.png").format == "PNG"
    assert "(validation_per_round.png)" in table
    assert len(json.loads((tmp / "grid" / "results.json").read_text())) == 4
    preset = json.loads((tmp / "grid" / "close_box-fedavgm-rounds2" / "preset.json").read_text())
    assert json.loads(preset["strategy_args"]) == {"server_momentum": 0.9}  # the paper's FedAvgM, by default
    # Cells of an older commit, before a preset field existed, are those cells when the field keeps its default.
    for cell in (tmp / "grid").glob("close_box-*/preset.json"):
        recorded = json.loads(cell.read_text())
        del recorded["image_norm"], recorded["gripper_input"], recorded["image_pool"], recorded["state_dropout"]
        del recorded["labels"]
        cell.write_text(json.dumps(recorded))
    again = flame(tmp, "experiment", "--preset", "smoke", "--tasks", "close_box", "--strategies", "fedavg",
                  "fedavgm", "--rounds", "1", "2", "--out", str(tmp / "grid"), "--bags", str(tmp / "bags"))
    assert again.returncode == 0 and again.stdout.count(", reused ===") == 4, again.stdout[-3000:]
    # --table-only runs nothing: the finished cells are tabulated, the one not run is named.
    (tmp / "grid" / "table.md").unlink()
    tabulated = flame(tmp, "experiment", "--preset", "smoke", "--tasks", "close_box", "--strategies", "fedavg",
                      "fedavgm", "--rounds", "1", "2", "3", "--out", str(tmp / "grid"), "--table-only")
    assert tabulated.returncode == 0, tabulated.stdout[-3000:] + tabulated.stderr[-3000:]
    assert "not run yet (--table-only): close_box-fedavg-rounds3, close_box-fedavgm-rounds3" in tabulated.stdout
    assert not (tmp / "grid" / "close_box-fedavg-rounds3").exists() and (tmp / "grid" / "table.md").is_file()


@pytest.mark.slow
@pytest.mark.timeout(600)  # a whole smoke run: the flame call's own timeout governs
def test_a_run_with_a_normalised_encoder_keypoints_no_flag_elsa_labels_dropout_object_head_and_wrist_camera(
        smoke_run):
    """Every beyond-paper option of the policy at once federates that policy; the wrist camera's demonstrations
    are recorded apart from the paper's."""
    from flame_learning import bags
    from flame_learning.checkpoints import load_policy
    from flame_learning.policy import SpatialSoftmax

    tmp = _one_round_after_the_smoke_run(smoke_run, "grouped", "--image-norm", "group", "--gripper-input", "none",
                                         "--image-pool", "spatial_softmax", "--labels", "elsa",
                                         "--state-dropout", "0.5", "--aux-objects", "tcp_offset", "--aux-scenes", "20",
                                         "--aux-pretrain-epochs", "2", "--cameras", "front_wrist")
    report = (tmp / "grouped" / "report.md").read_text()
    assert ("make_policy(image_size=64, image_norm='group', gripper_input='none', "
            "image_pool='spatial_softmax', labels='elsa', aux_objects='tcp_offset', cameras='front_wrist')") in report
    wrist_bags = bags.list_bags(bags.env_dir(tmp / "bags" / "cameras-front_wrist", "close_box", 0)).complete
    assert wrist_bags and bags.read_description(wrist_bags[0])[bags.CAMERAS_KEY] == ["front", "wrist"]
    assert ("augmentation none, state dropout 0.5, object head tcp_offset on 20 rendered scenes per robot (loss "
            "weight 1, the encoder and head first trained on them alone for 2 epochs in round 1).") in report
    trained, initial = (load_policy(tmp / "grouped" / f"round_00{k}.pt") for k in (1, 0))
    assert trained.config.image_norm == "group" and isinstance(trained.image_encoder[1], torch.nn.GroupNorm)
    assert trained.config.labels == "elsa"
    assert trained.config.gripper_input == "none" and trained.state_encoder[0].in_features == 7
    assert trained.config.image_pool == "spatial_softmax" and isinstance(trained.image_encoder[9], SpatialSoftmax)
    assert trained.config.aux_objects == "tcp_offset"
    assert not torch.equal(trained.object_head.weight, initial.object_head.weight)
    assert trained.config.cameras == "front_wrist"
    assert not torch.equal(trained.wrist_encoder[0].weight, initial.wrist_encoder[0].weight)
    assert any(not torch.equal(a, b) for a, b in zip(trained.state_dict().values(), initial.state_dict().values()))


def test_the_readme_states_each_presets_cost_as_the_command_line_does():
    from flame_bringup.presets import PRESETS, WALL_TIMES

    rows = {line.split("|")[1].strip(" `()CI"): line for line in (ROOT / "README.md").read_text().splitlines()
            if line.startswith("| `")}
    for name in PRESETS:
        assert name in rows and rows[name].rstrip(" |").endswith(WALL_TIMES[name]), (name, rows.get(name))


def test_an_experiment_with_two_ablation_axes_writes_its_table_and_a_curve_per_axis(tmp_path):
    from flame_bringup.experiment import write_table

    results = [{"task": "close_box", "strategy": "fedavg", "knobs": {"clients": c, "rounds": r}, "run": f"c{c}-r{r}",
                "rmse": (5.0 + c, 0.5), "success": (0.1 * r, 0.3), "best_round": r, "episodes": 2, "envs": 1}
               for c in (2, 4) for r in (1, 2)]
    results[0]["wall_s"] = 600.0  # a run whose cost was kept: it has a point against minutes
    table = write_table(tmp_path, results, "smoke", {"clients": [2, 4], "rounds": [1, 2]}).read_text()
    papers, ours = table.split("## Our metrics")
    ours, cost = ours.split("## Cost")
    assert "| FedAvg | 4 | 2 | — | — |" in cost  # runs from before their cost was kept
    rows = [line for line in ours.splitlines() if line.startswith("| FedAvg |")]
    assert len(rows) == 4 and "| FedAvg | 4 | 2 | 9.00 ± 0.50 | 0.20 ± 0.30 |" in rows
    assert "| FedAvg | 4 | 2 | — | — |" in papers  # results of runs before ELSA's metric: dashes, not zeros
    for axis in ("clients", "rounds"):
        assert Image.open(tmp_path / f"ablation_{axis}.png").format == "PNG" and f"(ablation_{axis}.png)" in table
    assert "(success_against_minutes.png)" in cost
    assert Image.open(tmp_path / "success_against_minutes.png").format == "PNG"


def test_an_ablation_over_seeds_plots_each_points_validation_success_per_round_from_its_cells_rounds(tmp_path):
    from flame_bringup.experiment import _validation_success, write_table
    from flame_learning.evaluation import EvaluationReport, SplitResult
    from flame_server.run_records import RoundRecord

    results = []
    for demos in (10, 30):
        for seed in (0, 1):
            run = f"d{demos}-s{seed}"
            (tmp_path / run).mkdir()
            for server_round in (0, 1, 2):
                successes = {400: [True] * (server_round + seed) + [False] * (4 - server_round - seed)}
                RoundRecord(round=server_round, run_id=1, strategy="fedavg", wall_s=1.0, central=EvaluationReport(
                    SplitResult(rmse={400: 0.1}, success=successes), SplitResult(rmse={410: 0.1}))).save(tmp_path / run)
            results.append({"task": "close_box", "strategy": "fedavg", "knobs": {"demos": demos, "seed": seed},
                            "run": run, "rmse": (5.0, 0.5), "success": (0.5, 0.3), "best_round": 2, "episodes": 50,
                            "envs": 10})
    assert _validation_success(tmp_path / "d10-s1") == {1: 0.5, 2: 0.75}  # round 0, the initial model, left out
    assert _validation_success(tmp_path / "no-such-cell") == {}
    table = write_table(tmp_path, results, "default", {"demos": [10, 30], "seed": [0, 1]}).read_text()
    assert "(validation_per_round.png)" in table
    assert Image.open(tmp_path / "validation_per_round.png").format == "PNG"
    # Cells whose rounds were not kept: the table stands without the plot.
    (tmp_path / "validation_per_round.png").unlink()
    bare = [{**r, "run": f"gone-{r['run']}"} for r in results]
    assert "validation_per_round" not in write_table(tmp_path, bare, "default", {"demos": [10, 30], "seed": [0, 1]}
                                                     ).read_text()


def test_over_a_seed_axis_the_table_gives_the_mean_and_its_95_percent_interval(tmp_path):
    from flame_bringup.experiment import t_interval, write_table

    mean, half = t_interval([0.4, 0.5, 0.6])
    assert mean == pytest.approx(0.5) and half == pytest.approx(4.303 * 0.1 / 3 ** 0.5)  # t(0.975, 2 df)
    assert t_interval([0.3])[1] != t_interval([0.3])[1]  # one seed: no interval (NaN)
    results = [{"task": "close_box", "strategy": "fedavg", "knobs": {"seed": seed}, "run": f"s{seed}",
                "rmse": (5.0 + seed, 0.5), "mse_raw": (2.0, 0.1), "success": (0.4 + 0.1 * seed, 0.3),
                "success_episodes": (0.4 + 0.1 * seed, 0.49), "best_round": 1, "episodes": 50, "envs": 10,
                "wall_s": 600.0 * (seed + 1), "mb_per_round": 30.0 + seed}
               for seed in (0, 1, 2)]
    table = write_table(tmp_path, results, "default", {"seed": [0, 1, 2]}).read_text()
    assert "| FedAvg | 20.0 | 31.0 |" in table.split("## Cost")[1]  # the mean over seeds: 10, 20, 30 min
    assert "Seeds: 0, 1, 2." in table and "95 % Student-t confidence interval" in table
    papers, ours = table.split("## Our metrics")
    assert f"| FedAvg | 2.00 ± 0.00 | — | 0.50 ± {half:.2f} |" in papers  # no √MSE in these (older) results
    assert "| *paper FedAvg* | 6.24 ± 0.79 | 6.24 ± 0.79 | 0.84 ± 0.37 |" in papers  # its one figure, both readings
    assert f"| FedAvg | 6.00 ± {4.303 * 1.0 / 3 ** 0.5:.2f} | 0.50 ± {half:.2f} |" in ours
    assert "- s0, s1, s2" not in table and "s0" in table.split("## Code")[1]  # provenance per run


def test_over_a_seed_axis_a_task_run_with_one_seed_gives_its_figure_alone(tmp_path):
    from flame_bringup.experiment import write_table

    def cell(task, seed, success):
        return {"task": task, "strategy": "fedavg", "knobs": {"seed": seed}, "run": f"{task}-s{seed}",
                "rmse": (5.0, 0.5), "mse_raw": (2.0, 0.1), "success": (success, 0.3),
                "success_episodes": (success, 0.49), "best_round": 1, "episodes": 50, "envs": 10}

    results = [cell("close_box", seed, 0.5) for seed in (0, 1, 2)] + [cell("insert_onto_square_peg", 0, 0.02)]
    table = write_table(tmp_path, results, "default", {"seed": [0, 1, 2]}).read_text()
    ours = table.split("## Our metrics")[1]
    row = next(line for line in ours.splitlines() if line.startswith("| FedAvg |"))
    assert row == "| FedAvg | 5.00 ± 0.00 | 5.00 (one seed) | 0.50 ± 0.00 | 0.02 (one seed) |", row
    assert "A cell run with one seed gives its figure alone" in table


def test_a_private_grid_states_each_cells_guarantee_and_a_plain_one_has_no_privacy_section(tmp_path):
    from flame_bringup.experiment import write_table
    from flame_bringup.presets import PRESETS
    from flame_bringup.report import privacy_cells
    from flame_server.privacy import epsilon

    def cell(noise, secure="off", **privacy):
        preset = PRESETS["default"].with_overrides(dp_noise=noise, secure_aggregation=secure, **privacy)
        return {"task": "close_box", "strategy": "fedavg", "knobs": {"dp_noise": noise, "secure_aggregation": secure},
                "run": f"n{noise}-{secure}",
                "rmse": (5.0, 0.5), "success": (0.4, 0.3), "best_round": 1, "episodes": 50, "envs": 10,
                **privacy_cells(preset)}

    assert privacy_cells(PRESETS["default"]) == {}
    results = [cell(0.0, dp_clip=1.0), cell(1.0, dp_clip=1.0), cell(0.0, secure="on")]
    rounds = PRESETS["default"].fleet.rounds
    assert results[1]["privacy"]["epsilon"] == pytest.approx(epsilon(1.0, rounds))
    axes = {"dp_noise": [0.0, 1.0], "secure_aggregation": ["off", "on"]}
    section = write_table(tmp_path, results, "default", axes).read_text().split("## Privacy")[1]
    rows = [line for line in section.split("## Code")[0].splitlines() if line.startswith("| FedAvg |")]
    assert rows == [f"| FedAvg | 0.0 | off | close_box | 1 | 0 | {rounds} | ∞ | 1e-05 | off |",
                    f"| FedAvg | 1.0 | off | close_box | 1 | 1 | {rounds} | {epsilon(1.0, rounds):.3g} | 1e-05 | off |",
                    "| FedAvg | 0.0 | on | close_box | — | — | — | — | — | on |"], rows
    plain = {k: v for k, v in results[0].items() if k != "privacy"}
    plain = write_table(tmp_path, [plain], "default", axes).read_text()
    assert "## Privacy" not in plain


def test_a_run_seed_draws_other_rollouts_of_the_same_environments():
    from flame_learning.evaluation import CentralEvaluator, EvaluationConfig

    def seeds(run_seed):
        config = EvaluationConfig.from_json({"task": "close_box", "validation_envs": [400], "test_envs": [410],
                                             "run_seed": run_seed})
        evaluator = CentralEvaluator(config, make_policy)
        return [evaluator._seed(410, k) for k in range(5)]

    assert seeds(0) == seeds(0) and seeds(1) == seeds(1)
    assert not set(seeds(0)) & set(seeds(1)) and not set(seeds(1)) & set(seeds(2))
    with pytest.raises(ValueError, match="run_seed must be a non-negative integer, got -1"):
        EvaluationConfig.from_json({"task": "close_box", "validation_envs": [400], "test_envs": [410], "run_seed": -1})


@pytest.mark.parametrize("args, message", [
    (["demo", "--preset", "smoke", "--clients", "0"], "bad value for clients"),
    (["demo", "--preset", "smoke", "--demos", "1"], "bad value for demos_per_client"),
    (["demo", "--preset", "huge"], "invalid choice: 'huge'"),
    (["demo", "--preset", "smoke", "--strategy-args", "[1]"], "bad value for strategy_args (a JSON object)"),
    (["demo", "--preset", "smoke", "--image-norm", "batch"], "bad value for image_norm (one of none, group)"),
    (["demo", "--preset", "smoke", "--gripper-input", "copy"], "bad value for gripper_input (one of flag, none)"),
    (["demo", "--preset", "smoke", "--image-pool", "max"],
     "bad value for image_pool (one of flatten, spatial_softmax)"),
    (["experiment", "--tasks", "fly_to_moon"], "unknown task(s) fly_to_moon"),
    (["experiment", "--tasks", "close_box", "--table-only", "--out", "/nonexistent/grid"],
     "--table-only: no experiment folder /nonexistent/grid"),
    (["demo", "--preset", "smoke", "--state-dropout", "1"], "bad value for state_dropout (at least 0, below 1)"),
    (["demo", "--preset", "smoke", "--learning-rate", "nan"], "bad value for learning_rate (a finite number above 0)"),
    (["experiment", "--preset", "smoke", "--tasks", "close_box", "--learning-rate", "1e-4", "0"],
     "close_box-fedavg-learning_rate0.0: preset 'smoke': bad value for learning_rate"),
    (["experiment", "--preset", "smoke", "--tasks", "close_box", "--weight-decay=-1e-5"],
     "bad value for weight_decay (a finite number, 0 or above)"),
    (["demo", "--preset", "smoke", "--secure-aggregation", "yes"], "bad value for secure_aggregation (one of off, on)"),
    (["demo", "--preset", "smoke", "--secure-aggregation", "on", "--strategy", "krum"],
     "bad value for strategy (fedavg with secure aggregation"),
    (["demo", "--preset", "smoke", "--secure-aggregation", "on", "--dp-clip", "1"],
     "bad value for dp_clip (0 with secure aggregation"),
])
def test_bad_demo_arguments_are_named(tmp_path, args, message):
    done = flame(tmp_path, *args, timeout=120)
    assert done.returncode != 0 and message in done.stderr


def test_methods_run_as_the_paper_describes_them_unless_told_otherwise():
    from flame_bringup.presets import PRESETS
    from flame_server.strategies import build_strategy

    base = PRESETS["default"]
    args = lambda preset: json.loads(preset.strategy_args)  # noqa: E731
    assert args(base.with_overrides(strategy="fedavgm")) == {"server_momentum": 0.9}
    assert args(base.with_overrides(strategy="fedavgm", strategy_args='{"server_momentum": 0.0}')) == \
        {"server_momentum": 0.0}
    assert args(base.with_overrides(strategy="fedadam")) == {"eta": 0.01}
    assert args(base.with_overrides(strategy="fedavg")) == {} == args(base.with_overrides(rounds=2))
    momentum = build_strategy("fedavgm", min_clients=2, fraction_train=1.0, fraction_evaluate=1.0,
                              extra=args(base.with_overrides(strategy="fedavgm")))
    assert momentum.server_momentum == 0.9
    with pytest.raises(ValueError, match="bad value for tie_break"):
        base.with_overrides(tie_break="last")
    with pytest.raises(ValueError, match="bad value for augment"):
        base.with_overrides(augment="flip")


@pytest.mark.parametrize("stage", ["recording", "federation"])
def test_a_stop_between_two_process_starts_leaves_none_behind(tmp_path, monkeypatch, stage):
    """A signal can land while the fleet is still starting: the sim up and its recorder not yet, or the
    aggregator up and the robots not yet. What was started is stopped all the same."""
    from flame_bringup import benchmark, recording
    from flame_bringup.presets import PRESETS

    env = Fleet(tmp_path / "fleet").env
    starts = recording if stage == "recording" else benchmark  # the module that starts the stage's processes
    started, real_start_node = [], starts.start_node
    second = "demo_recorder" if stage == "recording" else None

    def start_node(package, executable, *args, **kwargs):
        if executable == second:
            raise KeyboardInterrupt  # as the signal handler raises it, between two starts
        process = real_start_node(package, executable, *args, **kwargs)
        started.append(process)
        return process

    def start_robot_client(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(starts, "start_node", start_node)
    monkeypatch.setattr(benchmark, "start_robot_client", start_robot_client)
    preset, run = PRESETS["smoke"], tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        if stage == "recording":
            benchmark.record_demos(preset, tmp_path / "bags", run / "logs", env)
        else:
            benchmark.federate(preset, tmp_path / "bags", run, run / "logs", env)
    assert [Path(p.args[0]).name for p in started] == ["sim_node" if stage == "recording" else "aggregator"]
    assert all(p.poll() is not None for p in started)
    assert not _domain_processes(env["ROS_DOMAIN_ID"]), "processes left running"


def test_robots_that_exit_stop_the_demo_with_their_error(tmp_path, monkeypatch, demo_bags):
    """The aggregator waits for its robots for ever; the demo must not: a robot that exits is reported
    with the last line of its log, and once too few are left for a round the demo stops and says why."""
    from flame_bringup import benchmark
    from flame_bringup.presets import PRESETS
    from flame_learning.evaluation import TEST_START, VALIDATION_START

    # The aggregator's held-out demonstrations, so that it waits as it should rather than stopping on their
    # absence when it gets to evaluate the initial model before the robots' exits are seen (a loaded machine).
    bag_root = demo_bags.root_with("close_box", [VALIDATION_START, TEST_START], demos=1)

    real_rows = benchmark._robot_rows

    def unparseable_node_config(*args):
        rows = real_rows(*args)
        for row in rows:
            row["node_config"] += " device=auto"  # Flower's config syntax wants strings quoted
        return rows

    monkeypatch.setattr(benchmark, "_robot_rows", unparseable_node_config)
    env = Fleet(tmp_path / "fleet").env
    run = tmp_path / "run"
    started = time.monotonic()
    with pytest.raises(RuntimeError, match=r"only [01] robot\(s\) left running, fewer than the 2 a round needs; "
                                           r"robot_\d+ exited first: .*invalid format.*robot_\d+\.log"):
        benchmark.federate(PRESETS["smoke"], bag_root, run, run / "logs", env)
    assert time.monotonic() - started < 120
    assert not _domain_processes(env["ROS_DOMAIN_ID"]), "processes left running"


@pytest.mark.slow
def test_secure_aggregation_gives_fedavgs_model_to_within_secagg_quantisation(smoke_run):
    """SecAgg+ around FedAvg (--secure-aggregation on): each robot's update reaches the strategy only inside
    one unmasked sum, and round 1's model is plain FedAvg's of the smoke run to within SecAgg+'s
    quantisation (the robots weigh by their counts before masking; the launcher sets the largest weight to
    the largest count, so nothing is clipped)."""
    tmp = _one_round_after_the_smoke_run(smoke_run, "secure", "--secure-aggregation", "on")
    log = (tmp / "secure" / "logs" / "aggregator.log").read_text()
    assert "SecAgg+ around FedAvg" in log and "hosting flame_client.apps.bc_secagg:app" in log
    assert "round 1: SecAgg+ hands FedAvg 2 robots' results carrying 1 set(s) of weights" in log
    record = RoundRecord.load(RoundRecord.path(tmp / "secure", 1))
    trains = [r for r in record.replies if r.is_train]
    assert len(trains) == 4 * 2 and all(r.accepted for r in trains)  # four SecAgg+ stages, two robots
    assert record.updates_aggregated == 2
    plain, secure = (load_model(tmp / run, 1) for run in ("run", "secure"))
    for name in plain:
        assert plain[name].dtype == secure[name].dtype, name
        assert torch.allclose(plain[name].float(), secure[name].float(), atol=1e-4, rtol=0), name
    assert "Privacy: secure aggregation (SecAgg+" in (tmp / "secure" / "report.md").read_text()
