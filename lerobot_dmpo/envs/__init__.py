"""Simulated tasks, scripted experts, dataset recording and LeRobot env configs."""

from .tasks import OBS_TYPES, TASKS, ScriptedExpert, TaskSpec, get_task, list_tasks, register_task

__all__ = ["OBS_TYPES", "TASKS", "ScriptedExpert", "TaskSpec", "get_task", "list_tasks", "register_task"]
