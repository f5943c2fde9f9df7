import sys

from viable.cli import main

sys.exit(main())
