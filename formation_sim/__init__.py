"""The edge above the engine: the command line, benchmarks, plots, sweeps and reports.

Everything here may do I/O, start processes and threads, and import the server; `sim/`
imports nothing from here or from `server/`.
"""
