"""The fleet host: many robots in one process, each its own robot to the aggregator."""

import numpy as np
import pytest
from fleet import Fleet, train_replies

from flame_server.run_records import load_model

# Slow tier: fleet hosts of many robots (~130 s); the fast tier federates robots in processes.
pytestmark = pytest.mark.slow

ROUNDS = 2
HOSTED, STANDALONE = 5, 2  # robot_0…robot_4 in one fleet host, robot_5 and robot_6 on their own
ROBOTS = [f"robot_{i}" for i in range(HOSTED + STANDALONE)]


def federate(tmp_path, hosted: int) -> tuple:
    """An authenticated toy federation of ROBOTS, the first `hosted` of them in one fleet host."""
    fleet = Fleet(tmp_path / "logs")
    try:
        fleet.authenticate(ROBOTS)
        aggregator = fleet.toy_aggregator(tmp_path / "run", num_rounds=ROUNDS, min_clients=len(ROBOTS))
        host = fleet.fleet_host("fleet_0", count=hosted) if hosted else None
        for i in range(hosted, len(ROBOTS)):
            fleet.client(f"robot_{i}", partition=i)
        assert aggregator.wait(timeout=180) == 0, aggregator.log[-3000:]
        return tmp_path / "run", aggregator, host
    finally:
        fleet.close()


def test_hosted_robots_are_robots_like_any_other(tmp_path):
    run_dir, aggregator, host = federate(tmp_path / "mixed", HOSTED)
    for r in range(1, ROUNDS + 1):
        replies = train_replies(run_dir, r)
        assert sorted(replies) == ROBOTS and all(reply.accepted for reply in replies.values()), replies
    for i in range(HOSTED):  # each registered on its own, under its own namespace
        assert f"registered 'robot_{i}'" in aggregator.log
        assert f"'robot_{i}' registered with /aggregator as node" in host.log
        assert f"serving /robot_{i}/instruction" in host.log
    assert "went silent" not in aggregator.log
    assert f"hosting {HOSTED} robot(s) (robot_0 … robot_{HOSTED - 1})" in host.log
    # The same fleet with every robot in its own process ends with bit-identical weights.
    reference_dir, _, _ = federate(tmp_path / "standalone", 0)
    got, expected = load_model(run_dir, ROUNDS), load_model(reference_dir, ROUNDS)
    assert sorted(got) == sorted(expected)
    for name in expected:
        np.testing.assert_array_equal(got[name].numpy(), expected[name].numpy(), err_msg=name)


def test_a_fleet_host_runs_at_most_max_running_client_apps_at_once(tmp_path):
    fleet = Fleet(tmp_path / "logs")
    try:
        aggregator = fleet.toy_aggregator(tmp_path / "run", num_rounds=1, min_clients=4)
        fleet.fleet_host("fleet_0", count=4, max_running=1, node_config="partition-id={i} train-delay=1.0")
        assert aggregator.wait(timeout=120) == 0, aggregator.log[-3000:]
    finally:
        fleet.close()
    replies = train_replies(tmp_path / "run", 1)
    assert len(replies) == 4 and all(r.accepted for r in replies.values())
    # One at a time: the k-th robot served waited for the k-1 before it (each sleeps 1 s).
    waits = sorted(r.client_compute_s for r in replies.values())
    assert all(w >= k - 0.05 for k, w in enumerate(waits, start=1)), waits


@pytest.mark.parametrize("robots_file, complaint", [
    ("robots: [{client_id: robot_0, client_app: 'flame_client.apps.toy:app', colour: red}]",
     "robot 0 has unknown field(s) colour"),
    ("robots: [{client_id: r, client_app: 'flame_client.apps.toy:app'}, {client_id: r}]", "robot 'r' is listed twice"),
    ("robots: [{client_id: robot_0, client_app: 'flame_client.apps.toy:app', env_id: three}]",
     "robot 0: env_id must be int, got 'three'"),
    ("defaults: {client_app: 'no_such_module:app'}\nrobots: [{client_id: robot_0}]", "cannot import module"),
    ("robots: []", "expected a mapping with a non-empty list 'robots'"),
    ("robots: [{client_id: 'robot_{oops}', client_app: 'flame_client.apps.toy:app'}]", "cannot fill in 'oops'"),
])
def test_a_bad_robots_file_stops_the_fleet_host_with_its_reason(tmp_path, robots_file, complaint):
    path = tmp_path / "fleet.yaml"
    path.write_text(robots_file + "\n")
    fleet = Fleet(tmp_path / "logs")
    try:
        host = fleet.start("fleet", [str(_fleet_exe()), "--ros-args", "-p", f"robots_file:={path}"])
        assert host.wait(timeout=60) == 2, host.log
        assert complaint in host.log, host.log
    finally:
        fleet.close()


def _fleet_exe():
    from flame_bringup.processes import resolve_executable

    return resolve_executable("flame_client", "fleet")
