"""outputs: what the user reads and keeps: files, figures and numbers of a plan or a flight.

Owns the plan's files (`plan_files`), the flight's figures (`metrics`), the HTML report
(`report`), the Meshcat replay (`replay`), the autopilot and GIS exports (`exports`), the
Foxglove log (`mcap_log`), the `fly` job's folder (`flight_folder`) and atomic output
folders (`folders`).

May import: `sim`, `systems`, `planning`, `world`, `config` and the floors below.
"""
