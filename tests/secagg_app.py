"""A ServerApp + ClientApp pair in the structure of Flower's flower-secure-aggregation example (SecAgg+).

It mirrors `examples/flower-secure-aggregation` (secaggexample/client_app.py, server_app.py, task.py)
with `is-demo=false` and its CIFAR-10 data replaced by small synthetic tensors: the ClientApp is a
`NumPyClient` built by `client_fn` from the run config (`batch-size`, `local-epochs`, `learning-rate`)
and the node config (`partition-id`, `num-partitions`), wrapped by `secaggplus_mod`; the ServerApp runs
FedAvg through a `DefaultWorkflow` whose fit workflow is `SecAggPlusWorkflow(num-shares,
reconstruction-threshold)`, on a `LegacyContext`. Two additions for the tests: `num-partitions` falls
back to the run config where the node config lacks it (a robot's node config is its own), and the
ServerApp saves the final weights to `out`. Nothing here knows about ROS.
"""

import numpy as np
import torch
from flwr.client import ClientApp, NumPyClient
from flwr.client.mod import secaggplus_mod
from flwr.common import Context, Metrics, ndarrays_to_parameters
from flwr.server import Grid, LegacyContext, ServerApp, ServerConfig
from flwr.server.strategy import FedAvg
from flwr.server.workflow import DefaultWorkflow, SecAggPlusWorkflow
from flwr.server.workflow.constant import MAIN_PARAMS_RECORD
from torch import nn
from torch.utils.data import DataLoader, TensorDataset

CLASSES = 3


# -- task.py ----------------------------------------------------------------------------------------

class Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(6, 16), nn.Linear(16, CLASSES)

    def forward(self, x):
        return self.fc2(torch.relu(self.fc1(x)))


def make_net() -> Net:
    torch.manual_seed(0)
    return Net()


def get_weights(net: Net) -> list[np.ndarray]:
    return [value.cpu().numpy() for value in net.state_dict().values()]


def set_weights(net: Net, parameters: list[np.ndarray]) -> None:
    net.load_state_dict({k: torch.tensor(v) for k, v in zip(net.state_dict().keys(), parameters)}, strict=True)


def load_data(partition_id: int, num_partitions: int, batch_size: int) -> tuple[DataLoader, DataLoader]:
    """Each partition's own points, labelled by a rule shifted per partition (non-IID), 80/20 split."""
    g = torch.Generator().manual_seed(200 + partition_id + 1000 * num_partitions)
    x = torch.randn(40, 6, generator=g)
    y = ((x[:, 0] + x[:, 1] * (partition_id - 1) > 0).long() + (x[:, 2] > 1).long()).clamp(max=CLASSES - 1)
    train, test = TensorDataset(x[:32], y[:32]), TensorDataset(x[32:], y[32:])
    shuffled = torch.Generator().manual_seed(partition_id)  # the example's shuffle, the same on both engines
    return DataLoader(train, batch_size=batch_size, shuffle=True, generator=shuffled), DataLoader(test, batch_size)


def train(net: Net, trainloader: DataLoader, valloader: DataLoader, epochs: int, lr: float, device) -> dict:
    net.to(device)
    criterion = nn.CrossEntropyLoss()
    optimizer = torch.optim.SGD(net.parameters(), lr=lr, momentum=0.9)
    net.train()
    for _ in range(epochs):
        for x, y in trainloader:
            optimizer.zero_grad()
            criterion(net(x.to(device)), y.to(device)).backward()
            optimizer.step()
    val_loss, val_acc = test(net, valloader, device)
    return {"val_loss": val_loss, "val_accuracy": val_acc}


def test(net: Net, loader: DataLoader, device) -> tuple[float, float]:
    criterion = nn.CrossEntropyLoss(reduction="sum")
    net.eval()
    loss, correct, seen = 0.0, 0, 0
    with torch.no_grad():
        for x, y in loader:
            out = net(x.to(device))
            loss += float(criterion(out, y.to(device)))
            correct += int((out.argmax(1) == y.to(device)).sum())
            seen += len(y)
    return loss / seen, correct / seen


# -- client_app.py ----------------------------------------------------------------------------------

class FlowerClient(NumPyClient):
    def __init__(self, trainloader, valloader, local_epochs, learning_rate):
        self.net = make_net()
        self.trainloader, self.valloader = trainloader, valloader
        self.local_epochs, self.lr = local_epochs, learning_rate
        self.device = torch.device("cpu")

    def fit(self, parameters, config):
        set_weights(self.net, parameters)
        results = train(self.net, self.trainloader, self.valloader, self.local_epochs, self.lr, self.device)
        return get_weights(self.net), len(self.trainloader.dataset), results

    def evaluate(self, parameters, config):
        set_weights(self.net, parameters)
        loss, accuracy = test(self.net, self.valloader, self.device)
        return loss, len(self.valloader.dataset), {"accuracy": accuracy}


def client_fn(context: Context):
    partition_id = context.node_config["partition-id"]
    num_partitions = context.node_config.get("num-partitions", context.run_config["num-partitions"])
    batch_size = context.run_config["batch-size"]
    trainloader, valloader = load_data(partition_id, num_partitions, batch_size)
    return FlowerClient(trainloader, valloader, context.run_config["local-epochs"],
                        context.run_config["learning-rate"]).to_client()


client_app = ClientApp(client_fn=client_fn, mods=[secaggplus_mod])


# -- server_app.py ----------------------------------------------------------------------------------

def weighted_average(metrics: list[tuple[int, Metrics]]) -> Metrics:
    accuracies = [num_examples * m["accuracy"] for num_examples, m in metrics]
    return {"accuracy": sum(accuracies) / sum(num_examples for num_examples, _ in metrics)}


server_app = ServerApp()


@server_app.main()
def main(grid: Grid, context: Context) -> None:
    strategy = FedAvg(fraction_fit=1.0, fraction_evaluate=context.run_config["fraction-evaluate"],
                      min_available_clients=5, evaluate_metrics_aggregation_fn=weighted_average,
                      initial_parameters=ndarrays_to_parameters(get_weights(make_net())))
    out = str(context.run_config["out"])
    context = LegacyContext(context=context, config=ServerConfig(num_rounds=context.run_config["num-server-rounds"]),
                            strategy=strategy)
    fit_workflow = SecAggPlusWorkflow(num_shares=context.run_config["num-shares"],
                                      reconstruction_threshold=context.run_config["reconstruction-threshold"])
    DefaultWorkflow(fit_workflow=fit_workflow)(grid, context)
    final = context.state.array_records[MAIN_PARAMS_RECORD]
    np.savez(out, *[array.numpy() for array in final.values()])
