import sys

from offline_geometry.cli import main

sys.exit(main())
