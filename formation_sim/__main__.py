import sys

from formation_sim.cli import main

sys.exit(main())
