"""The four FLAME tasks, by name (docs/ARCHITECTURE.md, "The tasks")."""

from .base import Task, Waypoint
from .close_box import CloseBox
from .insert_onto_square_peg import InsertOntoSquarePeg
from .scoop_with_spatula import ScoopWithSpatula
from .slide_block_to_target import SlideBlockToTarget

TASKS: dict[str, type[Task]] = {cls.name: cls for cls in (SlideBlockToTarget, CloseBox, InsertOntoSquarePeg,
                                                          ScoopWithSpatula)}


def make_task(name: str) -> Task:
    try:
        return TASKS[name]()
    except KeyError:
        raise ValueError(f"unknown task '{name}'; known: {', '.join(TASKS)}") from None


__all__ = ["TASKS", "Task", "Waypoint", "make_task"]
