"""``python -m risk_plugin.cli``: the same as the ``risk-plugin`` command."""
import sys

from risk_plugin.cli.main import main

sys.exit(main())
