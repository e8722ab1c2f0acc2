"""``python -m depthformer`` (also what ``torchrun -m depthformer`` runs)."""

import sys

from depthformer.cli import main

sys.exit(main())
