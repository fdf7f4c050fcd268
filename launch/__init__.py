"""The composition root: the ``cobot`` command, the launcher and in-process runs.

This is the one package allowed to import several of ``cobot``,
``robot_agent``, ``sim``, ``dock_station`` and ``fleet`` (as rotorpy's
environment composes vehicle, controller and trajectory). The packages
themselves never import each other; they meet on the wire.
"""
