"""``python -m neuralmls``: the ``neuralmls`` command."""

import sys

from neuralmls.commands import main

sys.exit(main())
