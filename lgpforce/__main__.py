"""``python -m lgpforce`` is the ``lgpforce`` command."""

from lgpforce.cli import main

raise SystemExit(main())
