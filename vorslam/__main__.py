import sys

from vorslam.cli.main import main

sys.exit(main())
