"""Picklable stand-ins for batch tasks, for the executor tests (spawned workers import this module)."""

from __future__ import annotations

import time
from dataclasses import dataclass


@dataclass(frozen=True)
class FakeTask:
    """A task of `plans` items; the result is the sum of their squares, after `seconds` of sleep."""

    plans: tuple
    seconds: float = 0.002


def run_fake(task: FakeTask) -> tuple:
    time.sleep(task.seconds)
    return task.plans, sum(p * p for p in task.plans)


def split_fake(task: FakeTask) -> list:
    return [FakeTask((p,), task.seconds) for p in task.plans]


def lost_fake(task: FakeTask) -> tuple:
    return task.plans, None
