import sys

from plant.cli import main

sys.exit(main())
