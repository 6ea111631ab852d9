import sys

from monoprior.cli.main import main

sys.exit(main())
