"""``python -m meep_ik``: the main job on an embedded default scene (see ``meep_ik.demo``)."""
import sys

from .demo import main

sys.exit(main(sys.argv[1:]))
