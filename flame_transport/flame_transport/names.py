"""Default names and QoS of the federation graph (docs/ARCHITECTURE.md, "The federation contract").
All are remappable."""

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

AGGREGATOR_NODE = "/aggregator"
AGGREGATOR_SENDER = "aggregator"


def register_service(aggregator: str) -> str:
    return f"{aggregator}/register"


def heartbeat_topic(aggregator: str) -> str:
    return f"{aggregator}/heartbeat"


def model_topic(aggregator: str) -> str:
    return f"{aggregator}/global_model"


def verdict_topic(aggregator: str) -> str:
    return f"{aggregator}/verdicts"


def update_topic(host_node: str) -> str:
    """Where the robots of one process (a robot client, a fleet host) publish their updates; every robot
    tells the aggregator the name when it registers."""
    return f"{host_node}/updates"


def epoch_topic(aggregator: str) -> str:
    """Latched: the id of the aggregator process now serving; robots register again when it changes."""
    return f"{aggregator}/epoch"


# Late-joining clients must still get the round's weights: latch the last few models.
MODEL_QOS = QoSProfile(
    depth=4,
    history=HistoryPolicy.KEEP_LAST,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
# A robot reads every model that arrives: with a reader history of the last few, a flood of junk
# from another writer could push the aggregator's model out before the robot took it.
MODEL_READER_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_ALL,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)


def update_qos(robots: int) -> QoSProfile:
    """A host's update writer: reliable and volatile (Fast DDS lets an update go from the writer's history once
    the readers have it, where a latched one would stay for the process's life), deep enough for one update
    in flight per robot of the host. A robot publishes only once a reader is matched (the aggregator's, which
    subscribes when it first instructs one of the host's robots)."""
    return QoSProfile(depth=max(1, robots) + 1, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)


# The aggregator reads every update that arrives, like a robot its models: junk from another writer
# must not push a robot's update out of a shallow history before it is taken.
UPDATE_READER_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
# A fleet registers at once: every request is kept until it is answered (services keep 10 by default).
REGISTRATION_QOS = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
# Deep enough for a fleet's heartbeats arriving together (a reader that keeps the last 10 lost most of
# a fleet host's beats): a robot missing from it looks dead.
HEARTBEAT_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
VERDICT_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
EPOCH_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL)
