"""The probes behind docs/results/beyond_paper/ (`./flame probe NAME …`), each run once on tiny data:
scoop_with_spatula demonstrations recorded over ROS 2 (two robots, two each) and an untrained policy at
16 px with the probed runs' encoder (group norms, spatial softmax, no gripper flag)."""

import subprocess
import sys

import pytest
import torch

from flame_bringup import probes
from flame_bringup.cli import build_parser
from flame_learning.checkpoints import model_path
from flame_learning.policy import make_policy

TASK = "scoop_with_spatula"
SIZE = 16


@pytest.fixture(scope="module")
def task_dir(demo_bags):
    """Two demonstrations each of envs 0 and 1, recorded over ROS 2: BAGS/scoop_with_spatula."""
    return demo_bags.root_with(TASK, [0, 1], demos=2) / TASK


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run's folder as the aggregator leaves it: an initial model and (the same again) round 1."""
    run = tmp_path_factory.mktemp("run")
    for server_round in (0, 1):
        torch.save(make_policy(SIZE, "group", "none", "spatial_softmax").state_dict(), model_path(run, server_round))
    return run


def table_rows(text: str) -> list[list[str]]:
    """The cells of a markdown table's body rows (below its head and the |---| line)."""
    rows = [[cell.strip() for cell in line.strip("|").split(" | ")] for line in text.splitlines()
            if line.startswith("| ")]
    return rows[1:]


LEAST_ARGUMENTS = {"grasp": ["x.pt"], "image-reliance": ["run", "bags"], "local-round": ["run", "bags"],
                   "solo": ["run", "bags"], "localisation": ["run"], "localisation-plot": ["folder"],
                   "actuation": ["run"], "objects": [], "floor": ["run"]}


def test_the_command_line_has_a_subcommand_per_probe():
    assert set(LEAST_ARGUMENTS) == set(probes.PROBES)
    parser = build_parser()
    for name, (module, _) in probes.PROBES.items():
        args = parser.parse_args(["probe", name, *LEAST_ARGUMENTS[name]])
        assert args.func.__module__ == f"flame_bringup.probes.{module}"


def test_the_command_line_imports_a_probe_only_when_it_is_asked_for():
    code = """if True:
        import sys
        from flame_bringup.cli import build_parser
        parser = build_parser()
        parser.parse_args(["envs", "--task", "close_box"])
        loaded = sorted(m for m in sys.modules if m.startswith("flame_bringup.probes.") or m == "matplotlib")
        assert not loaded, loaded
        parser.parse_args(["probe", "grasp", "x.pt"])
        assert "flame_bringup.probes.grasp" in sys.modules and "flame_bringup.probes.solo" not in sys.modules
    """
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_bad_id_range_is_named(capsys):
    with pytest.raises(SystemExit):
        probes.main(["localisation", "run", "--envs", "7-3"])
    assert "'7-3' is not an id or a rising range" in capsys.readouterr().err


@pytest.mark.slow
def test_grasp_probe_drives_the_policy_and_the_expert(task_dir, run_dir, capsys):
    assert probes.main(["grasp", str(model_path(run_dir, 0)), "--envs", "0"]) == 0
    rows = table_rows(capsys.readouterr().out)
    assert [row[:2] for row in rows] == [["0", "policy"], ["0", "expert"]]
    assert rows[1][2] == "True", "the expert scoops in its own episode"


@pytest.mark.slow
def test_image_reliance_probe_measures_every_round(task_dir, run_dir, capsys):
    assert probes.main(["image-reliance", str(run_dir), str(task_dir / "env_0"), "--demos", "2"]) == 0
    rows = table_rows(capsys.readouterr().out)
    assert [row[0] for row in rows] == ["0", "1"]
    assert all(float(row[2]) > 0 for row in rows), "the actions move when the states are swapped"


@pytest.mark.slow
def test_local_round_probe_trains_each_robot_and_averages(task_dir, run_dir, capsys):
    assert probes.main(["local-round", str(run_dir), str(task_dir), "--robots", "2", "--epochs", "1", "--demos", "2",
                        "--reliance-demos", "2", "--state-dropout", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "state dropout 0.5" in out
    rows = table_rows(out)
    assert [row[0] for row in rows] == ["robot 0", "robot 1", "average of robots 0–1"]
    assert float(rows[0][4]) > 0 and rows[2][4] == "—"


@pytest.mark.slow
def test_solo_probe_trains_saves_and_grasp_probes(task_dir, run_dir, capsys):
    assert probes.main(["solo", str(run_dir), str(task_dir), "--robots", "0", "--epochs", "1", "--demos", "2",
                        "--episodes", "1"]) == 0
    out = capsys.readouterr().out
    assert "epoch 1: held-out RMSE" in out
    assert (run_dir / f"solo_robots0_{SIZE}px.pt").is_file()
    assert [row[:3] for row in table_rows(out)] == [["0", "0", "policy"], ["0", "0", "expert"]]


@pytest.mark.slow
def test_solo_probe_pools_robots_and_probes_the_validation_environments(task_dir, run_dir, capsys):
    assert probes.main(["solo", str(run_dir), str(task_dir), "--robots", "0-1", "--epochs", "2", "--demos", "2",
                        "--episodes", "1", "--image-size", "24"]) == 0
    out = capsys.readouterr().out
    assert "epoch 2: held-out RMSE" in out
    assert (run_dir / "solo_robots0-1_24px.pt").is_file()
    assert [row[0] for row in table_rows(out)][::2] == ["0", "400", "401", "402", "403", "404"]


@pytest.mark.slow
def test_localisation_probe_and_its_plot(run_dir, tmp_path, capsys):
    assert probes.main(["localisation", str(run_dir), "--envs", "0-1", "--test-env", "2", "--scenes", "2", "4",
                        "--held-out", "3", "--epochs", "1"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{TASK}: trained on envs 0-1, tested on env 2, {SIZE} px: rendered 4 + 3 scenes")
    assert [row[0] for row in table_rows(out)] == ["0 (guess the mean place)", "2", "4"]
    (tmp_path / "locate_envs0-1_on_env2.txt").write_text(out)
    assert probes.main(["localisation-plot", str(tmp_path)]) == 0
    assert (tmp_path / "localisation.png").stat().st_size > 0


def test_the_objects_probe_fits_heads_on_scenes_and_measures_a_runs_own_head_on_unseen_envs(task_dir, tmp_path,
                                                                                            capsys):
    from flame_learning.policy import TCP_OFFSET

    head_run = tmp_path / "head_run"
    head_run.mkdir()
    torch.save(make_policy(SIZE, aux_objects=TCP_OFFSET).state_dict(), model_path(head_run, 0))
    out_dir = tmp_path / "out"
    assert probes.main(["objects", "--task", TASK, "--bags", str(task_dir.parent), "--train-envs", "0-1",
                        "--test-envs", "400-401", "--scenes", "2", "4", "--test-scenes", "3", "--epochs", "1",
                        "--image-size", str(SIZE), "--runs", str(head_run), "--out", str(out_dir)]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{TASK}: fitted on envs 0-1, measured on 6 scenes of unseen envs 400-401, {SIZE} px")
    rows = table_rows(out)
    assert [row[0] for row in rows] == ["0 (the mean offset, no image)", "2", "4", "head_run (round_000, federated)"]
    assert all(len(row) == 5 and all(float(cell) >= 0 for cell in row[1:]) for row in rows)
    assert (out_dir / f"objects_{TASK}.md").read_text().count("\n| ") == 5
    assert (out_dir / f"objects_{TASK}.png").stat().st_size > 0
    no_head = tmp_path / "no_head"
    no_head.mkdir()
    torch.save(make_policy(SIZE).state_dict(), model_path(no_head, 0))
    with pytest.raises(SystemExit, match="without an object head"):
        probes.main(["objects", "--task", TASK, "--bags", str(task_dir.parent), "--train-envs", "0", "--test-envs",
                     "400", "--scenes", "2", "--test-scenes", "1", "--epochs", "1", "--image-size", str(SIZE),
                     "--runs", str(no_head), "--out", str(out_dir)])
    with pytest.raises(SystemExit, match="no demonstration bags of scoop_with_spatula envs 0"):
        probes.main(["objects", "--task", TASK, "--bags", str(tmp_path), "--train-envs", "0", "--out", str(out_dir)])


def _finished_run(folder, labels: str):
    """A finished run's folder as the actuation probe reads it: run.json, evaluation.json, the best round."""
    from flwr.app import ArrayRecord

    from flame_learning.checkpoints import model_spec
    from flame_server.run_records import RunIdentity, save_model

    folder.mkdir()
    args = {"image_size": SIZE, "labels": labels}
    save_model(folder, 1, ArrayRecord(make_policy(**args).state_dict()), model_spec("flame_learning.policy:make_policy",
                                                                                     args))
    evaluation = {"task": "close_box", "validation_envs": [0], "test_envs": [0, 1], "max_steps": 3}
    RunIdentity("flame_server.apps.flame:app", {"evaluation": evaluation}).save(folder)
    (folder / "evaluation.json").write_text('{"best_round": 1}')
    return folder


def test_the_floor_probe_rolls_out_the_initial_model_and_distinct_constant_actions(tmp_path, capsys):
    from flwr.app import ArrayRecord

    from flame_bringup.probes.floor import constant_actions
    from flame_learning.checkpoints import model_spec
    from flame_server.run_records import save_model

    run = _finished_run(tmp_path / "run", "elsa")
    args = {"image_size": SIZE, "labels": "elsa"}
    save_model(run, 0, ArrayRecord(make_policy(**args).state_dict()), model_spec("flame_learning.policy:make_policy",
                                                                                 args))
    assert probes.main(["floor", str(run), "--episodes", "1", "--constants", "3"]) == 0
    rows = table_rows(capsys.readouterr().out)
    assert [row[0] for row in rows] == ["initial model (round 0)", "constant 1", "constant 2", "constant 3"]
    assert all(row[2].endswith("/2") for row in rows)  # two test environments × one episode
    drawn = constant_actions(128, seed=0)
    assert len({tuple(v) for v in drawn}) == 128 and all(set(abs(v)) == {1.0} for v in drawn)
    assert [list(v) for v in constant_actions(3, 1)] == [list(v) for v in constant_actions(3, 1)]
    with pytest.raises(SystemExit, match="--constants 129: want 1 to 128"):
        probes.main(["floor", str(run), "--constants", "129"])
    with pytest.raises(SystemExit, match=r"run.json not found \(a finished run"):
        probes.main(["floor", str(tmp_path)])


def test_elsas_actuation_clamps_velocities_and_opens_the_gripper_above_zero():
    from flame_bringup.probes.actuation import actuation

    action = [2.0, -3.0, 0.5, 0, 0, 0, 0, 0.2]  # a closed gripper's label is 0: 0.2 is "closed, a little off"
    velocity, gripper = actuation("elsa")(action)
    assert list(velocity[:3]) == [1.0, -1.0, 0.5] and gripper == 1.0  # ELSA's (p + 1)/2 > 0.5 opens it
    velocity, gripper = actuation("no-clamp+midpoint")(action)
    assert list(velocity[:3]) == [2.0, -3.0, 0.5] and gripper == 0.0


def test_the_actuation_probe_rolls_the_best_round_out_under_each_variant(tmp_path, capsys):
    run = _finished_run(tmp_path / "run", "elsa")
    assert probes.main(["actuation", str(run), "--episodes", "1"]) == 0
    rows = table_rows(capsys.readouterr().out)
    assert [row[0] for row in rows] == ["elsa", "no-clamp", "midpoint", "no-clamp+midpoint"]
    assert all(row[3].endswith("/2") for row in rows)  # two test environments × one episode
    with pytest.raises(SystemExit, match="trained on 'commanded' labels"):
        probes.main(["actuation", str(_finished_run(tmp_path / "ours", "commanded"))])
