"""FLAME's learning side, shared by the robot clients and the aggregator: the BC policy, demonstration
bags and the dataset read from them, local training and metrics, the policy in the loop of a robot,
and the central evaluation (offline RMSE, online rollouts)."""
