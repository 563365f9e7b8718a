"""The run folder's records: typed, written atomically, read back as they were written."""

import json

import pytest

from flame_learning.evaluation import EvaluationReport, SplitResult
from flame_server.run_records import (
    ClientProgress,
    FinalEvaluation,
    Progress,
    PushStats,
    ReplyRecord,
    RolloutShown,
    RoundRecord,
    RunSummary,
    load_rounds,
)


def central() -> EvaluationReport:
    return EvaluationReport(validation=SplitResult({400: 0.21, 401: 0.19}, {400: [True, False], 401: [False]}),
                            test=SplitResult({410: 0.25}))


def test_a_round_record_reads_back_as_written(tmp_path):
    record = RoundRecord(
        round=2, run_id=77, strategy="fedavg", wall_s=1.5, aggregate_s=0.1, evaluate_s=3.0,
        train_metrics={"train_loss": 0.5}, evaluate_metrics={"val_rmse": 0.2},
        replies=[ReplyRecord("robot_0", "train", True, round_trip_s=0.4),
                 ReplyRecord("robot_1", "train", False, reason="went silent"),
                 ReplyRecord("robot_0", "evaluate", True)],
        pushes=[PushStats(encode_s=0.01, bytes_published=1000, referenced_records=1)], central=central())
    path = record.save(tmp_path)
    assert path == RoundRecord.path(tmp_path, 2) and path.name == "round_002.json"
    assert not list(tmp_path.glob(".*.tmp"))
    loaded = RoundRecord.load(path)
    assert loaded == record
    assert loaded.central.test.rmse[410] == 0.25 and loaded.central.validation.success[400] == [True, False]
    assert loaded.updates_aggregated == 1 and sorted(loaded.train_replies()) == ["robot_0", "robot_1"]
    assert loaded.central.summary() == pytest.approx({"val_rmse": 0.2, "test_rmse": 0.25, "val_success": 0.25})
    # Plain JSON for any other reader: env ids as keys, the record's fields at the top.
    raw = json.loads(path.read_text())
    assert raw["central"]["test"]["rmse"] == {"410": 0.25} and raw["replies"][1]["reason"] == "went silent"
    RoundRecord(round=0, run_id=77, strategy="fedavg", wall_s=0.0).save(tmp_path)
    assert [r.round for r in load_rounds(tmp_path)] == [0, 2]
    assert load_rounds(tmp_path)[0].central is None


def test_the_final_evaluation_summary_and_progress_read_back(tmp_path):
    evaluation = FinalEvaluation(best_round=3, task="close_box", episodes_per_env=2, mode="ros", report=central(),
                                 gif="best.gif", gif_episode=RolloutShown(410, 1, True, 57), test_rollout_s=12.0)
    evaluation.save(tmp_path)
    loaded = FinalEvaluation.load(tmp_path)
    assert loaded == evaluation and loaded.gif_episode.steps == 57
    assert json.loads((tmp_path / "evaluation.json").read_text())["summary"] == evaluation.summary

    summary = RunSummary(run_id=77, strategy="fedavg", num_rounds=2, final_model="round_002.pt",
                         train_metrics={1: {"train_loss": 0.5}, 2: {"train_loss": 0.4}})
    summary.save(tmp_path)
    assert RunSummary.load(tmp_path) == summary

    assert Progress.load(tmp_path) is None
    progress = Progress(time=1.0, round=4, clients={"robot_0": ClientProgress("training", 2, 5, 0.3, 0.4)})
    progress.save(tmp_path)
    assert Progress.load(tmp_path) == progress


def test_a_run_begun_before_a_knob_existed_resumes_with_it_at_its_default_and_not_under_another_value(tmp_path):
    from dataclasses import asdict, replace

    from flame_learning.policy import PolicyConfig
    from flame_learning.training import TrainConfig
    from flame_server.apps.flame import APP, NOT_IDENTITY, _run_to_resume
    from flame_server.flame_config import FlameConfig
    from flame_server.run_records import RunIdentity
    from flame_transport.node_runner import StartupError

    # What the benchmark gives an aggregator: every knob of the policy and of the train config. A run folder
    # of before the object head holds them without aux_objects, aux-scenes and aux-weight.
    config = FlameConfig(run_dir=str(tmp_path), model_args=PolicyConfig(image_size=64, labels="elsa").to_json(),
                         train_config=TrainConfig(local_epochs=2).to_flower())
    older = {k: v for k, v in asdict(config).items() if k not in NOT_IDENTITY}
    older["model_args"] = {k: v for k, v in older["model_args"].items() if k != "aux_objects"}
    older["train_config"] = {k: v for k, v in older["train_config"].items() if not k.startswith("aux-")}
    RunIdentity(APP, older, run_id=7).save(tmp_path)
    assert _run_to_resume(config, run_id=9) == (None, 7)
    other = replace(config, model_args={**config.model_args, "aux_objects": "tcp_offset"})
    with pytest.raises(StartupError, match="holds another run.*model_args"):
        _run_to_resume(other, run_id=9)
