import sys

from skyfix.cli import main

sys.exit(main())
