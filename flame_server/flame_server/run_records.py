"""The run folder and the records in it, as typed dataclasses with save and load.

    <run_dir>/round_NNN.pt        the global model after round NNN (torch state_dict; 000: the initial one)
    <run_dir>/round_NNN.json      RoundRecord: who replied, where the time went, metrics, central evaluation
    <run_dir>/progress.json       Progress: the robots' latest Instruction feedback in the running round
    <run_dir>/evaluation.json     FinalEvaluation: the best round on validation, rolled out on test
    <run_dir>/summary.json        RunSummary: the run's metrics per round and its final model
    <run_dir>/run.json            RunIdentity: the ServerApp and configuration the folder belongs to
    <run_dir>/resume.pkl          ResumeState: what a restarted aggregator needs to go on after a round

Every file is written to a temporary file beside it and renamed, so a reader never sees half of one.
The aggregator writes them; the report, the live table of `flame demo` and the tests read them.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import random
import tempfile
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from flwr.app import ArrayRecord

from flame_learning.checkpoints import EVALUATION_FILE, model_path, model_spec_path
from flame_learning.evaluation import EvaluationReport, SplitResult
from flame_transport.errors import short

TEMPORARY_SUFFIX = ".tmp"


def atomic_write(path: Path, write) -> None:
    """Write to a temporary file beside `path`, then rename: readers never see half a file.
    A full disk raises an OSError that names `path`."""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMPORARY_SUFFIX)
    except OSError as err:
        raise _named(err, path) from None
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise _named(err, path) from None
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _named(err: OSError, path: Path) -> OSError:
    if err.errno == errno.ENOSPC:
        return OSError(errno.ENOSPC, f"no space left on the device for {path}")
    return err


def remove_orphaned_temporaries(run_dir: Path) -> list[Path]:
    """What a writer killed mid-write left (its temporary file): never read, removed at start."""
    orphans = sorted(Path(run_dir).glob(f".*{TEMPORARY_SUFFIX}"))
    for orphan in orphans:
        orphan.unlink(missing_ok=True)
    return orphans


def _save_json(path: Path, payload: dict) -> Path:
    text = json.dumps(payload, indent=2, sort_keys=True).encode()
    atomic_write(path, lambda f: f.write(text))
    return path


def _load_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def _plain(cls, data: dict):
    """A flat dataclass from its JSON object (unknown keys are a newer writer's; ignored)."""
    return cls(**{f.name: data[f.name] for f in fields(cls) if f.name in data})


# ----------------------------------------------------------------------------- rounds

@dataclass
class ReplyRecord:
    """One line of a round's ledger: what came back from whom, and where the time went."""

    client_id: str
    message_type: str
    accepted: bool
    reason: str = ""
    round_trip_s: float = 0.0
    client_decode_s: float = 0.0
    client_compute_s: float = 0.0
    client_encode_s: float = 0.0
    server_decode_s: float = 0.0
    timeouts_in_a_row: int = 0     # rounds this robot let run out, this one included
    by_reference: bool = False     # its arrays came on its host's update topic, not in the reply
    bytes_received: int | None = None  # the reply serialized, and the arrays of the updates it names

    @property
    def is_train(self) -> bool:
        return self.message_type.startswith("train")


@dataclass
class PushStats:
    """One push of instructions: how the arrays went out."""

    encode_s: float = 0.0
    bytes_published: int = 0
    inline_records: int = 0
    referenced_records: int = 0


@dataclass
class RoundRecord:
    round: int
    run_id: int
    strategy: str
    wall_s: float                  # the round's federated part: instructions out, replies in, aggregation
    aggregate_s: float = 0.0       # the strategy's aggregate_train
    evaluate_s: float = 0.0        # central evaluation after the round
    train_metrics: dict = field(default_factory=dict)
    evaluate_metrics: dict = field(default_factory=dict)
    replies: list[ReplyRecord] = field(default_factory=list)
    pushes: list[PushStats] = field(default_factory=list)
    central: EvaluationReport | None = None
    model_updated: bool = True     # False: the strategy aggregated nothing (too few valid replies)
    short_of_replies: bool = False  # fewer updates aggregated than the run's min_replies

    @staticmethod
    def path(run_dir: Path, server_round: int) -> Path:
        return Path(run_dir) / f"round_{server_round:03d}.json"

    def train_replies(self) -> dict[str, ReplyRecord]:
        return {r.client_id: r for r in self.replies if r.is_train}

    @property
    def updates_aggregated(self) -> int:
        """Robots whose train replies were accepted: one update each (a SecAgg+ round takes four replies of a
        robot for its one masked update)."""
        return len({r.client_id for r in self.replies if r.is_train and r.accepted})

    def save(self, run_dir: Path) -> Path:
        payload = asdict(self)
        payload["central"] = self.central.to_json() if self.central is not None else None
        return _save_json(self.path(run_dir, self.round), payload)

    @classmethod
    def load(cls, path: Path) -> RoundRecord:
        data = _load_json(path)
        record = _plain(cls, data)
        record.replies = [_plain(ReplyRecord, r) for r in data.get("replies", [])]
        record.pushes = [_plain(PushStats, p) for p in data.get("pushes", [])]
        record.central = EvaluationReport.from_json(data["central"]) if data.get("central") else None
        return record


def recorded_rounds(run_dir: Path) -> list[int]:
    """The rounds a run folder holds records of, in order (read from their names: nothing parsed)."""
    return sorted(int(p.name[6:9]) for p in Path(run_dir).glob("round_[0-9][0-9][0-9].json"))


def load_rounds(run_dir: Path) -> list[RoundRecord]:
    return [RoundRecord.load(RoundRecord.path(run_dir, r)) for r in recorded_rounds(run_dir)]


def save_model(run_dir: Path, server_round: int, arrays: ArrayRecord, spec: dict | None = None) -> Path:
    """round_NNN.pt, and beside it (with `spec`, checkpoints.model_spec) round_NNN.model.json: what builds it."""
    state_dict = arrays.to_torch_state_dict()
    path = model_path(run_dir, server_round)
    if spec is not None:
        text = json.dumps(spec, indent=1) + "\n"
        atomic_write(model_spec_path(path), lambda f: f.write(text.encode()))
    atomic_write(path, lambda f: torch.save(state_dict, f))
    return path


def load_model(run_dir: Path, server_round: int) -> dict[str, torch.Tensor]:
    return torch.load(model_path(run_dir, server_round), weights_only=True)


# ----------------------------------------------------------------------------- progress

@dataclass
class ClientProgress:
    stage: str
    epoch: int = 0
    total_epochs: int = 0
    loss: float = float("nan")
    fraction: float = 0.0


@dataclass
class Progress:
    time: float
    round: int
    clients: dict[str, ClientProgress] = field(default_factory=dict)

    @staticmethod
    def path(run_dir: Path) -> Path:
        return Path(run_dir) / "progress.json"

    def save(self, run_dir: Path) -> Path:
        return _save_json(self.path(run_dir), asdict(self))

    @classmethod
    def load(cls, run_dir: Path) -> Progress | None:
        """The latest progress, or None where none was written yet."""
        try:
            data = _load_json(cls.path(run_dir))
        except FileNotFoundError:
            return None
        return cls(time=data["time"], round=data["round"],
                   clients={c: _plain(ClientProgress, p) for c, p in data["clients"].items()})


# ----------------------------------------------------------------------------- the end of a run

@dataclass
class RolloutShown:
    """The test rollout whose camera frames were saved as a GIF."""

    env_id: int
    episode: int
    success: bool
    steps: int


@dataclass
class OtherRule:
    """The best round by the other tie-break rule (evaluation.BEST_ROUND_TIE_BREAKS), and its test figures
    where it is another round (None: the same round as the run's rule)."""

    tie_break: str
    best_round: int
    test: SplitResult | None = None

    def to_json(self) -> dict:
        return {"tie_break": self.tie_break, "best_round": self.best_round,
                "test": None if self.test is None else self.test.to_json()}

    @classmethod
    def from_json(cls, data: dict) -> OtherRule:
        test = data.get("test")
        return cls(data["tie_break"], int(data["best_round"]), None if test is None else SplitResult.from_json(test))


@dataclass
class FinalEvaluation:
    """FLAME's protocol: the round best on validation, reported on test."""

    best_round: int
    task: str
    episodes_per_env: int
    mode: str
    report: EvaluationReport       # validation at the best round; test offline and online
    gif: str
    gif_episode: RolloutShown
    test_rollout_s: float
    other_rule: OtherRule | None = None  # None in runs from before both rules were kept

    FILE = EVALUATION_FILE

    @property
    def summary(self) -> dict[str, float]:
        return self.report.summary()

    @property
    def test(self) -> SplitResult:
        return self.report.test

    def save(self, run_dir: Path) -> Path:
        payload = asdict(self)
        payload["report"] = self.report.to_json()
        payload["other_rule"] = None if self.other_rule is None else self.other_rule.to_json()
        payload["summary"] = self.summary  # for readers without this module
        return _save_json(Path(run_dir) / self.FILE, payload)

    @classmethod
    def load(cls, run_dir: Path) -> FinalEvaluation:
        data = _load_json(Path(run_dir) / cls.FILE)
        evaluation = _plain(cls, data)
        evaluation.report = EvaluationReport.from_json(data["report"])
        evaluation.gif_episode = _plain(RolloutShown, data["gif_episode"])
        if data.get("other_rule") is not None:
            evaluation.other_rule = OtherRule.from_json(data["other_rule"])
        return evaluation


@dataclass
class RunSummary:
    run_id: int
    strategy: str
    num_rounds: int
    final_model: str
    train_metrics: dict[int, dict] = field(default_factory=dict)
    evaluate_metrics: dict[int, dict] = field(default_factory=dict)

    FILE = "summary.json"

    def save(self, run_dir: Path) -> Path:
        payload = asdict(self)
        for key in ("train_metrics", "evaluate_metrics"):
            payload[key] = {str(r): m for r, m in payload[key].items()}
        return _save_json(Path(run_dir) / self.FILE, payload)

    @classmethod
    def load(cls, run_dir: Path) -> RunSummary:
        summary = _plain(cls, _load_json(Path(run_dir) / cls.FILE))
        summary.train_metrics = {int(r): m for r, m in summary.train_metrics.items()}
        summary.evaluate_metrics = {int(r): m for r, m in summary.evaluate_metrics.items()}
        return summary


# ----------------------------------------------------------------------------- resuming

@dataclass
class RunIdentity:
    """Which run a folder holds: a restarted aggregator resumes it only under the same configuration.
    `code` (provenance) says what made the run; it is not part of the identity."""

    server_app: str
    config: dict
    code: dict = field(default_factory=dict)
    run_id: int | None = None  # the first process's; a resumed run keeps it

    FILE = "run.json"
    # What the aggregator writes in a run folder: removed when a run starts over there.
    RUN_FILES = ("round_[0-9][0-9][0-9].pt", "round_[0-9][0-9][0-9].json", "round_[0-9][0-9][0-9].model.json",
                 "progress.json", "evaluation.json", "summary.json", "run.json", "resume.pkl")

    def save(self, run_dir: Path) -> Path:
        return _save_json(Path(run_dir) / self.FILE, asdict(self))

    @classmethod
    def load(cls, run_dir: Path) -> RunIdentity | None:
        path = Path(run_dir) / cls.FILE
        return _plain(cls, _load_json(path)) if path.is_file() else None

    def differences(self, other: RunIdentity, defaults: dict | None = None) -> list[str]:
        """How `other` differs from this run; a setting this run's folder predates counts as its default."""
        defaults = defaults or {}
        mine = {**{k: v for k, v in defaults.items() if k not in self.config}, **self.config}
        keys = sorted(set(mine) | set(other.config))
        found = [f"{k}: {short(repr(mine.get(k)), 60)} there, {short(repr(other.config.get(k)), 60)} now"
                 for k in keys if mine.get(k) != other.config.get(k)]
        if self.server_app != other.server_app:
            found.insert(0, f"server_app: {self.server_app} there, {other.server_app} now")
        return found


@dataclass
class ResumeState:
    """What a restarted aggregator needs to go on after round `round`: the strategy as it stood
    (its server-optimiser moments, momentum, ...) and the random generators (Flower samples robots
    with `random`). Written after every round's record; the global model is round_NNN.pt.
    A pickle: it is only ever read back by the aggregator that wrote it, from its own run folder."""

    round: int
    strategy: bytes
    python_random: tuple
    numpy_random: tuple
    torch_random: bytes

    FILE = "resume.pkl"

    @classmethod
    def capture(cls, server_round: int, strategy: bytes) -> ResumeState:
        return cls(round=server_round, strategy=strategy, python_random=random.getstate(),
                   numpy_random=np.random.get_state(), torch_random=torch.get_rng_state().numpy().tobytes())

    def restore_random(self) -> None:
        random.setstate(self.python_random)
        np.random.set_state(self.numpy_random)
        torch.set_rng_state(torch.frombuffer(bytearray(self.torch_random), dtype=torch.uint8))

    def save(self, run_dir: Path) -> Path:
        path = Path(run_dir) / self.FILE
        atomic_write(path, lambda f: pickle.dump(self, f))
        return path

    @classmethod
    def load(cls, run_dir: Path) -> ResumeState | None:
        """None where there is none; a file that does not read back as one is a ValueError naming it."""
        path = Path(run_dir) / cls.FILE
        if not path.is_file():
            return None
        try:
            with open(path, "rb") as f:
                state = pickle.load(f)
        except Exception as err:  # noqa: BLE001 - truncated, overwritten or foreign: any of pickle's errors
            raise ValueError(f"{path} cannot be read back ({type(err).__name__}: {short(str(err), 120)})") from None
        if not isinstance(state, cls):
            raise ValueError(f"{path} holds a {type(state).__name__}, not a resume state")
        return state
