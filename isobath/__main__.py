import sys

from isobath.cli import main

sys.exit(main())
