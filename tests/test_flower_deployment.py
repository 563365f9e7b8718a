"""The transport benchmark's baseline: Flower's own deployment engine (a real SuperLink and SuperNodes,
the benchmark's Flower App submitted with `flwr run`) runs the benchmark's FedAvg rounds over every
SuperNode and hands back each round's time; and stops every process it started."""

import os

import pytest

from flame_bringup.flower_deployment import FlowerDeployment


@pytest.mark.slow
def test_flowers_deployment_engine_runs_the_benchmarks_rounds_and_stops_cleanly(tmp_path):
    deployment = FlowerDeployment(2, tmp_path, dict(os.environ))
    try:
        rounds = deployment.run_rounds(2, timeout_s=240)
        assert len(rounds) == 2 and all(0 < t < 240 for t in rounds)
        superlink_log = (tmp_path / "logs" / "superlink.log").read_text(errors="replace")
        # Every round reached both SuperNodes: FedAvg waited for min_train_nodes=2 and got 2 results.
        assert "Received 2 results and 0 failures" in (tmp_path / "logs" / "flwr_run.log").read_text(errors="replace")
        assert superlink_log.count("Activated") >= 2
    finally:
        deployment.close()
    assert all(p.poll() is not None for p in deployment.processes)
