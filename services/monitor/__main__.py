"""``python -m services.monitor --cell CELL.toml --zenoh-config Z.json5 --name monitor``."""

import sys

from services.monitor.service import main

if __name__ == "__main__":
    sys.exit(main())
