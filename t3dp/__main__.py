import sys

from t3dp.cli import main

sys.exit(main())
