"""The HIL rig: vehicle, roads, runners, bus server, dashboard, reports."""
