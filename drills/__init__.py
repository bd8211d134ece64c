"""Fault drills against a simulated cell: drill files, the runner, the reports.

A client of the cell from the outside, like a commissioning engineer's laptop: it speaks the
console's HTTP API, OPC UA as the MES, and the mock PLC's control socket. Nothing of the
supervisor imports it; `cell drill ...` runs `python -m drills ...`.
"""
