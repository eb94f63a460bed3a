from formation_sim.cli import entry

entry()
