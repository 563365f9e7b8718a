"""A ServerApp + ClientApp pair in the structure of Flower's quickstart-pytorch, to host over ROS 2.

It mirrors `examples/quickstart-pytorch` (client_app.py, server_app.py, task.py) with its data
replaced by small synthetic tensors: the ClientApp reads `local-epochs` and `batch-size` from
`context.run_config` and the learning rate from the train message's config, trains on mini-batches
of a shuffled DataLoader and replies with its weights, loss and example count; the ServerApp reads
`num-server-rounds`, `fraction-train` and `lr` from its run config and runs FedAvg with a central
`evaluate_fn`. Nothing here knows about ROS. The aggregator hosts it with
`-p server_app:=quickstart_app:server_app -p run_config:="num-server-rounds=3 …"`; Flower runs it
with the same run config (tests/flower_reference.py). `out` names the file for the final weights.
"""

import json

import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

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


def train(net: Net, data, epochs: int, lr: float, batch_size: int, partition_id: int) -> float:
    # Shuffled as the quickstart's trainloader is, by a seeded generator so both engines draw the same batches.
    loader = DataLoader(TensorDataset(*data), batch_size=batch_size, shuffle=True,
                        generator=torch.Generator().manual_seed(partition_id))
    optimizer = torch.optim.SGD(net.parameters(), lr=lr)
    running = 0.0
    for _ in range(epochs):
        for x, y in loader:
            optimizer.zero_grad()
            loss = nn.functional.mse_loss(net(x), y)
            loss.backward()
            optimizer.step()
            running += float(loss.detach())
    return running / (epochs * len(loader))


def test(net: Net, data) -> float:
    x, y = data
    with torch.no_grad():
        return float(nn.functional.mse_loss(net(x), y))


client_app = ClientApp()


@client_app.train()
def train_fn(msg: Message, context: Context) -> Message:
    net = make_net()
    net.load_state_dict(msg.content["arrays"].to_torch_state_dict())
    partition_id = int(context.node_config["partition-id"])
    data = load_data(partition_id)
    loss = train(net, data, context.run_config["local-epochs"], msg.content["config"]["lr"],
                 context.run_config["batch-size"], partition_id)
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
    strategy = FedAvg(fraction_train=float(config["fraction-train"]), min_available_nodes=NUM_PARTITIONS,
                      min_train_nodes=NUM_PARTITIONS, min_evaluate_nodes=NUM_PARTITIONS)
    central = {}

    def central_evaluate(server_round: int, arrays: ArrayRecord) -> MetricRecord:
        net = make_net()
        net.load_state_dict(arrays.to_torch_state_dict())
        central[server_round] = sum(test(net, load_data(p)) for p in range(NUM_PARTITIONS)) / NUM_PARTITIONS
        return MetricRecord({"central_loss": central[server_round]})

    result = strategy.start(
        grid=grid, initial_arrays=ArrayRecord(make_net().state_dict()),
        num_rounds=int(config["num-server-rounds"]), train_config=ConfigRecord({"lr": float(config["lr"])}),
        evaluate_fn=central_evaluate)
    out = str(config["out"])
    torch.save(result.arrays.to_torch_state_dict(), out)
    with open(out + ".json", "w") as f:
        json.dump({"central_loss": central,
                   "train_metrics": {r: dict(m) for r, m in result.train_metrics_clientapp.items()}}, f)
