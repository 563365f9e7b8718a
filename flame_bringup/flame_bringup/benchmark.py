"""One FLAME run on this machine: record (or reuse) demonstrations, federate, evaluate, report.

Demonstrations are recorded by pairs of processes (a sim node and a demo recorder), each pair
through a share of the environments; then every robot is a robot-client process of its own, or
(`Preset.robots_per_host`) one of many in a fleet host, the aggregator another; they talk over
ROS 2 only.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

from flame_bringup import recording
from flame_bringup.presets import Preset
from flame_bringup.processes import start_node, start_robot_client, stop_all
from flame_bringup.report import (
    BYZANTINE_FILE,
    ROUND_COLUMNS,
    byzantine_line,
    byzantine_record,
    privacy_line,
    round_cells,
    write_report,
)
from flame_learning.bags import (
    BagError,
    camera_root,
    env_dir,
    list_bags,
    read_description,
    refuse_another_scene,
    refuse_other_cameras,
)
from flame_learning.devices import usable_cores
from flame_learning.policy import policy_from, weight_bytes
from flame_server import privacy, secure_aggregation
from flame_server.run_records import FinalEvaluation, Progress, RoundRecord, RunSummary, recorded_rounds
from flame_sim.envs import make_env
from flame_sim.scene import scene_digest
from flame_sim.sim import WRIST
from flame_sim.tasks import make_task
from flame_transport.dds_shared_memory import segment_env
from flame_transport.trust import aggregator_parameters, ensure_keys, robot_parameters


def _now() -> str:
    return time.strftime("%H:%M:%S")


class StatusLine:
    """One line rewritten in place on a terminal; plain lines, less often, in a log."""

    def __init__(self):
        self.tty = sys.stdout.isatty()
        self._last = 0.0

    def update(self, text: str) -> None:
        if self.tty:
            print(f"\r{text}\033[K", end="", flush=True)
        elif time.monotonic() - self._last > 10:
            print(text, flush=True)
            self._last = time.monotonic()

    def done(self, text: str) -> None:
        print(f"\r{text}\033[K" if self.tty else text, flush=True)


def _complete(bag_root: Path, task: str, env_id: int) -> int:
    return len(list_bags(env_dir(bag_root, task, env_id)).complete)


def record_demos(preset: Preset, bag_root: Path, logs: Path, env: dict) -> float:
    """Make sure every environment has its demonstrations; returns the seconds spent."""
    wanted = {e: preset.fleet.demos_per_client for e in preset.train_envs}
    protocol = preset.evaluation
    wanted.update({e: protocol.eval_demos for e in protocol.validation_env_ids + protocol.test_env_ids})
    task, views = make_task(preset.task), preset.policy.views
    for env_id in wanted:
        try:
            refuse_another_scene(env_dir(bag_root, preset.task, env_id),
                                 scene_digest(task, make_env(preset.task, env_id).factors))
            refuse_other_cameras(env_dir(bag_root, preset.task, env_id), list(views))
        except BagError as err:
            raise RuntimeError(str(err)) from None
    missing = {e: n for e, n in wanted.items() if _complete(bag_root, preset.task, e) < n}
    total = sum(wanted.values())
    if not missing:
        print(f"[{_now()}] demonstrations: all {total} found under {bag_root}/{preset.task}, reused")
        return 0.0
    # Training and held-out environments alike, shared out among pairs of processes (not one per
    # robot for a fleet of hundreds) by the demonstrations each still needs.
    recorded = {e: _complete(bag_root, preset.task, e) for e in missing}
    pairs = recording.default_pairs()
    jobs = recording.share_out(missing, pairs, recorded)
    to_record = sum(n - recorded[e] for e, n in missing.items())
    print(f"[{_now()}] recording {to_record} expert demonstrations through {len(jobs)} recorder(s), "
          f"{min(pairs, len(jobs))} at a time ({usable_cores()} cores) -> {bag_root}")
    started, status = time.monotonic(), StatusLine()

    def progress(running: list[str]) -> None:
        have = sum(min(_complete(bag_root, preset.task, e), n) for e, n in wanted.items())
        status.update(f"[{_now()}] demonstrations {have}/{total} "
                      f"({time.monotonic() - started:.0f} s; recording: {', '.join(running)})")

    try:
        recording.run_pairs(preset.task, jobs, bag_root, logs, env, pairs, progress, poll_s=0.5,
                            wrist_camera=WRIST in views)
    except recording.RecordingFailed as err:
        raise RuntimeError(str(err)) from None
    elapsed = time.monotonic() - started
    have = sum(min(_complete(bag_root, preset.task, e), n) for e, n in wanted.items())
    if have < total:  # a recorder stopped by a signal exits 0 with its job unfinished
        raise RuntimeError(f"the recorders ended with {have} of {total} demonstrations; see {logs}/*_recorder.log")
    status.done(f"[{_now()}] demonstrations {total}/{total} recorded in {elapsed:.0f} s")
    return elapsed


def _num_samples(bag_dir: Path, demos: int) -> int:
    return sum(read_description(b)["steps"] for b in list_bags(bag_dir).complete[:demos])


WIDTHS = (5, 7, 10, 17, 8, 9, 11, 7)


def _row(cells) -> str:
    return "  ".join(str(c).rjust(w) for c, w in zip(cells, WIDTHS))


def _robots_line(out: Path, preset: Preset, server_round: int) -> str:
    """What the robots said last in this round (their Instruction feedback, via the aggregator)."""
    progress = Progress.load(out)
    clients = progress.clients if progress is not None and progress.round == server_round else {}
    training = [c for c in clients.values() if c.stage == "training"]
    # Evaluations follow the round's training, by other sampled robots: count no further than the round's.
    done = min(sum(c.stage == "replying" for c in clients.values()), preset.fleet.clients_per_round)
    line = f"{done}/{preset.fleet.clients_per_round} robots trained"
    if training:
        slowest = min(training, key=lambda c: c.epoch)
        line += f", slowest at epoch {slowest.epoch}/{slowest.total_epochs} (loss {slowest.loss:.4f})"
    elif done >= preset.fleet.clients_per_round:
        line += ", aggregating and evaluating"
    return line


HONEST_APP = "flame_client.apps.bc:app"
BYZANTINE_APP = "flame_client.apps.byzantine:app"


def _robot_app(preset: Preset, env_id: int) -> tuple[str, str]:
    """The ClientApp a robot hosts and the node config it adds to the BC app's: the one place that
    decides which robots are Byzantine (`Preset.attacker_envs`)."""
    if preset.privacy.secure_aggregation == "on":
        return secure_aggregation.CLIENT_APP, ""
    if env_id not in preset.attacker_envs:
        return HONEST_APP, ""
    return BYZANTINE_APP, preset.byzantine.spec.node_config()


def _privacy_parameters(preset: Preset, bag_root: Path) -> dict:
    """The FLAME ServerApp's differential privacy (its robots get the clipping mod, _robot_rows) and secure
    aggregation (its robots host the SecAgg+ ClientApp, _robot_app), whose largest weight is the largest
    sample count a robot declares: SecAgg+ quantises each update scaled by its weight over that."""
    secure = {}
    if preset.privacy.secure_aggregation == "on":
        secure = {"secure_aggregation": True, "secagg_max_weight": float(max(
            _num_samples(env_dir(bag_root, preset.task, e), preset.fleet.demos_per_client)
            for e in preset.train_envs))}
    if not preset.privacy.dp_clip:
        return secure
    return {"dp_clipping_norm": preset.privacy.dp_clip, "dp_noise_multiplier": preset.privacy.dp_noise, **secure}


def _robot_rows(preset: Preset, bag_root: Path, keys: Path, seed: int) -> list[dict]:
    """Every robot's fields (flame_client.fleet's robot fields): id, app, environment, data, keys."""
    rows = []
    for e in preset.train_envs:
        bag_dir = env_dir(bag_root, preset.task, e)
        client_app, attack_config = _robot_app(preset, e)
        client_id = f"robot_{e}"
        rows.append({"client_id": client_id, "client_app": client_app, "task": preset.task, "env_id": e,
                     "num_samples": _num_samples(bag_dir, preset.fleet.demos_per_client),
                     # The policy's shape comes with every instruction (the FLAME ServerApp's model-args).
                     "node_config": f"bag-dir='{bag_dir}' demos={preset.fleet.demos_per_client} seed={seed + e} "
                                    f"torch-threads=1 device='{preset.fleet.device}' {attack_config}".rstrip(),
                     "private_key": robot_parameters(keys, client_id)["private_key"],
                     **({"client_mods": privacy.CLIENT_MOD} if preset.privacy.dp_clip else {})})
    return rows


@dataclass
class RobotProcess:
    """A process the demo started for robots: one robot client, or a fleet host of several."""

    process: subprocess.Popen
    robots: int
    log: Path

    def exit_line(self) -> str:
        """What the process said last (a traceback's last line names its error)."""
        lines = [line for line in self.log.read_text(errors="replace").splitlines() if line.strip()] \
            if self.log.is_file() else []
        return (lines[-1].strip()[:300] if lines else "its log is empty") + f"; see {self.log}"


def start_robots(preset: Preset, bag_root: Path, keys: Path, logs: Path, env: dict, seed: int,
                 processes: list) -> list[RobotProcess]:
    """The robot clients: a process each, or (`robots_per_host`) fleet hosts of that many robots, each
    appended to `processes` as it starts (a signal midway leaves the caller all there is to stop).
    Robots share the cores: one torch thread each keeps them from fighting over them."""
    rows = _robot_rows(preset, bag_root, keys, seed)
    aggregator_key = robot_parameters(keys, "")["aggregator_key"]
    update_bytes = weight_bytes(policy_from(preset.policy))
    started = []
    if not preset.fleet.robots_per_host:
        robot_env = {**env, **segment_env(update_bytes)}  # its update is all a robot sends of size
        for row in rows:
            client_id = row.pop("client_id")
            started.append(RobotProcess(start_robot_client(client_id, row.pop("client_app"), logs, env=robot_env,
                                                           aggregator_key=aggregator_key, **row),
                                        1, logs / f"{client_id}.log"))
            processes.append(started[-1].process)
        return started
    for host, k in enumerate(range(0, len(rows), preset.fleet.robots_per_host)):
        robots_file = logs.parent / "fleet" / f"fleet_{host}.yaml"
        robots_file.parent.mkdir(parents=True, exist_ok=True)
        hosted = rows[k:k + preset.fleet.robots_per_host]
        robots_file.write_text(yaml.safe_dump({"robots": hosted}, sort_keys=False))
        log = logs / f"fleet_{host}.log"
        host_env = {**env, **segment_env(update_bytes, in_flight=len(hosted))}  # its robots may reply together
        started.append(RobotProcess(start_node("flame_client", "fleet", log, env=host_env, node_name=f"fleet_{host}",
                                               robots_file=str(robots_file), aggregator_key=aggregator_key,
                                               torch_threads=1), len(hosted), log))
        processes.append(started[-1].process)
    return started


class RobotWatch:
    """Says when a robot process exits, and stops the demo once too few robots are left for a round:
    the aggregator would wait for them for ever."""

    def __init__(self, robots: list[RobotProcess], per_round: int):
        self.robots, self.per_round, self.reported = robots, per_round, set()

    def check(self, status: StatusLine) -> None:
        for k, robot in enumerate(self.robots):
            if k not in self.reported and robot.process.poll() is not None:
                self.reported.add(k)
                status.done(f"[{_now()}] {robot.log.stem} exited with {robot.process.returncode}: "
                            f"{robot.exit_line()}")
        alive = sum(r.robots for r in self.robots if r.process.poll() is None)
        if alive < self.per_round:
            first = self.robots[min(self.reported)]
            raise RuntimeError(f"only {alive} robot(s) left running, fewer than the {self.per_round} a round "
                               f"needs; {first.log.stem} exited first: {first.exit_line()}")


def federate(preset: Preset, bag_root: Path, out: Path, logs: Path, env: dict, seed: int = 0) -> float:
    fraction = preset.fleet.clients_per_round / preset.fleet.clients
    # An authenticated fleet, the default path: keys for this run in its folder.
    keys = out / "keys"
    ensure_keys(keys, [f"robot_{e}" for e in preset.train_envs])
    processes = []  # every process started, so a signal between two starts leaves none behind
    small_env = {**env, **segment_env(0)}  # a sim node's camera images
    # The global model, latched, and the next round's beside it while robots still read the last.
    aggregator_env = {**env, **segment_env(weight_bytes(policy_from(preset.policy)), in_flight=2)}
    try:
        if preset.evaluation.eval_mode == "ros":
            processes.append(start_node("flame_sim", "sim_node", logs / "evaluator_sim.log", env=small_env,
                                        namespace="/evaluator", task=preset.task,
                                        env_id=preset.evaluation.validation_env_ids[0],
                                        wrist_camera=WRIST in preset.policy.views))
        aggregator = start_node(
            "flame_server", "aggregator", logs / "aggregator.log", env=aggregator_env, strategy=preset.strategy,
            num_rounds=preset.fleet.rounds, min_clients=preset.fleet.clients, fraction_train=fraction,
            fraction_evaluate=fraction,
            strategy_args=json.dumps({"min_train_nodes": preset.fleet.clients_per_round,
                                      "min_evaluate_nodes": preset.fleet.clients_per_round,
                                      **json.loads(preset.strategy_args)}),
            round_timeout=preset.fleet.round_timeout, run_dir=str(out), seed=seed,
            model="flame_learning.policy:make_policy", model_args=json.dumps(preset.policy.to_json()),
            train_config=json.dumps(preset.train.to_flower()),
            evaluation=json.dumps(preset.evaluation.config(preset.task, str(bag_root), preset.fleet.device, seed)),
            **_privacy_parameters(preset, bag_root), **aggregator_parameters(keys))
        processes.append(aggregator)
        robots = RobotWatch(start_robots(preset, bag_root, keys, logs, env, seed, processes),
                            preset.fleet.clients_per_round)
        fleet = preset.fleet
        print(f"[{_now()}] federation: {preset.strategy}, {fleet.rounds} rounds, {fleet.clients_per_round} of "
              f"{fleet.clients} robots per round, {preset.train.local_epochs} local epochs; logs in {logs}")
        if preset.byzantine.attackers:
            print(f"[{_now()}] Byzantine robots: {byzantine_line(preset)}")
        if preset.privacy.dp_clip or preset.privacy.secure_aggregation == "on":
            print(f"[{_now()}] privacy: {privacy_line(preset)}")
        print(_row(ROUND_COLUMNS), flush=True)
        started, shown, status = time.monotonic(), 0, StatusLine()
        while True:
            path = RoundRecord.path(out, shown)
            if path.exists():
                status.done(_row(round_cells(RoundRecord.load(path))))
                shown += 1
                continue
            if aggregator.poll() is not None:
                break
            robots.check(status)
            stage = ("evaluating the initial model" if shown == 0
                     else f"round {shown}: {_robots_line(out, preset, shown)}" if shown <= preset.fleet.rounds
                     else "rolling the best round out on the test environments")
            status.update(f"  {stage}… {time.monotonic() - started:.0f} s")
            time.sleep(0.5)
    finally:
        stop_all(processes)
    if aggregator.returncode != 0:
        raise RuntimeError(f"the aggregator exited with {aggregator.returncode}; see {logs / 'aggregator.log'}")
    if not (out / RunSummary.FILE).is_file():  # stopped by a signal: exit 0, the run unfinished
        raise RuntimeError(f"the aggregator stopped before the run finished; see {logs / 'aggregator.log'} "
                           "(an aggregator started again on its run folder resumes the run)")
    return time.monotonic() - started


def run_flame(preset: Preset, out: Path, bag_root: Path, seed: int = 0) -> FinalEvaluation:
    """Record, federate, evaluate and report one preset; returns the run's evaluation summary."""
    out = out.resolve()
    logs = out / "logs"
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    (out / "preset.json").write_text(json.dumps(preset.settings(), indent=1) + "\n")
    (out / BYZANTINE_FILE).write_text(json.dumps(byzantine_record(preset), indent=1) + "\n")
    print(f"[{_now()}] FLAME {preset.name}: {preset.task}, {preset.strategy}; run folder {out}")
    started = time.monotonic()
    bag_root = camera_root(bag_root, preset.policy.views).resolve()
    record_s = record_demos(preset, bag_root, logs, env)
    rounds_before = len(recorded_rounds(out))  # a folder that holds rounds already is resumed, not started anew
    federate_s = federate(preset, bag_root, out, logs, env, seed)
    timings = {"record_s": record_s, "federate_s": federate_s, "total_s": time.monotonic() - started,
               "rounds_before": rounds_before}
    report = write_report(out, preset, timings)
    print(f"[{_now()}] report: {report}")
    return FinalEvaluation.load(out)
