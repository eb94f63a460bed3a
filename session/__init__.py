"""The application layer (issue 24): one simulation run, live or headless, without web code.

`loop.SimulationLoop` owns a run (stepping on its own thread or driven inline, the obstacle
registry with ids, the request rules of `rules`, the running totals, the recording);
`status` renders what it says in words, `replay` records a run as one offline page,
`drawing` is the geometry every view draws. Above it: `server` (routes, schemas, the
request guard, the viser adapter) and `formation_sim` (the command line).
"""
