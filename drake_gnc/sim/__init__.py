"""sim: the closed-loop diagram, its simulation, and the verdict's rules checked as it flies.

Owns building the diagram (`diagram`), one simulation of it in its own Context (`flight`),
a mission flown sortie by sortie (`mission`), where the log goes as it flies (`flight_log`),
every rule that decides whether a flight completed its mission (`verdict`) and Theorem 1's
recovery sweep (`stability`).

May import: `systems`, `planning`, `world`, `config` and the floors below.
"""
