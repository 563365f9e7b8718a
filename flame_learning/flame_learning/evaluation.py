"""Central evaluation of the global policy, as FLAME judges it (docs/ARCHITECTURE.md, "Evaluation").

Offline, on the demonstration bags of the validation and test environments: our action RMSE on
scaled actions, and ELSA's validation MSE on raw actions (the paper's "RMSE"; training.OfflineMetrics).
Online: success over rollouts in those environments, the policy in the loop of the sim (in this
process, or over ROS 2 through a sim node). Validation is measured every round; the best round on
validation is then rolled out on test.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from flame_sim.envs import FLAME_ENVS_PER_TASK, HELD_OUT, make_env, rollout_seed
from flame_sim.tasks import TASKS

from . import bags
from .batched_rollout import Episode, RolloutPool, default_workers
from .controller import PolicyController
from .dataset import Samples, load_episodes, samples_from
from .devices import DEVICES, resolve_device, torch_threads
from .knobs import at_least, between, check_knobs, knob
from .policy import PolicyConfig
from .rollout import CAMERA_SIZE, RosRobot, SimRobot, run_episode
from .training import offline_metrics

# Among rounds of equal validation success: the lowest validation RMSE (ours), or the earliest (ELSA
# keeps the first checkpoint that reaches its best reward).
BEST_ROUND_TIE_BREAKS = ("lowest_rmse", "first")
MAX_CAMERA_SIZE = 512
GIF_SIZE = CAMERA_SIZE  # the one test rollout kept to look at renders at the sim node's camera size
VALIDATION_START = FLAME_ENVS_PER_TASK - 2 * HELD_OUT  # env 400: FLAME's first validation environment
TEST_START = FLAME_ENVS_PER_TASK - HELD_OUT            # env 410: the first test environment


@dataclass(frozen=True)
class EvaluationConfig:
    task: str
    validation_envs: tuple[int, ...]
    test_envs: tuple[int, ...]
    bag_root: str = "bags"
    episodes: int = 1              # online rollouts per environment
    validation_episodes: int | None = None  # per validation environment, where not `episodes`
    demos_per_env: int = 0         # demonstrations used for offline RMSE, the first ones (0: all)
    mode: str = "inprocess"        # or "ros": through the sim node in `sim_namespace`
    sim_namespace: str = "/evaluator"
    index_seed: int = 0
    online_validation: bool = True  # roll out on validation every round (else offline only)
    max_steps: int = 300           # per rollout: ELSA's online evaluation gives every task 300
    tie_break: str = "lowest_rmse"  # among rounds of equal validation success (BEST_ROUND_TIE_BREAKS)
    camera_size: int | None = None  # in-process rollouts' camera, in pixels (None: the policy's input size)
    workers: int = 0               # in-process rollout worker processes (0: one per core)
    device: str = "cpu"            # where the policy runs (devices.DEVICES)
    run_seed: int = 0              # the run's seed: which rollouts each environment gets (envs.rollout_seed)

    @classmethod
    def from_json(cls, data: dict) -> EvaluationConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"evaluation: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        missing = [k for k in ("task", "validation_envs", "test_envs") if k not in data]
        if missing:
            raise ValueError(f"evaluation: missing key(s) {', '.join(missing)}")
        if data["task"] not in TASKS:
            raise ValueError(f"evaluation: unknown task '{data['task']}'; known: {', '.join(TASKS)}")
        values = dict(data)
        for key in ("validation_envs", "test_envs"):
            envs = values[key]
            if not isinstance(envs, list) or not envs or not all(isinstance(e, int) and e >= 0 for e in envs):
                raise ValueError(f"evaluation: {key} must be a non-empty list of environment ids, got {envs!r}")
            values[key] = tuple(envs)
        if values.get("mode", "inprocess") not in ("inprocess", "ros"):
            raise ValueError(f"evaluation: mode must be 'inprocess' or 'ros', got {values['mode']!r}")
        if not isinstance(values.get("episodes", 1), int) or values.get("episodes", 1) < 1:
            raise ValueError(f"evaluation: episodes must be a positive integer, got {values['episodes']!r}")
        validation_episodes = values.get("validation_episodes")
        if validation_episodes is not None and (not isinstance(validation_episodes, int) or validation_episodes < 1):
            raise ValueError(f"evaluation: validation_episodes must be a positive integer or null (as episodes), "
                             f"got {validation_episodes!r}")
        steps = values.get("max_steps", 300)
        if not isinstance(steps, int) or steps < 1:
            raise ValueError(f"evaluation: max_steps must be a positive integer, got {steps!r}")
        if values.get("tie_break", "lowest_rmse") not in BEST_ROUND_TIE_BREAKS:
            raise ValueError(f"evaluation: tie_break must be one of {', '.join(BEST_ROUND_TIE_BREAKS)}, "
                             f"got {values['tie_break']!r}")
        camera = values.get("camera_size")
        if camera is not None and (not isinstance(camera, int) or not 8 <= camera <= MAX_CAMERA_SIZE):
            raise ValueError(f"evaluation: camera_size must be null or 8..{MAX_CAMERA_SIZE} pixels, got {camera!r}")
        workers = values.get("workers", 0)
        if not isinstance(workers, int) or workers < 0:
            raise ValueError(f"evaluation: workers must be a non-negative integer (0: one per core), got {workers!r}")
        if values.get("device", "cpu") not in DEVICES:
            raise ValueError(f"evaluation: device must be one of {', '.join(DEVICES)}, got {values['device']!r}")
        run_seed = values.get("run_seed", 0)
        if not isinstance(run_seed, int) or run_seed < 0:
            raise ValueError(f"evaluation: run_seed must be a non-negative integer, got {run_seed!r}")
        demos = values.get("demos_per_env", 0)
        if not isinstance(demos, int) or demos < 0:
            raise ValueError(f"evaluation: demos_per_env must be a non-negative integer (0: all), got {demos!r}")
        return cls(**values)

    def envs(self, split: str) -> tuple[int, ...]:
        return self.validation_envs if split == "validation" else self.test_envs

    def episodes_per_env(self, split: str) -> int:
        if split == "validation" and self.validation_episodes is not None:
            return self.validation_episodes
        return self.episodes


@dataclass(frozen=True)
class EvaluationProtocol:
    """How a run judges its global policy, in numbers of environments, demonstrations and episodes: the
    evaluation part of a preset. `config` makes the aggregator's EvaluationConfig of it."""

    eval_demos: int = knob(10, "held-out demonstrations per validation and test environment, for the offline "
                           "metrics (the paper's: 10)", **at_least(1))
    validation_envs: int = knob(HELD_OUT, f"validation environments, from env {VALIDATION_START} (the paper's: "
                                f"{HELD_OUT})", **between(1, HELD_OUT))
    test_envs: int = knob(HELD_OUT, f"test environments, from env {TEST_START} (the paper's: {HELD_OUT})",
                          **between(1, HELD_OUT))
    rollouts_per_env: int = knob(5, "online episodes per test environment, and per validation environment "
                                 "unless --validation-rollouts says (the paper's: 5)", **at_least(1))
    validation_rollouts: int | None = knob(None, "online episodes per validation environment every round "
                                           "(default: --rollouts-per-env)", kind=int, **at_least(1))
    eval_mode: str = knob("inprocess", "where rollouts run: in the aggregator's process, or through a sim node "
                          "over ROS 2", choices=("inprocess", "ros"), cli=False)
    eval_max_steps: int = knob(300, "step limit of every evaluation rollout (300, as ELSA)", **at_least(1))
    tie_break: str = knob("lowest_rmse", "the best round among rounds of equal validation success: the lowest "
                          "validation RMSE (lowest_rmse) or the earliest (first, as ELSA)",
                          choices=BEST_ROUND_TIE_BREAKS)
    eval_camera: int | None = knob(None, f"camera size in pixels of the evaluation's in-process rollouts (default: "
                                   f"the policy's input size; {CAMERA_SIZE} renders as the sim node and the bags do, "
                                   f"and the policy resamples)", kind=int, **between(8, MAX_CAMERA_SIZE))
    eval_workers: int = knob(0, "rollout worker processes of the central evaluation (0: one per core)",
                             **at_least(0))

    def __post_init__(self):
        check_knobs(self)

    @property
    def validation_env_ids(self) -> list[int]:
        return list(range(VALIDATION_START, VALIDATION_START + self.validation_envs))

    @property
    def test_env_ids(self) -> list[int]:
        return list(range(TEST_START, TEST_START + self.test_envs))

    def config(self, task: str, bag_root: str, device: str = "cpu", run_seed: int = 0) -> dict:
        """The aggregator's `evaluation` parameter (EvaluationConfig's JSON) for this protocol, the policy on
        `device`, the rollouts of `run_seed`."""
        return {"task": task, "validation_envs": self.validation_env_ids, "test_envs": self.test_env_ids,
                "bag_root": bag_root, "episodes": self.rollouts_per_env,
                "validation_episodes": self.validation_rollouts, "demos_per_env": self.eval_demos,
                "mode": self.eval_mode, "max_steps": self.eval_max_steps, "tie_break": self.tie_break,
                "camera_size": self.eval_camera, "workers": self.eval_workers, "device": device,
                "run_seed": run_seed}


def mean_std(values) -> tuple[float, float]:
    values = np.asarray(list(values), dtype=float)
    return (float(values.mean()), float(values.std())) if len(values) else (math.nan, math.nan)


@dataclass
class SplitResult:
    """One split's figures, per environment: both offline metrics and, where rolled out, each
    episode's success."""

    rmse: dict[int, float] = field(default_factory=dict)      # ours, on scaled actions
    success: dict[int, list[bool]] | None = None
    mse_raw: dict[int, float] = field(default_factory=dict)   # ELSA's, on raw actions

    def mean_rmse(self) -> float:
        return mean_std(self.rmse.values())[0]

    def mean_mse_raw(self) -> float:
        return mean_std(self.mse_raw.values())[0]

    def mean_success(self) -> float | None:
        return None if self.success is None else mean_std(np.mean(s) for s in self.success.values())[0]

    def to_json(self) -> dict:
        out = {"rmse": {str(env): value for env, value in self.rmse.items()},
               "mse_raw": {str(env): value for env, value in self.mse_raw.items()}}
        if self.success is not None:
            out["success"] = {str(env): list(outcomes) for env, outcomes in self.success.items()}
        return out

    @classmethod
    def from_json(cls, data: dict) -> SplitResult:
        success = data.get("success")
        return cls(rmse={int(env): float(v) for env, v in data["rmse"].items()},
                   mse_raw={int(env): float(v) for env, v in data.get("mse_raw", {}).items()},  # older runs: none
                   success=None if success is None else {int(env): [bool(x) for x in v] for env, v in success.items()})


@dataclass
class EvaluationReport:
    validation: SplitResult
    test: SplitResult

    def summary(self) -> dict[str, float]:
        """Means over environments: val_rmse, test_rmse, val_mse_raw, test_mse_raw, and val_success /
        test_success where rolled out."""
        out = {}
        for part, short in ((self.validation, "val"), (self.test, "test")):
            if part.rmse:
                out[f"{short}_rmse"] = part.mean_rmse()
            if part.mse_raw:
                out[f"{short}_mse_raw"] = part.mean_mse_raw()
            if part.success is not None:
                out[f"{short}_success"] = part.mean_success()
        return out

    def to_json(self) -> dict:
        return {"validation": self.validation.to_json(), "test": self.test.to_json()}

    @classmethod
    def from_json(cls, data: dict) -> EvaluationReport:
        return cls(SplitResult.from_json(data["validation"]), SplitResult.from_json(data["test"]))


class CentralEvaluator:
    """Offline metrics and rollouts of the global policy. In-process rollouts run in a RolloutPool (worker
    processes stepping many episodes in lockstep); through ROS 2, one episode at a time on the sim node."""

    def __init__(self, config: EvaluationConfig, make_model, log=print):
        self.config, self.make_model, self.log = config, make_model, log
        self.device = resolve_device(config.device)
        self._samples: dict[tuple, Samples] = {}
        self._robot: RosRobot | None = None
        self._pools: dict[tuple[int, tuple[str, ...]], RolloutPool] = {}  # by camera size and views

    # -- offline ---------------------------------------------------------------------------
    def _held_out_samples(self, env_id: int, policy: PolicyConfig) -> Samples:
        key = (env_id, policy.image_size, policy.labels, policy.views)
        if key not in self._samples:  # decoded once per run
            directory = bags.env_dir(Path(self.config.bag_root), self.config.task, env_id)
            samples = samples_from(load_episodes(directory, self.config.demos_per_env or None), policy.image_size,
                                   policy.labels, policy.views)
            self._samples[key] = Samples(*(tensor.to(self.device) for tensor in
                                           (samples.images, samples.states, samples.actions)))
        return self._samples[key]

    def offline(self, model: torch.nn.Module, split: str) -> SplitResult:
        # Rounds are synchronous: the robots wait while the aggregator evaluates, so the offline pass
        # takes the cores the rollouts will (1.7x faster on 2 cores than the aggregator's one thread).
        with torch_threads(self._cores()):
            metrics = {env: offline_metrics(model, self._held_out_samples(env, model.config))
                       for env in self.config.envs(split)}
        return SplitResult(rmse={env: m.rmse for env, m in metrics.items()},
                           mse_raw={env: m.mse_raw for env, m in metrics.items()})

    # -- online ----------------------------------------------------------------------------
    def camera_size(self, model: torch.nn.Module) -> int:
        return self.config.camera_size or model.config.image_size

    def online(self, model: torch.nn.Module, split: str) -> dict[int, list[bool]]:
        """Success of each rollout, per environment."""
        envs, per_env = self.config.envs(split), self.config.episodes_per_env(split)
        if self.config.mode == "ros":
            controller = PolicyController(model)
            return {env: [self._ros_rollout(controller, env, k) for k in range(per_env)] for env in envs}
        episodes = [Episode(env, self._seed(env, k)) for env in envs for k in range(per_env)]
        outcomes = iter(self._pool(self.camera_size(model), model.config.views).run(model, episodes,
                                                                                   self.config.max_steps))
        return {env: [next(outcomes).success for _ in range(per_env)] for env in envs}

    def _seed(self, env: int, episode: int) -> int:
        return rollout_seed(make_env(self.config.task, env, self.config.index_seed).seed, episode, self.config.run_seed)

    def _cores(self) -> int:
        return self.config.workers or default_workers()

    def _pool(self, camera_size: int, views: tuple[str, ...]) -> RolloutPool:
        if (camera_size, views) not in self._pools:
            self._pools[camera_size, views] = RolloutPool(self.config.task, self.config.index_seed, camera_size,
                                                          self.config.workers, self.config.device, views)
        return self._pools[camera_size, views]

    def _ros_robot(self, views: tuple[str, ...]) -> RosRobot:
        """The sim node's driver, kept between rollouts (one per set of cameras)."""
        if self._robot is None or self._robot.views != views:
            if self._robot is not None:
                self._robot.close()
            self._robot = RosRobot(self.config.sim_namespace, views=views)
        return self._robot

    def _ros_rollout(self, controller: PolicyController, env: int, episode: int) -> bool:
        return run_episode(self._ros_robot(controller.model.config.views), controller, env, self._seed(env, episode),
                           self.config.max_steps)[0]

    def replay(self, model: torch.nn.Module, env: int, episode: int) -> RolloutFrames:
        """One rollout again, with its frames to look at (rendered at GIF_SIZE). In process, it is the
        rollout the pool ran, step for step (the same sim, policy and seed; BatchController's fixed-shape
        forward); through ROS 2, the sim node's camera frames."""
        frames: list = []
        if self.config.mode == "ros":
            robot = self._ros_robot(model.config.views)
        else:
            robot = SimRobot(self.config.task, self.config.index_seed, self.camera_size(model), display_size=GIF_SIZE,
                             views=model.config.views)
        try:
            success, steps = run_episode(robot, PolicyController(model), env, self._seed(env, episode),
                                         self.config.max_steps, frames)
        finally:
            if robot is not self._robot:
                robot.close()
        return RolloutFrames(env_id=env, episode=episode, success=success, steps=steps, images=frames)

    # -- per round and at the end ----------------------------------------------------------
    def evaluate_round(self, arrays, server_round: int) -> EvaluationReport:
        model = self._model(arrays)
        started = time.perf_counter()
        if server_round == 0 and self.config.online_validation and self.config.mode == "inprocess":
            self._pool(self.camera_size(model), model.config.views).start()  # workers start while bags decode
        report = EvaluationReport(self.offline(model, "validation"), self.offline(model, "test"))
        # Round 0 is the untrained model: its rollouts would only run out the clock.
        if self.config.online_validation and server_round > 0:
            report.validation.success = self.online(model, "validation")
        self.log(f"central evaluation, round {server_round}: " + ", ".join(
            f"{name} {value:.4f}" for name, value in report.summary().items()) +
            f" ({time.perf_counter() - started:.1f} s)")
        return report

    def test_success(self, arrays) -> dict[int, list[bool]]:
        """Success of the test rollouts, per environment."""
        return self.online(self._model(arrays), "test")

    def evaluate_test(self, arrays) -> tuple[dict[int, list[bool]], RolloutFrames]:
        """Test rollouts, and the camera frames of one of them to look at: the first success if
        there is one (rollouts are deterministic, so replaying it costs one episode)."""
        model = self._model(arrays)
        results = self.online(model, "test")
        successes = [(env, k) for env, outcomes in results.items() for k, ok in enumerate(outcomes) if ok]
        env, episode = successes[0] if successes else (self.config.test_envs[0], 0)
        return results, self.replay(model, env, episode)

    def _model(self, arrays) -> torch.nn.Module:
        model = self.make_model()
        model.load_state_dict(arrays.to_torch_state_dict() if hasattr(arrays, "to_torch_state_dict") else arrays)
        return model.to(self.device).eval()

    def close(self) -> None:
        if self._robot is not None:
            self._robot.close()
            self._robot = None
        for pool in self._pools.values():
            pool.close()
        self._pools.clear()


@dataclass
class RolloutFrames:
    """One rollout kept to look at: which, how it ended, and its camera frames."""

    env_id: int
    episode: int
    success: bool
    steps: int
    images: list = field(default_factory=list, repr=False)


def best_round(rounds: dict[int, EvaluationReport], tie_break: str = "lowest_rmse") -> int:
    """The round with the highest validation success, ties (and rounds without rollouts) broken by
    `tie_break`. Round 0, the untrained model, only when it is all there is."""
    if tie_break not in BEST_ROUND_TIE_BREAKS:
        raise ValueError(f"tie_break must be one of {', '.join(BEST_ROUND_TIE_BREAKS)}, got {tie_break!r}")
    candidates = {r: s for r, s in rounds.items() if r > 0} or rounds

    def key(r):
        validation = candidates[r].validation
        return -(validation.mean_success() or 0.0), validation.mean_rmse() if tie_break == "lowest_rmse" else r

    return min(candidates, key=key)
