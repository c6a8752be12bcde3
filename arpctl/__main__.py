import sys

from arpctl.cli import main

sys.exit(main())
