"""Writes a FLAME run folder as the rounds end (see run_records for the layout)."""

from __future__ import annotations

import time
from pathlib import Path

from flwr.app import ArrayRecord, MetricRecord

from flame_learning.evaluation import (
    BEST_ROUND_TIE_BREAKS,
    CentralEvaluator,
    EvaluationReport,
    SplitResult,
    best_round,
)
from flame_sim.pictures import save_gif
from flame_transport.flower_compat import AggregationLog

from .run_records import (
    FinalEvaluation,
    OtherRule,
    RolloutShown,
    RoundRecord,
    RunSummary,
    load_model,
    load_rounds,
    save_model,
)


class RunWriter:
    """Every round: the global model, its RoundRecord and (with an evaluator) its central evaluation.
    At the end: the round best on validation rolled out on test, and the run's summary."""

    def __init__(self, run_dir: Path, run_id: int, strategy: str, num_rounds: int, grid,
                 aggregation: AggregationLog, evaluator: CentralEvaluator | None, logger,
                 model_spec: dict | None = None):
        self.run_dir, self.run_id, self.strategy, self.num_rounds = Path(run_dir), run_id, strategy, num_rounds
        self.run_dir.mkdir(parents=True, exist_ok=True)
        # A RosGrid keeps a ledger of replies and pushes; Flower's own grids do not.
        self.ledger = getattr(grid, "ledger", None)
        self.aggregation, self.evaluator, self.logger = aggregation, evaluator, logger
        self.model_spec = model_spec  # written beside every checkpoint (checkpoints.model_spec)
        self.central: dict[int, EvaluationReport] = {}
        self.on_round_recorded = lambda server_round: None  # after each round's files are written
        self.explain_unchanged = lambda updates: ""  # why a strategy could not aggregate that many updates
        # Rounds aggregating fewer updates than `min_replies`: past `max_short_rounds` of them the run
        # is not the run asked for, and fails (0 replies needed: never).
        self.min_replies, self.max_short_rounds = 0, 0
        self.short_rounds: list[int] = []
        self._round_started = time.monotonic()

    def restore(self, last_round: int) -> None:
        """Take a run up again after `last_round`: its evaluation history and metrics, from its records."""
        for record in load_rounds(self.run_dir):
            if record.round > last_round:
                continue  # written by a process that died before it could checkpoint the round
            if record.central is not None:
                self.central[record.round] = record.central
            self.aggregation.aggregate_s[record.round] = record.aggregate_s
            self.aggregation.train_metrics[record.round] = record.train_metrics
            self.aggregation.evaluate_metrics[record.round] = record.evaluate_metrics
            if not record.model_updated:
                self.aggregation.unchanged.add(record.round)
            if record.short_of_replies:
                self.short_rounds.append(record.round)

    def end_of_round(self, server_round: int, arrays: ArrayRecord) -> MetricRecord | None:
        """Flower's `evaluate_fn`: called with the initial model (round 0) and after every round."""
        replies, pushes = self.ledger.drain() if self.ledger is not None else ([], [])
        wall = time.monotonic() - self._round_started
        save_model(self.run_dir, server_round, arrays, self.model_spec)
        if self.evaluator is not None:
            self.central[server_round] = self.evaluator.evaluate_round(arrays, server_round)
        record = RoundRecord(
            round=server_round, run_id=self.run_id, strategy=self.strategy, wall_s=wall,
            aggregate_s=self.aggregation.aggregate_s.get(server_round, 0.0),
            evaluate_s=time.monotonic() - self._round_started - wall,
            train_metrics=self.aggregation.train_metrics.get(server_round, {}),
            evaluate_metrics=self.aggregation.evaluate_metrics.get(server_round, {}),
            replies=replies, pushes=pushes, central=self.central.get(server_round),
            model_updated=server_round not in self.aggregation.unchanged)
        record.short_of_replies = server_round > 0 and record.updates_aggregated < self.min_replies
        record.save(self.run_dir)
        self.on_round_recorded(server_round)
        if record.short_of_replies:
            self._short_round(record)
        if not record.model_updated:
            why = self.explain_unchanged(record.updates_aggregated)
            self.logger.error(f"round {server_round}: {self.strategy} aggregated nothing ({record.updates_aggregated} "
                              "valid update(s)); the global model is unchanged" + (f": {why}" if why else ""))
        if server_round:
            rejected = [f"{r.client_id}: {r.reason}" for r in replies if not r.accepted]
            self.logger.info(f"round {server_round}/{self.num_rounds} done in {wall:.2f} s: "
                             f"{record.updates_aggregated} update(s) aggregated, train {record.train_metrics}, "
                             f"evaluate {record.evaluate_metrics}"
                             + (f"; failed or rejected: {rejected}" if rejected else ""))
        self._round_started = time.monotonic()
        return MetricRecord(record.central.summary()) if record.central is not None else None

    def _short_round(self, record: RoundRecord) -> None:
        self.short_rounds.append(record.round)
        allowed = self.max_short_rounds
        self.logger.warning(f"round {record.round}: {record.updates_aggregated} update(s) aggregated, fewer than the "
                            f"{self.min_replies} the run needs (min_replies); {len(self.short_rounds)} such round(s) "
                            f"so far, {allowed} allowed (max_short_rounds)")
        if len(self.short_rounds) > allowed:
            raise RuntimeError(f"rounds {', '.join(map(str, self.short_rounds))} aggregated fewer than min_replies "
                               f"({self.min_replies}) updates, more than max_short_rounds ({allowed}) allows: the run "
                               f"is not the one asked for (see the rejections in {self.run_dir}/round_*.json)")

    def finish(self) -> None:
        """The test evaluation and the summary; a run in which no round changed the model failed."""
        if self.evaluator is not None:
            self._evaluate_best_round()
        RunSummary(run_id=self.run_id, strategy=self.strategy, num_rounds=self.num_rounds,
                   final_model=f"round_{self.num_rounds:03d}.pt", train_metrics=self.aggregation.train_metrics,
                   evaluate_metrics=self.aggregation.evaluate_metrics).save(self.run_dir)
        if self.aggregation.unchanged >= set(range(1, self.num_rounds + 1)):
            raise RuntimeError(f"no round of {self.num_rounds} aggregated any update: the final model is the "
                               f"initial one (see the rejections in {self.run_dir}/round_*.json)")

    def _other_rule(self, best: int) -> OtherRule:
        """The best round by the other rule (ELSA's `first` beside our `lowest_rmse`, or the reverse), rolled
        out on test too where it is another round: the paper's columns and ours each by their own rule."""
        rule = next(r for r in BEST_ROUND_TIE_BREAKS if r != self.evaluator.config.tie_break)
        other = best_round(self.central, rule)
        if other == best:
            return OtherRule(rule, other)
        self.logger.info(f"best round by the other rule ({rule}): {other}; rolling it out on the test environments")
        at_other = self.central[other]
        success = self.evaluator.test_success(load_model(self.run_dir, other))
        return OtherRule(rule, other, SplitResult(at_other.test.rmse, success, at_other.test.mse_raw))

    def _evaluate_best_round(self) -> None:
        """FLAME's protocol: the round best on validation is the one reported on test."""
        best = best_round(self.central, self.evaluator.config.tie_break)
        self.logger.info(f"best round on validation: {best}; rolling it out on the test environments")
        started = time.perf_counter()
        success, shown = self.evaluator.evaluate_test(load_model(self.run_dir, best))
        at_best = self.central[best]
        report = EvaluationReport(validation=at_best.validation, test=SplitResult(at_best.test.rmse, success,
                                                                            at_best.test.mse_raw))
        outcome = "success" if shown.success else "failure"
        gif = save_gif(shown.images, self.run_dir / f"best_policy_test_env{shown.env_id}_{outcome}.gif")
        config = self.evaluator.config
        evaluation = FinalEvaluation(
            best_round=best, task=config.task, episodes_per_env=config.episodes, mode=config.mode, report=report,
            gif=gif.name, gif_episode=RolloutShown(shown.env_id, shown.episode, shown.success, shown.steps),
            test_rollout_s=time.perf_counter() - started, other_rule=self._other_rule(best))
        evaluation.save(self.run_dir)
        self.logger.info(f"test at round {best}: {evaluation.summary}")
        self.evaluator.close()
