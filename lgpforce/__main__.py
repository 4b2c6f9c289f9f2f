"""``python -m lgpforce`` is the ``lgpforce`` command."""

from lgpforce.cli import console

console()
