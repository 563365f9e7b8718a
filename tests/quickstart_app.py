"""A ServerApp + ClientApp pair written as in Flower's quickstart-pytorch, to host over ROS 2.

Nothing here knows about ROS: the ServerApp builds its strategy inside `main`, runs
`strategy.start(...)` with a central `evaluate_fn` and saves the final weights, exactly as it would
under Flower's own engines. The aggregator hosts it with `-p server_app:=quickstart_app:server_app`.

Run config: num-server-rounds (3), fraction-train (1.0), local-epochs (2), lr (0.1), out (the file
for the final weights; $QUICKSTART_OUT where the engine passes no run config).
"""

import json
import os

import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg
from torch import nn

NUM_PARTITIONS = 3


class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(4, 8), nn.Linear(8, 1)

    def forward(self, x):
        return self.fc2(torch.tanh(self.fc1(x)))


def make_net() -> Net:
    torch.manual_seed(0)
    return Net()


def load_data(partition_id: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Each partition: its own inputs and a partition-specific linear target (non-IID)."""
    g = torch.Generator().manual_seed(100 + partition_id)
    x = torch.randn(16 * (partition_id + 1), 4, generator=g)
    w = torch.tensor([1.0, -2.0, 0.5, partition_id - 1.0])
    return x, (x @ w).unsqueeze(1)


def train(net: Net, data, epochs: int, lr: float) -> float:
    x, y = data
    optimizer = torch.optim.SGD(net.parameters(), lr=lr)
    for _ in range(epochs):  # full batch: deterministic
        optimizer.zero_grad()
        loss = nn.functional.mse_loss(net(x), y)
        loss.backward()
        optimizer.step()
    return float(loss)


def test(net: Net, data) -> float:
    x, y = data
    with torch.no_grad():
        return float(nn.functional.mse_loss(net(x), y))


client_app = ClientApp()


@client_app.train()
def train_fn(msg: Message, context: Context) -> Message:
    net = make_net()
    net.load_state_dict(msg.content["arrays"].to_torch_state_dict())
    data = load_data(int(context.node_config["partition-id"]))
    loss = train(net, data, int(msg.content["config"]["local-epochs"]), float(msg.content["config"]["lr"]))
    metrics = MetricRecord({"train_loss": loss, "num-examples": len(data[0])})
    return Message(RecordDict({"arrays": ArrayRecord(net.state_dict()), "metrics": metrics}), reply_to=msg)


@client_app.evaluate()
def evaluate_fn(msg: Message, context: Context) -> Message:
    net = make_net()
    net.load_state_dict(msg.content["arrays"].to_torch_state_dict())
    data = load_data(int(context.node_config["partition-id"]))
    metrics = MetricRecord({"eval_loss": test(net, data), "num-examples": len(data[0])})
    return Message(RecordDict({"metrics": metrics}), reply_to=msg)


server_app = ServerApp()


@server_app.main()
def main(grid: Grid, context: Context) -> None:
    config = context.run_config
    strategy = FedAvg(fraction_train=float(config.get("fraction-train", 1.0)), min_available_nodes=NUM_PARTITIONS,
                      min_train_nodes=NUM_PARTITIONS, min_evaluate_nodes=NUM_PARTITIONS)
    central = {}

    def central_evaluate(server_round: int, arrays: ArrayRecord) -> MetricRecord:
        net = make_net()
        net.load_state_dict(arrays.to_torch_state_dict())
        central[server_round] = sum(test(net, load_data(p)) for p in range(NUM_PARTITIONS)) / NUM_PARTITIONS
        return MetricRecord({"central_loss": central[server_round]})

    result = strategy.start(
        grid=grid, initial_arrays=ArrayRecord(make_net().state_dict()),
        num_rounds=int(config.get("num-server-rounds", 3)),
        train_config=ConfigRecord({"local-epochs": int(config.get("local-epochs", 2)),
                                   "lr": float(config.get("lr", 0.1))}),
        evaluate_fn=central_evaluate)
    out = str(config.get("out", "")) or os.environ["QUICKSTART_OUT"]
    torch.save(result.arrays.to_torch_state_dict(), out)
    with open(out + ".json", "w") as f:
        json.dump({"central_loss": central,
                   "train_metrics": {r: dict(m) for r, m in result.train_metrics_clientapp.items()}}, f)
