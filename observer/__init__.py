"""The Rerun observer and recorder: they watch the whole world on the wire (truth,
status, events, docks, fleet tasks) and import no runtime package (a task's target
is asked of the fleet manager over the wire, :mod:`cobot.task_queries`)."""
