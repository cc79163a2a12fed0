import sys

from evade.cli.main import main

sys.exit(main())
