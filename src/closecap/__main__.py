import sys

from closecap.cli import main

sys.exit(main())
