"""The four tasks of docs/model.md, registered by name (see :mod:`.base`)."""
from .base import StepResult, Task, TaskState, episode_rewards, load_object, make_task, register, task_class, task_names
from . import aggregation, formation, moving_gaussian, task_allocation  # noqa: F401  (registration)

__all__ = ["StepResult", "Task", "TaskState", "episode_rewards", "load_object", "make_task", "register", "task_class", "task_names"]
