"""dock_station: charging docks on the wire (`cobot dock`, see station.py)."""
