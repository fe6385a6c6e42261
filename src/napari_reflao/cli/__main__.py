"""``python -m napari_reflao.cli``: the ``reflao`` command where no script is installed.

torchrun starts each process this way (``torchrun ... -m napari_reflao.cli train ...``).
"""

from __future__ import annotations

import sys

from napari_reflao.cli import main

sys.exit(main())
