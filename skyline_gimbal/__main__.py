import sys

from skyline_gimbal.cli import main

if __name__ == "__main__":
    sys.exit(main())
