"""``python -m mapping.synth OUT``: the ``presist synth`` stage."""
import sys

from .generate import main

sys.exit(main())
