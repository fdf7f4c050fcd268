"""The launcher's side of a ``[traffic]`` stream: its tasks as ``[[tasks]]`` entries.

:func:`entries` turns :func:`fleet.traffic.stream_of` into
:class:`cobot.scenario.TaskEntry` objects numbered after the scenario's own
``[[tasks]]``, each with its stream request id, so that
:class:`launch.fleet_run.FleetWatch` submits them at their times exactly as it
submits the scripted tasks (and judges them the same way), and
:func:`launch.run.check_tasks` validates them before anything starts.
"""

from __future__ import annotations

from cobot.scenario import Scenario, TaskEntry
from fleet.traffic import stream_of


def entries(scenario: Scenario) -> tuple[TaskEntry, ...]:
    """The scenario's ``[traffic]`` tasks as entries ``len(scenario.tasks)``, ... (empty
    without a stream)."""
    first = len(scenario.tasks)
    return tuple(TaskEntry(first + t.n, t.body, t.at_s, t.request_id) for t in stream_of(scenario))


def all_entries(scenario: Scenario) -> tuple[TaskEntry, ...]:
    """The scenario's ``[[tasks]]`` and then its stream's, each entry at its index."""
    return (*scenario.tasks, *entries(scenario))
