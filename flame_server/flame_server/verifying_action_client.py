"""An rclpy ActionClient that files only the answers its caller vouches for.

On plain DDS anyone can start a second action server under a robot's action name. Both servers
get every request and both answer; rclpy takes the first answer to a request and drops the rest
("Ignoring unexpected ... response"), so the fastest liar would win every time. Judging each
answer before rclpy files it turns that round: a forged answer is dropped, and the robot's own
signed answer, arriving after it, is the one taken.

Two servers may also both answer a goal in full view of the judge (both accepting). rclpy forgets a
goal's request only once the executor has run its future's callbacks, so a second answer taken before
then is filed over the first, or, both accepting, makes `execute` raise ("Two goals were accepted with
the same ID"); it is dropped here as the repeat it is.

`execute` never raises: under rclpy's EventsExecutor, which spins the aggregator's instruction clients,
an exception out of an action client's `execute` kills the process (a segmentation fault, rclpy 7.1),
so one forged answer would take the aggregator down. What goes wrong is logged and the client goes on.

This leans on how rclpy hands a ready action client its data (`execute(taken_data)`, a dict with
'goal' and 'result' entries of (sequence number, response)); this module is the one place that does.
"""

from __future__ import annotations

from collections.abc import Callable

from rclpy.action import ActionClient

from flame_transport.errors import short
from flame_transport.throttled_log import ThrottledLog

# (goal uuid bytes, result response) -> why it is refused, or ""
ResultJudge = Callable[[bytes, object], str]
# goal response -> why it is refused, or ""
GoalJudge = Callable[[object], str]


class VerifyingActionClient(ActionClient):
    def __init__(self, node, action_type, action_name: str, *, judge_goal: GoalJudge, judge_result: ResultJudge,
                 **kwargs):
        super().__init__(node, action_type, action_name, **kwargs)
        self._judge_goal = judge_goal
        self._judge_result = judge_result
        self._refusals = ThrottledLog(node.get_logger())
        self._name = action_name

    async def execute(self, taken_data):
        try:
            self._judge(taken_data)
            await super().execute(taken_data)
        except Exception as err:  # noqa: BLE001 - see the module's docstring: it would end the process
            self._refusals.error(f"answers on {self._name} could not be filed: {type(err).__name__}: {short(err)}")

    def _judge(self, taken_data: dict) -> None:
        if "goal" in taken_data:
            sequence_number, response = taken_data["goal"]
            refusal = self._judged(self._judge_goal, response) or self._repeated_answer(sequence_number)
            if refusal:
                self._drop("goal", taken_data, refusal)
        if "result" in taken_data:
            sequence_number, response = taken_data["result"]
            goal_id = self._result_sequence_number_to_goal_id.get(sequence_number)
            refusal = self._judged(self._judge_result, bytes(goal_id.uuid), response) if goal_id is not None else ""
            if refusal:
                self._drop("result", taken_data, refusal)

    def _repeated_answer(self, sequence_number: int) -> str:
        answered = self._pending_goal_requests.get(sequence_number)
        if answered is not None and answered.done():
            return "the goal was answered already (another action server may be answering for the robot)"
        return ""

    @staticmethod
    def _judged(judge, *answer) -> str:
        """A judge that fails refuses the answer (and says why) rather than losing the rest of taken_data."""
        try:
            return judge(*answer)
        except Exception as err:  # noqa: BLE001 - whatever a peer sent, the client keeps serving
            return f"the answer could not be judged: {type(err).__name__}: {short(err)}"

    def _drop(self, what: str, taken_data: dict, refusal: str) -> None:
        del taken_data[what]
        self._refusals.warning(f"dropped a {what} answer on {self._name}: {short(refusal)}; "
                               "waiting for the robot's own")
