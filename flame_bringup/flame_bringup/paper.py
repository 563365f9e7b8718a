"""The FLAME paper's Table II (mean ± std), printed beside our figures for comparison.

Its "RMSE" column is ELSA's validation MSE on raw actions (flame_learning.training.OfflineMetrics), and
its ± on success is the std over all test episodes pooled (flame_bringup.report.METRIC_DEFINITIONS).
"""

TASK_ORDER = ("slide_block_to_target", "close_box", "insert_onto_square_peg", "scoop_with_spatula")
METHOD_NAMES = {"fedavg": "FedAvg", "fedavgm": "FedAvgM", "fedopt": "FedOpt (Flower's class)",
                "fedadam": "FedOpt as FedAdam", "krum": "Krum", "multikrum": "MultiKrum", "fedmedian": "FedMedian",
                "fedtrimmedavg": "FedTrimmedAvg", "bulyan": "Bulyan"}
# The paper's FedOpt is "an adaptive server optimiser such as Adam"; ELSA's public code runs only FedAvg.
# So its row stands beside both readings: Flower's FedOpt class (which aggregates as FedAvg) and FedAdam.
PAPER_ROW = {"fedadam": "fedopt"}

# method -> task -> (RMSE x1e-2 mean, std, success mean, std)
TABLE_II = {
    "fedavg": {"slide_block_to_target": (2.64, 0.13, 0.24, 0.43), "close_box": (6.24, 0.79, 0.84, 0.37),
               "insert_onto_square_peg": (30.99, 0.52, 0.0, 0.0), "scoop_with_spatula": (3.85, 0.21, 0.0, 0.0)},
    "fedavgm": {"slide_block_to_target": (13.45, 0.26, 0.0, 0.0), "close_box": (11.9, 1.03, 0.54, 0.49),
                "insert_onto_square_peg": (38.58, 0.38, 0.0, 0.0), "scoop_with_spatula": (40.3, 0.32, 0.0, 0.0)},
    "fedopt": {"slide_block_to_target": (2.76, 0.13, 0.28, 0.45), "close_box": (6.86, 0.91, 0.70, 0.46),
               "insert_onto_square_peg": (30.75, 0.50, 0.0, 0.0), "scoop_with_spatula": (3.89, 0.22, 0.0, 0.0)},
    "krum": {"slide_block_to_target": (7.24, 2.23, 0.10, 0.30), "close_box": (9.68, 1.98, 0.86, 0.38),
             "insert_onto_square_peg": (28.13, 7.06, 0.0, 0.0), "scoop_with_spatula": (10.19, 0.76, 0.0, 0.0)},
}


def method_name(strategy: str) -> str:
    return METHOD_NAMES.get(strategy.lower(), strategy)


def paper_cell(strategy: str, task: str) -> tuple[str, str]:
    """The paper's (RMSE x1e-2, success) cells for a method and task, or dashes."""
    row = paper_figures(strategy, task)
    if row is None:
        return "—", "—"
    return f"{row[0]:.2f} ± {row[1]:.2f}", f"{row[2]:.2f} ± {row[3]:.2f}"


def paper_figures(strategy: str, task: str) -> tuple[float, float, float, float] | None:
    """The paper's (MSE x1e-2, std, success, std) for a method and task, or None."""
    strategy = strategy.lower()
    return TABLE_II.get(PAPER_ROW.get(strategy, strategy), {}).get(task)
