"""dock_station."""
